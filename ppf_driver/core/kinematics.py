"""Inverse and forward kinematics of the wheel modules, and the ICM steering-rate Jacobian.

Conventions: wheel i has its steering axis at (x_i, y_i) (m). Its steering angle s_i (rad) is
the heading of the wheel in the robot frame; the wheel centre sits `wheel_offset` (m) to the
right of the heading, so the contact point is axis + offset*(sin s, -cos s). The rolling rate
(rad/s) is positive when the wheel rolls along its heading.

Steering along the velocity of the steering axis keeps the contact point free of side slip:
the offset adds only wz*offset (m/s) along the heading, so it changes only the rolling rate.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ppf_driver.core.angles import wrap_angle
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.core.validation import FloatArray, all_finite, as_finite_array, as_finite_float

#: Below this speed (m/s) a steering axis counts as at rest: its angle is held.
AXIS_AT_REST_SPEED = 1e-9


def _finite_last_axis(value: ArrayLike, name: str, size: int) -> FloatArray:
    """`value` as a float64 array of shape (..., size), all finite; ValueError naming it."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected numbers of shape (..., {size}), got {value!r}") from err
    if arr.ndim == 0 or arr.shape[-1] != size:
        raise ValueError(f"{name}: expected shape (..., {size}), got shape {arr.shape}")
    if not all_finite(arr):
        raise ValueError(f"{name}: must be finite, got {arr.tolist()!r}")
    return arr


def _finite_any_shape(value: ArrayLike, name: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected numbers, got {value!r}") from err
    if not all_finite(arr):
        raise ValueError(f"{name}: must be finite, got {arr.tolist()!r}")
    return arr


def axis_velocities(undercarriage: Undercarriage, twist: ArrayLike) -> FloatArray:
    """Velocity of every steering axis (m/s), shape (..., M, 2), for twists of shape (..., 3)."""
    t = _finite_last_axis(twist, "twist", 3)
    axes = undercarriage.steer_axes
    vx = t[..., None, 0] - t[..., None, 2] * axes[:, 1]
    vy = t[..., None, 1] + t[..., None, 2] * axes[:, 0]
    return np.stack([vx, vy], axis=-1)


def wheel_states_from_twist(
    undercarriage: Undercarriage,
    twist: ArrayLike,
    steer_prev: ArrayLike,
    steer_measured: ArrayLike | None = None,
    *,
    measured_weight: float = 0.6,
) -> tuple[FloatArray, FloatArray]:
    """Inverse kinematics: twist (vx, vy, wz) -> (steering angles (M,), rolling rates (M,)).

    Each steering angle points exactly along the velocity of its steering axis. Of the two
    solutions (angle with forward rolling, angle + pi with reverse rolling) the one with the
    lower cost is taken: |error to steer_prev| alone, or, when the measured angles are given,
    measured_weight*|error to measured| + (1 - measured_weight)*|error to steer_prev| (the
    Care-O-bot rule; the steer_prev term is the hysteresis that stops toggling near 90 degrees).
    Returned angles are unwrapped next to steer_prev (no jumps of 2*pi). A wheel whose axis is at
    rest (zero twist, or the ICM on its axis) keeps its previous angle.
    """
    m = undercarriage.num_wheels
    t = as_finite_array(twist, "twist", (3,))
    prev = as_finite_array(steer_prev, "steer_prev", (m,))
    meas = (
        None if steer_measured is None else as_finite_array(steer_measured, "steer_measured", (m,))
    )
    if not 0.0 <= measured_weight <= 1.0:
        raise ValueError(f"measured_weight: must be in [0, 1], got {measured_weight!r}")

    v = axis_velocities(undercarriage, t)
    speed = np.hypot(v[:, 0], v[:, 1])
    forward = np.arctan2(v[:, 1], v[:, 0])
    candidates = np.stack([forward, forward + np.pi], axis=0)  # (2, M)
    cost = np.abs(wrap_angle(candidates - prev))
    if meas is not None:
        cost = (
            measured_weight * np.abs(wrap_angle(candidates - meas)) + (1.0 - measured_weight) * cost
        )
    reverse = cost[1] < cost[0]
    chosen = np.where(reverse, candidates[1], candidates[0])
    moving = speed > AXIS_AT_REST_SPEED
    steer = np.where(moving, prev + wrap_angle(chosen - prev), prev)
    signed_speed = np.where(moving & reverse, -speed, np.where(moving, speed, 0.0))
    rolling = (signed_speed + t[2] * undercarriage.wheel_offset) / undercarriage.wheel_radius
    return steer, rolling


def twist_from_wheel_states(
    undercarriage: Undercarriage, steer: ArrayLike, rolling: ArrayLike
) -> FloatArray:
    """Forward kinematics (odometry): least-squares twist (vx, vy, wz) from all wheels.

    Each wheel gives two equations: along its heading the contact point moves at
    rolling*radius, across it not at all.
    """
    m = undercarriage.num_wheels
    s = as_finite_array(steer, "steer", (m,))
    w = as_finite_array(rolling, "rolling", (m,))
    x, y = undercarriage.steer_axes[:, 0], undercarriage.steer_axes[:, 1]
    c, sn = np.cos(s), np.sin(s)
    along = np.stack([c, sn, -c * y + sn * x + undercarriage.wheel_offset], axis=-1)
    across = np.stack([-sn, c, sn * y + c * x], axis=-1)
    a = np.concatenate([along, across], axis=0)
    b = np.concatenate([w * undercarriage.wheel_radius, np.zeros(m)])
    # The least-squares solution by the normal equations (a 3x3 solve, a fraction of lstsq's
    # SVD cost): a has full column rank whenever two wheels' contact points are apart (their
    # velocities fix the twist), so its 3x3 normal matrix is well conditioned; lstsq is the
    # fallback for a singular one.
    try:
        return np.asarray(np.linalg.solve(a.T @ a, a.T @ b), dtype=np.float64)
    except np.linalg.LinAlgError:
        solution, *_ = np.linalg.lstsq(a, b, rcond=None)
        return np.asarray(solution, dtype=np.float64)


def steer_rate_jacobian(
    undercarriage: Undercarriage, phi: ArrayLike, theta: ArrayLike
) -> FloatArray:
    """d(steering angle)/d(phi, theta) for every wheel: shape (..., M, 2) (rad/rad).

    The steering angle of wheel i depends on the ICM direction (phi, theta) only (rho scales the
    speed, its sign flips the angle by pi with the same derivative). The steering rates a motion
    of the ICM demands (paper eq. 4) are jac @ (phi', theta'). Near a singular point the
    Jacobian grows without bound; exactly on one it is inf.
    """
    ph = _finite_any_shape(phi, "phi")[..., None]
    th = _finite_any_shape(theta, "theta")[..., None]
    try:
        np.broadcast_shapes(ph.shape, th.shape)
    except ValueError as err:
        raise ValueError(
            f"phi, theta: shapes {ph.shape[:-1]} and {th.shape[:-1]} do not broadcast"
        ) from err
    axes = undercarriage.steer_axes
    k = 1.0 / undercarriage.d_max
    xi, yi = axes[:, 0], axes[:, 1]
    cth, sth, cph, sph = np.cos(th), np.sin(th), np.cos(ph), np.sin(ph)
    big_x = cth * cph - sth * k * yi
    big_y = cth * sph + sth * k * xi
    dx_dphi, dy_dphi = -cth * sph, cth * cph
    dx_dth, dy_dth = -sth * cph - cth * k * yi, -sth * sph + cth * k * xi
    norm2 = big_x**2 + big_y**2
    with np.errstate(divide="ignore", invalid="ignore"):
        j_phi = (big_x * dy_dphi - big_y * dx_dphi) / norm2
        j_theta = (big_x * dy_dth - big_y * dx_dth) / norm2
    j = np.stack([j_phi, j_theta], axis=-1)
    return np.where(norm2[..., None] > 0.0, j, np.inf)


def steer_rates_from_icm_rates(
    undercarriage: Undercarriage, phi_theta: ArrayLike, phi_theta_rate: ArrayLike
) -> FloatArray:
    """Steering rates (rad/s, shape (..., M)) demanded by the ICM moving at (phi', theta')."""
    p = _finite_last_axis(phi_theta, "phi_theta", 2)
    r = _finite_last_axis(phi_theta_rate, "phi_theta_rate", 2)
    j = steer_rate_jacobian(undercarriage, p[..., 0], p[..., 1])
    return np.einsum("...mk,...k->...m", j, r)


def required_steer_rate(
    undercarriage: Undercarriage, phi: ArrayLike, theta: ArrayLike, icm_speed: float
) -> FloatArray:
    """Worst-case steering rate (rad/s) over all wheels and directions of an ICM motion of speed
    `icm_speed` (rad/s in the (phi, theta) plane), at each (phi, theta): the paper's Fig. 4."""
    speed = as_finite_float(icm_speed, "icm_speed")
    if speed < 0.0:
        raise ValueError(f"icm_speed: must be >= 0, got {speed!r}")
    j = steer_rate_jacobian(undercarriage, phi, theta)
    return np.asarray(np.max(np.linalg.norm(j, axis=-1), axis=-1) * speed, dtype=np.float64)
