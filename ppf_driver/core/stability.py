"""Is a control period short enough? Stability of the discrete spring-damper laws (pure).

The steering servo and the rho law are spring-dampers with a virtual mass,
x'' = (k*(x_cmd - x) - c*x')/m, advanced once per cycle by semi-implicit Euler
(v += dt*a, then x += dt*v). That update is stable only while the spectral radius of its
step matrix stays below 1; with Care-O-bot 3's steering-servo gains that needs a loop rate of
about 16 Hz or more. The service checks this when it loads its configuration.

The ICM law is the third: `BaseController` advances (phi, theta) by explicit Euler
(p += dt*v with the old v, then v += dt*F/m), and away from the zones and the v_max clip the
force of PF is exactly the spring-damper F = k_p*(p_cmd - p) - k_v*v; PPF's prediction model
shares it (its optimised force tracks the same attraction). Its spectral radius below 1 is
necessary but not enough: once one step's damping overshoots (dt*k_v/m > 1, the velocity
flips sign every cycle) the v_max clip and the servo limits turn the ringing into a limit
cycle (measured with perfect wheels and the rho law time-scaled: PF at 5 Hz, where the
radius is 0.92, ends 1.4 rad from its target, at 10 Hz still 0.15 rad; at 25 Hz and up on
it). So the ICM law also needs dt*k_v/m <= 1: 16 Hz with the packaged gains.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ppf_driver.core.undercarriage import Undercarriage


def law_is_stable(
    stiffness: float, damping: float, mass: float, dt: float, *, explicit: bool = False
) -> bool:
    """Semi-implicit laws: spectral radius < 1; explicit (the ICM law): also one step's
    velocity relaxation dt*damping/mass at most 1 (no overshoot within a step)."""
    radius = spring_damper_spectral_radius(stiffness, damping, mass, dt, explicit=explicit)
    return radius < 1.0 and (not explicit or dt * damping / mass <= 1.0)


def spring_damper_spectral_radius(
    stiffness: float, damping: float, mass: float, dt: float, *, explicit: bool = False
) -> float:
    """Spectral radius of one Euler step of a spring-damper (< 1: stable): semi-implicit
    (v first, then x with the new v), or with `explicit` x with the old v."""
    if not (stiffness >= 0 and damping >= 0 and mass > 0 and dt > 0):
        raise ValueError(
            f"spring_damper_spectral_radius: need stiffness, damping >= 0 and mass, dt > 0, got "
            f"{stiffness!r}, {damping!r}, {mass!r}, {dt!r}"
        )
    a, b = stiffness / mass, damping / mass
    if explicit:
        step = np.array([[1.0, dt], [-dt * a, 1.0 - dt * b]])
    else:
        step = np.array([[1.0 - dt * dt * a, dt * (1.0 - dt * b)], [-dt * a, 1.0 - dt * b]])
    return float(np.max(np.abs(np.linalg.eigvals(step))))


@dataclass(frozen=True)
class UnstableLaw:
    """A spring-damper law that the period `dt` (s) makes unstable, and the lowest rate (Hz)
    at which it would be stable (searched up to 10 kHz)."""

    name: str
    stiffness: float
    damping: float
    mass: float
    spectral_radius: float
    min_rate_hz: float
    #: The config keys of (stiffness, damping, mass), named in the message.
    keys: tuple[str, str, str] = ("stiffness", "damping", "mass")
    #: Explicit Euler (the ICM law) rather than semi-implicit (servo, rho law).
    explicit: bool = False

    def __str__(self) -> str:
        gains = ", ".join(
            f"{key} = {value!r}"
            for key, value in zip(self.keys, (self.stiffness, self.damping, self.mass), strict=True)
        )
        what = f"spectral radius {self.spectral_radius:.2f}"
        if self.explicit:
            what += f", one step's damping dt*{self.keys[1]}/{self.keys[2]} must be <= 1"
        return (
            f"the {self.name} ({gains}) is unstable at this period ({what}); it needs at "
            f"least {self.min_rate_hz:.0f} Hz"
        )


def unstable_laws(
    undercarriage: Undercarriage,
    rho_law: tuple[float, float, float],
    dt: float,
    icm_law: tuple[float, float, float] | None = None,
) -> list[UnstableLaw]:
    """The laws that a control period of `dt` (s) makes unstable (empty: all stable).

    rho_law: (stiffness, damping, mass) of the rho law; icm_law: (k_p, k_v, m) of the ICM
    controllers' attraction (judged with explicit Euler, see the module docstring), None to
    leave it out; the steering servo's gains come from the undercarriage.
    """
    servo = undercarriage.steer_servo
    laws = {
        "steering servo": (
            (servo.spring, servo.damping, servo.virtual_mass),
            (
                "undercarriage.steer_servo.spring",
                "undercarriage.steer_servo.damping",
                "undercarriage.steer_servo.virtual_mass",
            ),
        ),
        "rho law": (
            rho_law,
            ("controller.rho_stiffness", "controller.rho_damping", "controller.rho_mass"),
        ),
    }
    if icm_law is not None:
        laws["ICM law"] = (icm_law, ("controller.k_p", "controller.k_v", "controller.m"))
    out = []
    for name, ((k, c, m), keys) in laws.items():
        explicit = name == "ICM law"
        if law_is_stable(k, c, m, dt, explicit=explicit):
            continue
        radius = spring_damper_spectral_radius(k, c, m, dt, explicit=explicit)
        rate = next(
            (
                hz
                for hz in np.geomspace(1.0, 1e4, 400)
                if law_is_stable(k, c, m, 1.0 / hz, explicit=explicit)
            ),
            float("inf"),
        )
        out.append(UnstableLaw(name, k, c, m, radius, float(np.ceil(rate)), keys, explicit))
    return out
