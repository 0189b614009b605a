"""Straightforward Python-loop versions of the MPC and PPF steps (spec 3.2/3.3, literally).

A loop over the horizon per pass, one point at a time. Not for the control loop: the reference
the vectorised implementation (ppf_driver.core.controllers) is tested against
(tests/unit/test_controllers.py) and benchmarked against (benchmarks/bench_controllers.py),
so it lives in testkit, not in the shipped package.
"""

from __future__ import annotations

import numpy as np

from ppf_driver.core.angles import wrap_angle
from ppf_driver.core.controllers.descent import (
    TRUST_HALVINGS,
    TRUST_SPEED_FACTOR,
    ppf_preconditioner,
)
from ppf_driver.core.controllers.params import ControllerParams
from ppf_driver.core.controllers.zones import ZoneField, clipped_equilibrium_velocity
from ppf_driver.core.validation import FloatArray


def loop_forward_pass(
    p0: FloatArray, v0: FloatArray, u: FloatArray, h: float, m: float
) -> tuple[FloatArray, FloatArray]:
    n = u.shape[0]
    p = np.empty((n + 1, 2))
    v = np.empty((n + 1, 2))
    p[0], v[0] = p0, v0
    for k in range(n):
        p[k + 1] = p[k] + h * v[k]
        v[k + 1] = v[k] + (h / m) * u[k]
    return p, v


def loop_ppf_direction(
    zones: ZoneField,
    params: ControllerParams,
    p: FloatArray,
    v: FloatArray,
    u: FloatArray,
    p_cmd: FloatArray,
) -> FloatArray:
    prm = params
    n = u.shape[0]
    lam_v = np.empty((n + 1, 2))
    nxt = np.zeros(2)
    for k in range(n, -1, -1):
        force = zones.force(p[k : k + 1], p_cmd, prm.k_p)
        v_bar = clipped_equilibrium_velocity(force, prm.k_v, prm.v_max)[0]
        nxt = prm.k_v * (v[k] - v_bar) + nxt
        lam_v[k] = nxt
    g = np.empty((n, 2))
    for k in range(n):
        g[k] = prm.r * u[k] + (prm.h / prm.m) * lam_v[k + 1]
    return g


def loop_mpc_gradient(
    zones: ZoneField,
    params: ControllerParams,
    p: FloatArray,
    v: FloatArray,
    u: FloatArray,
    p_cmd: FloatArray,
) -> FloatArray:
    prm = params
    n = u.shape[0]
    h = prm.h
    lam_p = np.empty((n + 1, 2))
    lam_v = np.empty((n + 1, 2))
    dp_n = p_cmd - p[n]
    dp_n[0] = wrap_angle(dp_n[0])
    lam_p[n] = -prm.k_p * dp_n
    lam_v[n] = prm.k_v * v[n]
    for k in range(n - 1, -1, -1):
        dp = p_cmd - p[k]
        dp[0] = wrap_angle(dp[0])
        grad_u = zones.gradient(p[k : k + 1])[0]
        lam_p[k] = -prm.k_p * dp + grad_u + lam_p[k + 1]
        speed = float(np.hypot(v[k, 0], v[k, 1]))
        over = prm.k_v_star * max(speed - prm.v_max, 0.0) / max(speed, 1e-12)
        dl_dv = prm.k_v * v[k] + over * v[k]
        lam_v[k] = dl_dv + h * lam_p[k + 1] + lam_v[k + 1]
    g = np.empty((n, 2))
    for k in range(n):
        g[k] = prm.mpc_r * u[k] + (h / prm.m) * lam_v[k + 1]
    return g


class LoopPpfController:
    """PPF step with loops over the horizon (same warm start, preconditioned step and
    receding horizon; no stall/divergence monitor)."""

    def __init__(self, zones: ZoneField, params: ControllerParams) -> None:
        self.zones = zones
        self.params = params
        self._u = np.zeros((params.horizon, 2))
        n = params.horizon
        pu = np.empty((n, n))
        vu = np.empty((n, n))
        for i in range(n):  # the response of p[1..N], v[1..N] to a unit u[i]
            unit = np.zeros((n, 2))
            unit[i, 0] = 1.0
            pp, vv = loop_forward_pass(np.zeros(2), np.zeros(2), unit, params.h, params.m)
            pu[:, i], vu[:, i] = pp[1:, 0], vv[1:, 0]
        self._precond = ppf_preconditioner(
            n, params.h, params.m, params.k_p, params.k_v, params.r, pu, vu
        )

    def step(
        self, p: FloatArray, v: FloatArray, p_cmd: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        prm = self.params
        u = self._u.copy()
        for _ in range(int(prm.iterations)):
            pp, vv = loop_forward_pass(p, v, u, prm.h, prm.m)
            g = loop_ppf_direction(self.zones, prm, pp, vv, u, p_cmd)
            pre = self._precond
            width = prm.alpha
            d = np.zeros_like(g)
            for k in range(u.shape[0]):
                for j in range(u.shape[0]):
                    d[k] += pre[k, j] * g[j]
            before = max(float(np.hypot(*vv[k])) for k in range(vv.shape[0]))
            trial = u.copy()
            for k in range(u.shape[0]):
                trial[k] = u[k] - width * d[k]
            for tries in range(TRUST_HALVINGS + 1):
                _, vt = loop_forward_pass(p, v, trial, prm.h, prm.m)
                top = max(float(np.hypot(*vt[k])) for k in range(vt.shape[0]))
                if top <= TRUST_SPEED_FACTOR * prm.v_max or top <= before:
                    break
                width = 0.0 if tries == TRUST_HALVINGS else 0.5 * width
                for k in range(u.shape[0]):
                    trial[k] = u[k] - width * d[k]
            u = trial
        pp, _ = loop_forward_pass(p, v, u, prm.h, prm.m)
        shifted = np.empty_like(u)
        for k in range(u.shape[0] - 1):
            shifted[k] = u[k + 1]
        shifted[-1] = u[-1]
        self._u = shifted
        return u[0].copy(), pp[1:]
