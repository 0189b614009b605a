"""A plain-JSON picture of a loaded config, to compare loads across refactors of the loader.

`python -m tests.unit.config_snapshot` rewrites tests/unit/data/config_snapshots.json from
the current loader; test_config_snapshots.py compares each file's load against it.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
SNAPSHOTS = Path(__file__).resolve().parent / "data" / "config_snapshots.json"

#: Keys whose values name where the file was read (not what was read).
_LOCATION_KEYS = {"source", "document", "config_file"}


def plain(value: Any) -> Any:
    """Dataclasses, enums, arrays and tuples as JSON values (dataclass fields sorted)."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: plain(getattr(value, f.name))
            for f in sorted(dataclasses.fields(value), key=lambda f: f.name)
            if f.name not in _LOCATION_KEYS
        }
    if isinstance(value, enum.Enum):
        return plain(value.value)
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in sorted(value.items())}
    if isinstance(value, float | int | str | bool) or value is None:
        return value
    return repr(value)


def config_files() -> list[Path]:
    """The service config files of the repository: config/*.toml with an [undercarriage]
    (full robot files) and the packaged default."""
    files = [ROOT / "ppf_driver" / "data" / "care-o-bot-3.toml"]
    files += sorted((ROOT / "config").glob("*.toml"))
    return files


def snapshot(path: Path) -> dict[str, Any]:
    """What each loader makes of `path` (a loader that refuses it: its error's class)."""
    import tomllib

    from hw.config import load_hw_config
    from ppf_driver.core.controllers import ControllerParams
    from ppf_driver.service.config import load_config

    out: dict[str, Any] = {}
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    if "undercarriage" in doc:
        cfg = load_config(path)
        out["driver"] = plain(cfg)
        out["hw"] = plain(load_hw_config(path))
    out["controller"] = plain(ControllerParams.from_toml_table(doc.get("controller", {})))
    return out


def snapshots() -> dict[str, Any]:
    return {str(p.relative_to(ROOT)): snapshot(p) for p in config_files()}


if __name__ == "__main__":
    SNAPSHOTS.write_text(json.dumps(snapshots(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {SNAPSHOTS}", file=sys.stderr)
