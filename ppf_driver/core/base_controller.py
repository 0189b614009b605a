"""One control cycle of the base: target twist -> ICM controller -> wheel-module commands.

    target twist --icm_from_twist, nearer_antipode--> target ICM (rho, phi, theta)
    --PF/MPC/PPF on (phi, theta)--> the ICM velocity the controller wants
    --limits (icm_velocity_bounds with the servo's own feedback change, curvature_speed_cap,
      project_velocity)--> the ICM velocity the steering servos and drives execute (fed
      back: the controller's state)
    --rho law within the drive ramps (speed target capped while wheels lag)--> rho, rho'
    --twist_from_icm--> twist --wheel_states_from_twist (flip hysteresis)--> steering targets
    --eq. 4 Jacobian at the mid-step ICM--> steering-rate demand --steer_servo_step (demand
      fed forward)--> steering-rate commands --rolling_for_headings (the headings the
      wheels have)--> rolling --drive_rates_from_rolling--> drive commands
    --desaturation_scale--> one factor on rho (fed back into the rho state: no wind-up)
    measured angles --icm_fit--> measured ICM, inconsistency, disagreement (reported)

`limits=None` with `unlimited=True` runs the chain without the limits (for comparisons).

Backend (`params.backend`, `ppf_driver.core.backend`): numpy runs the functions named above;
compiled runs their numba twins (`ppf_driver.core.compiled`), with the PPF the whole cycle in
one kernel call (`compiled.service_cycle_k`: inputs checked there, the state updated in place, the
command's arrays views of one new output array; `_step_compiled`), with another controller its
step and then `compiled.cycle_tail_k`; compiled or loaded from numba's cache in the
constructor (`startup_compile_s`), so no cycle waits for a compiler.

Pure: no clock, no I/O; dt is passed in. Angles rad, rates rad/s, rho and twist m/s (wz rad/s).
The steering targets come from the ICM direction (rho = +1), so a reversal (rho changing
sign through zero, the antipode) and a stop (rho = 0) keep every wheel where it is.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ppf_driver.core.angles import wrap_angle, wrap_float
from ppf_driver.core.backend import resolve_backend
from ppf_driver.core.controllers import (
    ControllerBackend,
    ControllerKind,
    ControllerParams,
    IcmController,
    IcmStep,
    RhoLaw,
    ZoneField,
    make_controller,
)
from ppf_driver.core.controllers.limits import (
    MotionLimits,
    curvature_speed_cap,
    icm_velocity_bounds,
    mid_step_jacobian,
    project_velocity,
    rho_rate_limit,
)
from ppf_driver.core.icm import (
    icm_from_twist,
    nearer_antipode,
    twist_from_icm,
)
from ppf_driver.core.kinematics import steer_rate_jacobian, wheel_states_from_twist
from ppf_driver.core.slip import icm_disagreement, icm_fit, slip_fit
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.core.validation import FloatArray, as_finite_array, as_positive_float
from ppf_driver.core.wheel_modules import (
    desaturation_scale,
    drive_rates_from_rolling,
    lateral_slip,
    rolling_for_headings,
    servo_feedback_change,
    steer_servo_step,
)

logger = logging.getLogger(__name__)

#: Largest steering-angle mismatch (rad) for which measured angles count as one ICM.
ICM_CONSISTENCY_TOLERANCE = 0.05
#: Side slip (m/s) a lagging wheel may take: the speed target is capped so that no wheel's
#: axis would slide faster than this across its heading (within the drive ramps).
LATERAL_SLIP_ALLOWED = 0.03

#: The cycle's target: a twist (`step`), an ICM with the antipode choice, an ICM as given
#: (`step_icm`); the codes of `compiled.MODE_TWIST`, `MODE_ICM`, `MODE_ICM_AS_GIVEN`.
_MODE_TWIST, _MODE_ICM, _MODE_ICM_AS_GIVEN = 0, 1, 2
_NAMES = ("target_twist", "target_icm", "target_icm")
_F64 = np.dtype(np.float64)


@dataclass(frozen=True)
class CycleCommand:
    """Everything one control cycle decided (numpy arrays, SI units; M wheels, N horizon).

    target_icm (3,): rho, phi, theta of the target after the antipode choice.
    icm, icm_rate (3,): commanded rho, phi, theta and their rates (after desaturation).
    twist (3,): vx, vy, wz of the commanded ICM state.
    predicted (N, 2): predicted (phi, theta) over the horizon ((0, 2) for PF), phi wrapped.
    steer_target (M,): steering angles the ICM needs (IK with flip hysteresis).
    steer_rate_demand (M,): steering rates the ICM motion demands (eq. 4, before limiting).
    steer_rate_cmd (M,): output of the steering servos (rad/s at the wheel).
    rolling_cmd (M,): wheel rolling rates; drive_rate_cmd (M,): incl. the coupling.
    desaturation: the ratio-preserving scale applied (1.0 = none).
    steer_error (M,): wrap(steer_target - measured angle) (rad).
    agreement_scale: the factor on the speed target this cycle because the wheels lag their
    targets (1.0 = none; `LATERAL_SLIP_ALLOWED`).
    icm_measured (2,): (phi, theta) that fits the measured angles best (of its two
    representations the one nearer the commanded ICM, `slip.icm_fit`); steer_inconsistency:
    the largest angle error of a wheel against it (rad); icm_disagreement: the angle between
    the commanded and that ICM direction, modulo the antipode (rad).
    limited: whether the servo/drive limits changed the ICM velocity the controller chose.

    On the compiled backend the arrays are views of one array made for this cycle (never
    written again: a command may be kept); treat them as read-only on either backend.
    """

    target_icm: FloatArray
    icm: FloatArray
    icm_rate: FloatArray
    twist: FloatArray
    predicted: FloatArray
    steer_target: FloatArray
    steer_rate_demand: FloatArray
    steer_rate_cmd: FloatArray
    rolling_cmd: FloatArray
    drive_rate_cmd: FloatArray
    desaturation: float
    steer_error: FloatArray
    agreement_scale: float
    icm_measured: FloatArray
    steer_inconsistency: float
    icm_disagreement: float
    limited: bool


class CompiledCycleCommand(CycleCommand):
    """The CycleCommand of a compiled service cycle (`BaseController.service_kernel`): each
    field is read from that cycle's output array `_out` when asked (a view of it, or a
    float), so a cycle whose command nobody reads but the set points builds none of it.
    The output array is new every cycle and never written again. The same fields as
    CycleCommand (`dataclasses.fields` and `asdict` work on it; `command()` is the plain
    CycleCommand). One subclass per output layout, `for_layout`, has the fields' places
    fixed; an instance is made without an __init__ call (the loop pays for each call):
    ``cmd = object.__new__(cls); object.__setattr__(cmd, "_out", out)``, or `of`."""

    __slots__ = ("_out",)
    _out: FloatArray

    @classmethod
    def for_layout(cls, layout: Any) -> type[CompiledCycleCommand]:
        """The subclass for outputs of that `compiled.CycleLayout`."""

        def view(where: slice) -> property:
            return property(lambda self: self._out[where])

        def scalar(k: int) -> property:
            at = layout.scalars.start + k
            return property(lambda self: float(self._out[at]))

        wheels, plan, n = layout.wheels, layout.plan, layout.n
        limited_at = layout.scalars.start + 4
        body: dict[str, Any] = {
            "__slots__": (),
            "target_icm": view(slice(0, 3)),
            "icm": view(slice(3, 6)),
            "icm_rate": view(slice(6, 9)),
            "twist": view(slice(9, 12)),
            "predicted": property(lambda self: self._out[plan].reshape(n, 2)),
            "steer_target": view(wheels[0]),
            "steer_rate_demand": view(wheels[1]),
            "steer_rate_cmd": view(wheels[2]),
            "rolling_cmd": view(wheels[3]),
            "drive_rate_cmd": view(wheels[4]),
            "steer_error": view(wheels[5]),
            "icm_measured": view(layout.measured),
            "desaturation": scalar(0),
            "agreement_scale": scalar(1),
            "steer_inconsistency": scalar(2),
            "icm_disagreement": scalar(3),
            "limited": property(lambda self: bool(self._out[limited_at] != 0.0)),
        }
        sub: type[CompiledCycleCommand] = type(cls.__name__, (cls,), body)
        return sub

    @staticmethod
    def of(kind: type[CompiledCycleCommand], out: FloatArray) -> CompiledCycleCommand:
        """The command of the output `out` (a `for_layout` subclass `kind`)."""
        command = object.__new__(kind)
        object.__setattr__(command, "_out", out)
        return command

    def command(self) -> CycleCommand:
        """The same command as a plain CycleCommand."""
        return CycleCommand(**{f: getattr(self, f) for f in CycleCommand.__dataclass_fields__})


class _ArrayRhoLaw(RhoLaw):
    """RhoLaw whose state (rho, rho') is slots 0 and 1 of an array (the compiled backend's
    scalar state, which the service's compiled cycle updates in place)."""

    def __init__(self, params: ControllerParams, scalars: FloatArray) -> None:
        self._scalars = scalars
        super().__init__(params)

    @property
    def rho(self) -> float:
        return float(self._scalars[0])

    @rho.setter
    def rho(self, value: float) -> None:
        self._scalars[0] = value

    @property
    def rate(self) -> float:
        return float(self._scalars[1])

    @rate.setter
    def rate(self, value: float) -> None:
        self._scalars[1] = value


def icm_from_steer_angles(
    undercarriage: Undercarriage,
    steer: ArrayLike,
    tolerance: float = ICM_CONSISTENCY_TOLERANCE,
) -> FloatArray | None:
    """(phi, theta) of the one ICM all steering angles agree with, or None if they do not.

    Each wheel's heading must be parallel to its axis velocity (vx - wz*y_i, vy + wz*x_i);
    that is one linear equation per wheel in (vx, vy, wz*d_max), solved by SVD. The angles are
    consistent if every wheel whose axis moves is within `tolerance` (rad, modulo pi).
    """
    m = undercarriage.num_wheels
    s = as_finite_array(steer, "steer", (m,))
    x, y = undercarriage.steer_axes[:, 0], undercarriage.steer_axes[:, 1]
    c, sn = np.cos(s), np.sin(s)
    rows = np.stack([sn, -c, (-y * sn - x * c) / undercarriage.d_max], axis=-1)
    _, _, vt = np.linalg.svd(rows)
    t = vt[-1] * np.array([1.0, 1.0, 1.0 / undercarriage.d_max])
    axis_v = np.stack([t[0] - t[2] * y, t[1] + t[2] * x], axis=-1)
    speed = np.hypot(axis_v[:, 0], axis_v[:, 1])
    moving = speed > 1e-6 * max(float(np.max(speed)), 1e-300)
    sin_err = np.abs(axis_v[:, 0] * sn - axis_v[:, 1] * c)
    if not np.all(sin_err[moving] <= math.sin(tolerance) * speed[moving]):
        return None
    return np.asarray(icm_from_twist(t, undercarriage.d_max)[1:], dtype=np.float64)


_COMPILED: Any = None


def _kernels() -> Any:
    """The compiled module (imported once a compiled BaseController exists; a module
    function rather than an attribute, so that a BaseController can be deep-copied)."""
    global _COMPILED
    if _COMPILED is None:
        from ppf_driver.core import compiled

        _COMPILED = compiled
    return _COMPILED


class BaseController:
    """The whole control chain of one base (pure; not thread-safe: one caller per instance).

    Parameters
    ----------
    undercarriage: geometry and limits.
    params: every gain (`ControllerParams`).
    kind: which ICM controller (PPF by default).
    limits: what the ICM motion may demand of the wheel modules (default: from the
    undercarriage, `MotionLimits.from_undercarriage`); None in `unlimited` studies only.
    """

    def __init__(
        self,
        undercarriage: Undercarriage,
        params: ControllerParams,
        kind: ControllerKind = ControllerKind.PPF,
        limits: MotionLimits | None = None,
        *,
        unlimited: bool = False,
    ) -> None:
        if not isinstance(kind, ControllerKind):
            raise ValueError(f"kind: expected a ControllerKind, got {kind!r}")
        self.undercarriage = undercarriage
        self.params = params
        self.kind = kind
        self.zones = ZoneField.for_undercarriage(undercarriage, params)
        self.controller: IcmController = make_controller(kind, self.zones, params)
        self.rho_law = RhoLaw(params)
        self.limits: MotionLimits | None = (
            None if unlimited else (limits or MotionLimits.from_undercarriage(undercarriage))
        )
        #: NUMPY or COMPILED (`params.backend` resolved); compile time at start-up (s).
        self.backend = resolve_backend(params.backend)
        self.startup_compile_s = 0.0
        # the compiled cycle's constants (compiled backend only; `_step_compiled`)
        self._compiled = False
        self._cycle: Any = None
        if self.backend is ControllerBackend.COMPILED:
            compiled = _kernels()
            self.startup_compile_s = compiled.warm_up(undercarriage, params)
            logger.info(
                "compiled controller kernels ready in %.2f s (compiled or loaded from the cache)",
                self.startup_compile_s,
            )
            self._compiled = True
            if kind is ControllerKind.PPF:
                self.controller = compiled.CompiledPpfController(self.zones, params)
            self._cycle = compiled.CompiledCycle(
                undercarriage, params, self.limits, LATERAL_SLIP_ALLOWED
            )
        #: How often the descent diverged and was restarted (see `step_icm`).
        self.divergences = 0
        # rho, rho', the side slip per m/s of rho and the hold flag (`compiled.S_` slots):
        # one array, which the service's compiled cycle updates in place (the rho law's
        # state is a view of it on the compiled backend)
        self._scalars = np.zeros(4)
        if self._compiled:
            self.rho_law = _ArrayRhoLaw(params, self._scalars)
        # After a reset from angles that agree on no ICM the wheels stay where they are until
        # the first motion is commanded.
        self._hold_wheels = False
        # The state (p, v, steer_target, steer_rate_cmd, demand; the properties below are
        # views of it): one array, updated in place (the compiled cycle writes it).
        m = undercarriage.num_wheels
        self._state = np.zeros(4 + 3 * m)
        self._steer_target[:] = undercarriage.neutral_steer
        self._side_slip_per_rho = 0.0
        self._meas = np.zeros(m)  # the compiled cycle's copy of the measured angles
        self._sink: tuple[Any, ...] | None = None  # see _step_compiled

    # ------------------------------------------------------------------ state
    @property
    def _side_slip_per_rho(self) -> float:
        """Last cycle's largest side slip per m/s of rho (a slot of the scalar state)."""
        return float(self._scalars[2])

    @_side_slip_per_rho.setter
    def _side_slip_per_rho(self, value: float) -> None:
        self._scalars[2] = value

    @property
    def _hold_wheels(self) -> bool:
        """The wheels are held where they stand (a slot of the scalar state)."""
        return bool(self._scalars[3] != 0.0)

    @_hold_wheels.setter
    def _hold_wheels(self, value: bool) -> None:
        self._scalars[3] = 1.0 if value else 0.0

    @property
    def _p(self) -> FloatArray:
        """The commanded (phi, theta) (a view of the state)."""
        return self._state[0:2]

    @property
    def _v(self) -> FloatArray:
        """The commanded (phi', theta') (a view of the state)."""
        return self._state[2:4]

    @property
    def _steer_target(self) -> FloatArray:
        """The last steering targets (M,) (a view of the state)."""
        m = self.undercarriage.num_wheels
        return self._state[4 : 4 + m]

    @property
    def _steer_rate_cmd(self) -> FloatArray:
        """The last steering-rate commands (M,) (a view of the state)."""
        m = self.undercarriage.num_wheels
        return self._state[4 + m : 4 + 2 * m]

    @property
    def _demand(self) -> FloatArray:
        """The last eq. 4 steering-rate demand (M,) (a view of the state)."""
        m = self.undercarriage.num_wheels
        return self._state[4 + 2 * m :]

    @property
    def icm_state(self) -> FloatArray:
        """Current commanded (rho, phi, theta) (copy)."""
        return np.array([self.rho_law.rho, self._p[0], self._p[1]])

    @property
    def icm_rate_state(self) -> FloatArray:
        """Current (rho', phi', theta') (copy)."""
        return np.array([self.rho_law.rate, self._v[0], self._v[1]])

    def reset(self, steer_measured: ArrayLike) -> None:
        """Start from the measured steering angles with zero motion.

        The ICM is taken from the angles if they agree on one (`icm_from_steer_angles`), else
        the last ICM is held and so are the wheels, until the first motion is commanded; the
        steering targets start at the measured angles.
        """
        meas = as_finite_array(steer_measured, "steer_measured", (self.undercarriage.num_wheels,))
        icm = icm_from_steer_angles(self.undercarriage, meas)
        self._hold_wheels = icm is None
        if icm is None:
            logger.info("measured steering angles agree on no ICM: holding %s", self._p)
        else:
            # Either representation fits the angles; keep the one nearer the held ICM.
            self._p[:] = nearer_antipode(np.array([1.0, icm[0], icm[1]]), self._p)[1:]
        self._v[:] = 0.0
        self.rho_law.reset()
        self.controller.reset()
        self._steer_target[:] = meas
        self._steer_rate_cmd[:] = 0.0
        self._demand[:] = 0.0
        self._side_slip_per_rho = 0.0

    def stop(self) -> None:
        """Stop at once: rho and all ICM rates to zero, the ICM (and so the wheels) kept.

        (A zero target twist in `step` stops smoothly, also keeping the ICM.)
        """
        self._v[:] = 0.0
        self.rho_law.reset()
        self.controller.reset()
        self._steer_rate_cmd[:] = 0.0
        self._demand[:] = 0.0

    # ------------------------------------------------------------------ one cycle
    def step(self, target_twist: ArrayLike, steer_measured: ArrayLike, dt: float) -> CycleCommand:
        """One cycle towards `target_twist` (vx, vy, wz) from the measured steering angles."""
        if self._cycle is not None:
            return self._step_compiled(_MODE_TWIST, target_twist, steer_measured, dt)
        target, meas, step_dt = self._checked(_MODE_TWIST, target_twist, steer_measured, dt)
        return self._step_numpy(target, meas, step_dt, choose_antipode=True)

    def step_icm(
        self,
        target_icm: ArrayLike,
        steer_measured: ArrayLike,
        dt: float,
        *,
        choose_antipode: bool = True,
    ) -> CycleCommand:
        """One cycle towards a target (rho, phi, theta); with choose_antipode the nearer of
        it and its antipode (a zero-rho target keeps the ICM). Without it the target is taken
        as given (the paper's Fig. 5 study steers (phi, theta) directly)."""
        mode = _MODE_ICM if choose_antipode else _MODE_ICM_AS_GIVEN
        if self._cycle is not None:
            return self._step_compiled(mode, target_icm, steer_measured, dt)
        target, meas, step_dt = self._checked(mode, target_icm, steer_measured, dt)
        return self._step_numpy(target, meas, step_dt, choose_antipode=choose_antipode)

    def _checked(
        self, mode: int, target: ArrayLike, steer_measured: ArrayLike, dt: float
    ) -> tuple[FloatArray, FloatArray, float]:
        """The checked inputs of a cycle (each bad one raises ValueError naming it, in this
        order: target_twist, steer_measured, dt, target_icm): the target ICM (a new array,
        phi not yet wrapped), the measured angles (a copy) and dt."""
        if mode == _MODE_TWIST:
            twist = as_finite_array(target, "target_twist", (3,))
            target = icm_from_twist(twist, self.undercarriage.d_max)
        m = self.undercarriage.num_wheels
        meas = np.array(as_finite_array(steer_measured, "steer_measured", (m,)))
        step_dt = as_positive_float(dt, "dt")
        return as_finite_array(target, "target_icm", (3,)).copy(), meas, step_dt

    def _choose_target(self, target: FloatArray, choose_antipode: bool) -> FloatArray:
        """The target with phi wrapped and (choose_antipode) the nearer antipode."""
        target[1] = wrap_float(float(target[1]))
        return nearer_antipode(target, self._p) if choose_antipode else target

    def _controller_step(self, target: FloatArray) -> IcmStep:
        """The ICM controller's step on (phi, theta), guarded: a diverged descent (a
        non-finite force or plan) restarts the controller and gives no force."""
        result = self.controller.step(self._p, self._v, target[1:])
        force = result.force
        if not np.all(np.isfinite(force)) or not np.all(np.isfinite(result.predicted)):
            # A diverged descent (step width too large) must not reach the wheels.
            self._count_restart(force)
            self.controller.reset()
            plan = np.repeat(self._p[None, :], result.predicted.shape[0], 0)
            result = IcmStep(np.zeros(2), plan)
        return result

    def _count_restart(self, force: Any) -> None:
        self.divergences += 1
        log = logger.warning if self.divergences == 1 else logger.debug
        log(
            "%s controller diverged (force %s, %d times): restarting it",
            self.kind,
            force,
            self.divergences,
        )

    def _step_compiled(
        self, mode: int, target: ArrayLike, steer_measured: ArrayLike, dt: float
    ) -> CycleCommand:
        """The cycle on the compiled backend: with the compiled PPF one kernel call
        (`compiled.service_cycle_k`, the same kernel as the service's, its measured motion,
        odometry and agreement row thrown away: one kernel to compile) from the inputs to
        the output; with any other controller its
        step here, then `compiled.cycle_tail_k`. The inputs are checked in the kernel
        (float64 arrays of the right shape and a float dt come in as they are; anything
        else is checked and converted first); a refused input is checked again the numpy
        way, which raises the same ValueError as the numpy backend, and nothing changes."""
        k = _COMPILED
        meas = self._meas
        if (
            type(target) is np.ndarray
            and target.dtype is _F64
            and target.shape == (3,)
            and type(steer_measured) is np.ndarray
            and steer_measured.dtype is _F64
            and steer_measured.shape == meas.shape
            and type(dt) is float
        ):
            a0, a1, a2 = target.tolist()
            meas[:] = steer_measured
        else:
            checked = as_finite_array(target, _NAMES[mode], (3,))
            a0, a1, a2 = checked.tolist()
            meas[:] = as_finite_array(steer_measured, "steer_measured", meas.shape)
            dt = as_positive_float(dt, "dt")
        ctl: Any = self.controller
        if type(ctl) is not k.CompiledPpfController:
            return self._step_other_compiled(mode, target, steer_measured, dt)
        sink = self._sink
        if sink is None:  # the measured motion, odometry and agreement row nobody reads
            z = np.zeros(meas.shape[0])
            sink = self._sink = (z, np.zeros(5), np.zeros((1, 4)), np.zeros(2, dtype=np.int64))
        code, out = k.service_cycle_k(
            mode,
            a0,
            a1,
            a2,
            meas,
            sink[0],
            sink[0],
            dt,
            0.0,
            self._scalars,
            self._state,
            self._cycle.axes,
            self._cycle.consts,
            *ctl.kernel_args,
            *sink[1:],
        )
        if code != k.CYCLE_OK and code < k.FLAG_GUARD:
            self._checked(mode, target, steer_measured, dt)  # raises, naming the input
            raise RuntimeError(f"compiled cycle refused inputs the checks pass (code {code})")
        return self._command(out, self._cycle.ppf_layout)

    def _step_other_compiled(
        self, mode: int, target: ArrayLike, steer_measured: ArrayLike, dt: float
    ) -> CycleCommand:
        """`_step_compiled` with a controller that is not compiled (PF, MPC, any other)."""
        k = _kernels()
        checked, meas, step_dt = self._checked(mode, target, steer_measured, dt)
        chosen = self._choose_target(checked, mode != _MODE_ICM_AS_GIVEN)
        result = self._controller_step(chosen)
        plan = np.array(result.predicted, dtype=np.float64, order="C")
        lay = self._cycle.layout(plan.shape[0])
        out = np.empty(lay.size)
        r, ph, th = chosen.tolist()
        k.cycle_tail_k(
            r,
            ph,
            th,
            meas,
            step_dt,
            np.array(result.force, dtype=np.float64),
            plan,
            self.rho_law.rho,
            self.rho_law.rate,
            self._side_slip_per_rho,
            self._hold_wheels,
            self._state,
            self._cycle.axes,
            self._cycle.consts,
            out,
        )
        return self._command(out, lay)

    def _command(self, out: FloatArray, lay: Any) -> CycleCommand:
        """The CycleCommand of a compiled cycle's output `out` (`compiled.CycleLayout`):
        its arrays are views of `out`, which is new every cycle; the scalars' state goes
        back into the rho law and the controller."""
        desat, agreement, incons, disagreement, limited, rho, rate, side, hold, guard = out[
            lay.scalars
        ].tolist()
        self.rho_law.rho = rho
        self.rho_law.rate = rate
        self._side_slip_per_rho = side
        self._hold_wheels = hold != 0.0
        if guard != 0.0:
            self._count_restart("not finite")
        target_icm, icm, icm_rate, twist = out[:12].reshape(4, 3)
        steer_target, demand, steer_rate, rolling, drive_rate, steer_error = out[
            lay.wheel_block
        ].reshape(6, lay.m)
        # The frozen dataclass's __init__ sets each of the 17 fields through
        # object.__setattr__: a few microseconds a cycle that one dict update avoids (the
        # fields are the same, `dataclasses.fields` and `replace` work on it as on any).
        cmd = object.__new__(CycleCommand)
        cmd.__dict__.update(
            target_icm=target_icm,
            icm=icm,
            icm_rate=icm_rate,
            twist=twist,
            predicted=out[lay.plan].reshape(lay.n, 2),
            steer_target=steer_target,
            steer_rate_demand=demand,
            steer_rate_cmd=steer_rate,
            rolling_cmd=rolling,
            drive_rate_cmd=drive_rate,
            desaturation=desat,
            steer_error=steer_error,
            agreement_scale=agreement,
            icm_measured=out[lay.measured],
            steer_inconsistency=incons,
            icm_disagreement=disagreement,
            limited=limited != 0.0,
        )
        return cmd

    def _step_numpy(
        self, target: FloatArray, meas: FloatArray, step_dt: float, *, choose_antipode: bool
    ) -> CycleCommand:
        """The cycle on the numpy backend (the reference) from checked inputs."""
        uc = self.undercarriage
        target = self._choose_target(target, choose_antipode)

        # (phi, theta): the ICM controller; explicit Euler as in its prediction model.
        result = self._controller_step(target)
        force = result.force
        p_new = self._p + step_dt * self._v
        v_new = self._v + (step_dt / self.params.m) * force
        p_new[0] = wrap_float(float(p_new[0]))
        # Keep theta on its chart: |theta| <= pi/2, no motion further out.
        if abs(p_new[1]) >= math.pi / 2:
            p_new[1] = math.copysign(math.pi / 2, p_new[1])
            if v_new[1] * p_new[1] > 0:
                v_new[1] = 0.0
        lim = self.limits
        if lim is None:
            rho, rho_rate = self.rho_law.step(float(target[0]), step_dt)
            agreement = 1.0
        else:
            # Supervision: while the wheels lag their targets (last cycle's side slip per m/s
            # of rho), the speed target is capped; rho follows within the drive ramps.
            cap = LATERAL_SLIP_ALLOWED / max(self._side_slip_per_rho, 1e-12)
            rho_cmd = min(max(float(target[0]), -cap), cap)
            agreement = 1.0 if target[0] == 0.0 else abs(rho_cmd / target[0])
            max_rate = rho_rate_limit(uc, lim, p_new)
            rho, rho_rate = self.rho_law.step(
                rho_cmd, step_dt, max_rate=max_rate, max_jerk=lim.rho_jerk
            )

        # Wheels from the ICM direction: rho scales the rolling, its sign reverses it.
        direction = twist_from_icm(np.array([1.0, p_new[0], p_new[1]]), uc.d_max)
        if self._hold_wheels and target[0] == 0.0 and rho == 0.0:
            steer_target, unit_rolling = meas.copy(), np.zeros_like(meas)
        else:
            self._hold_wheels = False
            steer_target, unit_rolling = wheel_states_from_twist(
                uc, direction, self._steer_target, meas
            )
        # The measured angles are `measurement_lead` old: compare the target with where the
        # wheels are now (extrapolated with the last command).
        now = meas if lim is None else meas + lim.measurement_lead * self._steer_rate_cmd
        if lim is None:
            jac = steer_rate_jacobian(uc, p_new[0], p_new[1])
        else:
            # eq. 4 at the middle of the step (the ICM moves on by dt*v over it; the last
            # executed v predicts where): the rate fed forward is the step's mean steering
            # rate, not its rate at the start, which left a lag wherever J changes fast.
            jac = mid_step_jacobian(uc, p_new, self._v, step_dt)
        limited = False
        if lim is not None:
            # What the servo's feedback adds this step does not depend on the plan: the plan
            # gets the rest of max_rate and max_accel (`icm_velocity_bounds`).
            feedback = servo_feedback_change(
                uc, steer_target, now, self._steer_rate_cmd, self._demand, step_dt
            )
            bounds = icm_velocity_bounds(
                uc,
                lim,
                p_new,
                jac,
                self._demand,
                rho,
                rho_rate,
                step_dt,
                feedback_change=feedback,
                steer_rate_prev=self._steer_rate_cmd,
            )
            speed = float(np.hypot(v_new[0], v_new[1]))
            cap = curvature_speed_cap(uc, lim, p_new, v_new)
            v_want = v_new * (cap / speed) if speed > cap else v_new
            v_lim, _ = project_velocity(bounds, v_want)
            limited = bool(np.any(np.abs(v_lim - v_new) > 1e-12))
            v_new = v_lim
        self._p[:] = p_new
        self._v[:] = v_new

        with np.errstate(invalid="ignore"):
            demand = np.where(np.all(np.isfinite(jac), axis=1), jac @ v_new, 0.0)
        feedforward = None if lim is None else demand
        servo = steer_servo_step(
            uc,
            steer_target,
            now,
            self._steer_rate_cmd,
            step_dt,
            feedforward=feedforward,
            feedforward_prev=None if lim is None else self._demand,
        )
        # Roll for the headings the wheels have over this step, not for the targets; slow
        # down while a lagging wheel would slide sideways.
        heading = now + 0.5 * step_dt * servo
        self._side_slip_per_rho = float(np.max(lateral_slip(uc, direction, heading)))
        if self._hold_wheels:
            rolling = np.zeros_like(meas)
        elif lim is None:
            rolling = rho * unit_rolling
        else:
            # the twist in the middle of the step (rho and the ICM move on)
            mid = np.array([rho + 0.5 * step_dt * rho_rate, *(p_new + 0.5 * step_dt * v_new)])
            rolling = rolling_for_headings(uc, twist_from_icm(mid, uc.d_max), heading)
        scale = desaturation_scale(uc, rolling)
        if scale < 1.0 and lim is not None:
            # at the drive limit: rho is what the scaled rolling gives, and it stops growing
            rho = float(mid[0]) * scale
            rho_rate = rho_rate * scale if rho_rate * rho < 0 else 0.0
            self.rho_law.rho, self.rho_law.rate = rho, rho_rate
            rolling = rolling * scale
        elif scale < 1.0:
            self.rho_law.scale(scale)
            rho, rho_rate = self.rho_law.rho, self.rho_law.rate
            rolling = rolling * scale
        icm = np.array([rho, p_new[0], p_new[1]])
        self._steer_target[:] = steer_target
        self._steer_rate_cmd[:] = servo
        self._demand[:] = demand
        icm_meas, inconsistency = icm_fit(uc, meas, near=p_new)
        predicted = result.predicted.copy()
        predicted[:, 0] = wrap_angle(predicted[:, 0])
        return CycleCommand(
            target_icm=target,
            icm=icm,
            icm_rate=np.array([rho_rate, v_new[0], v_new[1]]),
            twist=twist_from_icm(icm, uc.d_max),
            predicted=predicted,
            steer_target=steer_target.copy(),
            steer_rate_demand=demand,
            steer_rate_cmd=servo.copy(),
            rolling_cmd=rolling,
            drive_rate_cmd=drive_rates_from_rolling(uc, rolling, servo),
            desaturation=float(scale),
            steer_error=wrap_angle(steer_target - meas),
            agreement_scale=float(agreement),
            icm_measured=icm_meas,
            steer_inconsistency=float(inconsistency),
            icm_disagreement=float(icm_disagreement(p_new, icm_meas)),
            limited=limited,
        )

    def service_kernel(
        self, odometry: FloatArray, window: FloatArray, head: Any
    ) -> tuple[Any, tuple[Any, ...], Any] | None:
        """The service's one-call cycle (compiled backend with the compiled PPF; else None):
        (kernel, args, layout) for `compiled.service_cycle_k`, which is called as
        ``code, out = kernel(mode, a0, a1, a2, steer, steer_rate, drive_rate, dt,
        odometry_dt, *args)`` (out: a new array (layout.size + M + 7,) every cycle):
        the controller's cycle (`step`/`step_icm`, the state here updated in place), the
        measured motion, the odometry on `odometry` (5,) and one row of the agreement
        `window` (W, 4) with its `head` (2,) int64. A trusted path for a caller that builds
        its inputs itself (float64 arrays of shape (M,), float dt; the kernel still refuses
        a non-finite one with its BAD_ code, nothing changed); the output's command is
        `CompiledCycleCommand.for_layout(layout)`, a guard restart `count_guard_restart()`."""
        ctl: Any = self.controller
        if not self._compiled or type(ctl) is not _kernels().CompiledPpfController:
            return None
        args = (
            self._scalars,
            self._state,
            self._cycle.axes,
            self._cycle.consts,
            *ctl.kernel_args,
            odometry,
            window,
            head,
        )
        return _kernels().service_cycle_k, args, self._cycle.ppf_layout

    def count_guard_restart(self) -> None:
        """A compiled service cycle's guard restarted the descent (a non-finite result)."""
        self._count_restart("not finite")

    def slip_residual(
        self, steer: ArrayLike, steer_rate: ArrayLike, drive_rate: ArrayLike
    ) -> float:
        """The slip residual (m/s) of measured wheel states (M,) each: `slip.slip_fit`'s RMS
        (compiled on the compiled backend), for the wheel-agreement monitor."""
        if not self._compiled:
            return float(slip_fit(self.undercarriage, steer, steer_rate, drive_rate)[1])
        uc = self.undercarriage
        m = uc.num_wheels
        return float(
            _kernels().slip_residual_k(
                uc.steer_axes,
                uc.wheel_offset,
                uc.wheel_radius,
                uc.drive_coupling_factor,
                np.array(as_finite_array(steer, "steer", (m,))),
                np.array(as_finite_array(steer_rate, "steer_rate", (m,))),
                np.array(as_finite_array(drive_rate, "drive_rate", (m,))),
            )
        )


__all__ = [
    "ICM_CONSISTENCY_TOLERANCE",
    "BaseController",
    "CompiledCycleCommand",
    "CycleCommand",
    "icm_from_steer_angles",
]
