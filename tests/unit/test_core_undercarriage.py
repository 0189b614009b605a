"""Undercarriage (geometry, limits, Care-O-bot 3 profile, TOML) and MotorScaling."""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ppf_driver.config_file import load_undercarriage, read_toml
from ppf_driver.core import MotorScaling, SteerServoGains, Undercarriage
from ppf_driver.core.toml_out import dumps_toml
from ppf_driver.errors import ConfigError

COB3 = Undercarriage.care_o_bot_3()


def test_care_o_bot_3_values() -> None:
    """cob3-3 Platform.ini values from care-o-bot-3.md."""
    np.testing.assert_array_equal(
        COB3.steer_axes,
        [[0.235, 0.185], [-0.235, 0.185], [-0.235, -0.185], [0.235, -0.185]],
    )
    assert COB3.num_wheels == 4
    assert COB3.wheel_radius == 0.075
    assert COB3.wheel_offset == 0.022
    assert COB3.steer_drive_coupling == 0.5
    np.testing.assert_allclose(COB3.neutral_steer, [math.pi, math.pi, 0.0, 0.0])
    assert COB3.max_steer_rate == 24.4
    assert COB3.max_drive_rate == 12.267
    assert COB3.d_max == 0.299
    assert COB3.max_linear_speed == 1.1
    assert COB3.max_angular_speed == 1.8
    g = COB3.steer_servo
    assert (g.spring, g.damping, g.virtual_mass, g.max_rate, g.max_accel) == (
        15.0,
        2.75,
        0.1,
        10.0,
        40.0,
    )
    # d_max is the centre-to-axis distance (design: that puts the singular points at 0.785).
    assert COB3.d_max == pytest.approx(math.hypot(0.235, 0.185), abs=1e-3)


def test_undercarriage_is_frozen_and_its_arrays_read_only() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        COB3.d_max = 1.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        COB3.steer_axes[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        COB3.neutral_steer[0] = 1.0


def test_input_arrays_are_copied() -> None:
    axes = np.array([[0.3, 0.2], [-0.3, 0.2], [0.0, -0.3]])
    base = dataclasses.replace(COB3, steer_axes=axes, neutral_steer=np.zeros(3))
    axes[0, 0] = 9.0
    assert base.steer_axes[0, 0] == 0.3


def test_toml_text_round_trip() -> None:
    text = COB3.to_toml()
    assert "[undercarriage]" in text and "[undercarriage.steer_servo]" in text
    assert Undercarriage.from_toml(text) == COB3


def test_toml_file_round_trip(tmp_path: Path) -> None:
    other = dataclasses.replace(
        COB3,
        name="other base",
        d_max=0.35,
        wheel_offset=-0.01,
        steer_servo=SteerServoGains(spring=20.0, max_accel=55.5),
    )
    path = tmp_path / "base.toml"
    path.write_text(other.to_toml(), encoding="utf-8")
    assert load_undercarriage(path) == other
    assert load_undercarriage(str(path)) == other
    assert load_undercarriage(path) != COB3


@settings(deadline=None, max_examples=30)
@given(
    st.integers(2, 6).flatmap(
        lambda m: st.tuples(
            st.lists(
                st.tuples(st.floats(-1, 1), st.floats(-1, 1)).filter(
                    lambda p: math.hypot(*p) > 0.01
                ),
                min_size=m,
                max_size=m,
            ),
            st.lists(st.floats(-math.pi, math.pi), min_size=m, max_size=m),
        )
    ),
    st.floats(0.01, 0.3),
    st.floats(0.01, 5.0),
    st.text(max_size=20),
)
def test_toml_round_trip_of_random_bases(
    geometry: tuple[list[tuple[float, float]], list[float]],
    radius: float,
    d_max: float,
    name: str,
) -> None:
    axes, neutral = geometry
    base = dataclasses.replace(
        COB3,
        steer_axes=np.array(axes),
        neutral_steer=np.array(neutral),
        wheel_radius=radius,
        d_max=d_max,
        name=name,
    )
    back = Undercarriage.from_toml(base.to_toml())
    assert back == base
    np.testing.assert_array_equal(back.steer_axes, base.steer_axes)  # bit-exact floats
    assert back.name == name


def test_care_o_bot_3_is_the_packaged_profile() -> None:
    """One source for the geometry: the packaged TOML's [undercarriage] table."""
    packaged = Path(__file__).resolve().parents[2] / "ppf_driver" / "data" / "care-o-bot-3.toml"
    table = read_toml(packaged)["undercarriage"]
    assert Undercarriage.care_o_bot_3() == Undercarriage.from_toml_table(table)
    assert Undercarriage.care_o_bot_3().to_toml_table()["steer_axes"] == table["steer_axes"]


def test_toml_on_one_line_longer_than_a_file_name() -> None:
    """An inline table on one line is TOML text, not a path (even past the 255-byte limit)."""
    table = {k: v for k, v in COB3.to_toml_table().items() if k != "steer_servo"}
    line = "undercarriage = {" + ", ".join(f"{k} = {json.dumps(v)}" for k, v in table.items())
    line += "}"
    assert len(line) > 255 and "\n" not in line
    assert Undercarriage.from_toml(line) == COB3


def _table() -> dict[str, object]:
    return tomllib.loads(COB3.to_toml())["undercarriage"]


def test_unknown_key_error_names_the_key() -> None:
    table = _table()
    table["wheel_radus"] = 0.1
    with pytest.raises(ValueError, match="wheel_radus"):
        Undercarriage.from_toml_table(table)


@pytest.mark.parametrize("key", ["steer_axes", "wheel_radius", "d_max", "max_drive_rate"])
def test_missing_key_error_names_the_key(key: str) -> None:
    table = _table()
    del table[key]
    with pytest.raises(ValueError, match=key):
        Undercarriage.from_toml_table(table)


def test_optional_keys_take_their_defaults() -> None:
    table = _table()
    for key in ("steer_servo", "name", "max_linear_speed"):
        del table[key]
    base = Undercarriage.from_toml_table(table)
    assert base.steer_servo == SteerServoGains()
    assert base.max_linear_speed == 1.1


def test_servo_table_errors_name_the_key() -> None:
    table = _table()
    table["steer_servo"] = {"sprung": 1.0}
    with pytest.raises(ValueError, match="sprung"):
        Undercarriage.from_toml_table(table)
    table["steer_servo"] = {"damping": -1.0}
    with pytest.raises(ValueError, match="damping"):
        Undercarriage.from_toml_table(table)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("wheel_radius", -0.1),
        ("wheel_radius", "big"),
        ("d_max", 0.0),
        ("max_steer_rate", float("inf")),
        ("neutral_steer", [0.0, 0.0]),
        ("steer_axes", [[0.1, 0.2, 0.3]]),
        ("wheel_offset", float("nan")),
    ],
)
def test_bad_values_name_the_key(key: str, value: object) -> None:
    table = _table()
    table[key] = value
    with pytest.raises(ValueError, match=key):
        Undercarriage.from_toml_table(table)


def test_toml_text_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"no \[undercarriage\] table"):
        Undercarriage.from_toml("[robot]\nname = 'x'\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        Undercarriage.from_toml("[undercarriage\nname = 'x'\n")
    bad = tmp_path / "bad.toml"
    bad.write_text("[undercarriage]\nname = 'x'\n", encoding="utf-8")
    with pytest.raises(ConfigError, match=r"bad\.toml") as info:
        load_undercarriage(bad)
    assert "missing key" in str(info.value)
    with pytest.raises(ConfigError, match=r"nope\.toml"):
        load_undercarriage(tmp_path / "nope.toml")
    with pytest.raises(ValueError, match="expected TOML text"):
        Undercarriage.from_toml(bad)  # type: ignore[arg-type]  # a path is not text


def test_equality_and_hash_follow_the_values() -> None:
    again = Undercarriage.care_o_bot_3()
    assert again == COB3 and hash(again) == hash(COB3)
    assert dataclasses.replace(COB3, max_drive_rate=12.0) != COB3


def test_dumps_toml_is_read_back_by_tomllib() -> None:
    data = {"a": 1, "b": [1.5, -2e-9, 1e300], "c": 'quote " and \\ \u00e9', "t": {"x": True}}
    assert tomllib.loads(dumps_toml(data)) == data
    with pytest.raises(ValueError, match="b"):
        dumps_toml({"b": float("nan")})


# ---------------------------------------------------------------- motor scaling

MOTORS = MotorScaling.care_o_bot_3()


def test_care_o_bot_3_motor_signs_and_gears() -> None:
    """cob3-3: drives +1, -1, +1, -1; steers -1, +1, -1, +1; drive gear 15*2, steer 12.6667."""
    steer, drive = MOTORS.motor_from_wheel(np.ones(4), np.ones(4))
    np.testing.assert_allclose(steer, [-12.6667, 12.6667, -12.6667, 12.6667])
    np.testing.assert_allclose(drive, [30.0, -30.0, 30.0, -30.0])
    assert MOTORS.num_wheels == 4


@settings(deadline=None)
@given(
    st.lists(st.floats(-100, 100), min_size=4, max_size=4),
    st.lists(st.floats(-100, 100), min_size=4, max_size=4),
)
def test_motor_wheel_round_trip(steer: list[float], drive: list[float]) -> None:
    ms, md = MOTORS.motor_from_wheel(steer, drive)
    ws, wd = MOTORS.wheel_from_motor(ms, md)
    np.testing.assert_allclose(ws, steer, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(wd, drive, rtol=1e-12, atol=1e-12)
    # Motor level keeps magnitudes times the gear, sign per motor.
    np.testing.assert_allclose(np.abs(ms), np.abs(steer) * 12.6667, rtol=1e-12)
    np.testing.assert_allclose(np.sign(md), np.sign(drive) * MOTORS.drive_sign)


def test_motor_scaling_toml_round_trip() -> None:
    text = dumps_toml({"motors": MOTORS.to_toml_table()})
    back = MotorScaling.from_toml_table(tomllib.loads(text)["motors"])
    for key in ("steer_sign", "drive_sign", "steer_gear", "drive_gear"):
        np.testing.assert_array_equal(getattr(back, key), getattr(MOTORS, key))


def test_motor_scaling_key_errors_name_the_key() -> None:
    table = MOTORS.to_toml_table()
    del table["drive_gear"]
    with pytest.raises(ValueError, match=r"missing.*drive_gear"):
        MotorScaling.from_toml_table(table)
    table = MOTORS.to_toml_table()
    table["steer_signs"] = [1, 1, 1, 1]
    with pytest.raises(ValueError, match=r"unknown.*steer_signs"):
        MotorScaling.from_toml_table(table)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("steer_sign", [1.0, 0.5, 1.0, -1.0]),
        ("drive_sign", [1.0, -1.0, 1.0]),
        ("steer_gear", [1.0, 0.0, 1.0, 1.0]),
        ("drive_gear", [1.0, float("nan"), 1.0, 1.0]),
    ],
)
def test_motor_scaling_bad_values_name_the_key(key: str, value: list[float]) -> None:
    table = MOTORS.to_toml_table()
    table[key] = value
    with pytest.raises(ValueError, match=key):
        MotorScaling.from_toml_table(table)


@settings(deadline=None)
@given(st.text(max_size=40))
def test_dumps_toml_strings_round_trip(text: str) -> None:
    """Any text (non-BMP characters, control characters, DEL, quotes) survives the writer."""
    assert tomllib.loads(dumps_toml({"s": text}))["s"] == text
