"""Keys renamed to carry their unit (issue 19.6) are still read for one release under the old
name, with a DeprecationWarning naming the new key; both names at once are refused."""

from __future__ import annotations

import tomllib
from typing import Any

import pytest

from ppf_driver.config_file import read_toml
from ppf_driver.errors import ConfigError
from ppf_driver.service.config import DEFAULT_CONFIG, config_from_document

#: (section, the old key and value, the new key and the value it must load as)
CASES: tuple[tuple[str, str, Any, str, Any], ...] = (
    ("command_filter", "stale_timeout", 0.7, "stale_timeout_s", 0.7),
    ("command_filter", "log_interval", 2.0, "log_interval_s", 2.0),
    ("estop", "log_interval", 3.0, "log_interval_s", 3.0),
    ("arbitration", "log_interval", 4.0, "log_interval_s", 4.0),
    ("drives", "pdo_answer_timeout_ms", 6.0, "pdo_answer_timeout_s", 0.006),
    ("teleop", "key_hold", 0.9, "key_hold_s", 0.9),
)


def _document() -> dict[str, Any]:
    return read_toml(DEFAULT_CONFIG)


def _loaded(cfg: Any, section: str, key: str) -> Any:
    owner = {
        "command_filter": cfg.command_filter,
        "estop": cfg.estop,
        "arbitration": cfg.arbitration,
        "drives": cfg.hw.drives,
        "teleop": cfg.teleop,
    }[section]
    return getattr(owner, key)


@pytest.mark.parametrize(("section", "old", "value", "new", "loaded"), CASES)
def test_an_old_key_is_read_with_a_warning_naming_the_new_one(
    section: str, old: str, value: Any, new: str, loaded: Any
) -> None:
    doc = _document()
    table = doc.setdefault(section, {})
    table.pop(new, None)
    table[old] = value
    with pytest.warns(DeprecationWarning, match=rf"{section}\.{old} is deprecated.*use {new}"):
        cfg = config_from_document(doc, "old.toml")
    assert _loaded(cfg, section, new) == pytest.approx(loaded, rel=1e-12)


@pytest.mark.parametrize(("section", "old", "value", "new", "loaded"), CASES)
def test_the_new_key_loads_without_a_warning(
    section: str, old: str, value: Any, new: str, loaded: Any, recwarn: pytest.WarningsRecorder
) -> None:
    doc = _document()
    doc.setdefault(section, {})[new] = loaded
    cfg = config_from_document(doc, "new.toml")
    assert _loaded(cfg, section, new) == pytest.approx(loaded, rel=1e-12)
    assert [w for w in recwarn if issubclass(w.category, DeprecationWarning)] == []


@pytest.mark.parametrize(("section", "old", "value", "new", "loaded"), CASES)
def test_both_names_at_once_are_refused(
    section: str, old: str, value: Any, new: str, loaded: Any
) -> None:
    doc = _document()
    doc.setdefault(section, {}).update({old: value, new: loaded})
    with pytest.raises(ConfigError, match=rf"both '{old}' \(deprecated\) and '{new}'"):
        config_from_document(doc, "both.toml")


def test_an_arbitration_input_timeout_is_read_as_timeout_s() -> None:
    doc = _document()
    doc["arbitration"] = tomllib.loads("[inputs.json]\ntimeout = 2.0\n")
    with pytest.warns(DeprecationWarning, match=r"inputs\.json\.timeout is deprecated.*timeout_s"):
        cfg = config_from_document(doc, "old.toml")
    assert {i.name: i.timeout_s for i in cfg.arbitration.inputs}["json"] == 2.0


def test_the_packaged_files_use_the_new_names(recwarn: pytest.WarningsRecorder) -> None:
    from ppf_driver.service.config import load_config

    load_config()
    load_config(DEFAULT_CONFIG.parents[2] / "config" / "care-o-bot-3-elmo.toml")
    assert [str(w.message) for w in recwarn if issubclass(w.category, DeprecationWarning)] == []
