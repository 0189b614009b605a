"""Compiled twins (numba) of the control core's hot recurrences: the only core module that
imports numba (tests/unit/test_core_isolation.py), loaded only when a compiled backend is
chosen (`ppf_driver.core.backend`).

Each kernel mirrors one numpy function, step for step and in the same order of operations,
so that they agree to rounding (tests/unit/test_compiled_agreement.py: 1e-10 on random
states). A change to the numpy math must be made here too; the agreement test fails until
it is. The constant matrices (prediction, preconditioner, zone images) are not rebuilt here:
they are read from the numpy objects, so a change to how they are built reaches both paths.

    kernel                   mirrors (numpy)
    ppf_iterate              PpfController.step (ppf.py), up to `HorizonController.finish`
    ppf_finish_terms         the magnitudes of HorizonController.finish (horizon.py):
                             DescentMonitor.diverged, ZoneField.force +
                             clipped_equilibrium_velocity at p, the wrapped distance
    unit_rolling_speeds_k    limits.unit_rolling_speeds (one point)
    rho_rate_limit_k         limits.rho_rate_limit
    steer_rate_jacobian_k    kinematics.steer_rate_jacobian (one point)
    mid_step_jacobian_k      limits.mid_step_jacobian
    limit_velocity_k         limits.icm_velocity_bounds (with rolling_gradient, the
                             feedback_change and steer_rate_prev rows),
                             limits.curvature_speed_cap, the speed cap of
                             BaseController.step_icm, limits.project_velocity with
                             keep_direction=False (project_onto_bounds, _feasible)
    wheel_targets_k          kinematics.wheel_states_from_twist (axis_velocities)
    servo_feedback_change_k  wheel_modules.servo_feedback_change (_feedback_change)
    wheels_k                 wheel_modules.steer_servo_step (with feed-forward),
                             lateral_slip, rolling_for_headings
    icm_disagreement_k       slip.icm_disagreement (one pair)
    icm_rows_k, icm_fit_k    slip.icm_fit of one set of angles, before and after numpy's SVD
    wrap_column_k            angles.wrap_angle of the plan's phi column
    desaturation_k           wheel_modules.desaturation_scale
    drive_rates_k            wheel_modules.drive_rates_from_rolling
    slip_residual_k          the RMS residual of slip.slip_fit (one set of wheel states)
    demand_k                 the eq. 4 demand of BaseController.step_icm

`CompiledPpfController` is `PpfController` with `ppf_iterate`/`ppf_finish_terms` as its
step; `CompiledLimits` and `CompiledWheels` hold the undercarriage constants for
`BaseController`. `warm_up` compiles (or loads from numba's cache) every kernel and returns
the seconds it took.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numba
import numpy as np

from ppf_driver.core.controllers.descent import (
    DIVERGENCE_SPEED_FACTOR,
    TRUST_HALVINGS,
    TRUST_SPEED_FACTOR,
    DescentState,
)
from ppf_driver.core.controllers.horizon import IcmStep
from ppf_driver.core.controllers.limits import (
    CURVATURE_SHARE,
    SOFT_RELAXATION,
    MotionLimits,
)
from ppf_driver.core.controllers.params import ControllerParams
from ppf_driver.core.controllers.ppf import PpfController
from ppf_driver.core.controllers.zones import MIN_DISTANCE, ZoneField
from ppf_driver.core.kinematics import AXIS_AT_REST_SPEED
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.core.validation import FloatArray

_PI = math.pi
_TWO_PI = 2.0 * math.pi
_MIN_D2 = MIN_DISTANCE**2


def _jit(fn: Callable[..., Any]) -> Any:
    """njit with numba's on-disk cache where a cache directory is writable, else without."""
    try:
        return numba.njit(cache=True)(fn)
    except RuntimeError:  # no cache locator (read-only install, no writable home)
        return numba.njit(fn)


@_jit
def _wrap(a: float) -> float:
    """angles.wrap_angle of one float."""
    w = (a + _PI) % _TWO_PI - _PI
    if w <= -_PI:
        w += _TWO_PI
    return w


@_jit
def _matmul(a: FloatArray, x: FloatArray, out: FloatArray, row0: int) -> None:
    """out[r] = a[row0 + r] @ x for a (R, C), x (C, 2)."""
    for r in range(out.shape[0]):
        s0 = 0.0
        s1 = 0.0
        for c in range(x.shape[0]):
            w = a[row0 + r, c]
            s0 += w * x[c, 0]
            s1 += w * x[c, 1]
        out[r, 0] = s0
        out[r, 1] = s1


@_jit
def _peak(v_all: FloatArray, x: FloatArray, ab2: FloatArray) -> float:
    """descent.peak_speed(v_all @ x, ab2)."""
    top = 0.0
    for r in range(v_all.shape[0]):
        s0 = 0.0
        s1 = 0.0
        for c in range(x.shape[0]):
            w = v_all[r, c]
            s0 += w * x[c, 0]
            s1 += w * x[c, 1]
        sq = s0 * s0 * ab2[0] + s1 * s1 * ab2[1]
        if sq > top:
            top = sq
    return math.sqrt(top)


@_jit
def _repulsion(
    z0: float,
    z1: float,
    images_m2t: FloatArray,
    images_sq: FloatArray,
    images_one: FloatArray,
    force_scale: FloatArray,
    inv_r0: float,
) -> tuple[float, float]:
    """ZoneField.scaled_repulsion (zone_coefficients) of one scaled, wrapped point."""
    zz = z0 * z0 + z1 * z1
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    for j in range(images_sq.shape[0]):
        q = z0 * images_m2t[0, j] + z1 * images_m2t[1, j]
        q += images_sq[j]
        q += zz
        inv = 1.0 / math.sqrt(max(q, _MIN_D2))
        coef = max(inv - inv_r0, 0.0)
        coef *= inv * inv * inv
        s0 += coef * images_one[j, 0]
        s1 += coef * images_one[j, 1]
        s2 += coef * images_one[j, 2]
    return (z0 * s2 - s0) * force_scale[0], (z1 * s2 - s1) * force_scale[1]


@_jit
def ppf_iterate(
    u0: FloatArray,
    p: FloatArray,
    v: FloatArray,
    p_cmd: FloatArray,
    tracking: FloatArray,
    p1: FloatArray,
    p2: FloatArray,
    v_all: FloatArray,
    period: FloatArray,
    inv_period: FloatArray,
    images_m2t: FloatArray,
    images_sq: FloatArray,
    images_one: FloatArray,
    force_scale: FloatArray,
    inv_ab: FloatArray,
    ab: FloatArray,
    ab2: FloatArray,
    inv_r0: float,
    limit: float,
    trust: float,
    iterations: int,
    halvings: int,
    out_u: FloatArray,
    out_z: FloatArray,
    out_w: FloatArray,
) -> None:
    """The loop of PpfController.step: the final iterate u, plan z = p[1..N], w = v[1..N]
    (all (N, 2), unscaled) into out_u, out_z, out_w."""
    n = u0.shape[0]
    n1 = n + 1
    x = np.empty((n + 3, 2))
    for k in range(n):
        x[k, 0] = u0[k, 0] * inv_ab[0]
        x[k, 1] = u0[k, 1] * inv_ab[1]
    for c in range(2):
        x[n, c] = p[c] * inv_ab[c]
        x[n + 1, c] = v[c] * inv_ab[c]
        x[n + 2, c] = p_cmd[c] * inv_ab[c]
    out = np.empty((2 * n1, 2))
    force = np.empty((n1, 2))
    step = np.empty((n, 2))
    tmp = np.empty((n, 2))
    for _ in range(iterations):
        before = _peak(v_all, x, ab2)
        _matmul(tracking, x, out, 0)
        for r in range(2 * n1):
            out[r, 0] -= period[r] * np.rint(out[r, 0] * inv_period[r])
        for k in range(n1):
            r0, r1 = _repulsion(
                out[k, 0], out[k, 1], images_m2t, images_sq, images_one, force_scale, inv_r0
            )
            f0 = r0 + out[n1 + k, 0]
            f1 = r1 + out[n1 + k, 1]
            norm = math.sqrt(f0 * f0 * ab2[0] + f1 * f1 * ab2[1])
            sc = limit / max(norm, limit)
            force[k, 0] = f0 * sc
            force[k, 1] = f1 * sc
        _matmul(p1, x, step, 0)
        _matmul(p2, force, tmp, 0)
        for k in range(n):
            step[k, 0] -= tmp[k, 0]
            step[k, 1] -= tmp[k, 1]
            x[k, 0] -= step[k, 0]
            x[k, 1] -= step[k, 1]
        for tries in range(halvings + 1):
            top = _peak(v_all, x, ab2)
            if top <= trust or top <= before:
                break
            if tries == halvings:
                for k in range(n):
                    x[k, 0] += step[k, 0]
                    x[k, 1] += step[k, 1]
            else:
                for k in range(n):
                    step[k, 0] *= 0.5
                    step[k, 1] *= 0.5
                    x[k, 0] += step[k, 0]
                    x[k, 1] += step[k, 1]
    _matmul(tracking, x, out_z, 1)
    _matmul(v_all, x, out_w, 1)
    for k in range(n):
        for c in range(2):
            out_u[k, c] = x[k, c] * ab[c]
            out_z[k, c] *= ab[c]
            out_w[k, c] *= ab[c]


@_jit
def ppf_finish_terms(
    p: FloatArray,
    v: FloatArray,
    p_cmd: FloatArray,
    u: FloatArray,
    v_pred: FloatArray,
    images_m2t: FloatArray,
    images_sq: FloatArray,
    images_one: FloatArray,
    force_scale: FloatArray,
    inv_ab: FloatArray,
    ab: FloatArray,
    inv_r0: float,
    k_p: float,
    k_v: float,
    v_max: float,
    h_over_m: float,
    out: FloatArray,
) -> None:
    """out = (diverged, speed, speed_next, field_speed, distance, v_bar0, v_bar1) of
    HorizonController.finish for the final iterate u and its velocities v_pred."""
    finite = math.isfinite(u[0, 0]) and math.isfinite(u[0, 1])
    top = 0.0
    for k in range(v_pred.shape[0]):
        a = v_pred[k, 0]
        b = v_pred[k, 1]
        if not (math.isfinite(a) and math.isfinite(b)):
            finite = False
        sq = a * a + b * b
        if sq > top:
            top = sq
    limit = DIVERGENCE_SPEED_FACTOR * v_max
    diverged = (not finite) or top > limit * limit
    # ZoneField.force at p (terms: scaled, wrapped point) and the clipped equilibrium
    z0 = _wrap(p[0]) * inv_ab[0]
    z1 = p[1] * inv_ab[1]
    r0, r1 = _repulsion(z0, z1, images_m2t, images_sq, images_one, force_scale, inv_r0)
    g0 = -r0 * ab[0]
    g1 = -r1 * ab[1]
    f0 = k_p * _wrap(p_cmd[0] - p[0]) - g0
    f1 = k_p * (p_cmd[1] - p[1]) - g1
    norm = math.sqrt(f0 * f0 + f1 * f1)
    sc = v_max / max(norm, v_max * k_v)
    vb0 = f0 * sc
    vb1 = f1 * sc
    e0 = _wrap(p_cmd[0] - p[0])
    e1 = p_cmd[1] - p[1]
    if diverged:
        n0 = v[0]
        n1 = v[1]
    else:
        n0 = v[0] + h_over_m * u[0, 0]
        n1 = v[1] + h_over_m * u[0, 1]
    out[0] = 1.0 if diverged else 0.0
    out[1] = math.hypot(v[0], v[1])
    out[2] = math.hypot(n0, n1)
    out[3] = math.hypot(vb0, vb1)
    out[4] = math.hypot(e0, e1)
    out[5] = vb0
    out[6] = vb1


class CompiledPpfController(PpfController):
    """PpfController whose step runs the compiled kernels (the same result to rounding)."""

    def __init__(self, zones: ZoneField, params: ControllerParams) -> None:
        super().__init__(zones, params)
        n = params.horizon
        self._out_u = np.empty((n, 2))
        self._out_z = np.empty((n, 2))
        self._out_w = np.empty((n, 2))
        self._terms = np.empty(7)
        self._inv_r0 = 1.0 / zones.r_0

    def step(self, p: FloatArray, v: FloatArray, p_cmd: FloatArray) -> IcmStep:
        prm, zones = self.params, self.zones
        ppf_iterate(
            self._u,
            p,
            v,
            p_cmd,
            self._tracking,
            self._p1,
            self._p2,
            self._v_all,
            self._period,
            self._inv_period,
            zones.s_images_m2t,
            zones.s_images_sq,
            zones.s_images_one,
            zones.s_force_scale,
            zones.s_inv_ab,
            zones.s_ab,
            zones.s_ab2,
            self._inv_r0,
            prm.v_max * prm.k_v,
            TRUST_SPEED_FACTOR * prm.v_max,
            int(prm.iterations),
            TRUST_HALVINGS,
            self._out_u,
            self._out_z,
            self._out_w,
        )
        return self.finish(p, v, p_cmd, self._out_u, self._out_z.copy(), self._out_w)

    def finish(
        self,
        p: FloatArray,
        v: FloatArray,
        p_cmd: FloatArray,
        u: FloatArray,
        predicted: FloatArray,
        v_pred: FloatArray,
    ) -> IcmStep:
        """HorizonController.finish with its magnitudes from `ppf_finish_terms`."""
        prm, zones = self.params, self.zones
        t = self._terms
        ppf_finish_terms(
            p,
            v,
            p_cmd,
            u,
            v_pred,
            zones.s_images_m2t,
            zones.s_images_sq,
            zones.s_images_one,
            zones.s_force_scale,
            zones.s_inv_ab,
            zones.s_ab,
            self._inv_r0,
            prm.k_p,
            prm.k_v,
            prm.v_max,
            prm.h / prm.m,
            t,
        )
        state = self.monitor.judge(
            diverged=bool(t[0]),
            speed=float(t[1]),
            speed_next=float(t[2]),
            field_speed=float(t[3]),
            distance=float(t[4]),
        )
        if state is DescentState.OK:
            self._u[:-1] = u[1:]
            self._u[-1] = u[-1]
            return IcmStep(force=u[0].copy(), predicted=predicted, state=state)
        self._u = np.zeros_like(self._u)
        f0 = prm.k_v * (float(t[5]) - float(v[0]))
        f1 = prm.k_v * (float(t[6]) - float(v[1]))
        force = np.array([f0, f1]) if math.isfinite(f0) and math.isfinite(f1) else np.zeros(2)
        plan = np.repeat(p[None, :], u.shape[0], axis=0)
        return IcmStep(force=force, predicted=plan, state=state)


# ----------------------------------------------------------------------------- limits
@_jit
def unit_rolling_speeds_k(
    axes: FloatArray, d_max: float, offset: float, phi: float, theta: float, out: FloatArray
) -> None:
    """limits.unit_rolling_speeds at one (phi, theta) into out (M,)."""
    ct = math.cos(theta)
    vx = ct * math.cos(phi)
    vy = ct * math.sin(phi)
    wz = math.sin(theta) / d_max
    for i in range(axes.shape[0]):
        ax = vx - wz * axes[i, 1]
        ay = vy + wz * axes[i, 0]
        out[i] = math.hypot(ax, ay) + wz * offset


@_jit
def rho_rate_limit_k(
    axes: FloatArray,
    d_max: float,
    offset: float,
    radius: float,
    drive_accel: float,
    phi: float,
    theta: float,
) -> float:
    """limits.rho_rate_limit."""
    w = np.empty(axes.shape[0])
    unit_rolling_speeds_k(axes, d_max, offset, phi, theta, w)
    peak = 0.0
    for i in range(w.shape[0]):
        peak = max(peak, abs(w[i]))
    peak /= radius
    return drive_accel / max(peak, 1e-9)


@_jit
def steer_rate_jacobian_k(axes: FloatArray, d_max: float, phi: float, theta: float) -> FloatArray:
    """kinematics.steer_rate_jacobian at one (phi, theta): (M, 2), inf rows on an axis."""
    m = axes.shape[0]
    k = 1.0 / d_max
    cth = math.cos(theta)
    sth = math.sin(theta)
    cph = math.cos(phi)
    sph = math.sin(phi)
    out = np.empty((m, 2))
    for i in range(m):
        xi = axes[i, 0]
        yi = axes[i, 1]
        big_x = cth * cph - sth * k * yi
        big_y = cth * sph + sth * k * xi
        dx_dphi = -cth * sph
        dy_dphi = cth * cph
        dx_dth = -sth * cph - cth * k * yi
        dy_dth = -sth * sph + cth * k * xi
        norm2 = big_x * big_x + big_y * big_y
        if norm2 > 0.0:
            out[i, 0] = (big_x * dy_dphi - big_y * dx_dphi) / norm2
            out[i, 1] = (big_x * dy_dth - big_y * dx_dth) / norm2
        else:
            out[i, 0] = np.inf
            out[i, 1] = np.inf
    return out


@_jit
def mid_step_jacobian_k(
    axes: FloatArray, d_max: float, phi: float, theta: float, v0: float, v1: float, dt: float
) -> FloatArray:
    """limits.mid_step_jacobian: eq. 4 at p + dt/2*v, theta clamped to +-pi/2."""
    half = 0.5 * dt
    mid_phi = phi + half * v0
    mid_theta = min(max(theta + half * v1, -_PI / 2), _PI / 2)
    return steer_rate_jacobian_k(axes, d_max, mid_phi, mid_theta)


@_jit
def _feasible(a: FloatArray, lo: FloatArray, hi: FloatArray, v0: float, v1: float) -> bool:
    """limits._feasible of one candidate."""
    for r in range(a.shape[0]):
        av = v0 * a[r, 0] + v1 * a[r, 1]
        scale = 1e-9 * (1.0 + abs(lo[r]) + abs(hi[r]))
        if not (av >= lo[r] - scale and av <= hi[r] + scale):
            return False
    return True


@_jit
def _project_onto_bounds(
    rows: FloatArray, low: FloatArray, high: FloatArray, t0: float, t1: float, out: FloatArray
) -> bool:
    """limits.project_onto_bounds into out (2,); False where no point satisfies them."""
    r = rows.shape[0]
    if r == 0 or _feasible(rows, low, high, t0, t1):
        out[0] = t0
        out[1] = t1
        return True
    keep = 0
    for i in range(r):
        if rows[i, 0] * rows[i, 0] + rows[i, 1] * rows[i, 1] > 1e-24:
            keep += 1
    lines = np.empty((2 * keep, 2))
    c = np.empty(2 * keep)
    n2 = np.empty(2 * keep)
    q = 0
    for i in range(r):
        nn = rows[i, 0] * rows[i, 0] + rows[i, 1] * rows[i, 1]
        if nn > 1e-24:
            lines[q, 0] = rows[i, 0]
            lines[q, 1] = rows[i, 1]
            lines[keep + q, 0] = rows[i, 0]
            lines[keep + q, 1] = rows[i, 1]
            c[q] = low[i]
            c[keep + q] = high[i]
            n2[q] = nn
            n2[keep + q] = nn
            q += 1
    n_lines = 2 * keep
    best = np.inf
    found = False
    # projections on each line, then the corners (i < k, row-major), as in the numpy order
    for i in range(n_lines):
        f = (lines[i, 0] * t0 + lines[i, 1] * t1 - c[i]) / n2[i]
        x0 = t0 - lines[i, 0] * f
        x1 = t1 - lines[i, 1] * f
        if _feasible(rows, low, high, x0, x1):
            d = (x0 - t0) ** 2 + (x1 - t1) ** 2
            if d < best:
                best = d
                out[0] = x0
                out[1] = x1
                found = True
    for i in range(n_lines):
        for k in range(i + 1, n_lines):
            det = lines[i, 0] * lines[k, 1] - lines[i, 1] * lines[k, 0]
            if not abs(det) > 1e-12 * math.sqrt(n2[i] * n2[k]):
                continue
            x0 = (c[i] * lines[k, 1] - c[k] * lines[i, 1]) / det
            x1 = (lines[i, 0] * c[k] - lines[k, 0] * c[i]) / det
            if _feasible(rows, low, high, x0, x1):
                d = (x0 - t0) ** 2 + (x1 - t1) ** 2
                if d < best:
                    best = d
                    out[0] = x0
                    out[1] = x1
                    found = True
    return found


@_jit
def limit_velocity_k(
    axes: FloatArray,
    d_max: float,
    offset: float,
    radius: float,
    steer_rate: float,
    steer_accel: float,
    drive_accel: float,
    relaxation: FloatArray,
    phi: float,
    theta: float,
    jac: FloatArray,
    demand_prev: FloatArray,
    feedback_change: FloatArray,
    steer_rate_prev: FloatArray,
    rho: float,
    rho_rate: float,
    dt: float,
    v0: float,
    v1: float,
    out: FloatArray,
) -> None:
    """The limits block of BaseController.step_icm: out = (v_lim0, v_lim1, relaxation).
    The bounds are icm_velocity_bounds(..., feedback_change=, steer_rate_prev=)."""
    m = axes.shape[0]
    # curvature_speed_cap and the speed cap
    speed = math.hypot(v0, v1)
    cap = np.inf
    if speed != 0.0:
        d0 = v0 / speed
        d1 = v1 / speed
        hh = 1e-4
        ja = steer_rate_jacobian_k(axes, d_max, phi + hh * d0, theta + hh * d1)
        jb = steer_rate_jacobian_k(axes, d_max, phi - hh * d0, theta - hh * d1)
        finite = True
        for i in range(m):
            for c in range(2):
                if not (math.isfinite(ja[i, c]) and math.isfinite(jb[i, c])):
                    finite = False
        if finite:
            q = 0.0
            for i in range(m):
                q = max(q, abs((ja[i, 0] - jb[i, 0]) * d0 + (ja[i, 1] - jb[i, 1]) * d1))
            q /= 2 * hh
            if q > 0.0:
                cap = math.sqrt(CURVATURE_SHARE * steer_accel / q)
    if speed > cap:
        t0 = v0 * (cap / speed)
        t1 = v1 * (cap / speed)
    else:
        t0 = v0
        t1 = v1
    # icm_velocity_bounds
    hard = 0
    for i in range(m):
        if math.isfinite(jac[i, 0]) and math.isfinite(jac[i, 1]):
            hard += 1
    n_rows = 2 * hard + m
    a = np.empty((n_rows, 2))
    lo = np.empty(n_rows)
    hi = np.empty(n_rows)
    da = steer_accel * dt
    q = 0
    for i in range(m):
        if math.isfinite(jac[i, 0]) and math.isfinite(jac[i, 1]):
            a[q, 0] = jac[i, 0]
            a[q, 1] = jac[i, 1]
            a[hard + q, 0] = jac[i, 0]
            a[hard + q, 1] = jac[i, 1]
            fb_change = min(max(feedback_change[i], -da), da)
            fb_rate = min(
                max(steer_rate_prev[i] - demand_prev[i] + fb_change, -steer_rate), steer_rate
            )
            centre = demand_prev[i] - fb_change
            lo[q] = -steer_rate - fb_rate
            hi[q] = steer_rate - fb_rate
            lo[hard + q] = centre - da
            hi[hard + q] = centre + da
            q += 1
    eps = 1e-5
    wp = np.empty(m)
    wm = np.empty(m)
    w = np.empty(m)
    roll_limit = drive_accel * radius
    unit_rolling_speeds_k(axes, d_max, offset, phi, theta, w)
    unit_rolling_speeds_k(axes, d_max, offset, phi + eps, theta + 0.0, wp)
    unit_rolling_speeds_k(axes, d_max, offset, phi - eps, theta + 0.0, wm)
    for i in range(m):
        a[2 * hard + i, 0] = rho * ((wp[i] - wm[i]) / (2 * eps))
    unit_rolling_speeds_k(axes, d_max, offset, phi + 0.0, theta + eps, wp)
    unit_rolling_speeds_k(axes, d_max, offset, phi + 0.0, theta - eps, wm)
    for i in range(m):
        a[2 * hard + i, 1] = rho * ((wp[i] - wm[i]) / (2 * eps))
        lo[2 * hard + i] = -roll_limit - rho_rate * w[i]
        hi[2 * hard + i] = roll_limit - rho_rate * w[i]
    # project_velocity (keep_direction=False)
    lo2 = lo.copy()
    hi2 = hi.copy()
    for factor in relaxation:
        for r in range(hard, n_rows):
            centre = 0.5 * (lo[r] + hi[r])
            half = 0.5 * (hi[r] - lo[r])
            lo2[r] = centre - factor * half
            hi2[r] = centre + factor * half
        if _project_onto_bounds(a, lo2, hi2, t0, t1, out):
            out[2] = factor
            return
    if not _project_onto_bounds(a[:hard], lo[:hard], hi[:hard], t0, t1, out):
        out[0] = 0.0
        out[1] = 0.0
    out[2] = np.inf


class CompiledLimits:
    """The undercarriage and limit constants of `limit_velocity_k` and `rho_rate_limit_k`."""

    def __init__(self, undercarriage: Undercarriage, limits: MotionLimits) -> None:
        uc = undercarriage
        self.axes = np.ascontiguousarray(uc.steer_axes, dtype=np.float64)
        self.d_max = float(uc.d_max)
        self.offset = float(uc.wheel_offset)
        self.radius = float(uc.wheel_radius)
        self.limits = limits
        self.relaxation = np.array(SOFT_RELAXATION, dtype=np.float64)
        self._out = np.empty(3)

    def rho_rate_limit(self, phi: float, theta: float) -> float:
        return float(
            rho_rate_limit_k(
                self.axes,
                self.d_max,
                self.offset,
                self.radius,
                self.limits.drive_accel,
                phi,
                theta,
            )
        )

    def jacobian(self, phi: float, theta: float) -> FloatArray:
        out: FloatArray = steer_rate_jacobian_k(self.axes, self.d_max, phi, theta)
        return out

    def mid_step_jacobian(self, phi: float, theta: float, v: FloatArray, dt: float) -> FloatArray:
        out: FloatArray = mid_step_jacobian_k(
            self.axes, self.d_max, phi, theta, float(v[0]), float(v[1]), dt
        )
        return out

    def velocity(
        self,
        phi: float,
        theta: float,
        jac: FloatArray,
        demand_prev: FloatArray,
        feedback_change: FloatArray,
        steer_rate_prev: FloatArray,
        rho: float,
        rho_rate: float,
        dt: float,
        v: FloatArray,
    ) -> FloatArray:
        """The admissible ICM velocity (2,) (a new array), within the bounds that leave the
        servo's feedback its change and rate (`icm_velocity_bounds`)."""
        lim = self.limits
        limit_velocity_k(
            self.axes,
            self.d_max,
            self.offset,
            self.radius,
            lim.steer_rate,
            lim.steer_accel,
            lim.drive_accel,
            self.relaxation,
            phi,
            theta,
            jac,
            demand_prev,
            feedback_change,
            steer_rate_prev,
            rho,
            rho_rate,
            dt,
            float(v[0]),
            float(v[1]),
            self._out,
        )
        return self._out[:2].copy()


# ----------------------------------------------------------------------------- wheels
@_jit
def wheel_targets_k(
    axes: FloatArray,
    offset: float,
    radius: float,
    measured_weight: float,
    direction: FloatArray,
    steer_prev: FloatArray,
    meas: FloatArray,
    hold: bool,
    out: FloatArray,
) -> None:
    """wheel_states_from_twist(direction, steer_prev, meas) (unless hold: the measured angles
    kept, no rolling) into out (2, M): steer_target, unit_rolling."""
    t0, t1, t2 = direction[0], direction[1], direction[2]
    for i in range(axes.shape[0]):
        if hold:
            out[0, i] = meas[i]
            out[1, i] = 0.0
            continue
        vx = t0 - t2 * axes[i, 1]
        vy = t1 + t2 * axes[i, 0]
        speed = math.hypot(vx, vy)
        forward = math.atan2(vy, vx)
        back = forward + np.pi
        cost0 = abs(_wrap(forward - steer_prev[i]))
        cost1 = abs(_wrap(back - steer_prev[i]))
        cost0 = measured_weight * abs(_wrap(forward - meas[i])) + (1.0 - measured_weight) * cost0
        cost1 = measured_weight * abs(_wrap(back - meas[i])) + (1.0 - measured_weight) * cost1
        reverse = cost1 < cost0
        chosen = back if reverse else forward
        moving = speed > AXIS_AT_REST_SPEED
        out[0, i] = steer_prev[i] + _wrap(chosen - steer_prev[i]) if moving else steer_prev[i]
        signed = (-speed if reverse else speed) if moving else 0.0
        out[1, i] = (signed + t2 * offset) / radius


@_jit
def _feedback_change(
    spring: float,
    damping: float,
    virtual_mass: float,
    target: float,
    angle: float,
    fb_prev: float,
    dt: float,
) -> float:
    """wheel_modules._feedback_change of one wheel."""
    accel = (spring * _wrap(target - angle) - damping * fb_prev) / virtual_mass
    return dt * accel


@_jit
def servo_feedback_change_k(
    spring: float,
    damping: float,
    virtual_mass: float,
    target: FloatArray,
    angle: FloatArray,
    u_prev: FloatArray,
    ff_prev: FloatArray,
    dt: float,
) -> FloatArray:
    """wheel_modules.servo_feedback_change."""
    out = np.empty(target.shape[0])
    for i in range(target.shape[0]):
        fb_prev = u_prev[i] - ff_prev[i]
        out[i] = _feedback_change(spring, damping, virtual_mass, target[i], angle[i], fb_prev, dt)
    return out


@_jit
def wheels_k(
    axes: FloatArray,
    offset: float,
    radius: float,
    spring: float,
    damping: float,
    virtual_mass: float,
    max_accel: float,
    rate_limit: float,
    direction: FloatArray,
    steer_target: FloatArray,
    meas: FloatArray,
    now: FloatArray,
    u_prev: FloatArray,
    ff: FloatArray,
    ff_prev: FloatArray,
    dt: float,
    mid: FloatArray,
    out: FloatArray,
) -> float:
    """steer_servo_step(steer_target, now, u_prev, dt, ff, ff_prev), the side slip of the
    headings now + dt/2*servo under `direction` (max of lateral_slip) and the rolling for
    those headings under the twist `mid` (rolling_for_headings).

    out (4, M): servo, rolling for the headings, heading, and the steering error
    wrap(steer_target - meas). Returns the largest side slip per m/s of rho."""
    m = axes.shape[0]
    t0, t1, t2 = direction[0], direction[1], direction[2]
    side = 0.0
    for i in range(m):
        fb_prev = u_prev[i] - ff_prev[i]
        fb_change = _feedback_change(
            spring, damping, virtual_mass, steer_target[i], now[i], fb_prev, dt
        )
        raw = ff[i] + fb_prev + fb_change
        change = min(max(raw - u_prev[i], -max_accel * dt), max_accel * dt)
        servo = min(max(u_prev[i] + change, -rate_limit), rate_limit)
        out[0, i] = servo
        heading = now[i] + 0.5 * dt * servo
        out[2, i] = heading
        vx = t0 - t2 * axes[i, 1]
        vy = t1 + t2 * axes[i, 0]
        side = max(side, abs(-vx * math.sin(heading) + vy * math.cos(heading)))
        mx = mid[0] - mid[2] * axes[i, 1]
        my = mid[1] + mid[2] * axes[i, 0]
        out[1, i] = (mx * math.cos(heading) + my * math.sin(heading) + mid[2] * offset) / radius
        out[3, i] = _wrap(steer_target[i] - meas[i])
    return side


@_jit
def icm_disagreement_k(a0: float, a1: float, b0: float, b1: float) -> float:
    """slip.icm_disagreement of one pair of (phi, theta)."""
    ca = math.cos(a1)
    ax = ca * math.cos(a0)
    ay = ca * math.sin(a0)
    az = math.sin(a1)
    cb = math.cos(b1)
    bx = cb * math.cos(b0)
    by = cb * math.sin(b0)
    bz = math.sin(b1)
    dot = abs(ax * bx + ay * by + az * bz)
    cx = ay * bz - az * by
    cy = az * bx - ax * bz
    cz = ax * by - ay * bx
    return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), dot)


@_jit
def icm_rows_k(axes: FloatArray, d_max: float, steer: FloatArray) -> FloatArray:
    """The (M, 3) rows of slip.icm_fit (one heading equation per wheel)."""
    m = axes.shape[0]
    rows = np.empty((m, 3))
    for i in range(m):
        c = math.cos(steer[i])
        sn = math.sin(steer[i])
        rows[i, 0] = sn
        rows[i, 1] = -c
        rows[i, 2] = (-axes[i, 1] * sn - axes[i, 0] * c) / d_max
    return rows


@_jit
def icm_fit_k(
    axes: FloatArray, d_max: float, steer: FloatArray, null: FloatArray, out: FloatArray
) -> None:
    """The rest of slip.icm_fit from the SVD null vector `null` (3,) of `icm_rows_k`:
    out = (phi, theta, largest angle error of a moving wheel)."""
    m = axes.shape[0]
    t0 = null[0] * 1.0
    t1 = null[1] * 1.0
    t2 = null[2] * (1.0 / d_max)
    speed = np.empty(m)
    top = 0.0
    for i in range(m):
        speed[i] = math.hypot(t0 - t2 * axes[i, 1], t1 + t2 * axes[i, 0])
        top = max(top, speed[i])
    floor = 1e-6 * max(top, 1e-300)
    err = 0.0
    for i in range(m):
        if speed[i] > floor:
            vx = t0 - t2 * axes[i, 1]
            vy = t1 + t2 * axes[i, 0]
            ratio = abs(vx * math.sin(steer[i]) - vy * math.cos(steer[i])) / speed[i]
            err = max(err, math.asin(min(max(ratio, 0.0), 1.0)))
    out[0] = math.atan2(t1, t0)
    out[1] = math.atan2(t2 * d_max, math.hypot(t0, t1))
    out[2] = err


@_jit
def wrap_column_k(plan: FloatArray) -> FloatArray:
    """A copy of plan (K, 2) with column 0 wrapped (angles.wrap_angle)."""
    out = plan.copy()
    for k in range(plan.shape[0]):
        out[k, 0] = _wrap(plan[k, 0])
    return out


@_jit
def desaturation_k(rolling: FloatArray, max_drive_rate: float) -> float:
    """wheel_modules.desaturation_scale."""
    peak = 0.0
    for i in range(rolling.shape[0]):
        peak = max(peak, abs(rolling[i]))
    if peak <= max_drive_rate:
        return 1.0
    return max_drive_rate / peak


@_jit
def drive_rates_k(rolling: FloatArray, steer_rate: FloatArray, coupling: float) -> FloatArray:
    """wheel_modules.drive_rates_from_rolling."""
    out = np.empty(rolling.shape[0])
    for i in range(rolling.shape[0]):
        out[i] = rolling[i] + coupling * steer_rate[i]
    return out


class CompiledWheels:
    """The undercarriage constants of `wheel_targets_k`, `servo_feedback_change_k` and
    `wheels_k`."""

    def __init__(self, undercarriage: Undercarriage, measured_weight: float = 0.6) -> None:
        uc = undercarriage
        g = uc.steer_servo
        self.axes = np.ascontiguousarray(uc.steer_axes, dtype=np.float64)
        self.d_max = float(uc.d_max)
        self.offset = float(uc.wheel_offset)
        self.radius = float(uc.wheel_radius)
        self.measured_weight = float(measured_weight)
        self.servo = (float(g.spring), float(g.damping), float(g.virtual_mass))
        self.consts = (
            self.offset,
            self.radius,
            *self.servo,
            float(g.max_accel),
            float(min(g.max_rate, uc.max_steer_rate)),
        )
        self._targets = np.empty((2, uc.num_wheels))
        self.out = np.empty((4, uc.num_wheels))
        self._fit = np.empty(3)

    def targets(
        self, direction: FloatArray, steer_prev: FloatArray, meas: FloatArray, hold: bool
    ) -> tuple[FloatArray, FloatArray]:
        """(steer_target, unit_rolling): new arrays."""
        out = self._targets
        wheel_targets_k(
            self.axes,
            self.offset,
            self.radius,
            self.measured_weight,
            direction,
            steer_prev,
            meas,
            hold,
            out,
        )
        return out[0].copy(), out[1].copy()

    def feedback_change(
        self,
        steer_target: FloatArray,
        now: FloatArray,
        u_prev: FloatArray,
        ff_prev: FloatArray,
        dt: float,
    ) -> FloatArray:
        """wheel_modules.servo_feedback_change (a new array)."""
        out: FloatArray = servo_feedback_change_k(
            *self.servo, steer_target, now, u_prev, ff_prev, dt
        )
        return out

    def step(
        self,
        direction: FloatArray,
        steer_target: FloatArray,
        meas: FloatArray,
        now: FloatArray,
        u_prev: FloatArray,
        ff: FloatArray,
        ff_prev: FloatArray,
        dt: float,
        mid: FloatArray,
    ) -> tuple[FloatArray, FloatArray, FloatArray, float]:
        """(servo, rolling for the headings, steering error, side slip per rho): new
        arrays."""
        out = self.out
        side = wheels_k(
            self.axes,
            *self.consts,
            direction,
            steer_target,
            meas,
            now,
            u_prev,
            ff,
            ff_prev,
            dt,
            mid,
            out,
        )
        return out[0].copy(), out[1].copy(), out[3].copy(), float(side)

    def icm_fit(self, steer: FloatArray) -> tuple[FloatArray, float]:
        """slip.icm_fit of one set of angles: ((phi, theta), inconsistency); the SVD is
        numpy's (LAPACK), the rest compiled."""
        rows = icm_rows_k(self.axes, self.d_max, steer)
        _, _, vt = np.linalg.svd(rows)
        icm_fit_k(self.axes, self.d_max, steer, vt[-1], self._fit)
        return self._fit[:2].copy(), float(self._fit[2])


# ----------------------------------------------------------------------------- slip
@_jit
def slip_residual_k(
    axes: FloatArray,
    offset: float,
    radius: float,
    coupling: float,
    steer: FloatArray,
    steer_rate: FloatArray,
    drive_rate: FloatArray,
) -> float:
    """The RMS residual (m/s) of slip.slip_fit for one set of measured wheel states: the
    same 2M no-slip rows, least squares by the normal equations (Gaussian elimination with
    partial pivoting on the 3x3 normal matrix)."""
    m = axes.shape[0]
    rows = np.empty((2 * m, 3))
    b = np.zeros(2 * m)
    for i in range(m):
        x = axes[i, 0]
        y = axes[i, 1]
        c = math.cos(steer[i])
        sn = math.sin(steer[i])
        rows[i, 0] = c
        rows[i, 1] = sn
        rows[i, 2] = -c * y + sn * x + offset
        rows[m + i, 0] = -sn
        rows[m + i, 1] = c
        rows[m + i, 2] = sn * y + c * x
        b[i] = (drive_rate[i] - coupling * steer_rate[i]) * radius
    g = np.zeros((3, 4))  # [a'a | a'b]
    for r in range(2 * m):
        for j in range(3):
            for k in range(3):
                g[j, k] += rows[r, j] * rows[r, k]
            g[j, 3] += rows[r, j] * b[r]
    for col in range(3):
        piv = col
        for r in range(col + 1, 3):
            if abs(g[r, col]) > abs(g[piv, col]):
                piv = r
        if piv != col:
            for k in range(4):
                g[col, k], g[piv, k] = g[piv, k], g[col, k]
        for r in range(col + 1, 3):
            f = g[r, col] / g[col, col]
            for k in range(col, 4):
                g[r, k] -= f * g[col, k]
    t = np.empty(3)
    for j in range(2, -1, -1):
        s = g[j, 3]
        for k in range(j + 1, 3):
            s -= g[j, k] * t[k]
        t[j] = s / g[j, j]
    total = 0.0
    for r in range(2 * m):
        e = rows[r, 0] * t[0] + rows[r, 1] * t[1] + rows[r, 2] * t[2] - b[r]
        total += e * e
    return math.sqrt(total / (2 * m))


def warm_up(undercarriage: Undercarriage, params: ControllerParams) -> float:
    """Compile (or load from numba's cache) every kernel for the types the loop passes;
    returns the seconds it took. Called before a control loop's first cycle."""
    start = time.perf_counter()
    zones = ZoneField.for_undercarriage(undercarriage, params)
    ctl = CompiledPpfController(zones, params)
    ctl.step(np.zeros(2), np.zeros(2), np.array([0.1, 0.1]))
    lim = CompiledLimits(undercarriage, MotionLimits.from_undercarriage(undercarriage))
    jac = lim.jacobian(0.1, 0.1)
    m = undercarriage.num_wheels
    lim.rho_rate_limit(0.1, 0.1)
    lim.mid_step_jacobian(0.1, 0.1, np.array([0.1, 0.1]), 0.01)
    z = np.zeros(m)
    lim.velocity(0.1, 0.1, jac, z, z, z, 0.1, 0.0, 0.01, np.array([0.1, 0.1]))
    wheels = CompiledWheels(undercarriage)
    direction = np.array([1.0, 0.0, 0.0])
    wheels.targets(direction, z, z, False)
    wheels.feedback_change(z, z, z, z, 0.01)
    wheels.step(direction, z, z, z, z, z, z, 0.01, np.zeros(3))
    icm_disagreement_k(0.0, 0.0, 0.1, 0.1)
    wheels.icm_fit(np.array([0.1, 0.2, 0.3, 0.4]))
    wrap_column_k(np.zeros((params.horizon, 2)))
    desaturation_k(z, 1.0)
    drive_rates_k(z, z, 1.0)
    slip_residual_k(wheels.axes, 0.0, 1.0, 0.0, z, z, z)
    demand_k(jac, 0.1, 0.1)
    return time.perf_counter() - start


__all__ = [
    "CompiledLimits",
    "CompiledPpfController",
    "CompiledWheels",
    "demand_k",
    "desaturation_k",
    "drive_rates_k",
    "icm_disagreement_k",
    "icm_fit_k",
    "icm_rows_k",
    "limit_velocity_k",
    "mid_step_jacobian_k",
    "ppf_finish_terms",
    "ppf_iterate",
    "rho_rate_limit_k",
    "servo_feedback_change_k",
    "slip_residual_k",
    "steer_rate_jacobian_k",
    "unit_rolling_speeds_k",
    "warm_up",
    "wheel_targets_k",
    "wheels_k",
    "wrap_column_k",
]


@_jit
def demand_k(jac: FloatArray, v0: float, v1: float) -> FloatArray:
    """np.where(all finite rows of jac, jac @ v, 0) of BaseController.step_icm (eq. 4)."""
    out = np.empty(jac.shape[0])
    for i in range(jac.shape[0]):
        if math.isfinite(jac[i, 0]) and math.isfinite(jac[i, 1]):
            out[i] = jac[i, 0] * v0 + jac[i, 1] * v1
        else:
            out[i] = 0.0
    return out
