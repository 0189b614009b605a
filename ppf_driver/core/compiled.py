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
    measured_motion_k        service.measured.MeasuredMotion.step (the closed-form fit)
    odometry_k               service.telemetry.OdometryIntegrator.step (_pose_step)
    service_cycle_k          the service's cycle in one call: BaseController.step, the
                             measured motion, the odometry and the agreement window's row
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
from numpy.typing import NDArray

from ppf_driver.core.controllers.descent import (
    DIVERGENCE_SPEED_FACTOR,
    STALL_DISTANCE,
    STALL_FIELD_FACTOR,
    STALL_SPEED_FACTOR,
    TRUST_HALVINGS,
    TRUST_SPEED_FACTOR,
    DescentMonitor,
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
from ppf_driver.core.slip import JACOBI_SWEEPS, JACOBI_TOLERANCE, POLE_TOLERANCE
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.core.validation import FloatArray

IntArray = NDArray[np.int64]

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
    images_m2t: FloatArray,
    images_sq: FloatArray,
    images_one: FloatArray,
    force_scale: FloatArray,
    inv_ab: FloatArray,
    ab: FloatArray,
    ab2: FloatArray,
    period_z: float,
    period_a: float,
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
    (all (N, 2), unscaled) into out_u, out_z, out_w. The forward pass is the dense product
    with the tracking matrix, as numpy's (the recurrences it encodes, O(N), were tried: they
    round differently enough to lose the 1e-10 agreement next to a singular point, where
    the zones amplify every bit); the plan's peak speed of the last trust check is reused
    as the next iteration's (the same x, the same number)."""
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
    inv_z = 1.0 / period_z  # as numpy's inv_period = 1/period
    inv_a = 1.0 / period_a
    out = np.empty((2 * n1, 2))
    force = np.empty((n1, 2))
    step = np.empty((n, 2))
    tmp = np.empty((n, 2))
    peak = _peak(v_all, x, ab2)
    for _ in range(iterations):
        # the plan's peak speed at this iterate: the last trust check's, where it kept x
        before = peak
        _matmul(tracking, x, out, 0)
        for r in range(n1):
            out[r, 0] -= period_z * np.rint(out[r, 0] * inv_z)
        for r in range(n1, 2 * n1):
            out[r, 0] -= period_a * np.rint(out[r, 0] * inv_a)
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
                peak = top
                break
            if tries == halvings:
                for k in range(n):
                    x[k, 0] += step[k, 0]
                    x[k, 1] += step[k, 1]
                peak = _peak(v_all, x, ab2)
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


# ----------------------------------------------------------------------------- descent monitor
#: DescentState as the kernels code it, and the slots of `ArrayDescentMonitor.counts`.
_OK, _STALLED, _DIVERGED = 0, 1, 2
_STATES = (DescentState.OK, DescentState.STALLED, DescentState.DIVERGED)
_REST, _STATE, _STALLS, _DIVERGENCES = 0, 1, 2, 3


@_jit
def _judge(
    counts: IntArray,
    stall_steps: int,
    v_max: float,
    diverged: bool,
    speed: float,
    speed_next: float,
    field_speed: float,
    distance: float,
) -> int:
    """DescentMonitor.judge on the counters `counts` (rest streak, state, stalls,
    divergences): this step's state code."""
    at_rest = (
        speed < STALL_SPEED_FACTOR * v_max
        and speed_next < STALL_SPEED_FACTOR * v_max
        and field_speed >= STALL_FIELD_FACTOR * v_max
        and distance > STALL_DISTANCE
    )
    counts[_REST] = counts[_REST] + 1 if at_rest else 0
    if diverged:
        state = _DIVERGED
        if counts[_STATE] != _DIVERGED:
            counts[_DIVERGENCES] += 1
    elif counts[_REST] >= stall_steps:
        state = _STALLED
        if counts[_STATE] != _STALLED:
            counts[_STALLS] += 1
    else:
        state = _OK
    counts[_STATE] = state
    return state


class ArrayDescentMonitor(DescentMonitor):
    """DescentMonitor whose counters live in one int64 array, `counts` (rest streak, state
    code, stalls, divergences), which the compiled step updates in place."""

    def __init__(self, v_max: float, period: float) -> None:
        self.counts = np.zeros(4, dtype=np.int64)
        super().__init__(v_max, period)

    @property
    def stalls(self) -> int:
        return int(self.counts[_STALLS])

    @stalls.setter
    def stalls(self, value: int) -> None:
        self.counts[_STALLS] = value

    @property
    def divergences(self) -> int:
        return int(self.counts[_DIVERGENCES])

    @divergences.setter
    def divergences(self, value: int) -> None:
        self.counts[_DIVERGENCES] = value

    @property
    def state(self) -> DescentState:
        return _STATES[int(self.counts[_STATE])]

    @state.setter
    def state(self, value: DescentState) -> None:
        self.counts[_STATE] = _STATES.index(value)

    @property
    def _rest_steps(self) -> int:
        return int(self.counts[_REST])

    @_rest_steps.setter
    def _rest_steps(self, value: int) -> None:
        self.counts[_REST] = value


# ----------------------------------------------------------------------------- PPF step
#: Slots of `CompiledPpfController.consts` (the scalars of `_ppf_step`).
(
    _P_INV_R0,
    _P_LIMIT,
    _P_TRUST,
    _P_ITERATIONS,
    _P_HALVINGS,
    _P_K_P,
    _P_K_V,
    _P_V_MAX,
    _P_H_OVER_M,
    _P_STALL_STEPS,
    _P_H,
    _P_PERIOD_Z,
    _P_PERIOD_A,
    _P_FORCE_SCALE,
    _P_INV_AB,
    _P_AB,
    _P_AB2,
) = (0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 15, 17, 19)
#: (2,) vectors at _P_FORCE_SCALE, _P_INV_AB, _P_AB, _P_AB2: the zones' scales.
_P_SIZE = 21


@_jit
def _ppf_step(
    u: FloatArray,
    p: FloatArray,
    v: FloatArray,
    p_cmd: FloatArray,
    tracking: FloatArray,
    p1: FloatArray,
    p2: FloatArray,
    v_all: FloatArray,
    images_m2t: FloatArray,
    images_sq: FloatArray,
    images_one: FloatArray,
    consts: FloatArray,
    counts: IntArray,
    force: FloatArray,
    plan: FloatArray,
) -> int:
    """PpfController.step from the warm start u (N, 2), updated in place (shifted, or
    cleared on a fallback), as HorizonController.finish leaves it; the monitor's counters
    `counts` judged in place. force (2,) and plan (N, 2) are written; returns the state code."""
    n = u.shape[0]
    out_u = np.empty((n, 2))
    out_w = np.empty((n, 2))
    terms = np.empty(7)
    force_scale = consts[_P_FORCE_SCALE : _P_FORCE_SCALE + 2]
    inv_ab = consts[_P_INV_AB : _P_INV_AB + 2]
    ab = consts[_P_AB : _P_AB + 2]
    ab2 = consts[_P_AB2 : _P_AB2 + 2]
    ppf_iterate(
        u,
        p,
        v,
        p_cmd,
        tracking,
        p1,
        p2,
        v_all,
        images_m2t,
        images_sq,
        images_one,
        force_scale,
        inv_ab,
        ab,
        ab2,
        consts[_P_PERIOD_Z],
        consts[_P_PERIOD_A],
        consts[_P_INV_R0],
        consts[_P_LIMIT],
        consts[_P_TRUST],
        int(consts[_P_ITERATIONS]),
        int(consts[_P_HALVINGS]),
        out_u,
        plan,
        out_w,
    )
    k_v = consts[_P_K_V]
    v_max = consts[_P_V_MAX]
    ppf_finish_terms(
        p,
        v,
        p_cmd,
        out_u,
        out_w,
        images_m2t,
        images_sq,
        images_one,
        force_scale,
        inv_ab,
        ab,
        consts[_P_INV_R0],
        consts[_P_K_P],
        k_v,
        v_max,
        consts[_P_H_OVER_M],
        terms,
    )
    state = _judge(
        counts,
        int(consts[_P_STALL_STEPS]),
        v_max,
        terms[0] != 0.0,
        terms[1],
        terms[2],
        terms[3],
        terms[4],
    )
    if state == _OK:
        # receding horizon: apply u[0]; the next step starts from the shifted sequence
        for k in range(n - 1):
            u[k, 0] = out_u[k + 1, 0]
            u[k, 1] = out_u[k + 1, 1]
        u[n - 1, 0] = out_u[n - 1, 0]
        u[n - 1, 1] = out_u[n - 1, 1]
        force[0] = out_u[0, 0]
        force[1] = out_u[0, 1]
        return state
    # fallback: the PF law (bounded), a fresh descent next step, the plan held at p
    u[:, :] = 0.0
    f0 = k_v * (terms[5] - v[0])
    f1 = k_v * (terms[6] - v[1])
    finite = math.isfinite(f0) and math.isfinite(f1)
    force[0] = f0 if finite else 0.0
    force[1] = f1 if finite else 0.0
    for k in range(plan.shape[0]):
        plan[k, 0] = p[0]
        plan[k, 1] = p[1]
    return state


@_jit
def ppf_step_k(
    u: FloatArray,
    p: FloatArray,
    v: FloatArray,
    p_cmd: FloatArray,
    tracking: FloatArray,
    p1: FloatArray,
    p2: FloatArray,
    v_all: FloatArray,
    images_m2t: FloatArray,
    images_sq: FloatArray,
    images_one: FloatArray,
    consts: FloatArray,
    counts: IntArray,
    force: FloatArray,
    plan: FloatArray,
) -> int:
    """`_ppf_step` as an entry point (CompiledPpfController.step)."""
    return _ppf_step(
        u,
        p,
        v,
        p_cmd,
        tracking,
        p1,
        p2,
        v_all,
        images_m2t,
        images_sq,
        images_one,
        consts,
        counts,
        force,
        plan,
    )


class CompiledPpfController(PpfController):
    """PpfController whose step runs the compiled kernels (the same result to rounding):
    the descent, the monitor's judgement (`ArrayDescentMonitor`) and the shift of the warm
    start or the fallback in one kernel call (`ppf_step_k`)."""

    def __init__(self, zones: ZoneField, params: ControllerParams) -> None:
        super().__init__(zones, params)
        self.monitor: ArrayDescentMonitor = ArrayDescentMonitor(params.v_max, params.h)
        consts = np.empty(_P_SIZE)
        consts[_P_INV_R0] = 1.0 / zones.r_0
        consts[_P_LIMIT] = params.v_max * params.k_v
        consts[_P_TRUST] = TRUST_SPEED_FACTOR * params.v_max
        consts[_P_ITERATIONS] = int(params.iterations)
        consts[_P_HALVINGS] = TRUST_HALVINGS
        consts[_P_K_P] = params.k_p
        consts[_P_K_V] = params.k_v
        consts[_P_V_MAX] = params.v_max
        consts[_P_H_OVER_M] = params.h / params.m
        consts[_P_STALL_STEPS] = self.monitor.stall_steps
        consts[_P_H] = params.h
        consts[_P_PERIOD_Z] = self._period[0]
        consts[_P_PERIOD_A] = self._period[-1]
        for slot, value in (
            (_P_FORCE_SCALE, zones.s_force_scale),
            (_P_INV_AB, zones.s_inv_ab),
            (_P_AB, zones.s_ab),
            (_P_AB2, zones.s_ab2),
        ):
            consts[slot : slot + 2] = value
        self.consts = consts
        self._u = np.ascontiguousarray(self._u, dtype=np.float64)
        self._kernel_args: tuple[Any, ...] | None = None

    def reset(self) -> None:
        """Forget the warm start (in place: the fused cycle holds no copy) and the streak."""
        self._u[:, :] = 0.0
        self.monitor.reset()

    @property
    def kernel_args(self) -> tuple[Any, ...]:
        """The arrays of `_ppf_step` from u to counts, in its order (u: the warm start)."""
        args = self._kernel_args
        if args is None or args[0] is not self._u:  # built again if u was rebound
            args = self._kernel_args = self._build_kernel_args()
        return args

    def _build_kernel_args(self) -> tuple[Any, ...]:
        z = self.zones
        return (
            self._u,
            self._tracking,
            self._p1,
            self._p2,
            self._v_all,
            z.s_images_m2t,
            z.s_images_sq,
            z.s_images_one,
            self.consts,
            self.monitor.counts,
        )

    def step(self, p: FloatArray, v: FloatArray, p_cmd: FloatArray) -> IcmStep:
        z = self.zones
        force = np.empty(2)
        plan = np.empty((self._u.shape[0], 2))
        state = ppf_step_k(
            self._u,
            np.ascontiguousarray(p, dtype=np.float64),
            np.ascontiguousarray(v, dtype=np.float64),
            np.ascontiguousarray(p_cmd, dtype=np.float64),
            self._tracking,
            self._p1,
            self._p2,
            self._v_all,
            z.s_images_m2t,
            z.s_images_sq,
            z.s_images_one,
            self.consts,
            self.monitor.counts,
            force,
            plan,
        )
        return IcmStep(force=force, predicted=plan, state=_STATES[state])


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
def _null_vector(rows: FloatArray, out: FloatArray) -> None:
    """slip.null_vectors of one rows (M, 3) into out (3,): the same rotations in the same
    order (a sweep without one ends it: further sweeps would change nothing)."""
    m = rows.shape[0]
    a = rows.copy()
    vec = np.eye(3)
    for _ in range(JACOBI_SWEEPS):
        rotated = False
        for j in range(2):
            for k in range(j + 1, 3):
                alpha = 0.0
                beta = 0.0
                gamma = 0.0
                for i in range(m):
                    alpha += a[i, j] * a[i, j]
                    beta += a[i, k] * a[i, k]
                    gamma += a[i, j] * a[i, k]
                if not abs(gamma) > JACOBI_TOLERANCE * math.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                t = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                c = 1.0 / math.sqrt(1.0 + t * t)
                s = c * t
                for i in range(m):
                    x = a[i, j]
                    y = a[i, k]
                    a[i, j] = c * x - s * y
                    a[i, k] = s * x + c * y
                for i in range(3):
                    x = vec[i, j]
                    y = vec[i, k]
                    vec[i, j] = c * x - s * y
                    vec[i, k] = s * x + c * y
        if not rotated:
            break
    best = 0
    low = np.inf
    for j in range(3):
        norm = 0.0
        for i in range(m):
            norm += a[i, j] * a[i, j]
        if norm < low:
            low = norm
            best = j
    for i in range(3):
        out[i] = vec[i, best]


@_jit
def _icm_fit(
    axes: FloatArray,
    d_max: float,
    steer: FloatArray,
    near0: float,
    near1: float,
    out: FloatArray,
) -> None:
    """slip.icm_fit(steer, near=(near0, near1)) of one set of angles: out = (phi, theta,
    largest angle error of a moving wheel)."""
    null = np.empty(3)
    _null_vector(icm_rows_k(axes, d_max, steer), null)
    icm_fit_k(axes, d_max, steer, null, out)
    # either sign of the null vector fits: the representation nearer `near`
    ph = out[0]
    th = out[1]
    o_ph = _wrap(ph + _PI)
    if math.hypot(_wrap(o_ph - near0), -th - near1) < math.hypot(_wrap(ph - near0), th - near1):
        out[0] = o_ph
        out[1] = -th
    # at the pole (a turn on the spot) phi is rounding noise: near's, and theta near's side
    t2 = null[2] * (1.0 / d_max)
    if math.hypot(null[0] * 1.0, null[1] * 1.0) <= POLE_TOLERANCE * abs(t2 * d_max):
        out[0] = near0
        out[1] = _PI / 2 if near1 >= 0.0 else -_PI / 2


@_jit
def icm_fit_near_k(
    axes: FloatArray, d_max: float, steer: FloatArray, near0: float, near1: float, out: FloatArray
) -> None:
    """`_icm_fit` as an entry point (CompiledWheels.icm_fit)."""
    _icm_fit(axes, d_max, steer, near0, near1, out)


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

    def icm_fit(
        self, steer: FloatArray, near: tuple[float, float] = (0.0, 0.0)
    ) -> tuple[FloatArray, float]:
        """slip.icm_fit of one set of angles: ((phi, theta) the representation nearer
        `near`, inconsistency)."""
        icm_fit_near_k(self.axes, self.d_max, steer, float(near[0]), float(near[1]), self._fit)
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


# ----------------------------------------------------------------------------- whole cycle
#: Slots of `CompiledCycle.consts` (the scalars of `_cycle_tail`).
(
    _C_D_MAX,
    _C_OFFSET,
    _C_RADIUS,
    _C_COUPLING,
    _C_MAX_DRIVE_RATE,
    _C_MEASURED_WEIGHT,
    _C_SPRING,
    _C_DAMPING,
    _C_VIRTUAL_MASS,
    _C_SERVO_ACCEL,
    _C_SERVO_RATE,
    _C_LIMITED,
    _C_STEER_RATE,
    _C_STEER_ACCEL,
    _C_DRIVE_ACCEL,
    _C_RHO_JERK,
    _C_LEAD,
    _C_RHO_STIFFNESS,
    _C_RHO_DAMPING,
    _C_RHO_MASS,
    _C_MASS,
    _C_LATERAL_SLIP,
    _C_SIZE,
) = range(23)

#: `service_cycle_k`'s modes: the target is a twist; an ICM (the nearer antipode chosen); an ICM
#: taken as given.
MODE_TWIST, MODE_ICM, MODE_ICM_AS_GIVEN = 0, 1, 2
#: `service_cycle_k`'s answers: done, or which input was refused (nothing changed).
CYCLE_OK, BAD_TARGET, BAD_STEER, BAD_DT, BAD_TARGET_ICM = 0, 1, 2, 3, 4
#: The scalars at the end of a cycle's output (`CycleLayout.scalars`), in this order.
CYCLE_SCALARS = (
    "desaturation",
    "agreement_scale",
    "steer_inconsistency",
    "icm_disagreement",
    "limited",
    "rho",
    "rho_rate",
    "side_slip_per_rho",
    "hold_wheels",
    "guard_restart",
)
_N_SCALARS = len(CYCLE_SCALARS)


@_jit
def _layout(m: int, n: int) -> tuple[int, int, int, int]:
    """Offsets in a cycle's output (M wheels, N plan rows): the plan, the first of the six
    wheel blocks, icm_measured, the scalars; the size is the scalars' offset + _N_SCALARS."""
    plan = 12
    wheels = plan + 2 * n
    measured = wheels + 6 * m
    return plan, wheels, measured, measured + 2


class CycleLayout:
    """Where each CycleCommand field sits in one cycle's output array (float64):
    target_icm, icm, icm_rate, twist (3 each), the plan (N, 2) row-major, steer_target,
    steer_rate_demand, steer_rate_cmd, rolling_cmd, drive_rate_cmd, steer_error (M each),
    icm_measured (2), then `CYCLE_SCALARS`."""

    def __init__(self, m: int, n: int) -> None:
        plan, wheels, measured, scalars = (int(x) for x in _layout(m, n))
        self.m, self.n = m, n
        self.size = scalars + _N_SCALARS
        self.plan = slice(plan, wheels)
        self.wheels = [slice(wheels + b * m, wheels + (b + 1) * m) for b in range(6)]
        self.wheel_block = slice(wheels, wheels + 6 * m)
        self.measured = slice(measured, measured + 2)
        self.scalars = slice(scalars, self.size)


@_jit
def _state_views(
    state: FloatArray, m: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """p, v (2,), steer_target, steer_rate_cmd, demand (M,) of a BaseController's state
    array (4 + 3M,), in this order (`BaseController._state`)."""
    return (
        state[0:2],
        state[2:4],
        state[4 : 4 + m],
        state[4 + m : 4 + 2 * m],
        state[4 + 2 * m : 4 + 3 * m],
    )


@_jit
def _rho_law(
    rho: float,
    rate: float,
    rho_cmd: float,
    dt: float,
    stiffness: float,
    damping: float,
    mass: float,
    max_rate: float,
    max_jerk: float,
) -> tuple[float, float]:
    """RhoLaw.step from (rho, rate): the new (rho, rate)."""
    accel = (stiffness * (rho_cmd - rho) - damping * rate) / mass
    accel = min(max(accel, -max_jerk), max_jerk)
    new_rate = rate + dt * accel
    if math.isfinite(max_rate):
        gap = rho_cmd - rho
        if math.isfinite(max_jerk):
            reach = math.sqrt(2.0 * max_jerk * abs(gap))
            bound = min(max_rate, reach + max_jerk * dt)
        else:
            bound = max_rate
        new_rate = min(max(new_rate, -bound), bound) if gap * new_rate > 0 else new_rate
        if math.isfinite(max_jerk):
            step = max_jerk * dt
            new_rate = min(max(new_rate, rate - step), rate + step)
        new_rate = min(max(new_rate, -max_rate), max_rate)
    return rho + dt * new_rate, new_rate


@_jit
def _cycle_tail(
    t_rho: float,
    t_phi: float,
    t_theta: float,
    meas: FloatArray,
    dt: float,
    force: FloatArray,
    plan: FloatArray,
    rho: float,
    rho_rate: float,
    side_slip: float,
    hold_wheels: bool,
    state: FloatArray,
    axes: FloatArray,
    c: FloatArray,
    out: FloatArray,
) -> None:
    """BaseController.step_icm from the controller's force (2,) and plan (K, 2) on (the
    target (t_rho, t_phi, t_theta) after the antipode choice): Euler, the rho law within
    the drive ramps, the wheels (`_finish_compiled` of before: targets, limits, servo,
    rolling, desaturation) and the measured ICM. The state p, v (2,), steer_target,
    steer_rate_cmd, demand (M,) is updated in place; everything else goes to `out`
    (`CycleLayout`; rho, rho', the side slip and the hold flag among the scalars)."""
    m = axes.shape[0]
    p, v, steer_target, steer_rate_cmd, demand = _state_views(state, m)
    relaxation = c[_C_SIZE:]
    d_max = c[_C_D_MAX]
    offset = c[_C_OFFSET]
    radius = c[_C_RADIUS]
    limited_mode = c[_C_LIMITED] != 0.0
    # (phi, theta): explicit Euler as in the controller's prediction model
    phi = p[0] + dt * v[0]
    theta = p[1] + dt * v[1]
    h_m = dt / c[_C_MASS]
    v0 = v[0] + h_m * force[0]
    v1 = v[1] + h_m * force[1]
    phi = _wrap(phi)
    if abs(theta) >= _PI / 2:  # theta's chart: |theta| <= pi/2, no motion further out
        theta = math.copysign(_PI / 2, theta)
        if v1 * theta > 0:
            v1 = 0.0
    # rho: the speed target capped while the wheels lag, within the drive ramps
    if not limited_mode:
        rho, rho_rate = _rho_law(
            rho,
            rho_rate,
            t_rho,
            dt,
            c[_C_RHO_STIFFNESS],
            c[_C_RHO_DAMPING],
            c[_C_RHO_MASS],
            np.inf,
            np.inf,
        )
        agreement = 1.0
    else:
        cap = c[_C_LATERAL_SLIP] / max(side_slip, 1e-12)
        rho_cmd = min(max(t_rho, -cap), cap)
        agreement = 1.0 if t_rho == 0.0 else abs(rho_cmd / t_rho)
        max_rate = rho_rate_limit_k(axes, d_max, offset, radius, c[_C_DRIVE_ACCEL], phi, theta)
        rho, rho_rate = _rho_law(
            rho,
            rho_rate,
            rho_cmd,
            dt,
            c[_C_RHO_STIFFNESS],
            c[_C_RHO_DAMPING],
            c[_C_RHO_MASS],
            max_rate,
            c[_C_RHO_JERK],
        )
    # the wheels from the ICM direction (rho = +1)
    ct = math.cos(theta)
    direction = np.empty(3)
    direction[0] = 1.0 * ct * math.cos(phi)
    direction[1] = 1.0 * ct * math.sin(phi)
    direction[2] = 1.0 * math.sin(theta) / d_max
    hold = hold_wheels and t_rho == 0.0 and rho == 0.0
    targets = np.empty((2, m))
    wheel_targets_k(
        axes, offset, radius, c[_C_MEASURED_WEIGHT], direction, steer_target, meas, hold, targets
    )
    spring = c[_C_SPRING]
    damping = c[_C_DAMPING]
    virtual_mass = c[_C_VIRTUAL_MASS]
    limited = False
    if not limited_mode:
        now = meas
        jac = steer_rate_jacobian_k(axes, d_max, phi, theta)
    else:
        # the measured angles are `measurement_lead` old: where the wheels are now
        now = np.empty(m)
        for i in range(m):
            now[i] = meas[i] + c[_C_LEAD] * steer_rate_cmd[i]
        jac = mid_step_jacobian_k(axes, d_max, phi, theta, v[0], v[1], dt)
        feedback = servo_feedback_change_k(
            spring, damping, virtual_mass, targets[0], now, steer_rate_cmd, demand, dt
        )
        lim = np.empty(3)
        limit_velocity_k(
            axes,
            d_max,
            offset,
            radius,
            c[_C_STEER_RATE],
            c[_C_STEER_ACCEL],
            c[_C_DRIVE_ACCEL],
            relaxation,
            phi,
            theta,
            jac,
            demand,
            feedback,
            steer_rate_cmd,
            rho,
            rho_rate,
            dt,
            v0,
            v1,
            lim,
        )
        limited = abs(lim[0] - v0) > 1e-12 or abs(lim[1] - v1) > 1e-12
        v0 = lim[0]
        v1 = lim[1]
    p[0] = phi
    p[1] = theta
    v[0] = v0
    v[1] = v1
    new_demand = demand_k(jac, v0, v1)
    mid = np.zeros(3)
    mid_rho = 0.0
    if not limited_mode:
        ff = np.zeros(m)
        ff_prev = np.zeros(m)
    else:
        ff = new_demand
        ff_prev = demand
        half = 0.5 * dt
        mid_rho = rho + half * rho_rate
        mid_phi = phi + half * v0
        mid_theta = theta + half * v1
        mct = math.cos(mid_theta)
        mid[0] = mid_rho * mct * math.cos(mid_phi)
        mid[1] = mid_rho * mct * math.sin(mid_phi)
        mid[2] = mid_rho * math.sin(mid_theta) / d_max
    wheels = np.empty((4, m))
    side = wheels_k(
        axes,
        offset,
        radius,
        spring,
        damping,
        virtual_mass,
        c[_C_SERVO_ACCEL],
        c[_C_SERVO_RATE],
        direction,
        targets[0],
        meas,
        now,
        steer_rate_cmd,
        ff,
        ff_prev,
        dt,
        mid,
        wheels,
    )
    rolling = wheels[1]
    if hold:
        rolling[:] = 0.0
    elif not limited_mode:
        for i in range(m):
            rolling[i] = rho * targets[1, i]
    scale = desaturation_k(rolling, c[_C_MAX_DRIVE_RATE])
    if scale < 1.0 and limited_mode:
        # at the drive limit: rho is what the scaled rolling gives, and it stops growing
        rho = mid_rho * scale
        rho_rate = rho_rate * scale if rho_rate * rho < 0 else 0.0
        for i in range(m):
            rolling[i] = rolling[i] * scale
    elif scale < 1.0:
        rho *= scale
        rho_rate *= scale
        for i in range(m):
            rolling[i] = rolling[i] * scale
    for i in range(m):
        steer_target[i] = targets[0, i]
        steer_rate_cmd[i] = wheels[0, i]
        demand[i] = new_demand[i]
    # the output (CycleLayout)
    n = plan.shape[0]
    o_plan, o_wheels, o_measured, o_scalars = _layout(m, n)
    out[0] = t_rho
    out[1] = t_phi
    out[2] = t_theta
    out[3] = rho
    out[4] = phi
    out[5] = theta
    out[6] = rho_rate
    out[7] = v0
    out[8] = v1
    out[9] = rho * ct * math.cos(phi)
    out[10] = rho * ct * math.sin(phi)
    out[11] = rho * math.sin(theta) / d_max
    for k in range(n):
        out[o_plan + 2 * k] = _wrap(plan[k, 0])
        out[o_plan + 2 * k + 1] = plan[k, 1]
    coupling = c[_C_COUPLING]
    for i in range(m):
        out[o_wheels + i] = targets[0, i]
        out[o_wheels + m + i] = new_demand[i]
        out[o_wheels + 2 * m + i] = wheels[0, i]
        out[o_wheels + 3 * m + i] = rolling[i]
        out[o_wheels + 4 * m + i] = rolling[i] + coupling * wheels[0, i]
        out[o_wheels + 5 * m + i] = wheels[3, i]
    fit = np.empty(3)
    _icm_fit(axes, d_max, meas, phi, theta, fit)
    out[o_measured] = fit[0]
    out[o_measured + 1] = fit[1]
    out[o_scalars] = scale
    out[o_scalars + 1] = agreement
    out[o_scalars + 2] = fit[2]
    out[o_scalars + 3] = icm_disagreement_k(phi, theta, fit[0], fit[1])
    out[o_scalars + 4] = 1.0 if limited else 0.0
    out[o_scalars + 5] = rho
    out[o_scalars + 6] = rho_rate
    out[o_scalars + 7] = side
    out[o_scalars + 8] = 1.0 if hold else 0.0
    out[o_scalars + 9] = 0.0


@_jit
def cycle_tail_k(
    t_rho: float,
    t_phi: float,
    t_theta: float,
    meas: FloatArray,
    dt: float,
    force: FloatArray,
    plan: FloatArray,
    rho: float,
    rho_rate: float,
    side_slip: float,
    hold_wheels: bool,
    state: FloatArray,
    axes: FloatArray,
    c: FloatArray,
    out: FloatArray,
) -> None:
    """`_cycle_tail` as an entry point: the cycle after a controller that is not compiled
    (PF, MPC, or any other IcmController) chose its force and plan."""
    _cycle_tail(
        t_rho,
        t_phi,
        t_theta,
        meas,
        dt,
        force,
        plan,
        rho,
        rho_rate,
        side_slip,
        hold_wheels,
        state,
        axes,
        c,
        out,
    )


# ----------------------------------------------------------------------------- service cycle
#: `service_cycle_k`'s flags (added to CYCLE_OK): the guard restarted the descent; the
#: measured wheel states fit no twist (a singular normal matrix: the measured motion, the
#: odometry and the agreement window were left to the caller); the measured twist or the
#: odometry's dt is not finite (the same left to the caller, whose odometry refuses it).
FLAG_GUARD, FLAG_DEGENERATE_FIT, FLAG_BAD_ODOMETRY = 8, 16, 32
#: Slots of a BaseController's scalar state (`BaseController._scalars`).
S_RHO, S_RHO_RATE, S_SIDE_SLIP, S_HOLD = 0, 1, 2, 3
#: Slots of an odometry state (`OdometryIntegrator.state`): pose, path length, |rotation|.
O_X, O_Y, O_YAW, O_DISTANCE, O_TURNED = 0, 1, 2, 3, 4
#: Slots of an agreement window's head (`AgreementMonitor`): the next row, the rows filled.
W_NEXT, W_COUNT = 0, 1


@_jit
def _remainder_2pi(a: float) -> float:
    """telemetry._wrap: math.remainder(a, 2 pi), -pi as pi (exact for |a| < 3 pi)."""
    while a > _PI:
        a -= _TWO_PI
    while a < -_PI:
        a += _TWO_PI
    return _PI if a == -_PI else a


@_jit
def measured_motion_k(
    axes: FloatArray,
    c: FloatArray,
    steer: FloatArray,
    steer_rate: FloatArray,
    drive_rate: FloatArray,
    out: FloatArray,
    o: int,
) -> bool:
    """MeasuredMotion.step (service/measured.py, the closed-form fit) into out[o:]: rolling
    (M), twist (3), slip; False (only rolling written) for a singular normal matrix."""
    m = axes.shape[0]
    off = c[_C_OFFSET]
    radius = c[_C_RADIUS]
    coupling = c[_C_COUPLING]
    sum_x = 0.0
    sum_y = 0.0
    r_const = 0.0
    for i in range(m):
        sum_x += axes[i, 0]
        sum_y += axes[i, 1]
        r_const += axes[i, 0] ** 2 + axes[i, 1] ** 2
    r_const += m * off**2
    g0 = g1 = g2 = sum_c = sum_s = r_var = 0.0
    for i in range(m):
        x = axes[i, 0]
        y = axes[i, 1]
        roll = drive_rate[i] - coupling * steer_rate[i]
        out[o + i] = roll
        ch = math.cos(steer[i])
        sh = math.sin(steer[i])
        k_along = sh * x - ch * y + off
        speed = roll * radius
        g0 += ch * speed
        g1 += sh * speed
        g2 += k_along * speed
        sum_c += ch
        sum_s += sh
        r_var += (2.0 * off * x) * sh - (2.0 * off * y) * ch
    p = off * sum_c - sum_y
    q = off * sum_s + sum_x
    r = r_const + r_var
    schur = r - (p * p + q * q) / m
    if not schur > 1e-9 * max(r, 1e-300):
        return False
    wz = (g2 - (p * g0 + q * g1) / m) / schur
    vx = (g0 - p * wz) / m
    vy = (g1 - q * wz) / m
    sq = 0.0
    for i in range(m):
        x = axes[i, 0]
        y = axes[i, 1]
        ch = math.cos(steer[i])
        sh = math.sin(steer[i])
        k_along = sh * x - ch * y + off
        along = ch * vx + sh * vy + k_along * wz - out[o + i] * radius
        across = ch * vy - sh * vx + (sh * y + ch * x) * wz
        sq += along * along + across * across
    out[o + m] = vx
    out[o + m + 1] = vy
    out[o + m + 2] = wz
    out[o + m + 3] = math.sqrt(sq / (2 * m))
    return True


@_jit
def odometry_k(odo: FloatArray, vx: float, vy: float, wz: float, dt: float) -> bool:
    """OdometryIntegrator.step (telemetry._pose_step, the exact arc) on the state `odo`
    (x, y, yaw, distance, turned) in place; False (nothing changed) for a non-finite twist
    or dt, or dt < 0."""
    if not (math.isfinite(dt) and dt >= 0.0):
        return False
    if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(wz)):
        return False
    a = wz * dt
    if abs(a) < 1e-6:  # series of sin(a)/a and (1-cos(a))/a
        s = 1.0 - a * a / 6.0
        k = a / 2.0 - a**3 / 24.0
    else:
        s = math.sin(a) / a
        k = (1.0 - math.cos(a)) / a
    dx_body = (s * vx - k * vy) * dt
    dy_body = (k * vx + s * vy) * dt
    yaw = odo[O_YAW]
    cos_y = math.cos(yaw)
    sin_y = math.sin(yaw)
    odo[O_X] = odo[O_X] + cos_y * dx_body - sin_y * dy_body
    odo[O_Y] = odo[O_Y] + sin_y * dx_body + cos_y * dy_body
    odo[O_YAW] = _remainder_2pi(yaw + a)
    odo[O_DISTANCE] += math.hypot(vx, vy) * dt
    odo[O_TURNED] += abs(wz) * dt
    return True


@_jit
def service_cycle_k(
    mode: int,
    a0: float,
    a1: float,
    a2: float,
    steer: FloatArray,
    steer_rate: FloatArray,
    drive_rate: FloatArray,
    dt: float,
    odo_dt: float,
    scalars: FloatArray,
    state: FloatArray,
    axes: FloatArray,
    c: FloatArray,
    u: FloatArray,
    tracking: FloatArray,
    p1: FloatArray,
    p2: FloatArray,
    v_all: FloatArray,
    images_m2t: FloatArray,
    images_sq: FloatArray,
    images_one: FloatArray,
    ppf_consts: FloatArray,
    counts: IntArray,
    odo: FloatArray,
    window: FloatArray,
    head: IntArray,
) -> tuple[int, FloatArray]:
    """One service cycle in one call, into a new output array `out`.

    One whole BaseController cycle with the compiled PPF (BaseController.step for
    MODE_TWIST, step_icm otherwise): the checks of the inputs (a refused input returns its
    code before anything changes), the target ICM (icm_from_twist, phi wrapped,
    nearer_antipode), `_ppf_step` (u and counts: the controller's warm start and monitor),
    the guard against a non-finite force or plan (restart: u cleared, the streak reset;
    the guard_restart scalar set), then `_cycle_tail` (rho, rho', the side slip and the
    hold flag read from and written back to `scalars`, `S_` slots). Then the measured
    motion of the measured wheel states (`measured_motion_k` into out after the cycle's
    layout), the odometry (`odometry_k` on `odo`, with odo_dt; the pose after it copied to
    the last 3 slots of out) and one row (slip, icm_disagreement, steer_inconsistency,
    agreement_scale) of the agreement window (rows (W, 4), `head`: `W_` slots). Returns
    (a BAD_ code (nothing changed), or CYCLE_OK plus the `FLAG_`s; out)."""
    m = axes.shape[0]
    o = _layout(m, u.shape[0])[3]  # the scalars (CYCLE_SCALARS)
    mo = o + _N_SCALARS  # the measured motion, then the pose
    out = np.empty(mo + m + 7)
    p, v = state[0:2], state[2:4]
    if not (math.isfinite(a0) and math.isfinite(a1) and math.isfinite(a2)):
        return BAD_TARGET, out
    for i in range(m):
        if not math.isfinite(steer[i]):
            return BAD_STEER, out
    if not (dt > 0.0 and math.isfinite(dt)):
        return BAD_DT, out
    if mode == MODE_TWIST:  # icm_from_twist
        z = a2 * c[_C_D_MAX]
        lin = math.hypot(a0, a1)
        t_rho = math.hypot(lin, z)
        t_phi = _wrap(math.atan2(a1, a0))
        t_theta = math.atan2(z, lin)
    else:
        t_rho, t_phi, t_theta = a0, a1, a2
    if not (math.isfinite(t_rho) and math.isfinite(t_phi) and math.isfinite(t_theta)):
        return BAD_TARGET_ICM, out
    t_phi = _wrap(t_phi)
    if mode != MODE_ICM_AS_GIVEN:  # nearer_antipode
        o_phi = _wrap(t_phi + _PI)
        if math.hypot(_wrap(o_phi - p[0]), -t_theta - p[1]) < math.hypot(
            _wrap(t_phi - p[0]), t_theta - p[1]
        ):
            t_rho, t_phi, t_theta = -t_rho, o_phi, -t_theta
        if abs(t_rho) == 0.0:
            t_rho, t_phi, t_theta = 0.0, p[0], p[1]
    p_cmd = np.empty(2)
    p_cmd[0] = t_phi
    p_cmd[1] = t_theta
    force = np.empty(2)
    plan = np.empty((u.shape[0], 2))
    _ppf_step(
        u,
        p,
        v,
        p_cmd,
        tracking,
        p1,
        p2,
        v_all,
        images_m2t,
        images_sq,
        images_one,
        ppf_consts,
        counts,
        force,
        plan,
    )
    guard = not (math.isfinite(force[0]) and math.isfinite(force[1]))
    for k in range(plan.shape[0]):
        if not (math.isfinite(plan[k, 0]) and math.isfinite(plan[k, 1])):
            guard = True
    if guard:  # a diverged descent must not reach the wheels: restart it
        u[:, :] = 0.0
        counts[_REST] = 0
        counts[_STATE] = _OK
        force[0] = 0.0
        force[1] = 0.0
        for k in range(plan.shape[0]):
            plan[k, 0] = p[0]
            plan[k, 1] = p[1]
    _cycle_tail(
        t_rho,
        t_phi,
        t_theta,
        steer,
        dt,
        force,
        plan,
        scalars[S_RHO],
        scalars[S_RHO_RATE],
        scalars[S_SIDE_SLIP],
        scalars[S_HOLD] != 0.0,
        state,
        axes,
        c,
        out,
    )
    scalars[S_RHO] = out[o + 5]
    scalars[S_RHO_RATE] = out[o + 6]
    scalars[S_SIDE_SLIP] = out[o + 7]
    scalars[S_HOLD] = out[o + 8]
    flags = 0
    if guard:
        out[o + 9] = 1.0
        flags = FLAG_GUARD
    if not measured_motion_k(axes, c, steer, steer_rate, drive_rate, out, mo):
        return flags + FLAG_DEGENERATE_FIT, out
    if not odometry_k(odo, out[mo + m], out[mo + m + 1], out[mo + m + 2], odo_dt):
        return flags + FLAG_BAD_ODOMETRY, out
    po = mo + m + 4
    out[po] = odo[O_X]
    out[po + 1] = odo[O_Y]
    out[po + 2] = odo[O_YAW]
    row = head[W_NEXT]
    window[row, 0] = out[mo + m + 3]
    window[row, 1] = out[o + 3]
    window[row, 2] = out[o + 2]
    window[row, 3] = out[o + 1]
    head[W_NEXT] = (row + 1) % window.shape[0]
    head[W_COUNT] = min(head[W_COUNT] + 1, window.shape[0])
    return flags, out


class CompiledCycle:
    """The constants of `service_cycle_k` and `cycle_tail_k` for one BaseController (undercarriage,
    gains, limits or None) and the output layouts by plan length."""

    def __init__(
        self,
        undercarriage: Undercarriage,
        params: ControllerParams,
        limits: MotionLimits | None,
        lateral_slip_allowed: float,
        measured_weight: float = 0.6,
    ) -> None:
        uc = undercarriage
        g = uc.steer_servo
        relaxation = np.array(SOFT_RELAXATION, dtype=np.float64)
        c = np.zeros(_C_SIZE + relaxation.size)  # the relaxation factors at the end
        c[_C_SIZE:] = relaxation
        c[_C_D_MAX] = uc.d_max
        c[_C_OFFSET] = uc.wheel_offset
        c[_C_RADIUS] = uc.wheel_radius
        c[_C_COUPLING] = uc.drive_coupling_factor
        c[_C_MAX_DRIVE_RATE] = uc.max_drive_rate
        c[_C_MEASURED_WEIGHT] = measured_weight
        c[_C_SPRING] = g.spring
        c[_C_DAMPING] = g.damping
        c[_C_VIRTUAL_MASS] = g.virtual_mass
        c[_C_SERVO_ACCEL] = g.max_accel
        c[_C_SERVO_RATE] = min(g.max_rate, uc.max_steer_rate)
        c[_C_RHO_STIFFNESS] = params.rho_stiffness
        c[_C_RHO_DAMPING] = params.rho_damping
        c[_C_RHO_MASS] = params.rho_mass
        c[_C_MASS] = params.m
        c[_C_LATERAL_SLIP] = lateral_slip_allowed
        if limits is not None:
            c[_C_LIMITED] = 1.0
            c[_C_STEER_RATE] = limits.steer_rate
            c[_C_STEER_ACCEL] = limits.steer_accel
            c[_C_DRIVE_ACCEL] = limits.drive_accel
            c[_C_RHO_JERK] = limits.rho_jerk
            c[_C_LEAD] = limits.measurement_lead
        self.consts = c
        self.axes = np.ascontiguousarray(uc.steer_axes, dtype=np.float64)
        self.num_wheels = uc.num_wheels
        self._layouts: dict[int, CycleLayout] = {}
        #: The layout of a cycle with the compiled PPF (its plan: the horizon).
        self.ppf_layout = self.layout(params.horizon)

    def layout(self, n: int) -> CycleLayout:
        """The output layout for a plan of n rows."""
        lay = self._layouts.get(n)
        if lay is None:
            lay = self._layouts[n] = CycleLayout(self.num_wheels, n)
        return lay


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
    # the whole cycle (limited; the types are the same unlimited), fused and after a
    # controller that is not compiled
    cycle = CompiledCycle(
        undercarriage, params, MotionLimits.from_undercarriage(undercarriage), 0.03
    )
    state = [np.zeros(4 + 3 * m)]
    meas = np.zeros(m)
    args = (cycle.axes, cycle.consts)
    # the service's one-call cycle (state, odometry and agreement window thrown away)
    service_cycle_k(
        MODE_TWIST,
        0.1,
        0.0,
        0.1,
        meas,
        z,
        z,
        0.01,
        0.01,
        np.zeros(4),
        np.zeros(4 + 3 * m),
        *args,
        *ctl.kernel_args,
        np.zeros(5),
        np.zeros((2, 4)),
        np.zeros(2, dtype=np.int64),
    )
    out = np.empty(cycle.layout(0).size)
    plan = np.zeros((0, 2))
    cycle_tail_k(
        0.1, 0.0, 0.1, meas, 0.01, np.zeros(2), plan, 0.0, 0.0, 0.0, False, *state, *args, out
    )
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
    "measured_motion_k",
    "mid_step_jacobian_k",
    "odometry_k",
    "ppf_finish_terms",
    "ppf_iterate",
    "rho_rate_limit_k",
    "service_cycle_k",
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
