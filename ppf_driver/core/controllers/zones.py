"""Repulsive zones around the singular points and the potential-field force (spec section 2).

For singular point j at (phi_j, theta_j), with phi differences wrapped (a zone near phi = +-pi
acts across the seam):

    r_j(p) = sqrt((wrap(phi - phi_j)/a)^2 + ((theta - theta_j)/b)^2)
    U_j(p) = eta*(1/r_j - 1/r_0)^2  if r_j <= r_0, else 0
    F(p)   = k_p*wrap(p_cmd - p) - sum_j grad U_j(p)

Everything is elementwise over (K, J) arrays (K points, J = 2M singular points): no loop.
The gradient works in coordinates scaled by (1/a, 1/b), where r_j is a Euclidean distance,
against the points and, for points within a*r_0 of the seam, their images at phi_j -+ 2*pi,
after wrapping the query phi to [-pi, pi]: with a*r_0 < pi only the nearest image (the wrapped
difference) can lie inside r_0, so this is the wrapped distance exactly, and the squared
distances are one matrix product.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ppf_driver.core.angles import wrap_angle
from ppf_driver.core.controllers.params import ControllerParams
from ppf_driver.core.icm import singular_points
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.core.validation import FloatArray, as_finite_array

_TWO_PI = 2.0 * math.pi
#: Elliptic distances are floored here so that a point exactly on a singular point gives a
#: large finite force instead of inf/nan.
MIN_DISTANCE = 1e-6


@dataclass(frozen=True, eq=False)
class ZoneField:
    """The singular points (J, 2) (rad) and the zone shape; distances, potential, force.

    Attributes prefixed `s_` are the precomputed scaled quantities of the hot path (read-only).
    """

    points: FloatArray
    eta: float
    r_0: float
    a: float
    b: float
    s_inv_ab: FloatArray = field(init=False, repr=False)
    s_ab: FloatArray = field(init=False, repr=False)
    s_ab2: FloatArray = field(init=False, repr=False)
    s_period: float = field(init=False, repr=False)
    s_images: FloatArray = field(init=False, repr=False)
    s_images_m2t: FloatArray = field(init=False, repr=False)
    s_images_sq: FloatArray = field(init=False, repr=False)
    s_images_one: FloatArray = field(init=False, repr=False)
    s_force_scale: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = as_finite_array(self.points, "points", (None, 2)).copy()
        pts[:, 0] = wrap_angle(pts[:, 0])
        for key in ("eta", "r_0", "a", "b"):
            value = getattr(self, key)
            if not (math.isfinite(value) and value >= 0 and (key == "eta" or value > 0)):
                raise ValueError(f"{key}: must be a finite number > 0, got {value!r}")
        if self.a * self.r_0 >= math.pi:
            raise ValueError(
                f"a*r_0: a zone must be narrower than half the phi circle, got a={self.a!r}, "
                f"r_0={self.r_0!r} (a*r_0 = {self.a * self.r_0!r} >= pi)"
            )
        pts.setflags(write=False)
        inv_ab = np.array([1.0 / self.a, 1.0 / self.b])
        # Images across the seam only where a query phi in [-pi, pi] can reach them.
        reach = self.a * self.r_0
        images = [pts]
        images.append(pts[pts[:, 0] > math.pi - reach] - (_TWO_PI, 0.0))
        images.append(pts[pts[:, 0] < -math.pi + reach] + (_TWO_PI, 0.0))
        scaled = np.concatenate(images) * inv_ab
        consts = {
            "points": pts,
            "s_inv_ab": inv_ab,
            "s_ab": np.array([self.a, self.b]),
            "s_ab2": np.array([self.a**2, self.b**2]),
            "s_period": _TWO_PI / self.a,
            "s_images": scaled,
            "s_images_m2t": np.ascontiguousarray(-2.0 * scaled.T),
            "s_images_sq": np.einsum("jc,jc->j", scaled, scaled),
            # [images | 1]: coef @ this = (sum_j coef*t_j, sum_j coef) in one product
            "s_images_one": np.concatenate([scaled, np.ones((scaled.shape[0], 1))], axis=1),
            "s_force_scale": 2.0 * self.eta * inv_ab**2,
        }
        for key, value in consts.items():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, key, value)

    @classmethod
    def for_undercarriage(cls, undercarriage: Undercarriage, params: ControllerParams) -> ZoneField:
        """The 2M zones of `undercarriage` with the shape from `params`."""
        return cls(
            points=singular_points(undercarriage),
            eta=params.eta,
            r_0=params.r_0,
            a=params.a,
            b=params.b,
        )

    # ------------------------------------------------------------------ readable forms
    def distances(self, p: ArrayLike) -> FloatArray:
        """Elliptic distances r_j of points p (K, 2) to every singular point: shape (K, J)."""
        pts = np.atleast_2d(np.asarray(p, dtype=np.float64))
        dphi = wrap_angle(pts[:, None, 0] - self.points[None, :, 0]) / self.a
        dtheta = (pts[:, None, 1] - self.points[None, :, 1]) / self.b
        return np.asarray(np.hypot(dphi, dtheta), dtype=np.float64)

    def potential(self, p: ArrayLike) -> FloatArray:
        """Sum of the zone potentials at points p (K, 2): shape (K,)."""
        r = np.maximum(self.distances(p), MIN_DISTANCE)
        excess = np.maximum(1.0 / r - 1.0 / self.r_0, 0.0)
        return np.asarray(self.eta * np.sum(excess**2, axis=1), dtype=np.float64)

    # ------------------------------------------------------------------ hot path
    def zone_coefficients(self, z: FloatArray) -> FloatArray:
        """max(0, 1/r - 1/r_0)/r^3 against every image, (K, 3J), for scaled points z (K, 2)
        whose scaled phi is wrapped to [-pi/a, pi/a]."""
        q = z @ self.s_images_m2t
        q += self.s_images_sq
        q += np.einsum("kc,kc->k", z, z)[:, None]
        inv = 1.0 / np.sqrt(np.maximum(q, MIN_DISTANCE**2))
        coef = inv - 1.0 / self.r_0
        np.maximum(coef, 0.0, out=coef)
        inv3 = inv * inv
        inv3 *= inv
        coef *= inv3
        return coef

    def scaled_repulsion(self, z: FloatArray) -> FloatArray:
        """-grad U in scaled coordinates, times (1/a^2, 1/b^2): the repulsive part of the scaled
        force F*(1/a, 1/b) at scaled, wrapped points z (K, 2): shape (K, 2)."""
        sums = self.zone_coefficients(z) @ self.s_images_one
        rep = z * sums[:, 2:]
        rep -= sums[:, :2]
        rep *= self.s_force_scale
        return rep

    def terms(self, p: FloatArray, p_cmd: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(dp, grad U) at points p (K, 2): dp = wrap(p_cmd - p) and the zone gradient, both
        (K, 2) (float64 in, not validated)."""
        z = p * self.s_inv_ab
        z[:, 0] = wrap_angle(p[:, 0]) * (1.0 / self.a)
        grad = -self.scaled_repulsion(z) * self.s_ab
        dp = p_cmd - p
        dp[:, 0] = wrap_angle(dp[:, 0])
        return dp, grad

    def gradient(self, p: FloatArray) -> FloatArray:
        """grad sum_j U_j at points p (K, 2): shape (K, 2)."""
        return self.terms(np.asarray(p, dtype=np.float64), np.zeros(2))[1]

    def force(self, p: FloatArray, p_cmd: FloatArray, k_p: float) -> FloatArray:
        """F(p) = k_p*wrap(p_cmd - p) - grad U(p) at points p (K, 2): shape (K, 2)."""
        dp, grad = self.terms(p, p_cmd)
        return k_p * dp - grad


def clipped_equilibrium_velocity(force: FloatArray, k_v: float, v_max: float) -> FloatArray:
    """v_bar = min(1, v_max/|F/k_v|) * F/k_v, row-wise for forces (K, 2) (rad/s)."""
    norm = np.sqrt(np.einsum("kc,kc->k", force, force))
    scale = v_max / np.maximum(norm, v_max * k_v)
    return force * scale[:, None]
