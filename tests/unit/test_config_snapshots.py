"""Every config file of the repository loads as it did before the loader was unified (issue 19):
tests/unit/data/config_snapshots.json holds what the old loaders made of each file (written by
`python -m tests.unit.config_snapshot` on the last commit before the change). Keys renamed since
(units in names) are mapped onto their new names first; [dashboard] and [teleop], then plain
tables, must give the typed configs of those tables."""

from __future__ import annotations

import copy
import json
from typing import Any

import pytest

from tests.unit.config_snapshot import ROOT, SNAPSHOTS, config_files, plain, snapshot

#: (path inside a snapshot, old key, new key, scale) of the keys renamed since the snapshot.
RENAMED: tuple[tuple[tuple[str, ...], str, str, float], ...] = (
    (("command_filter",), "stale_timeout", "stale_timeout_s", 1.0),
    (("command_filter",), "log_interval", "log_interval_s", 1.0),
    (("estop",), "log_interval", "log_interval_s", 1.0),
    (("arbitration",), "log_interval", "log_interval_s", 1.0),
    (("hw", "drives"), "pdo_answer_timeout_ms", "pdo_answer_timeout_s", 1e-3),
    (("hw", "drives"), "elmo", "options", 1.0),
)


#: (table, key, default) of the keys added since the snapshot (the old loaders had no such key).
ADDED: tuple[tuple[str, str, Any], ...] = (("controller", "backend", "auto"),)


def _at(tree: dict[str, Any], path: tuple[str, ...]) -> dict[str, Any]:
    for key in path:
        tree = tree[key]
    return tree


def _move(table: dict[str, Any], old: str, new: str, scale: float) -> None:
    value = table.pop(old)
    table[new] = value * scale if scale != 1.0 else value


def upgrade(old: dict[str, Any]) -> dict[str, Any]:
    """A snapshot of the old loaders in today's names and types."""
    from dashboard.config import DashboardConfig
    from ppf_driver.teleop.config import TeleopConfig

    out = copy.deepcopy(old)
    for table, key, default in ADDED:
        for tree in (out, out.get("driver", {})):
            if table in tree:
                tree[table].setdefault(key, default)
    for section in ("driver", "hw"):
        if section not in out:
            continue
        tree = {"hw": out[section]} if section == "hw" else out[section]
        for path, old_key, new_key, scale in RENAMED:
            if path[0] == "hw" or section == "driver":
                _move(_at(tree, path), old_key, new_key, scale)
        if section == "driver":
            for entry in tree["arbitration"]["inputs"]:
                _move(entry, "timeout", "timeout_s", 1.0)
            tree["dashboard"] = plain(DashboardConfig.from_toml_table(tree["dashboard"]))
            tree["teleop"] = plain(TeleopConfig.from_toml_table(tree["teleop"]))
    return out


def _golden() -> dict[str, Any]:
    result: dict[str, Any] = json.loads(SNAPSHOTS.read_text(encoding="utf-8"))
    return result


def test_every_config_file_has_a_snapshot() -> None:
    names = {str(p.relative_to(ROOT)) for p in config_files()}
    assert names == set(_golden())
    assert "config/care-o-bot-3-elmo.toml" in names and "ppf_driver/data/care-o-bot-3.toml" in names


@pytest.mark.parametrize("name", sorted(_golden()))
def test_the_file_loads_as_before(name: str) -> None:
    expected = upgrade(_golden()[name])
    got = json.loads(json.dumps(snapshot(ROOT / name)))
    assert _same(got, expected) == []


def _same(a: Any, b: Any, where: str = "") -> list[str]:
    """The paths where a and b differ (floats to 1e-12 relative: ms -> s is a product)."""
    if isinstance(a, dict) and isinstance(b, dict):
        diffs = [f"{where}.{k}: only in one" for k in sorted(set(a) ^ set(b))]
        for k in sorted(set(a) & set(b)):
            diffs += _same(a[k], b[k], f"{where}.{k}")
        return diffs
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where}: lengths {len(a)} != {len(b)}"]
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in _same(x, y, f"{where}[{i}]")
        ]
    if isinstance(a, float) and isinstance(b, float):
        return [] if a == pytest.approx(b, rel=1e-12, abs=0) else [f"{where}: {a!r} != {b!r}"]
    return [] if a == b and type(a) is type(b) else [f"{where}: {a!r} != {b!r}"]
