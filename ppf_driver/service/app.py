"""The driver service: wires the control core, the CAN drive chain and the Zenoh edge.

One control cycle (in the loop thread, on absolute deadlines):

    Zenoh inputs -> command filter (stale, NaN, limits, e-stop, ramp) -> target twist
    drive measurements -> BaseController (PPF, kinematics, wheel modules) -> drive set points
    measured wheel states -> odometry -> telemetry (every n-th cycle, published off-thread)

Safety: any drive fault puts the drive chain into FAULT, where hw stops every motor together;
the controller then holds the ICM with zero speed until a reset command (``{prefix}/reset``,
JSON ``{"reset": true}``) brings the drives back. A reset is refused while the base moves (or
while the chain is operational: nothing to reset); its SDO exchanges run on a thread of their
own (``ppf-reset``) while the loop keeps cycling (the drives keep hearing the host heartbeat
from the recovery), and after it no sender moves the base before it sent a zero twist (the
command filter's re-arm gate). The e-stop latch is kept in ``[service].state_dir`` and
restored at start-up. An exception in the loop, the Zenoh threads or
the CAN receive thread stops every motor and ends the service with an error (systemd restarts
it). The systemd watchdog is fed by the loop itself, so a stalled loop gets the service killed
(and the drives quick-stop on their own heartbeat consumer).
"""

from __future__ import annotations

import enum
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from functools import partial
from typing import Any

import can
import numpy as np
import zenoh

from hw.driver import UndercarriageDriver
from hw.types import DriveChainState
from ppf_driver.core import singular_points
from ppf_driver.core.base_controller import BaseController, CycleCommand
from ppf_driver.errors import PpfError
from ppf_driver.service.arbitration import Arbiter
from ppf_driver.service.codecs import ResetCommand, log_safe
from ppf_driver.service.command_filter import CommandFilter, FilterOutput, screen_twist
from ppf_driver.service.config import DriverConfig
from ppf_driver.service.decision import (
    ZERO_TWIST,
    ControllerAction,
    SetPoints,
    TargetDecision,
    decide_target,
)
from ppf_driver.service.loop import FixedRateLoop
from ppf_driver.service.measured import MeasuredMotion, Motion, ServiceCycle
from ppf_driver.service.reset import (
    ResetReport,
    ResetState,
    ResetWorker,
    moving_speed,
    reset_refusal,
)
from ppf_driver.service.ros_messages import OdometrySample
from ppf_driver.service.state_file import (
    ESTOP_FILE,
    StateWriter,
    load_estop_state,
    resolve_state_dir,
)
from ppf_driver.service.systemd import SystemdNotifier
from ppf_driver.service.telemetry import (
    AgreementMonitor,
    OdometryIntegrator,
    Pose2D,
    StateMessage,
    odom_message,
)
from ppf_driver.service.zenoh_config import default_robot_config, load_config
from ppf_driver.service.zenoh_io import ZenohIO, ZenohKeys

log = logging.getLogger(__name__)

#: Seconds the loop's jitter percentiles are kept before they are recomputed (for ppf/state
#: and ppf/status): every 10 cycles at 50 Hz, and no more often at higher rates.
#: sys.setswitchinterval while the service runs (Python's default is 5 ms): the loop thread,
#: woken for its deadline while another thread runs Python (a status query, telemetry shaping,
#: a Zenoh callback), gets the GIL within 0.5 ms instead of up to 5 ms, a whole 200 Hz period.
#: The service owns its process; start() sets it, and says so in the log.
SWITCH_INTERVAL_S = 0.0005
_STATUS_PERIOD_S = 0.2
#: Longest a ppf/status query waits for the loop to build a fresh snapshot (s): at least
#: this, and at least 1.5 periods at low rates (at most 1.5 s, within a client's 2 s
#: timeout); past it (a stalled loop) it is answered with the last one.
_STATUS_WAIT_S = 0.5
_STATUS_WAIT_MAX_S = 1.5
#: A query within this many seconds of the last snapshot gets that one (a flood of queries
#: costs the loop at most one build per interval), unless the drive chain, the e-stop or
#: the fault reset's report changed since it was built.
_STATUS_REUSE_S = 0.1


def ros_sample(
    stamp_ns: int,
    pose: Any,
    twist: Any,
    odometry: OdometryIntegrator,
    meas: Any,
    rolling: Any,
    undercarriage: Any,
) -> OdometrySample:
    """The OdometrySample of one cycle: pose (telemetry.Pose2D), measured twist (3,), the
    measured wheel states (hw.types.WheelMeasurements) and rolling rates (M,) (rad/s)."""
    # the rolling angle of each wheel (coupling removed), as rolling_from_drive_rates does
    # for the rates (the driver's measurements are finite)
    wheel_angle = meas.drive_angle - undercarriage.drive_coupling_factor * meas.steer_angle
    vx, vy, wz = twist.tolist()
    return OdometrySample(
        stamp_ns=stamp_ns,
        x=pose.x,
        y=pose.y,
        yaw=pose.yaw,
        vx=vx,
        vy=vy,
        wz=wz,
        distance=odometry.distance,
        turned=odometry.turned,
        steer_position=tuple(meas.steer_angle.tolist()),
        steer_velocity=tuple(meas.steer_rate.tolist()),
        wheel_position=tuple(wheel_angle.tolist()),
        wheel_velocity=tuple(rolling.tolist()),
    )


class ServiceMode(enum.Enum):
    """Lifecycle of the service."""

    CREATED = "created"
    STARTING = "starting"
    RUNNING = "running"
    STOPPING = "stopping"
    STOPPED = "stopped"
    FAILED = "failed"


class DriverService:
    """The service: `start()`, then `wait()` until `request_stop()` or an error, then `stop()`.

    Parameters
    ----------
    config: the validated configuration.
    bus: an open python-can bus to use (the demo's virtual bus); default: the configured one.
    zenoh_config: a zenoh.Config; default: [zenoh].config_file, else the robot default.
    notifier: sd_notify sender (READY, WATCHDOG, STOPPING); default from the environment.
    """

    def __init__(
        self,
        config: DriverConfig,
        *,
        bus: can.BusABC | None = None,
        zenoh_config: zenoh.Config | None = None,
        notifier: SystemdNotifier | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.config = config
        self.mode = ServiceMode.CREATED
        self._clock = clock
        self.notifier = notifier or SystemdNotifier()
        uc = config.hw.undercarriage
        self.undercarriage = uc
        self.controller = BaseController(uc, config.controller, config.service.controller)
        self.state_path = resolve_state_dir(config.service.state_dir) / ESTOP_FILE
        self.filter = CommandFilter(
            config.command_filter, config.estop, load_estop_state(self.state_path)
        )
        self._state_writer = StateWriter(self.state_path)
        self._estop_version = self.filter.latch.version
        self.driver = UndercarriageDriver(config.hw, bus, clock=clock)
        keys = ZenohKeys(
            prefix=config.zenoh.prefix,
            ros_topic=config.zenoh.ros_cmd_vel_topic,
            ros_domain=config.zenoh.ros_domain,
        )
        if zenoh_config is None:
            zenoh_config = (
                load_config(config.zenoh.config_file)
                if config.zenoh.config_file
                else default_robot_config()
            )
        self.zenoh = ZenohIO(
            zenoh_config,
            keys=keys,
            status_provider=self._status,
            clock=clock,
            twist_screen=partial(screen_twist, config.command_filter),
            arbiter=Arbiter(config.arbitration) if config.arbitration.enabled else None,
            ros=config.zenoh.ros_settings(),
            num_wheels=uc.num_wheels,
        )
        self._wall_clock_ns = wall_clock_ns
        self._period = config.service.period_s  # looked up once, used every cycle
        self._telemetry_divisor = config.service.telemetry_divisor
        self._telemetry_left = self._telemetry_divisor  # cycles to the next telemetry cycle
        self._ros_period = 1.0 / config.zenoh.ros_rate_hz
        self._ros_due = -math.inf
        self.loop = FixedRateLoop(
            config.service.period_s,
            self._cycle,
            name="ppf-control-loop",
            on_error=self._on_loop_error,
        )
        self.odometry = OdometryIntegrator()
        self.measured = MeasuredMotion(uc)
        self.agreement = AgreementMonitor(uc)
        self.service_cycle = ServiceCycle(
            self.controller, self.measured, self.odometry, self.agreement
        )
        self._zones = singular_points(uc)
        self._zone_axes = np.array([config.controller.a, config.controller.b])
        self._zone_r0 = float(config.controller.r_0)
        self._zero_wheels = np.zeros(uc.num_wheels)
        self._zero_wheels.setflags(write=False)
        self._config_summary = config.summary()  # fixed for the service's life
        self._status_snapshot: dict[str, Any] = {"mode": self.mode.value}
        # ppf/status on demand: a query (on a Zenoh thread) asks, the loop builds the snapshot
        # at the end of its next cycle and counts it; the query waits for that count.
        self._status_cond = threading.Condition()
        self._status_wanted = False
        self._status_builds = 0
        self._status_built_at = -math.inf
        self._status_built_key: tuple[DriveChainState, bool, ResetReport] | None = None
        self._status_wait_s = min(
            _STATUS_WAIT_MAX_S, max(_STATUS_WAIT_S, 1.5 * config.service.period_s)
        )
        self._cycle_count = 0
        self._held_for_fault = False
        self._reset = ResetWorker(
            partial(self.driver.reset_faults, timeout_s=config.service.reset_timeout_s)
        )
        self._reset_report = ResetReport()
        self._stop_requested = threading.Event()
        self._stop_asked = False  # the same, for the loop's test each cycle (one attribute)
        self._zero_cycles_left: int | None = None
        self._shutdown_deadline = 0.0
        self._done = threading.Event()
        self._watchdog_every = 1
        self._watchdog_on = False  # a notify socket: the loop feeds the watchdog (start())
        self._reset_started = False  # a reset runs, its end not handled yet (_reset.running)
        self._error: BaseException | None = None
        self._timing_cache: dict[str, Any] | None = None
        self._timing_due = -math.inf

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Zenoh up, drives to operation enabled, loop running, then READY=1 to systemd."""
        self.mode = ServiceMode.STARTING
        if sys.getswitchinterval() > SWITCH_INTERVAL_S:
            log.info(
                "GIL switch interval %.1f ms (was %.1f)",
                SWITCH_INTERVAL_S * 1e3,
                sys.getswitchinterval() * 1e3,
            )
            sys.setswitchinterval(SWITCH_INTERVAL_S)
        self.notifier.status("starting: zenoh")
        try:
            self._state_writer.prepare(self.filter.latch.state())
            self._state_writer.start()
            self.zenoh.open()
            self.notifier.status("starting: drives")
            self.driver.start(timeout_s=self.config.service.start_timeout_s)
            # One zero cycle (set points + SYNC) so every drive reports where it stands.
            m = self.undercarriage.num_wheels
            self.driver.cycle(np.zeros(m), np.zeros(m), self._clock())
            if not self.driver.wait_for_feedback(2.0):
                raise PpfError("no feedback from the drives after start-up (no TPDO on SYNC)")
            meas = self.driver.measurements()
            self.controller.reset(meas.steer_angle)
            interval = self.notifier.watchdog_interval_s
            self._watchdog_on = self.notifier.enabled  # (without a socket watchdog() is a no-op)
            if interval is not None:
                # Feed at least twice per watchdog interval.
                self._watchdog_every = max(1, int(interval / 2 / self.config.service.period_s))
            # RUNNING before the loop's first cycle, so no status snapshot the loop builds
            # can say "starting" after start() returned.
            self.mode = ServiceMode.RUNNING
            self.loop.start()
        except BaseException:
            self.mode = ServiceMode.FAILED
            self._close_all()
            raise
        self._status_wanted = True  # a first full snapshot, at the end of the next cycle
        self.notifier.ready(
            f"running at {self.config.service.rate_hz:g} Hz on {self.config.hw.bus.spec}"
        )
        log.info(
            "service running: %g Hz, %s controller, bus %s, zenoh prefix %r",
            self.config.service.rate_hz,
            self.config.service.controller.value,
            self.config.hw.bus.spec,
            self.config.zenoh.prefix,
        )

    def request_stop(self) -> None:
        """Graceful stop (SIGTERM): zero command for a few cycles, then `stop()` finishes."""
        self._stop_requested.set()
        self._stop_asked = True

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the loop has ended (graceful stop done, or an error); True if ended."""
        return self._done.wait(timeout_s)

    def stop(self) -> None:
        """Bring everything down: loop, quick stop and disable, close bus and Zenoh. Idempotent.

        Re-raises the error that ended the loop, if any.
        """
        if self.mode in (ServiceMode.STOPPED,):
            return
        if self.mode is ServiceMode.RUNNING and self.loop.running:
            self.request_stop()
            self._done.wait(self.config.service.shutdown_max_s + 1.0)
        self.mode = ServiceMode.STOPPING if self.mode is not ServiceMode.FAILED else self.mode
        self.notifier.stopping()
        self.loop.stop()
        self._close_all()
        if self.mode is not ServiceMode.FAILED:
            self.mode = ServiceMode.STOPPED
        log.info("service stopped")
        if self._error is not None:
            raise PpfError(f"the service failed: {self._error!r}") from self._error

    def _close_all(self) -> None:
        try:
            self.driver.shutdown()
        except Exception:
            log.exception("drive shutdown failed")
        self._persist_estop()
        self._state_writer.stop()
        try:
            self.zenoh.close()
        except Exception:
            log.exception("zenoh close failed")

    @property
    def error(self) -> BaseException | None:
        return self._error

    # ------------------------------------------------------------------ the cycle
    def _cycle(self, now: float, dt: float) -> None:
        """One control cycle, as a sequence of small steps (each below). What happens only
        when something was handed over (Zenoh inputs, a reset request or its end, a status
        query, a stop, the ROS and telemetry periods) is behind one test each."""
        reset_request = self.zenoh.poll(self.filter, now)  # nothing to do: one flag
        meas = self.driver.measurements(now)
        if self._reset_started:
            self._finish_reset(now, meas.steer_angle)
        command = self.filter.step(now, self._period)
        if self.filter.latch.version != self._estop_version:
            self._persist_estop()
        chain = self.driver.state  # at the start of the cycle (ppf/state.drive_chain)
        decision = decide_target(
            command.twist,
            command.state,
            chain,
            resetting=self._reset_started,
            stop_requested=self._stop_asked and self._begin_shutdown(now),
            held=self._held_for_fault,
        )
        cycle, motion, pose = self._control(decision, command, meas, dt)
        self._send_setpoints(decision, cycle, now)
        self._cycle_count += 1
        if now >= self._ros_due:
            self._publish_ros(now, pose, motion, meas)
        if reset_request is not None:
            self._take_reset_request(reset_request, now, meas, command, decision)
        self._telemetry_left -= 1
        if self._telemetry_left <= 0:
            self._telemetry_left = self._telemetry_divisor
            if self.zenoh.telemetry_read:
                self._publish_telemetry(now, cycle, command, meas, motion, pose, chain)
            else:  # no reader of ppf/odom nor ppf/state: counted as two unread messages
                self.zenoh.telemetry_unread_cycles += 1
        if self._status_wanted or self._watchdog_on:
            self._keep_status(now)
        if self._zero_cycles_left is not None:
            self._finish_shutdown(now, motion, cycle)

    def _begin_shutdown(self, now: float) -> bool:
        """Whether a graceful stop runs (its zero-command cycles start on the first call)."""
        if not self._stop_requested.is_set():
            return False
        if self._zero_cycles_left is None:
            self._zero_cycles_left = self.config.service.shutdown_zero_cycles
            self._shutdown_deadline = now + self.config.service.shutdown_max_s
            log.info("stopping: zero command, then quick stop and disable")
        return True

    def _control(
        self, decision: TargetDecision, command: FilterOutput, meas: Any, dt: float
    ) -> tuple[CycleCommand, Motion, Pose2D]:
        """Apply the decision's controller action, then one controller step, the measured
        motion of `meas`, the odometry over dt and the agreement update (`ServiceCycle`:
        one kernel call on the compiled backend)."""
        action = decision.action
        if action is ControllerAction.HOLD:
            log.warning("drive chain %s: holding the ICM at zero speed", self.driver.state.value)
            self.controller.stop()
            self._held_for_fault = True
        elif action is ControllerAction.RESUME:
            # Back from a fault: start again from where the wheels really are.
            self.controller.reset(meas.steer_angle)
            self._held_for_fault = False
        if decision.limit_speed:
            self._limit_speed(command.twist)
        return self.service_cycle.step(decision.target, meas, self._period, dt)

    def _send_setpoints(self, decision: TargetDecision, cycle: CycleCommand, now: float) -> None:
        if decision.setpoints is SetPoints.COMMAND:
            self.driver.cycle(cycle.steer_rate_cmd, cycle.drive_rate_cmd, now)
        elif decision.setpoints is SetPoints.QUICK_STOP:
            self.driver.cycle(self._zero_wheels, self._zero_wheels, now)

    def _publish_ros(self, now: float, pose: Pose2D, motion: Motion, meas: Any) -> None:
        """odom, tf and joint_states for ROS 2, on a grid of the ROS period (no drift, no
        burst after a late cycle); _cycle calls it once the period is due."""
        self._ros_due = max(self._ros_due + self._ros_period, now)
        if not self.zenoh.ros_wanted():
            return  # nobody reads odom, tf nor joint_states: no sample built
        self.zenoh.publish_ros(
            ros_sample(
                self._wall_clock_ns(),
                pose,
                motion.twist,
                self.odometry,
                meas,
                motion.rolling,
                self.undercarriage,
            )
        )

    def _take_reset_request(
        self,
        request: tuple[ResetCommand, float],
        now: float,
        meas: Any,
        command: FilterOutput,
        decision: TargetDecision,
    ) -> None:
        """A reset request taken this cycle (ZenohIO.poll), judged on this cycle's motion."""
        commanded = command.twist if decision.operational else ZERO_TWIST
        self._request_reset(request, now, moving_speed(self.undercarriage, meas, commanded))

    def _publish_telemetry(
        self,
        now: float,
        cycle: CycleCommand,
        command: FilterOutput,
        meas: Any,
        motion: Motion,
        pose: Pose2D,
        chain: DriveChainState,
    ) -> None:
        """ppf/odom and ppf/state every telemetry_divisor-th cycle (_cycle counts), each only
        for a reader (no message building for nobody)."""
        if self.zenoh.wanted("odom"):
            self.zenoh.publish_odom(odom_message(now, pose, motion.twist))
        if self.zenoh.wanted("state"):
            self.zenoh.publish_state(self._state_message(now, cycle, command, meas, motion, chain))

    def _state_message(
        self,
        now: float,
        cycle: CycleCommand,
        command: FilterOutput,
        meas: Any,
        motion: Motion,
        chain: DriveChainState,
    ) -> StateMessage:
        """The one place a ppf/state message is built (shaped to JSON off the loop thread)."""
        return StateMessage(
            t=now,
            cycle=cycle,
            command=command,
            steer_meas=meas.steer_angle,
            drive_rate_meas=motion.rolling,
            measured_twist=motion.twist,
            drive_states=self.driver.motor_states(),
            drive_faults=self._drive_faults(),
            singular_points=self._zones,
            zone_axes=self._zone_axes,
            zone_r0=self._zone_r0,
            timing=self._timing(),
            counters=self.filter.counters(),
            drive_chain=chain.value,
            bus=self.driver.bus_state.value,
            arbitration=self.zenoh.arbitration_active(),
            agreement=self.agreement.section(),
        )

    def _keep_status(self, now: float) -> None:
        """The ppf/status snapshot when a query asked for one (built in this cycle, after
        its drive chain and e-stop: a status never reports a healthy base after a fault);
        the systemd watchdog."""
        if self._status_wanted:
            self._refresh_status()
        if self._watchdog_on and self._cycle_count % self._watchdog_every == 0:
            self.notifier.watchdog()

    def _finish_shutdown(self, now: float, motion: Motion, cycle: CycleCommand) -> None:
        """During a graceful stop: end the loop once the zero cycles are done and the wheels
        stand (or at the deadline)."""
        if self._zero_cycles_left is None:
            return
        self._zero_cycles_left -= 1
        still = float(np.max(np.abs(motion.rolling))) < 0.05 and abs(cycle.icm[0]) < 1e-3
        if (self._zero_cycles_left <= 0 and still) or now >= self._shutdown_deadline:
            self.loop.stop()
            self._done.set()
            self._wake_status_queries()

    def _limit_speed(self, twist: np.ndarray) -> None:
        """Clamp the controller's |rho| (m/s) to the rho of `twist` (3,), the filter's output."""
        bound = float(np.hypot(np.hypot(twist[0], twist[1]), twist[2] * self.undercarriage.d_max))
        rho = self.controller.rho_law.rho
        if abs(rho) > bound:
            self.controller.rho_law.reset(bound if rho > 0 else -bound)

    def _request_reset(
        self, request: tuple[ResetCommand, float], now: float, moving: float | None
    ) -> None:
        command, _at = request
        who = log_safe(command.source)
        refusal = reset_refusal(self.driver.state, moving, self._reset.running)
        if refusal is not None:
            log.warning("fault reset by %s refused: %s", who, refusal)
            self._set_reset_report(ResetState.REFUSED, command, now, refusal)
            return
        log.warning("fault reset requested by %s", who)
        # The re-arm gate closes now: a zero twist sent from here on (during the reset too)
        # re-arms its sender; one streaming the old command stays held.
        self.filter.disarm(now, "fault reset")
        self._set_reset_report(ResetState.RUNNING, command, now, "recovering the drives")
        self._reset.start(command)
        self._reset_started = True

    @property
    def resetting(self) -> bool:
        """A fault reset runs (its thread holds the drive chain)."""
        return self._reset.running

    def _finish_reset(self, now: float, steer_angle: np.ndarray) -> None:
        finished = self._reset.finished()
        if finished is None:
            return
        self._reset_started = False
        command, error = finished
        if error is not None and not isinstance(error, PpfError):
            raise PpfError(f"the fault reset failed: {error!r}") from error
        if error is not None:
            log.error("fault reset failed: %s", error)
            self._set_reset_report(ResetState.FAILED, command, now, log_safe(str(error), 300))
            return
        self.controller.reset(steer_angle)
        self._held_for_fault = False
        self.filter.restart_ramp()
        log.warning("fault reset done: drives operational")
        self._set_reset_report(ResetState.DONE, command, now, "drives operational")

    def _set_reset_report(
        self, state: ResetState, command: ResetCommand, now: float, detail: str
    ) -> None:
        self._reset_report = ResetReport(state, command.source, now, detail)

    def _persist_estop(self) -> None:
        """Hand the e-stop latch to the state writer (after every change)."""
        self._estop_version = self.filter.latch.version
        self._state_writer.submit(self.filter.latch.state())

    def _drive_faults(self) -> list[str | None]:
        by_node: dict[int | None, str] = {}
        for fault in self.driver.faults():
            by_node.setdefault(fault.node, f"{fault.cause.value}: {fault.detail}")
        return [by_node.get(mc.node_id) for mc in self.config.hw.drives.motors]

    def _timing(self) -> dict[str, Any]:
        """Loop figures for telemetry and status; the percentiles are recomputed once per
        status period only (they cost about a millisecond), the counters every call."""
        now = self._clock()
        if self._timing_cache is None or now >= self._timing_due:
            summary = self.loop.summary().to_dict()
            summary["period"] = self.config.service.period_s
            self._timing_cache = summary
            self._timing_due = now + _STATUS_PERIOD_S
        timing = self.loop.timing
        return self._timing_cache | {
            "cycles": timing.cycles,
            "overruns": timing.overruns,
            "missed_deadlines": timing.missed_deadlines,
        }

    def _on_loop_error(self, err: BaseException) -> None:
        self._error = err
        self.mode = ServiceMode.FAILED
        try:
            self.driver.stop_all()
        except Exception:
            log.exception("stop_all after a loop error failed")
        self._done.set()
        self._wake_status_queries()

    # ------------------------------------------------------------------ status
    def _refresh_status(self) -> None:
        """Build the ppf/status snapshot (in the loop thread while it runs) and wake the
        queries waiting for it."""
        now = self._clock()
        faults = [str(f) for f in self.driver.faults()]
        self._status_snapshot = {
            "mode": self.mode.value,
            "health": {
                "ok": self.mode is ServiceMode.RUNNING
                and self.driver.state is DriveChainState.OPERATIONAL,
                "drive_chain": self.driver.state.value,
                "bus": self.driver.bus_state.value,
                "faults": faults,
                "estop": self.filter.estop,
                "loop": self._timing(),
            },
            "drives": [
                {
                    "name": s.name,
                    "node": s.node,
                    "state": s.state.value,
                    "detail": s.detail,
                    "heartbeat_age": s.heartbeat_age,
                    "feedback_age": s.feedback_age,
                }
                for s in self.driver.motor_status(now)
            ],
            "emcy": [str(e) for e in self.driver.emcy_log()[-20:]],
            "commands": self.filter.counters(),
            # descent events since start: stalls, divergences (by magnitude), current state;
            # guard_restarts: non-finite results caught after the controller (should stay 0)
            "controller": {
                **self.controller.controller.monitor.counters(),
                "guard_restarts": self.controller.divergences,
            },
            "estop": self.filter.latch.summary()
            | {
                "state_file": str(self.state_path),
                "state_writes": self._state_writer.written,
                "state_write_failures": self._state_writer.failures,
            },
            "rearm_gate": self.filter.gated,
            "reset": self._reset_report.to_dict(),
            "agreement": self.agreement.summary(),
            "configuration": self._config_summary,
        }
        with self._status_cond:
            self._status_wanted = False
            self._status_builds += 1
            self._status_built_at = now
            self._status_built_key = self._status_key()
            self._status_cond.notify_all()

    def _status_key(self) -> tuple[DriveChainState, bool, ResetReport]:
        """What a reused snapshot must agree with (see _STATUS_REUSE_S)."""
        return (self.driver.state, self.filter.estop, self._reset_report)

    def _wake_status_queries(self) -> None:
        """The loop ends: a waiting query takes the last snapshot now."""
        with self._status_cond:
            self._status_builds += 1
            self._status_cond.notify_all()

    def _status(self) -> dict[str, Any]:
        """The ppf/status snapshot for a query (called on a Zenoh thread): built by the loop
        at the end of its next cycle; the last one (with the current mode) when the loop
        does not run or does not answer in time (_STATUS_WAIT_S, more at low rates)."""
        loop = self.loop
        if self._done.is_set() or not loop.running or threading.current_thread() is loop.thread:
            return self._status_snapshot | {"mode": self.mode.value}
        with self._status_cond:
            if (
                self._clock() - self._status_built_at < _STATUS_REUSE_S
                and self._status_built_key == self._status_key()
            ):
                return self._status_snapshot | {"mode": self.mode.value}
            builds = self._status_builds
            self._status_wanted = True
            self._status_cond.wait_for(lambda: self._status_builds != builds, self._status_wait_s)
        return self._status_snapshot | {"mode": self.mode.value}
