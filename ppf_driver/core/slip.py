"""Do the wheel modules agree on one rigid motion? Slip residual and steering inconsistency.

Pure numpy, broadcasting over leading axes (a whole trace at once, or one cycle).

slip: each wheel i gives two no-slip equations for the body twist t = (vx, vy, wz) at its
contact point (axis + offset*(sin s, -cos s)): along its heading the point moves at
rolling*radius, across it not at all, where rolling = drive rate - drive_coupling_factor *
steering rate (the measured rolling rate). `slip_fit` returns the least-squares twist of the
2M equations and the RMS of their residuals (m/s): the slip the wheels must take up because
no rigid motion explains what they do.

steering inconsistency: the angles alone. Each heading must be parallel to its axis velocity
(vx - wz*y_i, vy + wz*x_i); the twist direction that fits all of them best (the SVD null
vector, as `icm_from_steer_angles` does it) leaves each wheel an angle error modulo pi;
`steer_inconsistency` is the largest of them (rad), over the wheels whose axis moves.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from ppf_driver.core.angles import wrap_angle
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.core.validation import FloatArray

#: Within this angle (rad) of theta = +-pi/2 a fitted ICM counts as the pole (`icm_fit`).
POLE_TOLERANCE = 1e-5


def _wheel_array(value: ArrayLike, name: str, m: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != m:
        raise ValueError(f"{name}: expected shape (..., {m}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: must be finite, got {arr.tolist()!r:.200}")
    return arr


def slip_fit(
    undercarriage: Undercarriage,
    steer: ArrayLike,
    steer_rate: ArrayLike,
    drive_rate: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """(twist (..., 3), slip residual (...,) m/s) of measured wheel states (..., M) each.

    steer (rad), steer_rate and drive_rate (rad/s at the wheel, as the drive motor turns).
    """
    uc = undercarriage
    m = uc.num_wheels
    s = _wheel_array(steer, "steer", m)
    sr = _wheel_array(steer_rate, "steer_rate", m)
    dr = _wheel_array(drive_rate, "drive_rate", m)
    s, sr, dr = np.broadcast_arrays(s, sr, dr)
    x, y = uc.steer_axes[:, 0], uc.steer_axes[:, 1]
    c, sn = np.cos(s), np.sin(s)
    along = np.stack([c, sn, -c * y + sn * x + uc.wheel_offset], axis=-1)
    across = np.stack([-sn, c, sn * y + c * x], axis=-1)
    a = np.concatenate([along, across], axis=-2)  # (..., 2M, 3)
    rolling = dr - uc.drive_coupling_factor * sr
    b = np.concatenate([rolling * uc.wheel_radius, np.zeros_like(rolling)], axis=-1)
    # Least squares by the normal equations (3x3 solves: half the cost of pinv's SVD per
    # call, the same twist to ~1e-15): a has full column rank whenever two wheels' contact
    # points are apart, which they are on any base with two distinct steering axes (the
    # contact points fix the twist); pinv is the fallback for a singular normal matrix.
    at = np.swapaxes(a, -1, -2)
    try:
        twist = np.linalg.solve(at @ a, at @ b[..., None])[..., 0]
    except np.linalg.LinAlgError:
        twist = np.einsum("...ij,...j->...i", np.linalg.pinv(a), b)
    resid = np.einsum("...ij,...j->...i", a, twist) - b
    rms = np.sqrt(np.mean(resid * resid, axis=-1))
    return twist, rms


#: One-sided Jacobi (`null_vectors`): a column pair counts as orthogonal below this
#: cosine; this many sweeps over the pairs (3 columns converge in about 5).
JACOBI_TOLERANCE = 1e-15
JACOBI_SWEEPS = 8


def _sum_products(a: FloatArray, b: FloatArray) -> FloatArray:
    """sum_i a[..., i]*b[..., i], added in the order of i (as the compiled twin adds)."""
    total = np.zeros(a.shape[:-1])
    for i in range(a.shape[-1]):
        total = total + a[..., i] * b[..., i]
    return total


def null_vectors(rows: FloatArray) -> FloatArray:
    """The unit right singular vector (either sign) with the smallest singular value of
    each rows (..., M, 3): vt[..., -1, :] of an SVD, here by one-sided Jacobi rotations of
    the three columns (Hestenes; JACOBI_SWEEPS sweeps, a pair rotated while its cosine is
    above JACOBI_TOLERANCE), accurate to rounding. An explicit algorithm rather than
    LAPACK's so that the compiled twin (`compiled._null_vector`) computes the same vector
    to the last bits: the angle error of a wheel whose axis barely moves divides by that
    small speed, and amplifies any difference between two algorithms."""
    if rows.ndim == 2:
        return _null_vector(rows)
    a = [np.array(rows[..., c], dtype=np.float64) for c in range(3)]  # columns (..., M)
    lead = rows.shape[:-2]
    vec = [[np.full(lead, 1.0 if i == j else 0.0) for j in range(3)] for i in range(3)]
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for _ in range(JACOBI_SWEEPS):
            rotated = False
            for j, k in ((0, 1), (0, 2), (1, 2)):
                alpha = _sum_products(a[j], a[j])
                beta = _sum_products(a[k], a[k])
                gamma = _sum_products(a[j], a[k])
                rotate = np.abs(gamma) > JACOBI_TOLERANCE * np.sqrt(alpha * beta)
                if not rotate.any():
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * np.where(rotate, gamma, 1.0))
                t = np.copysign(1.0, zeta) / (np.abs(zeta) + np.sqrt(1.0 + zeta * zeta))
                cos = 1.0 / np.sqrt(1.0 + t * t)
                sin = cos * t
                # rotated where the pair is not yet orthogonal, else kept exactly
                cs, sn, keep = cos[..., None], sin[..., None], rotate[..., None]
                a[j], a[k] = (
                    np.where(keep, cs * a[j] - sn * a[k], a[j]),
                    np.where(keep, sn * a[j] + cs * a[k], a[k]),
                )
                for i in range(3):
                    x, y = vec[i][j], vec[i][k]
                    vec[i][j] = np.where(rotate, cos * x - sin * y, x)
                    vec[i][k] = np.where(rotate, sin * x + cos * y, y)
            if not rotated:  # a sweep without a rotation: the next ones change nothing
                break
    norms = np.stack([_sum_products(col, col) for col in a], axis=-1)  # (..., 3)
    best = np.argmin(norms, axis=-1)
    columns = np.stack([np.stack(vec[i], axis=-1) for i in range(3)], axis=-2)  # (..., 3, 3)
    return np.take_along_axis(columns, best[..., None, None], axis=-1)[..., 0]


def _null_vector(rows: FloatArray) -> FloatArray:
    """`null_vectors` of one rows (M, 3) on Python floats (numpy's per-call cost would be
    most of it): the same operations in the same order."""
    a = [rows[:, c].tolist() for c in range(3)]
    vec = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    m = len(a[0])
    for _ in range(JACOBI_SWEEPS):
        rotated = False
        for j, k in ((0, 1), (0, 2), (1, 2)):
            aj, ak = a[j], a[k]
            alpha = beta = gamma = 0.0
            for i in range(m):
                alpha += aj[i] * aj[i]
                beta += ak[i] * ak[i]
                gamma += aj[i] * ak[i]
            if not abs(gamma) > JACOBI_TOLERANCE * math.sqrt(alpha * beta):
                continue
            rotated = True
            zeta = (beta - alpha) / (2.0 * gamma)
            t = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
            cos = 1.0 / math.sqrt(1.0 + t * t)
            sin = cos * t
            for i in range(m):
                x, y = aj[i], ak[i]
                aj[i] = cos * x - sin * y
                ak[i] = sin * x + cos * y
            for row in vec:
                x, y = row[j], row[k]
                row[j] = cos * x - sin * y
                row[k] = sin * x + cos * y
        if not rotated:
            break
    best, low = 0, math.inf
    for j in range(3):
        norm = 0.0
        for x in a[j]:
            norm += x * x
        if norm < low:
            best, low = j, norm
    return np.array([vec[i][best] for i in range(3)])


def icm_fit(
    undercarriage: Undercarriage, steer: ArrayLike, near: ArrayLike = (0.0, 0.0)
) -> tuple[FloatArray, FloatArray]:
    """((phi, theta) (..., 2) of the ICM that fits the steering angles (..., M) best, and the
    largest angle error (rad, modulo pi, in [0, pi/2]) any moving wheel has against it).

    The angles fit an ICM and its antipode alike (either sign of the SVD's null vector);
    of the two, (phi, theta) is the one nearer `near` (..., 2) (as `icm.nearer_antipode`
    chooses; the default (0, 0): vx >= 0), so that the result does not depend on the sign
    LAPACK happens to return and compiled twins can reproduce it. Within POLE_TOLERANCE
    (rad) of the pole theta = +-pi/2 (a turn on the spot, where every phi is the same ICM
    and the fitted phi is rounding noise) the result is (phi of near, pi/2 on the side of
    near's theta, +pi/2 for theta 0)."""
    uc = undercarriage
    m = uc.num_wheels
    s = _wheel_array(steer, "steer", m)
    x, y = uc.steer_axes[:, 0], uc.steer_axes[:, 1]
    c, sn = np.cos(s), np.sin(s)
    rows = np.stack([sn, -c, (-y * sn - x * c) / uc.d_max], axis=-1)  # (..., M, 3)
    t = null_vectors(rows) * np.array([1.0, 1.0, 1.0 / uc.d_max])
    axis_vx = t[..., None, 0] - t[..., None, 2] * y
    axis_vy = t[..., None, 1] + t[..., None, 2] * x
    speed = np.hypot(axis_vx, axis_vy)
    top = np.max(speed, axis=-1, keepdims=True)
    moving = speed > 1e-6 * np.maximum(top, 1e-300)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.abs(axis_vx * sn - axis_vy * c) / speed
    err = np.where(moving, np.arcsin(np.clip(ratio, 0.0, 1.0)), 0.0)
    lin = np.hypot(t[..., 0], t[..., 1])
    spin = t[..., 2] * uc.d_max
    phi = np.arctan2(t[..., 1], t[..., 0])
    theta = np.arctan2(spin, lin)
    n = np.asarray(near, dtype=np.float64)
    n_phi, n_theta = n[..., 0], n[..., 1]
    o_phi = wrap_angle(phi + np.pi)
    use_other = np.hypot(wrap_angle(o_phi - n_phi), -theta - n_theta) < np.hypot(
        wrap_angle(phi - n_phi), theta - n_theta
    )
    phi = np.where(use_other, o_phi, phi)
    theta = np.where(use_other, -theta, theta)
    # at the pole (a turn on the spot) phi is rounding noise: near's, and theta near's side
    pole = lin <= POLE_TOLERANCE * np.abs(spin)
    phi = np.where(pole, n_phi, phi)
    theta = np.where(pole, np.where(n_theta >= 0.0, np.pi / 2, -np.pi / 2), theta)
    icm = np.stack(np.broadcast_arrays(phi, theta), -1)
    return np.asarray(icm, dtype=np.float64), np.asarray(np.max(err, axis=-1), dtype=np.float64)


def steer_inconsistency(undercarriage: Undercarriage, steer: ArrayLike) -> FloatArray:
    """Largest angle error (rad, modulo pi, in [0, pi/2]) of any moving wheel against the
    ICM that fits all measured steering angles `steer` (..., M) best."""
    return icm_fit(undercarriage, steer)[1]


def icm_disagreement(phi_theta_a: ArrayLike, phi_theta_b: ArrayLike) -> FloatArray:
    """Angle (rad, in [0, pi/2]) between two ICM directions on the unit sphere, modulo the
    antipode: (rho, phi, theta) and (-rho, phi + pi, -theta) are the same ICM.

    atan2(|ua x ub|, |ua . ub|): accurate to rounding at every angle (an arccos of the dot
    product loses half the digits near 0, where the wheels agree)."""
    a = np.asarray(phi_theta_a, dtype=np.float64)
    b = np.asarray(phi_theta_b, dtype=np.float64)
    ax, ay, az = _unit_components(a)
    bx, by, bz = _unit_components(b)
    dot = np.abs(ax * bx + ay * by + az * bz)
    cx = ay * bz - az * by
    cy = az * bx - ax * bz
    cz = ax * by - ay * bx
    return np.asarray(np.arctan2(np.sqrt(cx * cx + cy * cy + cz * cz), dot), dtype=np.float64)


def _unit_components(pt: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    if pt.ndim == 0 or pt.shape[-1] != 2:
        raise ValueError(f"phi_theta: expected shape (..., 2), got shape {pt.shape}")
    phi, theta = pt[..., 0], pt[..., 1]
    ct = np.cos(theta)
    return ct * np.cos(phi), ct * np.sin(phi), np.sin(theta)


def great_circle(phi_theta_a: ArrayLike, phi_theta_b: ArrayLike) -> FloatArray:
    """Great-circle angle (rad, in [0, pi]) between two ICM directions (phi, theta)."""
    ua = _unit(np.asarray(phi_theta_a, dtype=np.float64))
    ub = _unit(np.asarray(phi_theta_b, dtype=np.float64))
    dot = np.sum(ua * ub, axis=-1)
    return np.asarray(np.arccos(np.clip(dot, -1.0, 1.0)), dtype=np.float64)


def _unit(pt: FloatArray) -> FloatArray:
    if pt.ndim == 0 or pt.shape[-1] != 2:
        raise ValueError(f"phi_theta: expected shape (..., 2), got shape {pt.shape}")
    phi, theta = pt[..., 0], pt[..., 1]
    ct = np.cos(theta)
    return np.stack([ct * np.cos(phi), ct * np.sin(phi), np.sin(theta)], axis=-1)


#: The tolerance of the issue's criterion, for reference (m/s).
SLIP_CRITERION = 0.010
#: The steering-inconsistency criterion (rad).
INCONSISTENCY_CRITERION = 0.05

__all__ = [
    "INCONSISTENCY_CRITERION",
    "POLE_TOLERANCE",
    "SLIP_CRITERION",
    "great_circle",
    "icm_disagreement",
    "icm_fit",
    "null_vectors",
    "slip_fit",
    "steer_inconsistency",
]
