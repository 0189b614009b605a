"""The spherical twist (ICM representation, paper eq. 2) and the singular points.

twist = (vx, vy, wz) in the robot frame (m/s, m/s, rad/s); icm = (rho, phi, theta):

    rho   = sqrt(vx^2 + vy^2 + (wz*d_max)^2)        (m/s, signed: see `antipode`)
    phi   = atan2(vy, vx)                           (rad, periodic, (-pi, pi])
    theta = atan(wz*d_max / sqrt(vx^2 + vy^2))      (rad, [-pi/2, pi/2])

Arrays: a twist or icm is shape (..., 3); functions broadcast over leading axes.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from ppf_driver.core.angles import wrap_angle
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.core.validation import FloatArray, all_finite, as_positive_float


def _as_triples(value: ArrayLike, name: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected numbers of shape (..., 3), got {value!r}") from err
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., 3), got shape {arr.shape}")
    if not all_finite(arr):
        raise ValueError(f"{name}: must be finite, got {arr.tolist()!r}")
    return arr


def _as_pairs(value: ArrayLike, name: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected numbers of shape (..., 2), got {value!r}") from err
    if arr.ndim == 0 or arr.shape[-1] != 2:
        raise ValueError(f"{name}: expected shape (..., 2), got shape {arr.shape}")
    if not all_finite(arr):
        raise ValueError(f"{name}: must be finite, got {arr.tolist()!r}")
    return arr


# ----------------------------------------------------------------------------- one-ICM fast path
# The control loop calls these with one (3,) float64 array a few times per cycle, where numpy's
# per-call overhead is most of the cost: for exactly that input the same formulas run on Python
# floats (math), the same up to rounding (tests/unit/test_core_icm.py checks 1e-12). Anything
# else (other shapes, lists, non-finite values, which then raise) takes the numpy path.
_TWO_PI = 2.0 * math.pi


def _finite_floats(value: ArrayLike, size: int) -> list[float] | None:
    if type(value) is np.ndarray and value.shape == (size,) and value.dtype == np.float64:
        out: list[float] = value.tolist()
        if all(math.isfinite(x) for x in out):
            return out
    return None


def _wrap(a: float) -> float:
    w = (a + math.pi) % _TWO_PI - math.pi
    return w + _TWO_PI if w <= -math.pi else w


def icm_from_twist(twist: ArrayLike, d_max: float) -> FloatArray:
    """(vx, vy, wz) -> (rho, phi, theta) with rho >= 0. A zero twist gives (0, 0, 0)."""
    one = _finite_floats(twist, 3)
    if one is not None:
        d = as_positive_float(d_max, "d_max")
        x, y, z = one[0], one[1], one[2] * d
        lin = math.hypot(x, y)
        # One rounding for rho (hypot of hypot rounds twice: off by one ulp, 2x for subnormals).
        return np.array([math.hypot(x, y, z), _wrap(math.atan2(y, x)), math.atan2(z, lin)])
    t = _as_triples(twist, "twist")
    d = as_positive_float(d_max, "d_max")
    vx, vy, wz = t[..., 0], t[..., 1], t[..., 2] * d
    v_lin = np.hypot(vx, vy)
    rho = np.hypot(v_lin, wz)  # no underflow to 0 for tiny twists (sqrt of squares would)
    phi = wrap_angle(np.arctan2(vy, vx))
    theta = np.arctan2(wz, v_lin)  # = atan(wz*d/|v|) in [-pi/2, pi/2] since |v| >= 0
    return np.stack([rho, phi, theta], axis=-1)


def twist_from_icm(icm: ArrayLike, d_max: float) -> FloatArray:
    """(rho, phi, theta) -> (vx, vy, wz); rho may be negative (the antipode, same twist)."""
    one = _finite_floats(icm, 3)
    if one is not None:
        d = as_positive_float(d_max, "d_max")
        return twist_from_icm_floats(one[0], one[1], one[2], d)
    s = _as_triples(icm, "icm")
    d = as_positive_float(d_max, "d_max")
    rho, phi, theta = s[..., 0], s[..., 1], s[..., 2]
    c = np.cos(theta)
    return np.stack([rho * c * np.cos(phi), rho * c * np.sin(phi), rho * np.sin(theta) / d], -1)


def twist_from_icm_floats(rho: float, phi: float, theta: float, d_max: float) -> FloatArray:
    """`twist_from_icm` of one finite (rho, phi, theta) given as floats (d_max > 0; not
    checked: for callers that made the values themselves)."""
    ct = math.cos(theta)
    return np.array(
        [rho * ct * math.cos(phi), rho * ct * math.sin(phi), rho * math.sin(theta) / d_max]
    )


def antipode(icm: ArrayLike) -> FloatArray:
    """(rho, phi, theta) -> (-rho, phi + pi, -theta): the same twist, the other representation."""
    s = _as_triples(icm, "icm")
    return np.stack([-s[..., 0], wrap_angle(s[..., 1] + np.pi), -s[..., 2]], axis=-1)


def icm_distance(phi_theta_a: ArrayLike, phi_theta_b: ArrayLike) -> FloatArray:
    """Euclidean distance in the (phi, theta) plane with phi differences wrapped (rad)."""
    a = _as_pairs(phi_theta_a, "phi_theta_a")
    b = _as_pairs(phi_theta_b, "phi_theta_b")
    dphi = wrap_angle(a[..., 0] - b[..., 0])
    return np.hypot(dphi, a[..., 1] - b[..., 1])


def nearer_antipode(icm_target: ArrayLike, phi_theta_now: ArrayLike) -> FloatArray:
    """Of the target and its antipode, the representation whose (phi, theta) is nearer now.

    With this choice a reversal of the commanded direction moves no wheel: the ICM stays where it
    is and rho changes sign. A zero-rho target keeps the current (phi, theta) (stop in place).
    """
    one, now1 = _finite_floats(icm_target, 3), _finite_floats(phi_theta_now, 2)
    if one is not None and now1 is not None:
        r, ph, th = one
        n0, n1 = now1
        o_ph = _wrap(ph + math.pi)
        if math.hypot(_wrap(o_ph - n0), -th - n1) < math.hypot(_wrap(ph - n0), th - n1):
            r, ph, th = -r, o_ph, -th
        return np.array([0.0, n0, n1] if abs(r) == 0.0 else [r, ph, th])
    target = _as_triples(icm_target, "icm_target")
    now = _as_pairs(phi_theta_now, "phi_theta_now")
    other = antipode(target)
    use_other = icm_distance(other[..., 1:], now) < icm_distance(target[..., 1:], now)
    chosen = np.where(use_other[..., None], other, target)
    at_rest = np.abs(chosen[..., 0]) == 0.0
    held = np.concatenate(
        [np.zeros_like(chosen[..., :1]), np.broadcast_to(now, chosen[..., 1:].shape)], -1
    )
    return np.where(at_rest[..., None], held, chosen)


def singular_points(undercarriage: Undercarriage) -> FloatArray:
    """(2M, 2) array of (phi, theta): the ICM on each steering axis.

    Rows 2i and 2i+1 belong to wheel i: wz > 0 first, then wz < 0. At these points the steering
    axis of wheel i is at rest ((vx, vy) = wz*(y_i, -x_i)) and its steering angle is undefined.
    """
    axes = undercarriage.steer_axes
    x, y = axes[:, 0], axes[:, 1]
    theta = np.arctan(undercarriage.d_max / np.hypot(x, y))
    pos = np.stack([np.arctan2(-x, y), theta], axis=-1)
    neg = np.stack([np.arctan2(x, -y), -theta], axis=-1)
    return np.stack([pos, neg], axis=1).reshape(-1, 2)
