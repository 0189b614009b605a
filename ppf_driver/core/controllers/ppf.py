"""PPF: predictive potential fields with costate enforcement (paper eqs. 37-43).

See docs/controllers.md.

The position costates get no source; each velocity costate servoes the predicted velocity
towards the clipped equilibrium velocity of the predicted position:

    v_bar[k] = min(1, v_max/|F(p[k])/k_v|)*F(p[k])/k_v
    lam_v[k] = k_v*(v[k] - v_bar[k]) + lam_v[k+1],  lam_v[N] = k_v*(v[N] - v_bar[N])
    g[k]     = r*u[k] + (h/m)*lam_v[k+1]

`ppf_direction` is the readable form; `PpfController.step` is the same computation fused for
speed (scaled coordinates, one matrix product per forward pass, no loop over the horizon).
"""

from __future__ import annotations

import numpy as np

from ppf_driver.core.controllers.descent import (
    TRUST_HALVINGS,
    TRUST_SPEED_FACTOR,
    peak_speed,
    ppf_preconditioner,
)
from ppf_driver.core.controllers.horizon import (
    HorizonController,
    IcmStep,
    prediction_matrix,
    reversed_cumsum,
)
from ppf_driver.core.controllers.params import ControllerKind, ControllerParams
from ppf_driver.core.controllers.zones import ZoneField, clipped_equilibrium_velocity
from ppf_driver.core.validation import FloatArray


def ppf_direction(
    zones: ZoneField,
    params: ControllerParams,
    p: FloatArray,
    v: FloatArray,
    u: FloatArray,
    p_cmd: FloatArray,
) -> FloatArray:
    """The PPF descent direction (N, 2) from the forward pass p, v (N+1, 2) and u (N, 2)."""
    prm = params
    v_bar = clipped_equilibrium_velocity(zones.force(p, p_cmd, prm.k_p), prm.k_v, prm.v_max)
    lam_v = reversed_cumsum(prm.k_v * (v - v_bar))
    return prm.r * u + (prm.h / prm.m) * lam_v[1:]


def _tracking_matrix(n: int, h: float, m: float, k_p: float) -> FloatArray:
    """(2(N+1), N+3): [z; k_p*(zc - z)] = B @ [u; z0; w0; zc]: the forward pass and the
    attraction in one product."""
    a = prediction_matrix(n, h, m)
    b = np.zeros((2 * (n + 1), n + 3))
    b[: n + 1, : n + 2] = a[: n + 1]
    b[n + 1 :, : n + 2] = -k_p * a[: n + 1]
    b[n + 1 :, n + 2] = k_p
    return b


class PpfController(HorizonController):
    """The paper's method: the preconditioned descent of `HorizonController` with the
    enforced costates."""

    kind = ControllerKind.PPF

    def __init__(self, zones: ZoneField, params: ControllerParams) -> None:
        super().__init__(zones, params)
        n, h, m = params.horizon, params.h, params.m
        self._tracking = _tracking_matrix(n, h, m, params.k_p)
        # g = r*u + (h/m)*S @ (k_v*v - k_v*v_bar) = G1 @ x - G2 @ (k_v*v_bar), x = [u; z0; w0; zc]
        k = np.arange(n)[:, None]
        j = np.arange(n + 1)[None, :]
        g2 = (h / m) * (j >= k + 1).astype(np.float64)
        v_rows = np.zeros((n + 1, n + 3))
        v_rows[:, : n + 2] = self._model[n + 1 :]
        g1 = params.k_v * (g2 @ v_rows)
        g1[:, :n] += params.r * np.eye(n)
        self._g1, self._g2 = g1, g2
        # the step alpha*P^-1 @ g as two products: P1 @ x - P2 @ (k_v*v_bar)
        self._p1 = self.alpha * self._precond @ g1
        self._p2 = self.alpha * self._precond @ g2
        self._v_rows = v_rows[1:]
        self._v_all = v_rows
        period = np.full(2 * (n + 1), zones.s_period)
        period[n + 1 :] *= params.k_p  # the attraction rows carry k_p
        self._period = period
        self._inv_period = 1.0 / period

    def preconditioner(self) -> FloatArray:
        prm = self.params
        return ppf_preconditioner(
            prm.horizon, prm.h, prm.m, prm.k_p, prm.k_v, prm.r, self._pu, self._vu
        )

    def gradient(
        self, p: FloatArray, v: FloatArray, u: FloatArray, p_cmd: FloatArray
    ) -> FloatArray:
        return ppf_direction(self.zones, self.params, p, v, u, p_cmd)

    def step(self, p: FloatArray, v: FloatArray, p_cmd: FloatArray) -> IcmStep:
        """The fused form of `HorizonController.step` with `ppf_direction` (same result).

        Scaled coordinates z = p*(1/a, 1/b) (the zones are circles there); per iteration one
        product gives the prediction and the attraction, one the zone coefficients, two
        the preconditioned step, one the trust check: about 35 array operations, none over k.
        """
        prm, zones = self.params, self.zones
        n = prm.horizon
        n1 = n + 1
        inv_ab = zones.s_inv_ab
        limit = prm.v_max * prm.k_v
        x = np.empty((n + 3, 2))
        np.multiply(self._u, inv_ab, out=x[:n])
        x[n] = p * inv_ab
        x[n + 1] = v * inv_ab
        x[n + 2] = p_cmd * inv_ab
        u = x[:n]
        trust = TRUST_SPEED_FACTOR * prm.v_max
        ab2 = zones.s_ab2
        v_all = self._v_all
        for _ in range(int(prm.iterations)):  # iterations, not the horizon
            before = peak_speed(v_all @ x, ab2)
            out = self._tracking @ x
            # phi of z and of k_p*(zc - z): wrap both at once (wrap_angle's job, in the
            # scaled units of each row; three ufuncs instead of its five)
            phi = out[:, 0]
            phi -= self._period * np.rint(phi * self._inv_period)
            force = zones.scaled_repulsion(out[:n1])
            force += out[n1:]  # F*(1/a, 1/b)
            norm = np.sqrt((force * force) @ zones.s_ab2)  # |F| in rad units
            force *= (limit / np.maximum(norm, limit))[:, None]  # k_v*v_bar, scaled
            step = self._p1 @ x
            step -= self._p2 @ force
            u -= step
            for tries in range(TRUST_HALVINGS + 1):
                top = peak_speed(v_all @ x, ab2)
                if top <= trust or top <= before:
                    break
                if tries == TRUST_HALVINGS:
                    u += step  # no step passes: keep the iterate
                else:
                    step *= 0.5
                    u += step
        z = self._tracking[1:n1] @ x
        w = self._v_rows @ x
        u *= zones.s_ab
        return self.finish(p, v, p_cmd, u, z * zones.s_ab, w * zones.s_ab)
