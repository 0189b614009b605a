"""Reading config files: the one place a TOML file is opened and parsed (the I/O edge).

`read_toml` gives the parsed document or a ConfigError naming the file; every command and
loader that takes a config file goes through it (`ppf_driver.service.config.load_config` for
the whole service file, `hw.config.load_hw_config`, `ppf-driver simulate / fig4 / teleop /
dashboard`). The tables are then handed to their typed `from_toml_table` / `from_table`.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from ppf_driver.errors import ConfigError


def read_toml(path: str | Path) -> dict[str, Any]:
    """The parsed TOML document of `path`; ConfigError naming the file (unreadable, not TOML)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{p}: cannot read the config file: {err.strerror or err}") from err
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p}: not valid TOML: {err}") from err


def read_tables(path: str | Path | None) -> dict[str, Any]:
    """`read_toml(path)`, or an empty document without a file."""
    return {} if path is None else read_toml(path)


def load_undercarriage(path: str | Path) -> Any:
    """The `[undercarriage]` of a TOML file (a `ppf_driver.core.Undercarriage`); ConfigError
    naming the file and the key."""
    from ppf_driver.core import Undercarriage

    doc = read_toml(path)
    where = f"{path}: undercarriage"
    if "undercarriage" not in doc:
        raise ConfigError(f"{where}: no [undercarriage] table")
    try:
        return Undercarriage.from_toml_table(doc["undercarriage"], where=where)
    except ConfigError:
        raise
    except ValueError as err:
        raise ConfigError(str(err)) from err


def table_of(path: str | Path | None, doc: dict[str, Any], section: str, parse: Any) -> Any:
    """`parse(doc[section])` (None when absent), a ConfigError prefixed with the file's name."""
    try:
        return parse(doc.get(section))
    except ConfigError as err:
        if path is None:
            raise
        raise ConfigError(f"{path}: {err}") from err
