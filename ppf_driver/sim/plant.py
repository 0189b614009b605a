"""A kinematic plant of M wheel modules: steer and drive motor velocity loops with rate and
acceleration limits, integrated in substeps, measured with a transport delay.

Each velocity loop ramps its rate towards the command at no more than the acceleration limit
(the drives' AC/DC ramps) and clips it to the rate limit. Units: rad, rad/s, rad/s^2, s, at the
wheel (after the gear).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ppf_driver.core import Undercarriage
from ppf_driver.core.validation import FloatArray, as_finite_array

#: Care-O-bot 3 drive ramps at the wheel: steer 1e6 counts/s^2 / 8257 counts/rad,
#: drive 5e5 counts/s^2 / 19557 counts/rad.
COB3_STEER_ACCEL = 1e6 / (4096 * 12.6667 / (2 * math.pi))
COB3_DRIVE_ACCEL = 5e5 / (4096 * 30.0 / (2 * math.pi))


@dataclass(frozen=True)
class PlantParams:
    """Limits and timing of the simulated wheel modules (rate limits from the undercarriage)."""

    steer_max_accel: float = COB3_STEER_ACCEL
    drive_max_accel: float = COB3_DRIVE_ACCEL
    delay: float = 0.010
    substep: float = 0.005

    def __post_init__(self) -> None:
        for key in ("steer_max_accel", "drive_max_accel", "substep"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key}: must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.delay) and self.delay >= 0):
            raise ValueError(f"delay: must be a finite number >= 0, got {self.delay!r}")
        ratio = self.delay / self.substep
        if abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(
                f"delay: must be a multiple of substep {self.substep!r}, got {self.delay!r}"
            )

    @classmethod
    def for_period(cls, dt: float) -> PlantParams:
        """The defaults with a substep that divides the control period dt (s): the largest
        dt/k <= 5 ms; the 10 ms delay rounded to a whole number of those substeps."""
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt: must be a finite number > 0, got {dt!r}")
        base = cls()
        substep = dt / math.ceil(dt / base.substep - 1e-9)
        return cls(substep=substep, delay=round(base.delay / substep) * substep)


@dataclass(frozen=True)
class WheelMeasurement:
    """What the modules report: steering angles, steering rates, drive rates (M,) each."""

    steer: FloatArray
    steer_rate: FloatArray
    drive_rate: FloatArray


class WheelModulePlant:
    """M wheel modules with velocity-controlled steer and drive motors."""

    def __init__(
        self,
        undercarriage: Undercarriage,
        params: PlantParams | None = None,
        steer: ArrayLike | None = None,
    ) -> None:
        self.undercarriage = undercarriage
        self.params = params or PlantParams()
        m = undercarriage.num_wheels
        start = undercarriage.neutral_steer if steer is None else steer
        self.steer = as_finite_array(start, "steer", (m,)).copy()
        self.steer_rate = np.zeros(m)
        self.drive_rate = np.zeros(m)
        self.drive_angle = np.zeros(m)
        depth = round(self.params.delay / self.params.substep) + 1
        self._history: collections.deque[WheelMeasurement] = collections.deque(maxlen=depth)
        self._history.append(self._snapshot())

    def _snapshot(self) -> WheelMeasurement:
        return WheelMeasurement(self.steer.copy(), self.steer_rate.copy(), self.drive_rate.copy())

    def measure(self) -> WheelMeasurement:
        """The state `delay` seconds ago (the oldest snapshot until the history is full)."""
        return self._history[0]

    def advance(self, steer_rate_cmd: ArrayLike, drive_rate_cmd: ArrayLike, dt: float) -> None:
        """Hold the commands for dt (s, a multiple of the substep) and integrate."""
        uc, prm = self.undercarriage, self.params
        m = uc.num_wheels
        s_cmd = as_finite_array(steer_rate_cmd, "steer_rate_cmd", (m,))
        d_cmd = as_finite_array(drive_rate_cmd, "drive_rate_cmd", (m,))
        steps = round(dt / prm.substep)
        if steps < 1 or abs(steps * prm.substep - dt) > 1e-9:
            raise ValueError(f"dt: must be a multiple of the substep {prm.substep!r}, got {dt!r}")
        h = prm.substep
        s_target = np.clip(s_cmd, -uc.max_steer_rate, uc.max_steer_rate)
        d_target = np.clip(d_cmd, -uc.max_drive_rate, uc.max_drive_rate)
        for _ in range(steps):
            s_old, d_old = self.steer_rate, self.drive_rate
            ds = np.clip(s_target - s_old, -prm.steer_max_accel * h, prm.steer_max_accel * h)
            dd = np.clip(d_target - d_old, -prm.drive_max_accel * h, prm.drive_max_accel * h)
            self.steer_rate = s_old + ds
            self.drive_rate = d_old + dd
            self.steer = self.steer + 0.5 * h * (s_old + self.steer_rate)
            self.drive_angle = self.drive_angle + 0.5 * h * (d_old + self.drive_rate)
            self._history.append(self._snapshot())
