"""The e-stop's state file, its settings and the reset decision (no service, no Zenoh)."""

from __future__ import annotations

from pathlib import Path

import pytest

from hw.types import DriveChainState
from ppf_driver.errors import ConfigError
from ppf_driver.service.estop import EstopSettings, EstopState
from ppf_driver.service.reset import reset_refusal
from ppf_driver.service.state_file import StateWriter, load_estop_state, resolve_state_dir


def test_state_dir_order() -> None:
    assert resolve_state_dir("/x/y", {"STATE_DIRECTORY": "/s"}) == Path("/x/y")
    assert resolve_state_dir(None, {"STATE_DIRECTORY": "/s:/t"}) == Path("/s")
    assert resolve_state_dir(None, {"XDG_STATE_HOME": "/xdg"}) == Path("/xdg/ppf-driver")
    assert resolve_state_dir(None, {"HOME": "/h"}) == Path("/h/.local/state/ppf-driver")


def test_state_roundtrip_missing_and_damaged(tmp_path: Path) -> None:
    path = tmp_path / "d" / "estop.json"
    assert not load_estop_state(path).engaged  # a first start
    writer = StateWriter(path)
    writer.prepare(EstopState((("pendant", "stop"),)))
    assert load_estop_state(path).holders == (("pendant", "stop"),)
    for damaged in (
        "{",
        '{"engaged": "yes"}',
        '{"engaged": true, "holders": [[1, 2]]}',
        "x" * 20000,
    ):
        path.write_text(damaged)
        state = load_estop_state(path)
        assert state.engaged, damaged  # fail safe: a damaged file engages
    path.write_text('{"engaged": true, "holders": []}')
    assert load_estop_state(path).engaged


def test_unwritable_state_dir_fails_at_start_up(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(Exception, match="state_dir"):
        StateWriter(blocker / "estop.json").prepare(EstopState())


def test_writer_thread_writes_the_newest(tmp_path: Path) -> None:
    writer = StateWriter(tmp_path / "estop.json")
    writer.prepare(EstopState())
    writer.start()
    writer.submit(EstopState((("a", "stop"),)))
    writer.submit(EstopState((("b", "stop"),)))
    writer.stop()
    assert load_estop_state(tmp_path / "estop.json").holders[0][0] in ("a", "b")
    assert load_estop_state(tmp_path / "estop.json").holders[-1][0] == "b"


@pytest.mark.parametrize(
    ("table", "key"),
    [
        ({"release_stations": "pendant"}, "release_stations"),
        ({"release_stations": ["a\nb"]}, "release_stations"),
        ({"release_quiet_s": 0}, "release_quiet_s"),
        ({"release_quiet_s": True}, "release_quiet_s"),
        ({"release_quiet_s": 500}, "release_quiet_s"),
        ({"deadman": [{"source": "p"}]}, "deadman[0]"),
        ({"deadman": [{"source": "p", "timeout_s": -1}]}, "deadman[0].timeout_s"),
        ({"deadman": {"source": "p"}}, "deadman"),
        ({"release": []}, "unknown"),
    ],
)
def test_estop_settings_name_key_and_value(table: dict, key: str) -> None:  # type: ignore[type-arg]
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        EstopSettings.from_table(table)


def test_reset_refusal() -> None:
    fault, ok = DriveChainState.FAULT, DriveChainState.OPERATIONAL
    assert reset_refusal(fault, None, False) is None
    assert reset_refusal(DriveChainState.HALTED, None, False) is None
    assert "moves" in (reset_refusal(ok, 0.9, False) or "")
    assert "moves" in (reset_refusal(fault, 0.2, False) or "")
    assert "nothing to reset" in (reset_refusal(ok, None, False) or "")
    assert "already" in (reset_refusal(fault, None, True) or "")
