"""The ``[teleop]`` configuration table (joystick axes, deadman button, scaling; keyboard).

[teleop]
rate_hz = 20.0            # cmd_vel publish rate while a control is active (Hz)
max_linear = 0.4          # m/s at full deflection (|(vx, vy)| is clipped to it)
max_angular = 0.8         # rad/s at full deflection
stop_repeats = 3          # zero commands sent on release / close
device = "/dev/input/js0" # joystick device (the command line's DEVICE wins)
deadman_button = 4        # button index that must be held to drive (LB on most pads)
axis_vx = 1               # axis index -> forward (left stick up/down)
axis_vy = 0               # axis index -> left (left stick left/right)
axis_wz = 3               # axis index -> counter-clockwise (right stick left/right)
invert_vx = true          # stick up reads negative on Linux: invert so up = forward
invert_vy = true          # stick left reads negative: invert so left = +vy
invert_wz = true          # stick left reads negative: invert so left = +wz (CCW)
deadzone = 0.1            # fraction of full deflection read as zero (0 .. 0.9)
key_hold_s = 0.6          # s a key press keeps driving without a key repeat
key_linear = 0.25         # m/s per key (w/s/a/d, arrows)
key_angular = 0.5         # rad/s per key (q/e)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar

from ppf_driver.config_tables import (
    Check,
    check_fields,
    dataclass_from_table,
    flag,
    integer,
    number,
    text,
)
from ppf_driver.errors import ConfigError


@dataclass(frozen=True)
class TeleopConfig:
    """Settings of the teleop clients (see the module docstring; SI units)."""

    rate_hz: float = 20.0
    max_linear: float = 0.4
    max_angular: float = 0.8
    stop_repeats: int = 3
    device: str = "/dev/input/js0"
    deadman_button: int = 4
    axis_vx: int = 1
    axis_vy: int = 0
    axis_wz: int = 3
    invert_vx: bool = True
    invert_vy: bool = True
    invert_wz: bool = True
    deadzone: float = 0.1
    key_hold_s: float = 0.6
    key_linear: float = 0.25
    key_angular: float = 0.5

    #: Keys read under their old names for one release (with a deprecation warning).
    RENAMED_KEYS: ClassVar[dict[str, str]] = {"key_hold": "key_hold_s"}

    def __post_init__(self) -> None:
        where = "teleop"
        check_fields(self, where, _CHECKS)
        if self.key_linear > self.max_linear or self.key_angular > self.max_angular:
            raise ConfigError(
                f"{where}: key_linear {self.key_linear!r} / key_angular {self.key_angular!r} "
                f"exceed max_linear {self.max_linear!r} / max_angular {self.max_angular!r}"
            )

    def replace(self, **changes: Any) -> TeleopConfig:
        """A copy with `changes` (checked like the original)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_toml_table(
        cls, table: Mapping[str, Any] | None, *, where: str = "teleop"
    ) -> TeleopConfig:
        """From a parsed ``[teleop]`` table (None: defaults); ConfigError naming key and value."""
        return dataclass_from_table(cls, table, where)


_CHECKS: dict[str, Check] = {
    "rate_hz": number(1.0, 200.0),
    "max_linear": number(0.0, 3.0),
    "max_angular": number(0.0, 6.0),
    "stop_repeats": integer(0, 255),
    "device": text(what="a device path"),
    "deadman_button": integer(0, 255),
    "axis_vx": integer(0, 255),
    "axis_vy": integer(0, 255),
    "axis_wz": integer(0, 255),
    "invert_vx": flag,
    "invert_vy": flag,
    "invert_wz": flag,
    "deadzone": number(0.0, 0.9),
    "key_hold_s": number(0.05, 5.0),
    "key_linear": number(0.0, 3.0),
    "key_angular": number(0.0, 6.0),
}
