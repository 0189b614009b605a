"""The rho law: a 1-D spring-damper with virtual mass towards rho_cmd (spec section 5).

    rho'' = (stiffness*(rho_cmd - rho) - damping*rho')/mass

Semi-implicit Euler with the dt passed in. rho is signed (the antipode representation), so a
reversal of direction passes through zero instead of turning the wheels.

Optional limits per step (what the drives can follow): |rho''| <= max_jerk (m/s^3) and
|rho'| <= max_rate (m/s^2, from the drive ramps; `limits.rho_rate_limit`). When rho' is at
its bound the law brakes in time: rho' is also kept below sqrt(2*max_jerk*|rho_cmd - rho|)
towards the target, so it arrives without overshoot beyond what the jerk bound allows.
"""

from __future__ import annotations

import math

from ppf_driver.core.controllers.params import ControllerParams


class RhoLaw:
    """State (rho m/s, rho' m/s^2) of the speed along the ICM direction."""

    def __init__(self, params: ControllerParams, rho: float = 0.0) -> None:
        self.params = params
        self.rho = float(rho)
        self.rate = 0.0

    def reset(self, rho: float = 0.0) -> None:
        self.rho = float(rho)
        self.rate = 0.0

    def step(
        self,
        rho_cmd: float,
        dt: float,
        *,
        max_rate: float = math.inf,
        max_jerk: float = math.inf,
    ) -> tuple[float, float]:
        """Advance by dt (s) towards rho_cmd (m/s); returns (rho, rho').

        max_rate (m/s^2) and max_jerk (m/s^3) bound rho' and rho'' (must be > 0; inf: none).
        """
        if not (max_rate > 0 and max_jerk > 0):
            raise ValueError(f"max_rate, max_jerk: must be > 0, got {max_rate!r}, {max_jerk!r}")
        prm = self.params
        accel = (prm.rho_stiffness * (rho_cmd - self.rho) - prm.rho_damping * self.rate) / (
            prm.rho_mass
        )
        accel = min(max(accel, -max_jerk), max_jerk)
        rate = self.rate + dt * accel
        if math.isfinite(max_rate):
            gap = rho_cmd - self.rho
            if math.isfinite(max_jerk):
                # brake in time: no more speed towards the target than can be taken out
                reach = math.sqrt(2.0 * max_jerk * abs(gap))
                bound = min(max_rate, reach + max_jerk * dt)
            else:
                bound = max_rate
            rate = min(max(rate, -bound), bound) if gap * rate > 0 else rate
            if math.isfinite(max_jerk):  # the braking bound moves: still within the jerk
                step = max_jerk * dt
                rate = min(max(rate, self.rate - step), self.rate + step)
            rate = min(max(rate, -max_rate), max_rate)
        self.rate = rate
        self.rho += dt * self.rate
        return self.rho, self.rate

    def scale(self, factor: float) -> None:
        """Feed a desaturation factor in (0, 1] back into the state (no wind-up)."""
        self.rho *= factor
        self.rate *= factor
