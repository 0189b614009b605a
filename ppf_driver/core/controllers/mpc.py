"""MPC: gradient descent on the PMP costates of a cost with a velocity penalty.

See docs/controllers.md.

    L[k] = 1/2 k_p|dp[k]|^2 + 1/2 k_v|v[k]|^2 + 1/2 r|u[k]|^2 + sum_j U_j(p[k])
           + 1/2 k_v_star max(0, |v[k]| - v_max)^2                      (k = 0..N-1)
    Phi  = 1/2 k_p|dp[N]|^2 + 1/2 k_v|v[N]|^2

dp = wrap(p_cmd - p). The gradient dJ/du is the discrete adjoint of the Euler model: both
costate recurrences are reversed cumulative sums (no Python loop over the horizon).
"""

from __future__ import annotations

import math

import numpy as np

from ppf_driver.core.controllers.descent import mpc_preconditioner
from ppf_driver.core.controllers.horizon import (
    HorizonController,
    IcmStep,
    forward_pass,
    reversed_cumsum,
)
from ppf_driver.core.controllers.params import ControllerKind, ControllerParams
from ppf_driver.core.controllers.zones import ZoneField
from ppf_driver.core.validation import FloatArray


def _speed_excess(v: FloatArray, v_max: float) -> tuple[FloatArray, FloatArray]:
    speed = np.sqrt(np.einsum("kc,kc->k", v, v))
    return speed, np.maximum(speed - v_max, 0.0)


def mpc_cost(
    zones: ZoneField,
    params: ControllerParams,
    p0: FloatArray,
    v0: FloatArray,
    u: FloatArray,
    p_cmd: FloatArray,
    *,
    r: float | None = None,
) -> float:
    """J(u) = sum_{k<N} L[k] + Phi for inputs u (N, 2) from (p0, v0); r defaults to mpc_r."""
    prm = params
    weight = prm.mpc_r if r is None else r
    p, v = forward_pass(p0, v0, u, prm.h, prm.m)
    dp, _ = zones.terms(p, p_cmd)
    _, excess = _speed_excess(v, prm.v_max)
    stage = (
        0.5 * prm.k_p * np.sum(dp[:-1] ** 2)
        + 0.5 * prm.k_v * np.sum(v[:-1] ** 2)
        + 0.5 * weight * np.sum(u**2)
        + np.sum(zones.potential(p[:-1]))
        + 0.5 * prm.k_v_star * np.sum(excess[:-1] ** 2)
    )
    terminal = 0.5 * prm.k_p * np.sum(dp[-1] ** 2) + 0.5 * prm.k_v * np.sum(v[-1] ** 2)
    return float(stage + terminal)


def mpc_gradient(
    zones: ZoneField,
    params: ControllerParams,
    p: FloatArray,
    v: FloatArray,
    u: FloatArray,
    p_cmd: FloatArray,
    *,
    r: float | None = None,
) -> FloatArray:
    """dJ/du (N, 2) by the costates, from the forward pass p, v (N+1, 2) and u (N, 2).

    lam_p[N] = dPhi/dp[N], lam_v[N] = dPhi/dv[N];
    lam_p[k] = dL/dp[k] + lam_p[k+1];  lam_v[k] = dL/dv[k] + h*lam_p[k+1] + lam_v[k+1];
    g[k] = r*u[k] + (h/m)*lam_v[k+1].
    """
    prm = params
    weight = prm.mpc_r if r is None else r
    h = prm.h
    dp, grad_u = zones.terms(p, p_cmd)
    src_p = -prm.k_p * dp
    src_p[:-1] += grad_u[:-1]
    lam_p = reversed_cumsum(src_p)
    speed, excess = _speed_excess(v, prm.v_max)
    src_v = prm.k_v * v
    over = prm.k_v_star * excess / np.maximum(speed, 1e-12)
    src_v[:-1] += over[:-1, None] * v[:-1] + h * lam_p[1:]
    lam_v = reversed_cumsum(src_v)
    return weight * u + (h / prm.m) * lam_v[1:]


#: Armijo constant and the most halvings of the line search per iteration.
ARMIJO = 1e-4
MAX_HALVINGS = 12


class MpcController(HorizonController):
    """Classical predictive control: Gauss-Newton-preconditioned descent of the MPC cost with
    a backtracking (Armijo) line search on the true cost, so every iteration lowers J."""

    kind = ControllerKind.MPC

    @property
    def alpha(self) -> float:
        return self.params.mpc_alpha

    def preconditioner(self) -> FloatArray:
        prm = self.params
        return mpc_preconditioner(prm.horizon, prm.k_p, prm.k_v, prm.mpc_r, self._pu, self._vu)

    def gradient(
        self, p: FloatArray, v: FloatArray, u: FloatArray, p_cmd: FloatArray
    ) -> FloatArray:
        return mpc_gradient(self.zones, self.params, p, v, u, p_cmd)

    def step(self, p: FloatArray, v: FloatArray, p_cmd: FloatArray) -> IcmStep:
        prm, zones = self.params, self.zones
        u = self._u.copy()
        cost = mpc_cost(zones, prm, p, v, u, p_cmd)
        for _ in range(int(prm.iterations)):
            pp, vv = forward_pass(p, v, u, prm.h, prm.m)
            g = mpc_gradient(zones, prm, pp, vv, u, p_cmd)
            d = self._precond @ g
            slope = float(np.sum(g * d))
            if not (math.isfinite(slope) and slope > 0.0):
                break
            t = self.alpha
            for _ in range(MAX_HALVINGS):
                trial = u - t * d
                new = mpc_cost(zones, prm, p, v, trial, p_cmd)
                if new <= cost - ARMIJO * t * slope:
                    u, cost = trial, new
                    break
                t *= 0.5
            else:
                break  # no decrease along d: converged as far as floats tell
        pp, vv = forward_pass(p, v, u, prm.h, prm.m)
        return self.finish(p, v, p_cmd, u, pp[1:], vv[1:])
