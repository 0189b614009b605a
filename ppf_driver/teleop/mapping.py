"""Pure teleop mapping: joystick axes and keys -> twist, deadman, scaling, release gate.

No device and no clock: values and times (s) are passed in. A twist is (vx, vy, wz) in m/s,
m/s, rad/s, robot frame (x forward, y left, wz counter-clockwise).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum

from ppf_driver.teleop.config import TeleopConfig

Twist = tuple[float, float, float]
ZERO: Twist = (0.0, 0.0, 0.0)

AXIS_MAX = 32767.0
"""Full deflection of a Linux joystick axis (js_event value)."""


def apply_deadzone(value: float, deadzone: float) -> float:
    """Deflection in [-1, 1] with |value| <= deadzone read as 0 and the rest rescaled to 0..1."""
    if not math.isfinite(value):
        raise ValueError(f"apply_deadzone: value must be finite, got {value!r}")
    v = max(-1.0, min(1.0, value))
    if abs(v) <= deadzone:
        return 0.0
    return math.copysign((abs(v) - deadzone) / (1.0 - deadzone), v)


def clip_twist(vx: float, vy: float, wz: float, max_linear: float, max_angular: float) -> Twist:
    """|(vx, vy)| clipped to max_linear (direction kept), |wz| to max_angular."""
    speed = math.hypot(vx, vy)
    if speed > max_linear > 0.0 or (max_linear == 0.0 and speed > 0.0):
        k = max_linear / speed
        vx, vy = vx * k, vy * k
    return (vx, vy, max(-max_angular, min(max_angular, wz)))


def twist_from_pad(
    x: float, y: float, rotation: float, max_linear: float, max_angular: float
) -> Twist:
    """A 2-D pad (x forward, y left, each in [-1, 1]) and a rotation in [-1, 1] -> twist.

    The pad's deflection is clipped to the unit disc (a corner is not faster than an edge).
    """
    for name, v in (("x", x), ("y", y), ("rotation", rotation)):
        if not math.isfinite(v):
            raise ValueError(f"twist_from_pad: {name} must be finite, got {v!r}")
    return clip_twist(
        x * max_linear, y * max_linear, rotation * max_angular, max_linear, max_angular
    )


@dataclass
class JoystickState:
    """Latest axis values (raw js_event values, -32767..32767) and button states by index."""

    axes: dict[int, int] = field(default_factory=dict)
    buttons: dict[int, bool] = field(default_factory=dict)


def joystick_twist(state: JoystickState, config: TeleopConfig) -> tuple[Twist, bool]:
    """(twist, deadman held) of a joystick state. Released deadman: (ZERO, False)."""
    held = bool(state.buttons.get(config.deadman_button, False))
    if not held:
        return ZERO, False

    def axis(index: int, invert: bool) -> float:
        raw = state.axes.get(index, 0) / AXIS_MAX
        v = apply_deadzone(raw, config.deadzone)
        return -v if invert else v

    vx = axis(config.axis_vx, config.invert_vx)
    vy = axis(config.axis_vy, config.invert_vy)
    wz = axis(config.axis_wz, config.invert_wz)
    return twist_from_pad(vx, vy, wz, config.max_linear, config.max_angular), True


class Key(Enum):
    """Keyboard teleop keys (the terminal reader turns bytes into these)."""

    FORWARD = "forward"
    BACK = "back"
    LEFT = "left"
    RIGHT = "right"
    ROTATE_LEFT = "rotate_left"
    ROTATE_RIGHT = "rotate_right"
    STOP = "stop"
    QUIT = "quit"


KEY_BYTES: Mapping[bytes, Key] = {
    b"w": Key.FORWARD,
    b"s": Key.BACK,
    b"a": Key.LEFT,
    b"d": Key.RIGHT,
    b"q": Key.ROTATE_LEFT,
    b"e": Key.ROTATE_RIGHT,
    b"\x1b[A": Key.FORWARD,
    b"\x1b[B": Key.BACK,
    b"\x1b[D": Key.LEFT,
    b"\x1b[C": Key.RIGHT,
    b" ": Key.STOP,
    b"x": Key.QUIT,
    b"\x03": Key.QUIT,  # Ctrl-C in raw mode
    b"\x04": Key.QUIT,  # Ctrl-D
    b"\x1b": Key.QUIT,  # a lone Esc
}


def keys_from_bytes(data: bytes) -> list[Key]:
    """Split terminal input into keys (arrow-key escape sequences first); unknown bytes dropped."""
    out: list[Key] = []
    i = 0
    while i < len(data):
        seq = data[i : i + 3]
        if seq in KEY_BYTES and len(seq) == 3:
            out.append(KEY_BYTES[seq])
            i += 3
            continue
        one = data[i : i + 1]
        key = KEY_BYTES.get(one.lower())
        if key is not None:
            out.append(key)
        i += 1
    return out


_KEY_AXES: Mapping[Key, tuple[float, float, float]] = {
    Key.FORWARD: (1.0, 0.0, 0.0),
    Key.BACK: (-1.0, 0.0, 0.0),
    Key.LEFT: (0.0, 1.0, 0.0),
    Key.RIGHT: (0.0, -1.0, 0.0),
    Key.ROTATE_LEFT: (0.0, 0.0, 1.0),
    Key.ROTATE_RIGHT: (0.0, 0.0, -1.0),
}


class KeyboardMapper:
    """Keys -> twist. A terminal sends no key-up: a key counts as held until `key_hold_s` s pass
    without a repeat of it. Keys combine (w + q: forward while turning). STOP releases all."""

    def __init__(self, config: TeleopConfig) -> None:
        self.config = config
        self._pressed: dict[Key, float] = {}
        self.quit = False

    def press(self, key: Key, now: float) -> None:
        if key is Key.QUIT:
            self.quit = True
            self._pressed.clear()
        elif key is Key.STOP:
            self._pressed.clear()
        else:
            opposite = {
                Key.FORWARD: Key.BACK,
                Key.BACK: Key.FORWARD,
                Key.LEFT: Key.RIGHT,
                Key.RIGHT: Key.LEFT,
                Key.ROTATE_LEFT: Key.ROTATE_RIGHT,
                Key.ROTATE_RIGHT: Key.ROTATE_LEFT,
            }[key]
            self._pressed.pop(opposite, None)
            self._pressed[key] = now

    def twist(self, now: float) -> tuple[Twist, bool]:
        """(twist, active) at time `now` (s); keys older than key_hold_s are released."""
        hold = self.config.key_hold_s
        self._pressed = {k: t for k, t in self._pressed.items() if now - t <= hold}
        if not self._pressed:
            return ZERO, False
        x = sum(_KEY_AXES[k][0] for k in self._pressed)
        y = sum(_KEY_AXES[k][1] for k in self._pressed)
        r = sum(_KEY_AXES[k][2] for k in self._pressed)
        c = self.config
        return clip_twist(
            x * c.key_linear, y * c.key_linear, r * c.key_angular, c.max_linear, c.max_angular
        ), True


class GateState(Enum):
    """What the release gate is doing."""

    IDLE = "idle"  # nothing held: publish nothing (other sources may drive)
    ACTIVE = "active"  # a control is held: publish its twist every cycle
    STOPPING = "stopping"  # just released: publish zero stop_repeats times


class ReleaseGate:
    """Per-cycle decision of a teleop client: the twist to publish, or None.

    Active: the twist. On release (or `close()`): ZERO for `stop_repeats` cycles, then nothing,
    so a released client stops the base at once but does not block other command sources.
    """

    def __init__(self, stop_repeats: int = 3) -> None:
        if stop_repeats < 1:
            raise ValueError(f"stop_repeats: must be >= 1, got {stop_repeats!r}")
        self.stop_repeats = stop_repeats
        self.state = GateState.IDLE
        self._left = 0

    def step(self, twist: Twist, active: bool) -> Twist | None:
        if active:
            self.state = GateState.ACTIVE
            return twist
        if self.state is GateState.ACTIVE:
            self.state = GateState.STOPPING
            self._left = self.stop_repeats
        if self.state is GateState.STOPPING:
            self._left -= 1
            if self._left <= 0:
                self.state = GateState.IDLE
            return ZERO
        return None
