"""Pure teleop mapping: axes -> twist, deadman, deadzone, scaling, keys, the release gate."""

from __future__ import annotations

import math

import pytest

from ppf_driver.errors import ConfigError
from ppf_driver.teleop.config import TeleopConfig
from ppf_driver.teleop.mapping import (
    ZERO,
    GateState,
    JoystickState,
    Key,
    KeyboardMapper,
    ReleaseGate,
    apply_deadzone,
    clip_twist,
    joystick_twist,
    keys_from_bytes,
    twist_from_pad,
)

CFG = TeleopConfig(max_linear=0.5, max_angular=1.0, deadzone=0.1, deadman_button=4)


def test_deadzone() -> None:
    assert apply_deadzone(0.05, 0.1) == 0.0
    assert apply_deadzone(-0.1, 0.1) == 0.0
    assert apply_deadzone(1.0, 0.1) == 1.0
    assert apply_deadzone(-0.55, 0.1) == pytest.approx(-0.5)
    assert apply_deadzone(3.0, 0.1) == 1.0
    with pytest.raises(ValueError, match="nan"):
        apply_deadzone(math.nan, 0.1)


def test_deadman_released_gives_zero_and_inactive() -> None:
    state = JoystickState(axes={1: -32767, 0: 0, 3: 0}, buttons={4: False})
    assert joystick_twist(state, CFG) == (ZERO, False)
    assert joystick_twist(JoystickState(axes={1: -32767}), CFG) == (ZERO, False)


def test_axes_mapping_and_inversion() -> None:
    # Linux: stick up = negative axis 1; inverted -> forward.
    up = JoystickState(axes={1: -32767}, buttons={4: True})
    (vx, vy, wz), held = joystick_twist(up, CFG)
    assert held and vx == pytest.approx(0.5) and vy == 0.0 and wz == 0.0
    left = JoystickState(axes={0: -32767, 3: -32767}, buttons={4: True})
    (vx, vy, wz), _ = joystick_twist(left, CFG)
    assert vy == pytest.approx(0.5) and wz == pytest.approx(1.0)
    not_inverted = CFG.replace(invert_vx=False, axis_vx=2)
    (vx, _, _), _ = joystick_twist(JoystickState(axes={2: 16383}, buttons={4: True}), not_inverted)
    assert vx == pytest.approx(0.5 * (16383 / 32767 - 0.1) / 0.9)


def test_diagonal_is_clipped_to_max_linear() -> None:
    corner = JoystickState(axes={0: -32767, 1: -32767}, buttons={4: True})
    (vx, vy, _), _ = joystick_twist(corner, CFG)
    assert math.hypot(vx, vy) == pytest.approx(0.5)
    assert vx == pytest.approx(vy)


def test_pad_and_clip() -> None:
    assert twist_from_pad(1.0, 1.0, -2.0, 0.4, 0.8) == pytest.approx(
        (0.4 / math.sqrt(2), 0.4 / math.sqrt(2), -0.8)
    )
    assert clip_twist(0.1, 0.0, 0.1, 0.5, 1.0) == (0.1, 0.0, 0.1)
    assert clip_twist(1.0, 0.0, 0.0, 0.0, 1.0) == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="rotation"):
        twist_from_pad(0.0, 0.0, math.inf, 0.4, 0.8)


def test_keys_from_bytes() -> None:
    assert keys_from_bytes(b"w\x1b[Dq") == [Key.FORWARD, Key.LEFT, Key.ROTATE_LEFT]
    assert keys_from_bytes(b"W ") == [Key.FORWARD, Key.STOP]
    assert keys_from_bytes(b"\x03") == [Key.QUIT]
    assert keys_from_bytes(b"z9") == []


def test_keyboard_hold_and_release() -> None:
    kb = KeyboardMapper(TeleopConfig(key_linear=0.2, key_angular=0.5, key_hold_s=0.5))
    assert kb.twist(0.0) == (ZERO, False)
    kb.press(Key.FORWARD, 0.0)
    kb.press(Key.ROTATE_LEFT, 0.1)
    assert kb.twist(0.2) == ((0.2, 0.0, 0.5), True)
    kb.press(Key.FORWARD, 0.4)  # key repeat keeps it
    assert kb.twist(0.7) == ((0.2, 0.0, 0.0), True)  # rotate released (0.6 s old)
    assert kb.twist(1.0) == (ZERO, False)  # no repeat: released
    kb.press(Key.LEFT, 2.0)
    kb.press(Key.RIGHT, 2.1)  # the opposite key replaces it
    assert kb.twist(2.2) == ((0.0, -0.2, 0.0), True)
    kb.press(Key.STOP, 2.3)
    assert kb.twist(2.3) == (ZERO, False)
    kb.press(Key.FORWARD, 3.0)
    kb.press(Key.QUIT, 3.1)
    assert kb.quit and kb.twist(3.1) == (ZERO, False)


def test_release_gate() -> None:
    gate = ReleaseGate(stop_repeats=2)
    assert gate.step(ZERO, False) is None  # idle: nothing (other sources may drive)
    assert gate.step((0.1, 0.0, 0.0), True) == (0.1, 0.0, 0.0)
    assert gate.state is GateState.ACTIVE
    assert gate.step((0.1, 0.0, 0.0), False) == ZERO
    assert gate.state is GateState.STOPPING
    assert gate.step((0.1, 0.0, 0.0), False) == ZERO
    assert gate.step((0.1, 0.0, 0.0), False) is None
    assert gate.state is GateState.IDLE
    with pytest.raises(ValueError, match="stop_repeats"):
        ReleaseGate(0)


def test_teleop_config_errors_name_key_and_value() -> None:
    assert TeleopConfig.from_toml_table(None) == TeleopConfig()
    assert TeleopConfig.from_toml_table({"deadman_button": 5}).deadman_button == 5
    for key, value in {
        "rate_hz": 0.0,
        "deadzone": 0.95,
        "deadman_button": -1,
        "axis_vx": 1.5,
        "invert_wz": 1,
        "device": "",
    }.items():
        with pytest.raises(ConfigError, match=f"teleop.{key}") as info:
            TeleopConfig.from_toml_table({key: value})
        assert repr(value) in str(info.value)
    with pytest.raises(ConfigError, match="unknown key"):
        TeleopConfig.from_toml_table({"deadman": 4})
    with pytest.raises(ConfigError, match="key_linear"):
        TeleopConfig(max_linear=0.1, key_linear=0.2)
