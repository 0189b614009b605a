"""Wheel-module (WM) controllers: the steering servo, the drive command, desaturation.

Wheel level throughout (rad, rad/s at the steering axis and at the wheel); motor scaling is
`ppf_driver.core.motors`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ppf_driver.core.angles import wrap_angle
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.core.validation import FloatArray, as_finite_array, as_positive_float


def steer_servo_step(
    undercarriage: Undercarriage,
    steer_target: ArrayLike,
    steer_angle: ArrayLike,
    steer_rate_prev: ArrayLike,
    dt: float,
    feedforward: ArrayLike | None = None,
    feedforward_prev: ArrayLike | None = None,
) -> FloatArray:
    """One step of the spring-damper steering servo with virtual mass, per wheel.

    Without feedforward: e = wrap(target - angle); a = (spring*e - damping*u_prev)/virtual_mass,
    clipped to +-max_accel; u = u_prev + dt*a, clipped to +-min(max_rate,
    undercarriage.max_steer_rate).
    With feedforward f (the steering rates the ICM motion demands, paper eq. 4; f_prev: last
    step's): the spring-damper acts on the feedback part u_fb = u_prev - f_prev only, and
    u = f + u_fb + dt*a_fb, with the change of u clipped to +-max_accel*dt and u to the rate
    limit. Returns the steering-rate command u (rad/s, shape (M,)).
    """
    m = undercarriage.num_wheels
    target = as_finite_array(steer_target, "steer_target", (m,))
    angle = as_finite_array(steer_angle, "steer_angle", (m,))
    u_prev = as_finite_array(steer_rate_prev, "steer_rate_prev", (m,))
    ff = np.zeros(m) if feedforward is None else as_finite_array(feedforward, "feedforward", (m,))
    ff_prev = (
        np.zeros(m)
        if feedforward_prev is None
        else as_finite_array(feedforward_prev, "feedforward_prev", (m,))
    )
    step = as_positive_float(dt, "dt")
    g = undercarriage.steer_servo
    fb_prev = u_prev - ff_prev
    raw = ff + fb_prev + _feedback_change(undercarriage, target, angle, fb_prev, step)
    change = np.clip(raw - u_prev, -g.max_accel * step, g.max_accel * step)
    limit = min(g.max_rate, undercarriage.max_steer_rate)
    return np.clip(u_prev + change, -limit, limit)


def _feedback_change(
    undercarriage: Undercarriage,
    target: FloatArray,
    angle: FloatArray,
    fb_prev: FloatArray,
    dt: float,
) -> FloatArray:
    g = undercarriage.steer_servo
    accel = (g.spring * wrap_angle(target - angle) - g.damping * fb_prev) / g.virtual_mass
    return np.asarray(dt * accel, dtype=np.float64)


def servo_feedback_change(
    undercarriage: Undercarriage,
    steer_target: ArrayLike,
    steer_angle: ArrayLike,
    steer_rate_prev: ArrayLike,
    feedforward_prev: ArrayLike,
    dt: float,
) -> FloatArray:
    """(M,) rad/s: by how much the feedback part of `steer_servo_step` (with feed-forward)
    changes this step, dt*(spring*e - damping*(u_prev - f_prev))/virtual_mass, before its
    clip: it does not depend on this step's feed-forward, so the planner can leave it room
    within max_accel (`icm_velocity_bounds(feedback_change=...)`)."""
    m = undercarriage.num_wheels
    target = as_finite_array(steer_target, "steer_target", (m,))
    angle = as_finite_array(steer_angle, "steer_angle", (m,))
    u_prev = as_finite_array(steer_rate_prev, "steer_rate_prev", (m,))
    ff_prev = as_finite_array(feedforward_prev, "feedforward_prev", (m,))
    step = as_positive_float(dt, "dt")
    return _feedback_change(undercarriage, target, angle, u_prev - ff_prev, step)


def drive_rates_from_rolling(
    undercarriage: Undercarriage, rolling: ArrayLike, steer_rate: ArrayLike
) -> FloatArray:
    """Drive rate (rad/s at the wheel, before the motor gear) that gives `rolling` while the
    module steers at `steer_rate`: rolling + factor*steer_rate, factor = -coupling + offset/radius.
    """
    m = undercarriage.num_wheels
    w = as_finite_array(rolling, "rolling", (m,))
    s = as_finite_array(steer_rate, "steer_rate", (m,))
    return w + undercarriage.drive_coupling_factor * s


def rolling_from_drive_rates(
    undercarriage: Undercarriage, drive_rate: ArrayLike, steer_rate: ArrayLike
) -> FloatArray:
    """Measured rolling rate from the measured drive and steering rates (inverse of above)."""
    m = undercarriage.num_wheels
    d = as_finite_array(drive_rate, "drive_rate", (m,))
    s = as_finite_array(steer_rate, "steer_rate", (m,))
    return d - undercarriage.drive_coupling_factor * s


def desaturation_scale(undercarriage: Undercarriage, rolling: ArrayLike) -> float:
    """One factor in (0, 1] that brings every wheel within max_drive_rate.

    Rolling rates are linear in the twist for a fixed steering solution, so multiplying the whole
    motion (the twist, or rho) by this factor keeps its shape: no wheel is clamped alone.
    """
    w = as_finite_array(rolling, "rolling", (undercarriage.num_wheels,))
    peak = float(np.max(np.abs(w)))
    if peak <= undercarriage.max_drive_rate:
        return 1.0
    return undercarriage.max_drive_rate / peak


def rolling_for_headings(
    undercarriage: Undercarriage, twist: ArrayLike, heading: ArrayLike
) -> FloatArray:
    """Rolling rates (rad/s, (M,)) that give `twist` along the headings the wheels really
    have: the axis velocity projected on each heading (cosine scaling; a wheel turned the
    other way rolls backwards) plus wz*offset, over the radius."""
    uc = undercarriage
    m = uc.num_wheels
    t = as_finite_array(twist, "twist", (3,))
    h = as_finite_array(heading, "heading", (m,))
    x, y = uc.steer_axes[:, 0], uc.steer_axes[:, 1]
    vx, vy = t[0] - t[2] * y, t[1] + t[2] * x
    return (vx * np.cos(h) + vy * np.sin(h) + t[2] * uc.wheel_offset) / uc.wheel_radius


def lateral_slip(undercarriage: Undercarriage, twist: ArrayLike, heading: ArrayLike) -> FloatArray:
    """Speed (m/s, (M,), >= 0) of each steering axis across its heading under `twist`: what
    no rolling rate can take up."""
    uc = undercarriage
    m = uc.num_wheels
    t = as_finite_array(twist, "twist", (3,))
    h = as_finite_array(heading, "heading", (m,))
    x, y = uc.steer_axes[:, 0], uc.steer_axes[:, 1]
    vx, vy = t[0] - t[2] * y, t[1] + t[2] * x
    return np.asarray(np.abs(-vx * np.sin(h) + vy * np.cos(h)), dtype=np.float64)
