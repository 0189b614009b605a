"""The measured motion of one cycle: rolling rates, body twist and slip residual in one fit.

The service needs three things from the measured wheel states every cycle: the rolling rates
(`ppf_driver.core.rolling_from_drive_rates`), the body twist that odometry integrates
(`ppf_driver.core.twist_from_wheel_states`) and the slip residual the agreement monitor keeps
(`ppf_driver.core.slip.slip_fit`). The last two are the same least-squares problem (two
no-slip equations per wheel, see `ppf_driver.core.slip`), which the core functions each build
and solve on their own, with generic array code (a pseudo-inverse by SVD for the slip).

`MeasuredMotion` solves it once, in closed form. The normal matrix of the 2M equations is

    [[M, 0, p], [0, M, q], [p, q, R]]    p = sum(off*cos s_i - y_i), q = sum(off*sin s_i + x_i),
                                         R = sum(x_i^2 + y_i^2 + off^2 + 2 off (x_i sin s_i
                                             - y_i cos s_i))

(off: the wheel offset), so the twist follows from one Schur complement, with every constant
of the geometry computed once. Same values as the core functions (a test checks them to
1e-10); a degenerate geometry (a singular normal matrix) falls back to them. Pure: arrays in,
numbers out; the inputs are the driver's measurements (finite by construction).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ppf_driver.core import twist_from_wheel_states
from ppf_driver.core.base_controller import BaseController, CompiledCycleCommand, CycleCommand
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.core.validation import FloatArray
from ppf_driver.service.telemetry import AgreementMonitor, OdometryIntegrator, Pose2D


@dataclass(frozen=True, slots=True, eq=False)
class Motion:
    """rolling (M,) rad/s; twist (3,) (vx, vy, wz) m/s, m/s, rad/s; slip: RMS residual (m/s)
    of the 2M no-slip equations at that twist."""

    rolling: FloatArray
    twist: FloatArray
    slip: float


class MeasuredMotion:
    """Rolling rates, least-squares twist and slip residual of measured wheel states."""

    def __init__(self, undercarriage: Undercarriage) -> None:
        uc = undercarriage
        self.undercarriage = uc
        self._m = uc.num_wheels
        x = np.ascontiguousarray(uc.steer_axes[:, 0], dtype=np.float64)
        y = np.ascontiguousarray(uc.steer_axes[:, 1], dtype=np.float64)
        self._off = float(uc.wheel_offset)
        self._radius = float(uc.wheel_radius)
        self._coupling = float(uc.drive_coupling_factor)
        self._sum_x = float(np.sum(x))
        self._sum_y = float(np.sum(y))
        self._r_const = float(np.sum(x**2 + y**2)) + self._m * self._off**2
        # per wheel (x, y, 2 off x, 2 off y): the fit runs on floats, a few wheels do not
        # pay for numpy's per-call overhead
        self._wheels = tuple(
            zip(
                x.tolist(),
                y.tolist(),
                (2.0 * self._off * x).tolist(),
                (2.0 * self._off * y).tolist(),
                strict=True,
            )
        )

    def step(self, steer: FloatArray, steer_rate: FloatArray, drive_rate: FloatArray) -> Motion:
        """steer (M,) rad, steer_rate and drive_rate (M,) rad/s at the wheel (measured)."""
        rolling = drive_rate - self._coupling * steer_rate
        off, m, radius = self._off, self._m, self._radius
        cos, sin = math.cos, math.sin
        rows = []  # per wheel: cos, sin, third columns of the along / across rows, speed
        g0 = g1 = g2 = sum_c = sum_s = r_var = 0.0
        for (x, y, off2x, off2y), heading, roll in zip(
            self._wheels, steer.tolist(), rolling.tolist(), strict=True
        ):
            c = cos(heading)
            s = sin(heading)
            k_along = s * x - c * y + off
            speed = roll * radius  # right-hand side of the "along" row
            g0 += c * speed
            g1 += s * speed
            g2 += k_along * speed
            sum_c += c
            sum_s += s
            r_var += off2x * s - off2y * c
            rows.append((c, s, k_along, s * y + c * x, speed))
        p = off * sum_c - self._sum_y
        q = off * sum_s + self._sum_x
        r = self._r_const + r_var
        schur = r - (p * p + q * q) / m
        if not schur > 1e-9 * max(r, 1e-300):
            return self._fallback(steer, rolling, steer_rate, drive_rate)
        wz = (g2 - (p * g0 + q * g1) / m) / schur
        vx = (g0 - p * wz) / m
        vy = (g1 - q * wz) / m
        sq = 0.0
        for c, s, k_along, k_across, speed in rows:
            along = c * vx + s * vy + k_along * wz - speed
            across = c * vy - s * vx + k_across * wz
            sq += along * along + across * across
        slip = math.sqrt(sq / (2 * m))
        return Motion(rolling, np.array([vx, vy, wz]), slip)

    def _fallback(
        self,
        steer: FloatArray,
        rolling: FloatArray,
        steer_rate: FloatArray,
        drive_rate: FloatArray,
    ) -> Motion:
        from ppf_driver.core.slip import slip_fit

        twist = twist_from_wheel_states(self.undercarriage, steer, rolling)
        _, rms = slip_fit(self.undercarriage, steer, steer_rate, drive_rate)
        return Motion(rolling, twist, float(rms))


class _OutMotion(Motion):
    """The Motion of a compiled service cycle: read from its output array `_out` when
    asked; one subclass per place in the output (`at`), made as CompiledCycleCommand's."""

    __slots__ = ("_out",)
    _out: FloatArray

    @classmethod
    def at(cls, start: int, m: int) -> type[_OutMotion]:
        """The subclass for rolling (M,) at `start`, then twist (3,), then slip."""
        rolling, twist, slip = (
            slice(start, start + m),
            slice(start + m, start + m + 3),
            start + m + 3,
        )
        body: dict[str, Any] = {
            "__slots__": (),
            "rolling": property(lambda self: self._out[rolling]),
            "twist": property(lambda self: self._out[twist]),
            "slip": property(lambda self: float(self._out[slip])),
        }
        sub: type[_OutMotion] = type(cls.__name__, (cls,), body)
        return sub


class _OutPose(Pose2D):
    """The Pose2D after a compiled service cycle: read from its output array `_out` when
    asked (x, y, yaw: the last three slots); made as CompiledCycleCommand's."""

    __slots__ = ("_out",)
    _out: FloatArray

    x = property(lambda self: float(self._out[-3]))
    y = property(lambda self: float(self._out[-2]))
    yaw = property(lambda self: float(self._out[-1]))

    def pose(self) -> Pose2D:
        """The same pose as a plain Pose2D."""
        return Pose2D(self.x, self.y, self.yaw)

    def __eq__(self, other: object) -> bool:
        return self.pose() == (other.pose() if isinstance(other, _OutPose) else other)

    def __hash__(self) -> int:
        return hash(self.pose())


class ServiceCycle:
    """The service loop's controller step, measured motion, odometry and agreement update
    of one cycle, in one call.

    On the compiled backend (with the compiled PPF) that is one kernel call
    (`BaseController.service_kernel`): the inputs are the driver's measurements (float64
    arrays (M,), built by the driver, finite by construction: not checked again here) and
    the filter's target twist; the command, motion and pose are read from the kernel's
    output when asked. Elsewhere it runs `BaseController.step`, `MeasuredMotion.step`,
    `OdometryIntegrator.step` and `AgreementMonitor.update` one after the other (the
    reference). Either way the measured twist comes from the MEASURED wheel states.
    """

    def __init__(
        self,
        controller: BaseController,
        measured: MeasuredMotion,
        odometry: OdometryIntegrator,
        agreement: AgreementMonitor,
    ) -> None:
        self.controller = controller
        self.measured = measured
        self.odometry = odometry
        self.agreement = agreement
        m = measured.undercarriage.num_wheels
        self._m = m
        fused = controller.service_kernel(odometry.state, agreement.window, agreement.head)
        self._kernel: Any = None
        if fused is not None:
            self._kernel, self._args, layout = fused
            self._command_type = CompiledCycleCommand.for_layout(layout)
            self._motion_type = _OutMotion.at(layout.size, m)

    def step(
        self, target: FloatArray, meas: Any, dt: float, odometry_dt: float
    ) -> tuple[CycleCommand, Motion, Pose2D]:
        """One cycle: the controller towards `target` (3,) twist from the measured steering
        angles with dt (s), the measured motion of `meas` (hw.types.WheelMeasurements), the
        odometry over odometry_dt (s), the agreement window's row."""
        kernel = self._kernel
        if kernel is None:
            return self._reference(target, meas, dt, odometry_dt)
        a0, a1, a2 = target.tolist()
        code, out = kernel(
            0,  # compiled.MODE_TWIST
            a0,
            a1,
            a2,
            meas.steer_angle,
            meas.steer_rate,
            meas.drive_rate,
            dt,
            odometry_dt,
            *self._args,
        )
        # the three results without an __init__ call each (see CompiledCycleCommand)
        command = _new(self._command_type)
        _set(command, "_out", out)
        motion = _new(self._motion_type)
        _set(motion, "_out", out)
        pose = _new(_OutPose)
        _set(pose, "_out", out)
        if code:
            return self._rare(code, command, motion, pose, target, meas, dt, odometry_dt)
        self.agreement.last_cycle = command
        return command, motion, pose

    def _reference(
        self, target: FloatArray, meas: Any, dt: float, odometry_dt: float
    ) -> tuple[CycleCommand, Motion, Pose2D]:
        cycle = self.controller.step(target, meas.steer_angle, dt)
        return (cycle, *self._measure(cycle, meas, odometry_dt))

    def _measure(self, cycle: CycleCommand, meas: Any, odometry_dt: float) -> tuple[Motion, Pose2D]:
        motion = self.measured.step(meas.steer_angle, meas.steer_rate, meas.drive_rate)
        pose = self.odometry.step(motion.twist, odometry_dt)
        self.agreement.update(
            cycle, meas.steer_angle, meas.steer_rate, meas.drive_rate, slip=motion.slip
        )
        return motion, pose

    def _rare(
        self,
        code: int,
        command: CycleCommand,
        motion: Motion,
        pose: Pose2D,
        target: FloatArray,
        meas: Any,
        dt: float,
        odometry_dt: float,
    ) -> tuple[CycleCommand, Motion, Pose2D]:
        """A kernel answer other than CYCLE_OK: a refused input raises the ValueError of the
        checked path; a guard restart is counted; a degenerate fit or a refused odometry
        step are left to the reference (which falls back, or raises)."""
        from ppf_driver.core import compiled

        if code < compiled.FLAG_GUARD:  # a BAD_ code: nothing changed
            self.controller.step(target, meas.steer_angle, dt)  # raises, naming the input
            raise RuntimeError(f"compiled cycle refused inputs the checks pass (code {code})")
        if code & compiled.FLAG_GUARD:
            self.controller.count_guard_restart()
        if code & (compiled.FLAG_DEGENERATE_FIT | compiled.FLAG_BAD_ODOMETRY):
            return (command, *self._measure(command, meas, odometry_dt))
        self.agreement.last_cycle = command
        return command, motion, pose


_new = object.__new__
_set = object.__setattr__


__all__ = ["MeasuredMotion", "Motion", "ServiceCycle"]
