"""The physics behind the emulated drives: motor velocity loops, coupling, ground-truth pose.

Pure numpy, time passed in. Motor order: the M steering motors, then the M drive motors
(motor-shaft rad and rad/s). Each step: the drive's ramp (trajectory generator) moves the
demand towards the target within the given acceleration, the motor follows the demand through a
first-order velocity loop (time constant `tau`, at most `max_accel`), the shafts integrate.
Wheel level via `MotorScaling`; the steer-drive coupling via `rolling_from_drive_rates`; the
base's twist is the least-squares fit of all wheels (`twist_from_wheel_states`) and the slip
its residual per wheel (m/s): how hard the wheels fight each other.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ppf_driver.core import (
    MotorScaling,
    Undercarriage,
    axis_velocities,
    rolling_from_drive_rates,
    twist_from_wheel_states,
)
from ppf_driver.core.validation import FloatArray, as_finite_array
from ppf_driver.errors import PpfError


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """The true state of the simulated base at time t (s, physics clock).

    pose: (3,) x, y (m), yaw (rad) in the start frame; twist: (3,) vx, vy (m/s), wz (rad/s)
    in the robot frame; slip: (M,) contact-point velocity the fitted twist cannot explain
    (m/s); steer: (M,) wheel steering angles (rad); rolling: (M,) rolling rates (rad/s);
    motor_velocity: (2M,) motor-shaft rates (rad/s).
    """

    t: float
    pose: FloatArray
    twist: FloatArray
    slip: FloatArray
    steer: FloatArray
    rolling: FloatArray
    motor_velocity: FloatArray


def slip_from_wheel_states(
    undercarriage: Undercarriage, steer: ArrayLike, rolling: ArrayLike, twist: ArrayLike
) -> FloatArray:
    """Per wheel (M,): |contact-point velocity from the twist - what the wheel does| (m/s).

    Along the heading the contact point should move at rolling*radius, across it not at all;
    this is the residual of `twist_from_wheel_states`' least-squares fit.
    """
    s = as_finite_array(steer, "steer", (undercarriage.num_wheels,))
    w = as_finite_array(rolling, "rolling", (undercarriage.num_wheels,))
    t = as_finite_array(twist, "twist", (3,))
    v = axis_velocities(undercarriage, t)
    c, sn = np.cos(s), np.sin(s)
    along = c * v[:, 0] + sn * v[:, 1] + t[2] * undercarriage.wheel_offset
    across = -sn * v[:, 0] + c * v[:, 1]
    return np.hypot(along - w * undercarriage.wheel_radius, across)


class UndercarriagePhysics:
    """Integrates the 2M motors and the base; see the module docstring.

    Parameters
    ----------
    max_velocity, max_accel : (2M,) motor rad/s and rad/s^2 (what the motor can do).
    initial_steer : (M,) wheel steering angles at t0 (rad); drive angles start at 0.
    dt : physics step (s). tau : velocity loop time constant (s).
    delay : measurement delay (s): `delayed(t)` returns the shafts as they were at t - delay.
    base_dt : period of the base's twist/pose/slip update (s), a multiple of dt.
    track_base : update the base's twist, pose and slip (the ground truth); False where
        nobody can read them (a simulator in a process of its own): `ground_truth` refuses.

    The motor steps run on Python floats, one motor at a time (2M tiny numpy arrays cost
    more in call overhead than the arithmetic): the same operations in the same order as
    the element-wise numpy form, so the same IEEE results. `pos`, `vel` and `demand` are
    (2M,) arrays, current after each `advance`.
    """

    def __init__(
        self,
        undercarriage: Undercarriage,
        scaling: MotorScaling,
        *,
        max_velocity: ArrayLike,
        max_accel: ArrayLike,
        initial_steer: ArrayLike,
        t0: float = 0.0,
        dt: float = 0.002,
        tau: float = 0.005,
        delay: float = 0.010,
        base_dt: float = 0.010,
        track_base: bool = True,
    ):
        m = undercarriage.num_wheels
        self.uc, self.scaling, self.m, self.n = undercarriage, scaling, m, 2 * m
        self.max_velocity = as_finite_array(max_velocity, "max_velocity", (2 * m,))
        self.max_accel = as_finite_array(max_accel, "max_accel", (2 * m,))
        steer0 = as_finite_array(initial_steer, "initial_steer", (m,))
        steer_motor, _ = scaling.motor_from_wheel(steer0, np.zeros(m))
        self.dt, self.tau, self.delay = float(dt), float(tau), float(delay)
        self.base_dt = float(base_dt)
        self.track_base = bool(track_base)
        self._base_elapsed = 0.0
        self.t = float(t0)
        # the motor states as Python floats (the steps' own form); `pos`, `vel`, `demand`
        # are their (2M,) arrays
        self.positions: list[float] = [*np.asarray(steer_motor, dtype=float).tolist()] + [0.0] * m
        self.velocities: list[float] = [0.0] * (2 * m)
        self.demands: list[float] = [0.0] * (2 * m)
        self.pose = np.zeros(3)
        self.twist = np.zeros(3)
        self.slip = np.zeros(m)
        self.steer = steer0.copy()
        self.rolling = np.zeros(m)
        self._vmax = [float(v) for v in self.max_velocity]
        self._amax_dt = [float(a) * self.dt for a in self.max_accel]
        self._neg_amax_dt = [-float(a) * self.dt for a in self.max_accel]
        hist = int(np.ceil(self.delay / self.dt)) + 3
        # (t, pos, vel) after each of the last `hist` steps, oldest first
        self._history: deque[tuple[float, tuple[float, ...], tuple[float, ...]]] = deque(
            [(self.t, tuple(self.positions), tuple(self.velocities))] * hist, maxlen=hist
        )

    @property
    def pos(self) -> FloatArray:
        """(2M,) motor shaft angles now (rad), a copy."""
        return np.array(self.positions)

    @property
    def vel(self) -> FloatArray:
        """(2M,) motor rates now (rad/s), a copy."""
        return np.array(self.velocities)

    @property
    def demand(self) -> FloatArray:
        """(2M,) the ramps' output (rad/s), what the velocity loops follow, a copy."""
        return np.array(self.demands)

    def advance(
        self, t: float, target: FloatArray, ramp: FloatArray, max_steps: int = 5000
    ) -> None:
        """Step to time t with (2M,) target velocities (rad/s) and ramp accelerations (rad/s^2).

        The motors step by dt; the base's twist and pose are updated every base_dt
        (trapezoidal over the elapsed time). After a stall longer than max_steps*dt the clock
        jumps (the motors keep their state).
        """
        self.advance_to(t, target.tolist(), ramp.tolist(), max_steps)

    def advance_to(
        self, t: float, target: list[float], ramp: list[float], max_steps: int = 5000
    ) -> int:
        """`advance` with the targets and ramps as lists (the simulator's path); the steps."""
        steps = int((t - self.t) / self.dt)
        if steps <= 0:
            return 0
        if steps > max_steps:
            self.t = t - max_steps * self.dt
            steps = max_steps
        self.advance_steps(steps, target, ramp)
        return steps

    def advance_steps(self, steps: int, target: list[float], ramp: list[float]) -> None:
        """`steps` motor steps with (2M,) targets and ramps as lists (the simulator's path)."""
        dt, gain = self.dt, min(1.0, self.dt / self.tau)
        keep = self._history.maxlen or 1
        first_kept = steps - keep  # only the last `keep` steps enter the history
        pos, vel, demand = self.positions, self.velocities, self.demands
        kept_pos: list[list[float]] = []
        kept_vel: list[list[float]] = []
        for i in range(self.n):
            vmax, amax, neg_amax = self._vmax[i], self._amax_dt[i], self._neg_amax_dt[i]
            goal = min(max(target[i], -vmax), vmax)
            up, down = ramp[i] * dt, -ramp[i] * dt
            d, v, p = demand[i], vel[i], pos[i]
            tail_p: list[float] = []
            tail_v: list[float] = []
            dv = (d - v) * gain
            if d == goal and v + min(max(dv, neg_amax), amax) == v:
                # a fixed point (at rest, or converged to a constant rate): the same inputs
                # leave demand and velocity as they are at every step; only the shaft turns
                vdt = v * dt
                if vdt == 0.0 and p != 0.0:  # at rest: p + 0.0 is p
                    kept = min(steps, keep)
                    tail_p, tail_v = [p] * kept, [v] * kept
                else:
                    for k in range(steps):
                        p += vdt
                        if k >= first_kept:
                            tail_p.append(p)
                            tail_v.append(v)
                pos[i] = p
                kept_pos.append(tail_p)
                kept_vel.append(tail_v)
                continue
            for k in range(steps):  # clip(x, lo, hi) as comparisons: no call per step
                step = goal - d
                if step > up:
                    step = up
                elif step < down:
                    step = down
                d += step
                dv = (d - v) * gain
                if dv > amax:
                    dv = amax
                elif dv < neg_amax:
                    dv = neg_amax
                v += dv
                p += v * dt
                if k >= first_kept:
                    tail_p.append(p)
                    tail_v.append(v)
            demand[i], vel[i], pos[i] = d, v, p
            kept_pos.append(tail_p)
            kept_vel.append(tail_v)
        t = self.t
        times = []
        for _ in range(steps):
            t += dt
            times.append(t)
        self.t = t
        self._history.extend(
            zip(
                times[-keep:],
                zip(*kept_pos, strict=True),
                zip(*kept_vel, strict=True),
                strict=True,
            )
        )
        self._base_elapsed += steps * dt
        if self._base_elapsed >= self.base_dt - 1e-12:
            if self.track_base:
                self._update_base(self._base_elapsed)
            self._base_elapsed = 0.0

    def _update_base(self, elapsed: float) -> None:
        m = self.m
        pos, vel = self.pos, self.vel
        steer, _ = self.scaling.wheel_from_motor(pos[:m], pos[m:])
        steer_rate, drive_rate = self.scaling.wheel_from_motor(vel[:m], vel[m:])
        rolling = rolling_from_drive_rates(self.uc, drive_rate, steer_rate)
        twist = twist_from_wheel_states(self.uc, steer, rolling)
        mean = 0.5 * (self.twist + twist)
        yaw_mid = self.pose[2] + 0.5 * mean[2] * elapsed
        c, s = np.cos(yaw_mid), np.sin(yaw_mid)
        self.pose += elapsed * np.array(
            [c * mean[0] - s * mean[1], s * mean[0] + c * mean[1], mean[2]]
        )
        self.twist, self.steer, self.rolling = twist, steer, rolling
        self.slip = slip_from_wheel_states(self.uc, steer, rolling, twist)

    def delayed(self, t: float) -> tuple[FloatArray, FloatArray]:
        """(pos, vel) of the motors as they were at t - delay (the newest step not after it)."""
        pos, vel = self.delayed_values(t)
        return np.array(pos), np.array(vel)

    def delayed_values(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        """`delayed` as tuples of floats (the simulator's path); the oldest kept step when
        none is old enough."""
        when = t - self.delay + 1e-12
        for h_t, pos, vel in reversed(self._history):
            if h_t <= when:
                return pos, vel
        _, pos, vel = self._history[0]
        return pos, vel

    def ground_truth(self) -> GroundTruth:
        if not self.track_base:
            raise PpfError("ground_truth: this physics does not track the base (track_base=False)")
        return GroundTruth(
            t=self.t,
            pose=self.pose.copy(),
            twist=self.twist.copy(),
            slip=self.slip.copy(),
            steer=self.steer.copy(),
            rolling=self.rolling.copy(),
            motor_velocity=self.vel,
        )
