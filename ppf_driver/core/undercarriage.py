"""The undercarriage: geometry and limits of a base with M steered and driven wheel modules.

Every robot-specific number lives in a TOML file, never in code: `care_o_bot_3()` is the
`[undercarriage]` table of the packaged profile ppf_driver/data/care-o-bot-3.toml. Units: m,
rad, rad/s, rad/s^2. Wheel-level quantities only; motor-level scaling (signs, gear ratios) is
`ppf_driver.core.motors.MotorScaling`. No file I/O here: `from_toml` takes TOML text; files
are read by `ppf_driver.config_file`.
"""

from __future__ import annotations

import functools
import importlib.resources
import tomllib
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from ppf_driver.config_tables import (
    check_fields,
    check_known_keys,
    missing_keys,
    number,
    positive,
    positive_as_given,
)
from ppf_driver.core.toml_out import dumps_toml
from ppf_driver.core.validation import FloatArray, as_finite_array

#: The packaged profile whose [undercarriage] table `Undercarriage.care_o_bot_3()` is.
CARE_O_BOT_3_RESOURCE = ("ppf_driver", "data/care-o-bot-3.toml")


@dataclass(frozen=True)
class SteerServoGains:
    """Spring-damper steering servo with virtual mass, per wheel module (Care-O-bot 3 gains).

    a = (spring*e - damping*u_prev)/virtual_mass, clipped to +-max_accel (rad/s^2);
    u = u_prev + dt*a, clipped to +-max_rate (rad/s).
    """

    spring: float = 15.0
    damping: float = 2.75
    virtual_mass: float = 0.1
    max_rate: float = 10.0
    max_accel: float = 40.0

    def __post_init__(self) -> None:
        check_fields(self, "steer_servo", {f.name: positive_as_given for f in fields(self)})


_UNDERCARRIAGE_CHECKS = {
    **dict.fromkeys(
        (
            "wheel_radius",
            "max_steer_rate",
            "max_drive_rate",
            "d_max",
            "max_linear_speed",
            "max_angular_speed",
            "max_drive_accel",
        ),
        positive,
    ),
    **dict.fromkeys(("wheel_offset", "steer_drive_coupling"), number()),
}


def _readonly(array: FloatArray) -> FloatArray:
    out = np.array(array, dtype=np.float64)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class Undercarriage:
    """Geometry and limits of the base (wheel level).

    steer_axes: (M, 2) positions of the steering axes in the robot frame (m), x forward, y left.
    wheel_radius: m. wheel_offset: wheel centre off the steering axis, sideways to the right of
    the wheel's heading (m). steer_drive_coupling: wheel rolling (rad) per steering turn (rad)
    from the gear train. neutral_steer: (M,) steering angles at rest (rad).
    max_steer_rate, max_drive_rate: wheel-module limits (rad/s). d_max: norming length of the
    spherical twist (m). max_linear_speed (m/s), max_angular_speed (rad/s): twist limits.
    max_drive_accel: what the drive ramps do at the wheel (rad/s^2; Care-O-bot 3: 5e5
    counts/s^2 over 19 557 counts/rad = 25.57); the planned rolling stays within it.
    """

    steer_axes: FloatArray
    wheel_radius: float
    wheel_offset: float
    steer_drive_coupling: float
    neutral_steer: FloatArray
    max_steer_rate: float
    max_drive_rate: float
    d_max: float
    max_linear_speed: float = 1.1
    max_angular_speed: float = 1.8
    max_drive_accel: float = 25.57
    steer_servo: SteerServoGains = field(default_factory=SteerServoGains)
    name: str = "undercarriage"

    def __post_init__(self) -> None:
        axes = as_finite_array(self.steer_axes, "steer_axes", (None, 2))
        if axes.shape[0] < 2:
            raise ValueError(f"steer_axes: need at least 2 wheel modules, got {axes.shape[0]}")
        neutral = as_finite_array(self.neutral_steer, "neutral_steer", (axes.shape[0],))
        object.__setattr__(self, "steer_axes", _readonly(axes))
        object.__setattr__(self, "neutral_steer", _readonly(neutral))
        check_fields(self, "undercarriage", _UNDERCARRIAGE_CHECKS)
        if abs(self.wheel_offset) >= self.wheel_radius * 10:
            raise ValueError(
                f"wheel_offset: implausible {self.wheel_offset!r} m for wheel_radius = "
                f"{self.wheel_radius!r} m (|wheel_offset| must stay below 10 wheel radii)"
            )
        if np.any(np.hypot(axes[:, 0], axes[:, 1]) < 1e-6):
            raise ValueError("steer_axes: a steering axis at the robot centre is not supported")

    # ------------------------------------------------------------------ derived values
    @property
    def num_wheels(self) -> int:
        return int(self.steer_axes.shape[0])

    @property
    def drive_coupling_factor(self) -> float:
        """Drive-motor compensation per steering rate: -coupling + offset/radius (rad/rad).

        drive command = rolling rate + factor*steering rate;
        measured rolling rate = drive rate - factor*steering rate.
        """
        return -self.steer_drive_coupling + self.wheel_offset / self.wheel_radius

    # ------------------------------------------------------------------ profiles
    @classmethod
    def care_o_bot_3(cls) -> Undercarriage:
        """Care-O-bot 3 (cob3-3 Platform.ini; d_max = 0.299 m, the centre-to-axis distance):
        the [undercarriage] table of the packaged profile (CARE_O_BOT_3_RESOURCE)."""
        return _care_o_bot_3()

    # ------------------------------------------------------------------ TOML
    def to_toml_table(self) -> dict[str, Any]:
        """The `[undercarriage]` table as plain TOML values (lists, floats, strings)."""
        return {
            "name": self.name,
            "steer_axes": [[float(x), float(y)] for x, y in self.steer_axes],
            "wheel_radius": self.wheel_radius,
            "wheel_offset": self.wheel_offset,
            "steer_drive_coupling": self.steer_drive_coupling,
            "neutral_steer": [float(a) for a in self.neutral_steer],
            "max_steer_rate": self.max_steer_rate,
            "max_drive_rate": self.max_drive_rate,
            "d_max": self.d_max,
            "max_linear_speed": self.max_linear_speed,
            "max_angular_speed": self.max_angular_speed,
            "max_drive_accel": self.max_drive_accel,
            "steer_servo": {
                f.name: float(getattr(self.steer_servo, f.name)) for f in fields(self.steer_servo)
            },
        }

    @classmethod
    def from_toml_table(
        cls, table: dict[str, Any], *, where: str = "undercarriage"
    ) -> Undercarriage:
        """Build from a parsed TOML table; errors name the key (prefixed by `where`)."""
        if not isinstance(table, dict):
            raise ValueError(f"{where}: expected a table, got {table!r}")
        check_known_keys(table, {f.name for f in fields(cls)}, where)
        missing = missing_keys(cls, table)
        if missing:
            raise ValueError(f"{where}: missing key(s) {missing}")
        kwargs = dict(table)
        servo = kwargs.pop("steer_servo", {})
        if not isinstance(servo, dict):
            raise ValueError(f"{where}.steer_servo: expected a table, got {servo!r}")
        check_known_keys(servo, {f.name for f in fields(SteerServoGains)}, f"{where}.steer_servo")
        for key, value in [*kwargs.items(), *((f"steer_servo.{k}", v) for k, v in servo.items())]:
            if _holds_bool(value):
                raise ValueError(f"{where}.{key} = {value!r}: expected numbers, not true/false")
        try:
            return cls(**kwargs, steer_servo=SteerServoGains(**servo))
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from err
        except TypeError as err:
            raise ValueError(f"{where}: {err}") from err

    def to_toml(self) -> str:
        """TOML text with one `[undercarriage]` table."""
        return dumps_toml({"undercarriage": self.to_toml_table()})

    @classmethod
    def from_toml(cls, text: str, *, where: str = "undercarriage") -> Undercarriage:
        """From TOML text holding an `[undercarriage]` table (a file: `ppf_driver.config_file.
        load_undercarriage`); `where` prefixes the errors (e.g. the file name)."""
        if not isinstance(text, str):
            raise ValueError(f"{where}: expected TOML text, got {type(text).__name__}")
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{where}: not valid TOML: {err}") from err
        if "undercarriage" not in data:
            raise ValueError(f"{where}: no [undercarriage] table")
        return cls.from_toml_table(data["undercarriage"], where=where)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Undercarriage):
            return NotImplemented
        return self.to_toml_table() == other.to_toml_table()

    def __hash__(self) -> int:
        return hash(self.to_toml())


def _holds_bool(value: Any) -> bool:
    """True/false where numbers belong (numpy would take them as 1.0 and 0.0)."""
    if isinstance(value, bool):
        return True
    return isinstance(value, list | tuple) and any(_holds_bool(v) for v in value)


@functools.cache
def _care_o_bot_3() -> Undercarriage:
    """The packaged profile's [undercarriage] (read once: a resource of the package, not a
    user's file; Undercarriage is frozen and its arrays read-only, so it can be shared)."""
    package, name = CARE_O_BOT_3_RESOURCE
    text = importlib.resources.files(package).joinpath(*name.split("/")).read_text(encoding="utf-8")
    return Undercarriage.from_toml(text, where=f"{package}/{name}: undercarriage")
