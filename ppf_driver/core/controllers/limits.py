"""Plan within what the wheel modules execute: limits on the ICM motion (pure numpy).

The controllers (PF, MPC, PPF) choose a velocity v = (phi', theta') of the ICM. Each wheel's
steering rate is then J_i(p) v (paper eq. 4) and its rolling rate changes at
rho*G_i(p) v + rho'*w_i(p) (w: the unit rolling rates, G their gradient in (phi, theta)).
`MotionLimits` holds what the servos and drives do (from the undercarriage, times optional
margins), `icm_velocity_bounds` turns it into linear bounds lo <= A v <= hi (leaving the
servo's own feedback its share of the rate and acceleration, when given), and
`project_velocity` picks the admissible v nearest the controller's choice. The bounds are
split into hard ones (the steering rates: always satisfiable, v = 0 is admissible) and soft
ones (steering and drive accelerations): if both cannot hold at once, the soft ones are
dropped for that step.

`rho_rate_limit` gives the bound on rho' (m/s^2) from the drive acceleration for the current
ICM direction. `mid_step_jacobian` is eq. 4 at the middle of the step, so the rate fed
forward is the step's mean steering rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike

from ppf_driver.core.kinematics import steer_rate_jacobian
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.core.validation import FloatArray, as_finite_array

#: Share of the servo's max_rate / max_accel the planned ICM motion and the servo's feedback
#: may take together. The feedback's own rate and change are left to it exactly each step
#: (`icm_velocity_bounds(feedback_change=..., steer_rate_prev=...)`), so no share is held back
#: for it any more (before: 0.85 and 0.6, which cost fig5 its settle time).
RATE_MARGIN = 1.0
ACCEL_MARGIN = 1.0
#: Share of the drive acceleration the planned rolling may demand (the steer-drive coupling
#: term takes part of the ramp too).
DRIVE_MARGIN = 0.6


@dataclass(frozen=True)
class MotionLimits:
    """What the ICM motion may demand of the wheel modules (wheel level).

    steer_rate (rad/s), steer_accel (rad/s^2): of every steering axis; drive_accel (rad/s^2):
    change of every rolling rate; rho_jerk (m/s^3): the rho law's rho'' bound.
    measurement_lead (s, >= 0): how old the measured steering angles are when the cycle
    runs (the transport delay; the study's plant: 10 ms); the servo compares its target with
    the angle extrapolated by this time.
    """

    steer_rate: float
    steer_accel: float
    drive_accel: float
    rho_jerk: float
    measurement_lead: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "measurement_lead":
                if not (isinstance(value, int | float) and 0 <= value < math.inf):
                    raise ValueError(
                        f"limits.{f.name}: must be a finite number >= 0, got {value!r}"
                    )
                object.__setattr__(self, f.name, float(value))
                continue
            if not (isinstance(value, int | float) and value > 0 and not math.isnan(value)):
                raise ValueError(f"limits.{f.name}: must be a number > 0, got {value!r}")
            object.__setattr__(self, f.name, float(value))

    @classmethod
    def from_undercarriage(
        cls,
        undercarriage: Undercarriage,
        *,
        rate_margin: float = RATE_MARGIN,
        accel_margin: float = ACCEL_MARGIN,
        drive_margin: float = DRIVE_MARGIN,
        measurement_lead: float = 0.0,
    ) -> MotionLimits:
        """The servo's max_rate and max_accel (and the undercarriage's max_steer_rate) and the
        drives' max_drive_accel, each times its margin in (0, 1]."""
        for name, value in (
            ("rate_margin", rate_margin),
            ("accel_margin", accel_margin),
            ("drive_margin", drive_margin),
        ):
            if not (0.0 < value <= 1.0):
                raise ValueError(f"{name}: must be in (0, 1], got {value!r}")
        uc = undercarriage
        servo = uc.steer_servo
        drive = drive_margin * uc.max_drive_accel
        return cls(
            steer_rate=rate_margin * min(servo.max_rate, uc.max_steer_rate),
            steer_accel=accel_margin * servo.max_accel,
            drive_accel=drive,
            # rho' reaches its bound within about 0.1 s
            rho_jerk=10.0 * drive * uc.wheel_radius,
            measurement_lead=measurement_lead,
        )


def unit_rolling_speeds(undercarriage: Undercarriage, phi_theta: ArrayLike) -> FloatArray:
    """Rim speeds (m/s, (..., M), >= 0 forward along the axis velocity) of every wheel for
    the unit ICM twist rho = 1 at (phi, theta): |axis velocity| + wz*offset."""
    p = np.asarray(phi_theta, dtype=np.float64)
    phi, theta = p[..., 0], p[..., 1]
    ct = np.cos(theta)
    vx, vy, wz = ct * np.cos(phi), ct * np.sin(phi), np.sin(theta) / undercarriage.d_max
    x, y = undercarriage.steer_axes[:, 0], undercarriage.steer_axes[:, 1]
    ax = vx[..., None] - wz[..., None] * y
    ay = vy[..., None] + wz[..., None] * x
    return np.asarray(
        np.hypot(ax, ay) + wz[..., None] * undercarriage.wheel_offset, dtype=np.float64
    )


def mid_step_jacobian(
    undercarriage: Undercarriage, phi_theta: ArrayLike, v: ArrayLike, dt: float
) -> FloatArray:
    """(M, 2): the eq. 4 Jacobian at the ICM half a step ahead, p + dt/2*v (theta kept on its
    chart, |theta| <= pi/2); v: the ICM velocity expected over the step (the last executed).

    Over a step the ICM moves from p to p + dt*v and each wheel's target angle by about
    J(p + dt/2*v) v dt (midpoint rule), not J(p) v dt: where J changes fast along the path
    (passing a zone) the start-of-step rate left the wheels behind by a lag that differs per
    wheel, i.e. steering inconsistency and slip."""
    p = as_finite_array(phi_theta, "phi_theta", (2,))
    vel = as_finite_array(v, "v", (2,))
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt: must be a finite number > 0, got {dt!r}")
    mid = p + 0.5 * dt * vel
    theta = min(max(float(mid[1]), -math.pi / 2), math.pi / 2)
    return np.asarray(steer_rate_jacobian(undercarriage, mid[0], theta), dtype=np.float64)


def rolling_gradient(undercarriage: Undercarriage, phi_theta: ArrayLike) -> FloatArray:
    """d(rim speed of the unit twist)/d(phi, theta), shape (M, 2) (m/s per rad), by central
    differences (the rim speed is smooth away from the singular points)."""
    p = as_finite_array(phi_theta, "phi_theta", (2,))
    eps = 1e-5
    offsets = np.array([[eps, 0.0], [-eps, 0.0], [0.0, eps], [0.0, -eps]])
    w = unit_rolling_speeds(undercarriage, p[None, :] + offsets)  # (4, M)
    return np.stack([(w[0] - w[1]) / (2 * eps), (w[2] - w[3]) / (2 * eps)], axis=-1)


def rho_rate_limit(
    undercarriage: Undercarriage, limits: MotionLimits, phi_theta: ArrayLike
) -> float:
    """Largest |rho'| (m/s^2) with which no wheel's rolling changes faster than
    limits.drive_accel at the ICM direction (phi, theta)."""
    w = unit_rolling_speeds(undercarriage, as_finite_array(phi_theta, "phi_theta", (2,)))
    peak = float(np.max(np.abs(w))) / undercarriage.wheel_radius  # rad/s per m/s of rho
    return limits.drive_accel / max(peak, 1e-9)


#: Share of steer_accel the change of the Jacobian along the path may take (the rest is for
#: changes of the ICM velocity).
CURVATURE_SHARE = 2.0


def curvature_speed_cap(
    undercarriage: Undercarriage, limits: MotionLimits, phi_theta: ArrayLike, v: ArrayLike
) -> float:
    """Largest ICM speed (rad/s) in the direction of v at which the steering acceleration
    that the Jacobian's change along the path alone demands, |(dJ/ds . d) d| * speed^2, stays
    within CURVATURE_SHARE*steer_accel for every wheel (inf if v = 0 or J is flat).

    Moving at constant ICM velocity past a zone still accelerates the steering (J changes):
    this slows the ICM before the one-step bounds of `icm_velocity_bounds` would be too late.
    """
    p = as_finite_array(phi_theta, "phi_theta", (2,))
    vel = as_finite_array(v, "v", (2,))
    speed = float(np.hypot(vel[0], vel[1]))
    if speed == 0.0:
        return math.inf
    d = vel / speed
    h = 1e-4
    ends = np.stack([p + h * d, p - h * d])
    j = steer_rate_jacobian(undercarriage, ends[:, 0], ends[:, 1])  # (2, M, 2)
    if not np.all(np.isfinite(j)):
        return math.inf
    q = float(np.max(np.abs((j[0] - j[1]) @ d))) / (2 * h)
    if q <= 0.0:
        return math.inf
    return math.sqrt(CURVATURE_SHARE * limits.steer_accel / q)


@dataclass(frozen=True)
class VelocityBounds:
    """lo <= a @ v <= hi, hard rows first (`hard` of them), then the soft ones."""

    a: FloatArray
    lo: FloatArray
    hi: FloatArray
    hard: int


def icm_velocity_bounds(
    undercarriage: Undercarriage,
    limits: MotionLimits,
    phi_theta: ArrayLike,
    jacobian: ArrayLike,
    demand_prev: ArrayLike,
    rho: float,
    rho_rate: float,
    dt: float,
    *,
    feedback_change: ArrayLike | None = None,
    steer_rate_prev: ArrayLike | None = None,
) -> VelocityBounds:
    """The bounds on the next ICM velocity v (2,) at p = phi_theta for one step of dt (s).

    hard: |J v| <= steer_rate per wheel (J: (M, 2), paper eq. 4);
    soft: |J v - demand_prev| <= steer_accel*dt (the steering acceleration) and
    |rho*G v + rho'*w| <= drive_accel*radius (the rolling acceleration, m/s^2), G and w from
    `rolling_gradient` and `unit_rolling_speeds`. Rows with a non-finite Jacobian (the ICM on
    a steering axis) are left out.

    With the servo's state (`steer_servo_step` with feed-forward: its command is J v + the
    feedback part), feedback_change (M,) (`servo_feedback_change`: how much the feedback part
    changes this step, clipped to +-steer_accel*dt) and steer_rate_prev (M,) (the servo's last
    command; feedback now = steer_rate_prev - demand_prev + feedback_change, clipped to
    +-steer_rate), the rows bound the whole command: |J v + feedback now| <= steer_rate and
    |J v - demand_prev + feedback_change| <= steer_accel*dt. Holding the demand (accel) and
    v = 0 (rate) stay admissible.
    """
    uc = undercarriage
    m = uc.num_wheels
    p = as_finite_array(phi_theta, "phi_theta", (2,))
    jac = np.asarray(jacobian, dtype=np.float64)
    if jac.shape != (m, 2):
        raise ValueError(f"jacobian: expected shape ({m}, 2), got {jac.shape}")
    prev = as_finite_array(demand_prev, "demand_prev", (m,))
    finite = np.all(np.isfinite(jac), axis=1)
    j = jac[finite]
    r = limits.steer_rate
    da = limits.steer_accel * dt
    a_roll = rho * rolling_gradient(uc, p)
    w = unit_rolling_speeds(uc, p)
    roll_limit = limits.drive_accel * uc.wheel_radius
    rows = np.concatenate([j, j, a_roll], axis=0)
    # The servo's command is demand + feedback: leave the feedback its change (accel rows)
    # and its rate (rate rows). Clipped so that holding the demand (accel) and v = 0 (rate)
    # stay admissible.
    fb_change = np.zeros(j.shape[0])
    fb_rate = np.zeros(j.shape[0])
    if feedback_change is not None:
        fb_change = np.clip(
            as_finite_array(feedback_change, "feedback_change", (m,))[finite], -da, da
        )
        if steer_rate_prev is not None:
            u_prev = as_finite_array(steer_rate_prev, "steer_rate_prev", (m,))[finite]
            fb_rate = np.clip(u_prev - prev[finite] + fb_change, -r, r)
    centre = prev[finite] - fb_change
    lo = np.concatenate([-r - fb_rate, centre - da, -roll_limit - rho_rate * w])
    hi = np.concatenate([r - fb_rate, centre + da, roll_limit - rho_rate * w])
    return VelocityBounds(rows, lo, hi, int(j.shape[0]))


def _feasible(a: FloatArray, lo: FloatArray, hi: FloatArray, v: FloatArray) -> np.ndarray:
    """(K,) bool: which candidates v (K, 2) satisfy every row (with a small tolerance)."""
    av = v @ a.T  # (K, R)
    scale = 1e-9 * (1.0 + np.abs(lo) + np.abs(hi))
    return np.all((av >= lo - scale) & (av <= hi + scale), axis=1)


def project_onto_bounds(
    a: ArrayLike, lo: ArrayLike, hi: ArrayLike, target: ArrayLike
) -> FloatArray | None:
    """The point v (2,) nearest `target` with lo <= a @ v <= hi (a: (R, 2)), or None if no
    point satisfies them. Exact: the nearest point is the target, its projection on one
    bounding line, or a corner (two lines meeting); every candidate is checked."""
    rows = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    low = np.asarray(lo, dtype=np.float64).reshape(-1)
    high = np.asarray(hi, dtype=np.float64).reshape(-1)
    t = as_finite_array(target, "target", (2,))
    if rows.shape[0] == 0:
        return t.copy()
    if _feasible(rows, low, high, t[None, :])[0]:
        return t.copy()
    norm2 = np.einsum("rc,rc->r", rows, rows)
    keep = norm2 > 1e-24
    lines = np.concatenate([rows[keep], rows[keep]], axis=0)  # (L, 2): lines . v = c
    c = np.concatenate([low[keep], high[keep]])
    n2 = np.concatenate([norm2[keep], norm2[keep]])
    proj = t[None, :] - lines * ((lines @ t - c) / n2)[:, None]
    i, k = np.triu_indices(lines.shape[0], 1)
    det = lines[i, 0] * lines[k, 1] - lines[i, 1] * lines[k, 0]
    ok = np.abs(det) > 1e-12 * np.sqrt(n2[i] * n2[k])
    i, k, det = i[ok], k[ok], det[ok]
    corners = np.stack(
        [
            (c[i] * lines[k, 1] - c[k] * lines[i, 1]) / det,
            (lines[i, 0] * c[k] - lines[k, 0] * c[i]) / det,
        ],
        axis=-1,
    )
    cand = np.concatenate([proj, corners], axis=0)
    good = cand[_feasible(rows, low, high, cand)]
    if good.shape[0] == 0:
        return None
    best = good[np.argmin(np.sum((good - t) ** 2, axis=1))]
    return np.asarray(best, dtype=np.float64)


def scale_into_bounds(bounds: VelocityBounds, v_target: ArrayLike) -> float | None:
    """The largest s in [0, 1] with s*v_target within all bounds (the direction the
    controller chose kept, only its speed reduced), or None if no such s exists."""
    t = as_finite_array(v_target, "v_target", (2,))
    a = bounds.a @ t
    lo_s, hi_s = 0.0, 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        pos, neg = a > 1e-15, a < -1e-15
        if np.any(pos):
            hi_s = min(hi_s, float(np.min(bounds.hi[pos] / a[pos])))
            lo_s = max(lo_s, float(np.max(bounds.lo[pos] / a[pos])))
        if np.any(neg):
            hi_s = min(hi_s, float(np.min(bounds.lo[neg] / a[neg])))
            lo_s = max(lo_s, float(np.max(bounds.hi[neg] / a[neg])))
    flat = ~(pos | neg)
    if np.any((bounds.lo[flat] > 1e-12) | (bounds.hi[flat] < -1e-12)):
        return None
    if lo_s > hi_s + 1e-12:
        return None
    return hi_s


#: How far the soft bands are widened, in turn, when they cannot hold with the hard ones.
SOFT_RELAXATION = (1.0, 1.5, 2.5, 4.0)
#: Reduce the controller's ICM speed, keeping its direction, where that is admissible (off:
#: the nearest admissible velocity met the agreement criteria better in bench_wheel_agreement).
KEEP_DIRECTION = False


def project_velocity(
    bounds: VelocityBounds, v_target: ArrayLike, *, keep_direction: bool = KEEP_DIRECTION
) -> tuple[FloatArray, float]:
    """(v, relaxation): the admissible velocity for v_target, and by how much the soft bands
    had to be widened about their centres for one to exist (`SOFT_RELAXATION`; inf: the soft
    rows were dropped, only the hard ones hold). With keep_direction the controller's
    direction is kept and only its speed reduced (`scale_into_bounds`) where that is
    admissible; otherwise (and then) the admissible velocity nearest v_target."""
    t = as_finite_array(v_target, "v_target", (2,))
    h = bounds.hard
    centre = 0.5 * (bounds.lo[h:] + bounds.hi[h:])
    half = 0.5 * (bounds.hi[h:] - bounds.lo[h:])
    for factor in SOFT_RELAXATION:
        lo = np.concatenate([bounds.lo[:h], centre - factor * half])
        hi = np.concatenate([bounds.hi[:h], centre + factor * half])
        if keep_direction:
            scale = scale_into_bounds(VelocityBounds(bounds.a, lo, hi, h), t)
            if scale is not None:
                return t * scale, factor
        v = project_onto_bounds(bounds.a, lo, hi, t)
        if v is not None:
            return v, factor
    hard = project_onto_bounds(bounds.a[:h], bounds.lo[:h], bounds.hi[:h], t)
    # The hard rows are |J v| <= r: v = 0 satisfies them, so a point always exists.
    return (np.zeros(2) if hard is None else hard), math.inf


__all__ = [
    "ACCEL_MARGIN",
    "CURVATURE_SHARE",
    "DRIVE_MARGIN",
    "KEEP_DIRECTION",
    "RATE_MARGIN",
    "SOFT_RELAXATION",
    "MotionLimits",
    "VelocityBounds",
    "curvature_speed_cap",
    "icm_velocity_bounds",
    "mid_step_jacobian",
    "project_onto_bounds",
    "project_velocity",
    "rho_rate_limit",
    "rolling_gradient",
    "scale_into_bounds",
    "unit_rolling_speeds",
]
