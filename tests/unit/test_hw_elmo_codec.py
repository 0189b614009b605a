"""Elmo Harmonica codec against hand-written bytes; the Elmo keys of [drives]."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from hw import elmo_codec as e
from hw.config import DriveProtocolKind, hw_config_from_dict
from hw.types import MotorState
from ppf_driver.errors import ConfigError

ELMO_CONFIG = Path(__file__).resolve().parents[2] / "config" / "care-o-bot-3-elmo.toml"


def test_set_query_execute_bytes():
    assert e.pack_set("JV", 1000) == b"JV\x00\x00\xe8\x03\x00\x00"
    assert e.pack_set("JV", -1) == b"JV\x00\x00\xff\xff\xff\xff"
    assert e.pack_set("HM", 25412, 2) == b"HM\x02\x00\x44\x63\x00\x00"
    assert e.pack_set("mo", 1) == b"MO\x00\x00\x01\x00\x00\x00"
    assert e.pack_query("SR") == b"SR\x00\x00"
    assert e.pack_query("HM", 1) == b"HM\x01\x00"
    assert e.pack_execute("BG") == b"BG\x00\x00"
    assert e.pack_execute("ST") == b"ST\x00\x00"


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: e.pack_set("J", 1), "two ASCII letters"),
        (lambda: e.pack_set("J1", 1), "two ASCII letters"),
        (lambda: e.pack_set("JV", 2**31), "int32"),
        (lambda: e.pack_set("JV", 1.5), "int32"),  # type: ignore[arg-type]
        (lambda: e.pack_query("HM", -1), "index -1"),
        (lambda: e.pack_query("HM", 0x4000), "index 16384"),
        (lambda: e.pack_execute("JV"), "not an execute command"),
    ],
)
def test_bad_frames_raise_naming_the_value(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_decode_replies():
    assert e.decode(b"SR\x00\x00\x10\x00\x00\x00") == e.InterpreterFrame("SR", 0, 0x10, False)
    assert e.decode(b"BG\x00\x00") == e.InterpreterFrame("BG", 0, None, False)
    assert e.decode(b"HM\x01\x00\x00\x00\x00\x00") == e.InterpreterFrame("HM", 1, 0, False)
    err = e.decode(b"MO\x00\x40\x3a\x00\x00\x00")
    assert err == e.InterpreterFrame("MO", 0, 58, True)
    assert str(err) == "MO: error: motor must be on (EC 58)"  # Elmo's EC table
    assert e.error_text(57) == "motor must be off (EC 57)"
    assert e.error_text(21) == "operand out of range (EC 21)"
    assert e.error_text(48) == "motor could not start (EC 48)"
    assert e.error_text(999) == "interpreter error code 999"
    assert str(e.decode(b"HM\x02\x00\x44\x63\x00\x00")) == "HM[2]=25412"
    assert e.pack_reply("MO", 0, 58, error=True) == b"MO\x00\x40\x3a\x00\x00\x00"
    assert e.pack_reply("BG", 0, None) == b"BG\x00\x00"


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"SR", "length 2"),
        (b"SR\x00\x00\x00", "length 5"),
        (b"S1\x00\x00", "no letters"),
        (b"SR\x00\x80", "float"),
    ],
)
def test_decode_rejects_malformed(data, match):
    with pytest.raises(ValueError, match=match):
        e.decode(data)


@pytest.mark.parametrize(
    ("sr", "error", "state"),
    [
        (0x0000_0010, None, MotorState.ENABLED),
        (0x0000_0000, None, MotorState.DISABLED),
        (0x0000_0003, e.DriveErrorCode.UNDER_VOLTAGE, MotorState.FAULT),
        (0x0000_0005, e.DriveErrorCode.OVER_VOLTAGE, MotorState.FAULT),
        (0x0000_000B, e.DriveErrorCode.SHORT_CIRCUIT, MotorState.FAULT),
        (0x0000_000D, e.DriveErrorCode.OVER_TEMPERATURE, MotorState.FAULT),
        (0x0000_0040, None, MotorState.FAULT),
        (0x0000_2010, None, MotorState.ENABLED),
    ],
)
def test_status_register(sr, error, state):
    d = e.decode_sr(sr)
    assert d.drive_error is error and e.motor_state(d) is state
    assert d.motor_on == bool(sr & 0x10) and d.current_limit == bool(sr & 0x2000)
    if error is not None:
        assert e.encode_sr(motor_on=False, drive_error=error) == sr


def test_status_register_words_and_unknown_code():
    assert str(e.decode_sr(0x0B)) == "SR 0x0000000B, motor off, drive error: short-circuit"
    assert str(e.decode_sr(0x2050)) == (
        "SR 0x00002050, motor on, motor failure latched, current limit"
    )
    odd = e.decode_sr(0x07)  # code 6: not one the driver knows
    assert odd.drive_error is None and "unknown code 6" in str(odd)
    assert e.motor_state(odd) is MotorState.FAULT
    assert e.decode_sr(-1).raw == 0xFFFFFFFF  # int32 as received


def test_motor_failure_bits():
    assert e.describe_mf(0) == "MF 0x00000000: no failure"
    assert e.describe_mf(1 << 2 | 1 << 21) == "MF 0x00200004: feedback loss, motor stuck"
    assert "other bits 0x00000001" in e.describe_mf(1)
    assert e.motor_failures(1 << 7 | 1 << 8 | 1 << 17 | 1) == (
        e.MotorFailure.SPEED_TRACKING
        | e.MotorFailure.POSITION_TRACKING
        | e.MotorFailure.SPEED_LIMIT
    )
    assert e.consumer_heartbeat_entry(0, 1000) == 0x0000_03E8
    assert e.consumer_heartbeat_entry(5, 250) == 0x0005_00FA


# ------------------------------------------------------------------------------- config
def doc(**drives: object) -> dict:
    data = tomllib.loads(ELMO_CONFIG.read_text())
    data["drives"].update(drives)
    return data


def test_elmo_profile_loads_with_cob3_values():
    cfg = hw_config_from_dict(doc(), "cob.toml")
    assert cfg.drives.protocol is DriveProtocolKind.ELMO
    el = cfg.drives.elmo
    assert el is not None and el.homing
    assert el.homing_offsets == (25412, 26771, 25459, 26831)
    assert el.homing_input == 9 and el.homing_rate == -1.0
    assert (el.homing_gain, el.homing_dead_band) == (2.5, 0.03)
    assert [mc.node_id for mc in cfg.drives.motors] == [1, 3, 5, 7, 2, 4, 6, 8]
    assert list(cfg.motors.drive_sign) == [1, -1, 1, -1]
    assert list(cfg.motors.steer_sign) == [-1, 1, -1, 1]
    assert el.drive_deceleration == (500000.0,) * 4 and el.steer_deceleration == (1e6,) * 4
    assert cfg.drives.host_heartbeat_timeout_ms == 1000


def test_elmo_profile_is_a_full_service_config():
    from ppf_driver.service.config import load_config

    packaged = tomllib.loads(
        (Path(__file__).resolve().parents[2] / "ppf_driver/data/care-o-bot-3.toml").read_text()
    )
    mine = tomllib.loads(ELMO_CONFIG.read_text())
    assert set(packaged) <= set(mine)
    cfg = load_config(ELMO_CONFIG)
    assert cfg.hw.drives.protocol is DriveProtocolKind.ELMO


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        ("homing", "yes", r"cob.toml: drives.homing = 'yes': expected true or false"),
        ("homing_offsets", [1, 2, 3], r"drives.homing_offsets = \[1, 2, 3\]: expected 4 int32"),
        ("homing_offsets", [1, 2, 3, 2.5], r"drives.homing_offsets = .*: expected 4 int32"),
        ("homing_rate", 0, r"drives.homing_rate = 0: expected a rate"),
        ("homing_gain", -1, r"drives.homing_gain = -1: expected a finite number > 0"),
        ("homing_input", -2, r"drives.homing_input = -2: expected an integer"),
        ("steer_deceleration", [1, 2], r"drives.steer_deceleration = \[1, 2\]: expected 4"),
        ("status_polls_per_cycle", 0, r"drives.status_polls_per_cycle = 0"),
        ("homing_bogus", 1, r"unknown key\(s\) \['homing_bogus'\]"),
    ],
)
def test_bad_elmo_keys_name_file_key_value(key, value, match):
    with pytest.raises(ConfigError, match=match):
        hw_config_from_dict(doc(**{key: value}), "cob.toml")


def test_elmo_keys_are_unknown_for_cia402():
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \[.*'homing'"):
        hw_config_from_dict(doc(protocol="cia402"), "cob.toml")
