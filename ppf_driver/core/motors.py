"""Motor-level scaling: wheel-level rad and rad/s <-> motor-shaft rad and rad/s.

motor = sign * gear * wheel, per motor; signs and gear ratios come from configuration.
Steering angles are headings: heading = steer_zero + steering motor angle / (sign * gear),
where steer_zero is the heading at which the steering encoder reads 0 (0 for drives whose
encoder counts from the heading's zero; Care-O-bot's Harmonicas: the neutral angles, because
their homing ends at encoder 0 with the wheels at the neutral heading, see docs/elmo.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike

from ppf_driver.core.validation import FloatArray, as_finite_array


@dataclass(frozen=True, eq=False)
class MotorScaling:
    """Per wheel module: steer and drive motor signs (+1/-1), gear ratios (motor/wheel) and
    steer_zero (M,), the heading (rad) at steering encoder angle 0 (default 0)."""

    steer_sign: FloatArray
    drive_sign: FloatArray
    steer_gear: FloatArray
    drive_gear: FloatArray
    steer_zero: FloatArray | None = None

    def __post_init__(self) -> None:
        m = np.asarray(self.steer_sign).shape[0] if np.ndim(self.steer_sign) == 1 else -1
        if m < 1:
            raise ValueError(f"steer_sign: expected a list of +1/-1, got {self.steer_sign!r}")
        if self.steer_zero is None:
            object.__setattr__(self, "steer_zero", np.zeros(m))
        for name in ("steer_sign", "drive_sign", "steer_gear", "drive_gear", "steer_zero"):
            arr = as_finite_array(getattr(self, name), name, (m,))
            if name.endswith("sign") and not np.all(np.isin(arr, (-1.0, 1.0))):
                raise ValueError(f"{name}: every entry must be +1 or -1, got {arr.tolist()}")
            if name.endswith("gear") and not np.all(arr > 0):
                raise ValueError(f"{name}: every gear ratio must be > 0, got {arr.tolist()}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @classmethod
    def care_o_bot_3(cls) -> MotorScaling:
        """cob3-3: drives +1, -1, +1, -1; steers -1, +1, -1, +1; gears 15*2 and 12.6667."""
        return cls(
            steer_sign=np.array([-1.0, 1.0, -1.0, 1.0]),
            drive_sign=np.array([1.0, -1.0, 1.0, -1.0]),
            steer_gear=np.full(4, 12.6667),
            drive_gear=np.full(4, 30.0),
        )

    @property
    def num_wheels(self) -> int:
        return int(self.steer_sign.shape[0])

    def motor_from_wheel(self, steer: ArrayLike, drive: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Wheel-level (steer, drive) angles or rates -> motor-level (steer, drive)."""
        s = as_finite_array(steer, "steer", (self.num_wheels,))
        d = as_finite_array(drive, "drive", (self.num_wheels,))
        return s * self.steer_sign * self.steer_gear, d * self.drive_sign * self.drive_gear

    def wheel_from_motor(self, steer: ArrayLike, drive: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Motor-level (steer, drive) angles or rates -> wheel-level (steer, drive)."""
        s = as_finite_array(steer, "steer_motor", (self.num_wheels,))
        d = as_finite_array(drive, "drive_motor", (self.num_wheels,))
        return s / (self.steer_sign * self.steer_gear), d / (self.drive_sign * self.drive_gear)

    def heading_from_motor(self, steer_motor_angle: ArrayLike) -> FloatArray:
        """(M,) steering motor angles (rad, encoder frame) -> wheel headings (rad)."""
        s = as_finite_array(steer_motor_angle, "steer_motor", (self.num_wheels,))
        return self._zero + s / (self.steer_sign * self.steer_gear)

    def motor_from_heading(self, heading: ArrayLike) -> FloatArray:
        """(M,) wheel headings (rad) -> steering motor angles (rad, encoder frame)."""
        h = as_finite_array(heading, "heading", (self.num_wheels,))
        return (h - self._zero) * self.steer_sign * self.steer_gear

    @property
    def _zero(self) -> FloatArray:
        return cast(FloatArray, self.steer_zero)  # never None after __post_init__

    def to_toml_table(self) -> dict[str, Any]:
        return {
            k: [float(v) for v in getattr(self, k)]
            for k in ("steer_sign", "drive_sign", "steer_gear", "drive_gear", "steer_zero")
        }

    @classmethod
    def from_toml_table(cls, table: dict[str, Any], *, where: str = "motors") -> MotorScaling:
        keys = {"steer_sign", "drive_sign", "steer_gear", "drive_gear", "steer_zero"}
        if not isinstance(table, dict):
            raise ValueError(f"{where}: expected a table, got {table!r}")
        unknown = sorted(set(table) - keys)
        missing = sorted(keys - set(table) - {"steer_zero"})
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown}; known: {sorted(keys)}")
        if missing:
            raise ValueError(f"{where}: missing key(s) {missing}")
        arrays = {}
        for k, v in table.items():
            if isinstance(v, bool) or (isinstance(v, list) and any(isinstance(x, bool) for x in v)):
                raise ValueError(f"{where}: {k} = {v!r}: expected numbers, not true/false")
            try:
                arrays[k] = np.asarray(v, dtype=np.float64)
            except (TypeError, ValueError) as err:
                raise ValueError(
                    f"{where}: {k}: expected a list of numbers, got {v!r:.80}"
                ) from err
        try:
            return cls(**arrays)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: {err}; got {table!r:.200}") from err
