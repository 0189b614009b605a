"""The simulated undercarriage: 2M emulated CiA 402 drives and their physics on a CAN bus.

Two named threads: ``ppf-sim-rx`` receives every frame and answers it (NMT, SDO, RPDOs, SYNC:
TPDOs with the measurements as they were `measurement_delay` ago), ``ppf-sim-clock`` runs the
drives' heartbeat producers and consumers, delayed frames, scheduled faults and, while a drive
needs it, the periodic tick. All frames leave through one seam, `_emit`, where injected faults
act. An exception in either thread is stored and re-raised by `check()` and `stop()`.

The physics runs on demand: it is advanced to the time of each event that reads or changes
the motion (SYNC, an SDO request, an immediate RPDO, NMT, a fault, a clock tick, a ground
truth query), with the targets the drives demanded since the previous one; the steps are the
same dt steps as a free-running clock would take. On SYNC the TPDOs go out first: the physics
is advanced only as far as the sample they report (`measurement_delay` ago, CiA 301: the
values sampled at the SYNC), then to the SYNC, then the latched RPDO data are applied.

The clock thread sleeps until the next thing due: a heartbeat to produce, a host heartbeat
deadline of a drive's consumer, a delayed frame, a power-up or scheduled fault, at most
`idle_s`; every `tick_s` while a drive needs ticks (event-driven TPDOs, a quick stop running
down to standstill). So a quiet bus costs a few wake-ups a second, and a SYNC is never queued
behind a tick.
"""

from __future__ import annotations

import ctypes
import heapq
import logging
import math
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import can
import canopen
import numpy as np
from numpy.typing import ArrayLike

from hw import cia402_codec as c
from hw import protocols
from hw.bus import CAN_ERR_BUSOFF, CAN_ERR_RESTARTED
from hw.cia402_codec import Cia402State
from hw.config import HwConfig
from ppf_driver.errors import PpfError
from sim_backend.drive import EmulatedDrive, HeartbeatLoss
from sim_backend.faults import FaultKind, FaultSpec
from sim_backend.link import FLAG_ERROR, FLAG_REMOTE, link_for
from sim_backend.physics import GroundTruth, UndercarriagePhysics

logger = logging.getLogger(__name__)


def _name_os_thread(name: str) -> None:
    """Give the calling thread's OS thread `name` (Linux; top, ps and /proc show it), so
    the simulator's threads can be told apart from outside; elsewhere nothing."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None)
        libc.prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME
    except (OSError, AttributeError):
        return


class _Periodic:
    """Stands in for canopen's PeriodicMessageTask: sent by the sim clock thread.

    The first frame goes out at once, the next ones on the grid of multiples of the period
    (of the simulator's clock): the producers of one period, configured at different
    moments, then share the clock thread's wake-ups (one per period, not one per drive).
    No interval is longer than the period.
    """

    def __init__(self, sim: SimUndercarriage, can_id: int, data: bytes, period: float):
        self.sim, self.can_id, self.data, self.period = sim, can_id, bytes(data), period
        self.due = sim.clock()
        self.active = True
        self.sent = 0

    def next_due(self, now: float) -> float:
        """After a send at `now`: when the next one is due."""
        self.sent += 1
        if self.sent == 1 and self.period > 0:
            return (math.floor(now / self.period) + 1) * self.period
        return max(self.due + self.period, now - self.period)

    def stop(self) -> None:
        self.active = False

    def update(self, data: bytes) -> None:
        self.data = bytes(data)


class _SimNetwork(canopen.Network):
    """canopen Network whose output goes through the simulator's seam (never the bus)."""

    def __init__(self, sim: SimUndercarriage):
        super().__init__(None)
        self._sim = sim

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._sim._emit(can_id, bytes(data))

    def send_periodic(  # type: ignore[override]
        self, can_id: int, data: bytes, period: float, remote: bool = False
    ) -> _Periodic:
        task = _Periodic(self._sim, can_id, bytes(data), period)
        self._sim._periodic.append(task)
        self._sim._wake.set()  # the clock thread schedules its first send
        return task


@dataclass
class _Injection:
    silent: bool = False
    drop: int = 0
    delay_s: float = 0.0
    delay_n: int = 0


@dataclass(order=True)
class _Delayed:
    due: float
    seq: int
    can_id: int = field(compare=False)
    data: bytes = field(compare=False)


#: Wheel rad over which the emulated homing switch stays closed past its edge, in the
#: search direction (the host's turn before arming, 0.5 rad at 1 rad/s, leaves it).
SWITCH_WIDTH_RAD = 0.1
#: A simulation that should home quickly starts this far (wheel rad) before the switch in the
#: search direction: the steers turn homing_escape_s (0.5 s) unarmed, then meet the switch.
HOMING_LEAD_RAD = 0.8


def homing_switch_steer(config: HwConfig) -> np.ndarray:
    """(M,) true wheel headings (rad) of the homing switches of Elmo drives, placed by the
    reference's convention (Care-O-bot's cob_base_drive_chain): at the switch the drive loads
    the homing offset into PX, and heading = encoder angle + the wheel's neutral angle
    (Platform.ini WheelNeutralPosition, here `[undercarriage] neutral_steer`). Computed from
    the offsets, scaling and neutral angles, never from the driver's own reading
    (`MotorScaling.steer_zero`), so that a driver reading the heading differently is caught.

    cob3-3: offsets 25412, 26771, 25459, 26831 counts (CanCtrl.ini EncOffsetIncr), 4096 counts
    * 12.6667 per steering turn, signs -1, +1, -1, +1, neutral 180, 180, 0, 0 degrees: the
    switches at about 3.7, 5.8, 183.3 and 186.2 degrees.
    """
    if config.drives.elmo is None:
        raise PpfError("homing_switch_steer: the drives are not Elmo (protocol != 'elmo')")
    m = config.num_wheels
    cpr = np.array([mc.counts_per_rad for mc in config.drives.motors[:m]])
    offsets = np.asarray(config.drives.elmo.homing_offsets, dtype=np.float64)
    encoder, _ = config.motors.wheel_from_motor(offsets / cpr, np.zeros(m))
    return np.asarray(config.undercarriage.neutral_steer + encoder)


def homing_start_steer(config: HwConfig) -> np.ndarray:
    """(M,) wheel headings HOMING_LEAD_RAD before the switches in the search direction:
    ``SimUndercarriage(config, bus, initial_steer=homing_start_steer(config))`` homes in
    about a second instead of up to a steering turn."""
    elmo = config.drives.elmo
    if elmo is None:
        raise PpfError("homing_start_steer: the drives are not Elmo (protocol != 'elmo')")
    return homing_switch_steer(config) - math.copysign(HOMING_LEAD_RAD, elmo.homing_rate)


class SimUndercarriage:
    """The simulated base with its drives on `bus` (any python-can bus, e.g. virtual, vcan).

    Parameters
    ----------
    config : HwConfig
        Node IDs, encoder counts, limits ([drives]), geometry and scaling.
    bus : can.BusABC
        Not closed by `stop()` unless own_bus=True.
    initial_steer : (M,) wheel steering angles at start (rad); default the neutral angles.
    measurement_delay : s between the physics and what the TPDOs report (default 10 ms).
    home_switch_steer : (M,) true wheel headings (rad) of the homing switches of Elmo drives
        (protocol = "elmo"); default `homing_switch_steer` (the reference's convention).
    boot_delay : {node ID: s} drives that power up late (silent until then: no boot-up
        message, no SDO answer); math.inf: never.
    tick_s : the clock thread's period while a drive needs ticks (event-driven TPDOs, a quick
        stop running down); idle_s : its longest sleep otherwise (the physics runs on demand
        and every frame that reads or changes it brings it up to date, see the module
        docstring: the idle wake-up only re-reads the drives' demands).
    ground_truth : track the base's pose, twist and slip for `ground_truth()` (False where
        nobody can ask, a simulator in its own process: saves the base's kinematics).
    """

    def __init__(
        self,
        config: HwConfig,
        bus: can.BusABC,
        *,
        initial_steer: ArrayLike | None = None,
        measurement_delay: float = 0.010,
        physics_dt: float = 0.002,
        tick_s: float = 0.005,
        idle_s: float = 0.25,
        own_bus: bool = False,
        clock: Callable[[], float] | None = None,
        home_switch_steer: ArrayLike | None = None,
        boot_delay: Mapping[int, float] | None = None,
        ground_truth: bool = True,
    ):
        self.config = config
        self.bus = bus
        self._link = link_for(bus)
        self._send_frame = self._link.send_frame
        self.own_bus = own_bus
        self.clock: Callable[[], float] = clock or time.monotonic
        self.tick_s = tick_s
        self.idle_s = max(float(idle_s), float(tick_s))
        self._wake = threading.Event()  # the clock thread: something new may be due sooner
        self._lock = threading.RLock()
        self._network = _SimNetwork(self)
        self._periodic: list[_Periodic] = []
        self._delayed: list[_Delayed] = []
        self._seq = 0
        self._bus_off = False
        self._schedule: list[tuple[float, int, FaultSpec, bool]] = []
        motors = config.drives.motors
        self._cpr = np.array([mc.counts_per_rad for mc in motors])
        self._cpr_list: list[float] = self._cpr.tolist()
        self.drives = self._make_drives(config, home_switch_steer)
        self._by_node = {d.node_id: d for d in self.drives}
        self._inject = {d.node_id: _Injection() for d in self.drives}
        self._boot_delay = dict(boot_delay or {})
        unknown = sorted(set(self._boot_delay) - set(self._by_node))
        if unknown:
            raise ValueError(f"boot_delay: no drive with node ID {unknown}")
        steer0 = config.undercarriage.neutral_steer if initial_steer is None else initial_steer
        vmax = np.array([mc.max_velocity for mc in motors]) / self._cpr
        self.physics = UndercarriagePhysics(
            config.undercarriage,
            config.motors,
            max_velocity=vmax * 1.05,
            max_accel=np.array([mc.quick_stop_decel for mc in motors]) / self._cpr * 2.0,
            initial_steer=np.asarray(steer0, dtype=np.float64),
            t0=self.clock(),
            dt=physics_dt,
            delay=measurement_delay,
            track_base=ground_truth,
        )
        self._next_full = 0.0  # the clock thread's next full tick (physics, event TPDOs)
        self._ticking = False  # whether the clock thread ticks every tick_s
        self._target = [0.0] * len(motors)
        self._ramp = [1.0] * len(motors)
        self._sampled: tuple[float, ...] | None = None  # the history entry last sampled
        self._rpdo_of: dict[int, tuple[EmulatedDrive, int]] = {}
        self._rpdo_dirty = True
        self._threads: list[threading.Thread] = []
        self._running = threading.Event()
        self._error: BaseException | None = None
        self._started_at = 0.0
        self.syncs = 0
        self.frames_out = 0

    def _make_drives(
        self, config: HwConfig, home_switch_steer: ArrayLike | None
    ) -> list[EmulatedDrive]:
        """The drives of the configured protocol: its registry entry's emulator
        (`hw.protocols`); an unregistered protocol is a ConfigError, never a CiA 402 stand-in."""
        entry = protocols.entry(config.drives.protocol, where=f"{config.source}: drives.protocol")
        factory = protocols.resolve(entry.emulator)
        drives: list[EmulatedDrive] = factory(config, self._network, self._cpr, home_switch_steer)
        nodes = [d.node_id for d in drives]
        if nodes != [mc.node_id for mc in config.drives.motors]:
            raise PpfError(
                f"{entry.emulator}: made drives {nodes}, expected one per motor in motor order"
            )
        return drives

    # ------------------------------------------------------------------ life cycle
    def start(self) -> SimUndercarriage:
        """Power on every drive (boot-up messages) and start the threads."""
        with self._lock:
            self._started_at = self.clock()
            for d in self.drives:
                if d.node_id in self._boot_delay:
                    self._inject[d.node_id].silent = True  # powered off: hears and says nothing
                else:
                    d.boot()
            self._sample(self._started_at)
        self._running.set()
        for name, target in (("ppf-sim-rx", self._rx_loop), ("ppf-sim-clock", self._clock_loop)):
            th = threading.Thread(target=self._guard, args=(target,), name=name, daemon=True)
            th.start()
            self._threads.append(th)
        logger.info("simulated undercarriage: %d drives on %s", len(self.drives), self.bus)
        return self

    def stop(self) -> None:
        """Stop the threads (drives fall silent), close the bus if own_bus; re-raise errors."""
        self._running.clear()
        self._wake.set()
        self._link.interrupt()
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads = []
        if self.own_bus:
            self.bus.shutdown()
        self.check()

    def __enter__(self) -> SimUndercarriage:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def check(self) -> None:
        """Re-raise an exception from a simulator thread."""
        if self._error is not None:
            err, self._error = self._error, None
            raise PpfError(f"simulator thread failed: {err!r}") from err

    def _guard(self, target: object) -> None:
        _name_os_thread(threading.current_thread().name)
        try:
            target()  # type: ignore[operator]
        except BaseException as exc:
            logger.exception("simulator thread failed")
            self._error = exc
            self._running.clear()

    # ------------------------------------------------------------------ the output seam
    def _emit(self, can_id: int, data: bytes) -> None:
        if self._bus_off:
            return
        inj = self._inject.get(can_id & 0x7F)
        if can_id >= 0x80 and inj is not None and inj.silent:
            return
        try:
            self._send_frame(can_id, data)
            self.frames_out += 1
        except can.CanError as err:
            logger.warning("simulator: send 0x%03X failed: %s", can_id, err)

    def _emit_all(self, frames: list[tuple[int, bytes]]) -> None:
        """`_emit` of each frame, in one batch (one system call on the socket link)."""
        if self._bus_off:
            return
        inject = self._inject
        out = [
            (cob, data)
            for cob, data in frames
            if cob < 0x80 or (inj := inject.get(cob & 0x7F)) is None or not inj.silent
        ]
        try:
            self._link.send_frames(out)
            self.frames_out += len(out)
        except can.CanError as err:
            logger.warning("simulator: send of %d frames failed: %s", len(out), err)

    def _send(self, can_id: int, data: bytes, error: bool = False) -> None:
        try:
            self._link.send_frame(can_id, data, error)
            self.frames_out += 1
        except can.CanError as err:
            logger.warning("simulator: send 0x%03X failed: %s", can_id, err)

    # ------------------------------------------------------------------ receiving
    def _rx_loop(self) -> None:
        recv, skip = self._link.recv_frames, FLAG_ERROR | FLAG_REMOTE
        while self._running.is_set():
            frames = recv(self._link.idle_timeout_s)
            if not frames:
                continue
            with self._lock:
                now = self.clock()
                for cob, flags, data in frames:
                    if not flags & skip:
                        self._dispatch(cob, data, now)

    def _dispatch(self, cob: int, data: bytes, now: float) -> None:
        if self._bus_off:
            return
        if cob == c.SYNC_COB_ID:
            self._on_sync(now)
        elif cob == c.NMT_COB_ID:
            self._refresh(now)
            for d in self.drives:
                if not self._inject[d.node_id].silent:
                    d.on_nmt(data)
            self._rpdo_dirty = True
            self._changed()
        elif c.HEARTBEAT_BASE <= cob < c.HEARTBEAT_BASE + 0x80:
            producer = cob - c.HEARTBEAT_BASE
            for d in self.drives:
                if not self._inject[d.node_id].silent:
                    armed = d.host_heartbeat_armed
                    d.on_heartbeat(producer, now)
                    if not armed and d.host_heartbeat_armed:
                        self._wake.set()  # its consumer's deadline is new
        elif c.SDO_RX_BASE < cob < c.SDO_RX_BASE + 0x80:
            drive = self._by_node.get(cob - c.SDO_RX_BASE)
            if drive is not None and drive.sdo_allowed and not self._inject[drive.node_id].silent:
                self._refresh(now)  # an upload of 0x6064/0x606C/0x606B reads them as of now
                self._network.notify(cob, bytearray(data), now)
                self._rpdo_dirty = True
                self._changed()
        else:
            if self._rpdo_dirty:
                self._rpdo_of = {
                    cob_id: (d, k) for d in self.drives for cob_id, k in d.rpdo_cob_ids().items()
                }
                self._rpdo_dirty = False
            hit = self._rpdo_of.get(cob)
            if hit is not None and not self._inject[hit[0].node_id].silent:
                drive, k = hit
                if drive.rpdo_latched(k):  # applied at the next SYNC: nothing moves now
                    drive.on_rpdo(k, data)
                else:
                    self._refresh(now)
                    drive.on_rpdo(k, data)
                    self._update_targets()

    def _changed(self) -> None:
        """After an NMT command or SDO request: the drives' demands, and the clock's next
        due time, may have changed."""
        self._update_targets()
        self._wake.set()

    def _on_sync(self, now: float) -> None:
        self.syncs += 1
        # Answer first: advance only as far as the sample the TPDOs report (the shafts
        # `measurement_delay` before the SYNC), send them, then advance to the SYNC.
        self._advance(now - self.physics.delay)
        self._sample(now)
        answers: list[tuple[int, bytes]] = []
        for d in self.drives:
            inj = self._inject[d.node_id]
            if inj.silent:
                continue
            frames = d.on_sync()
            if not frames:
                continue
            if inj.drop > 0:
                inj.drop -= 1
                continue
            if inj.delay_n > 0:
                inj.delay_n -= 1
                for cob, data in frames:
                    self._seq += 1
                    heapq.heappush(self._delayed, _Delayed(now + inj.delay_s, self._seq, cob, data))
                self._wake.set()
                continue
            answers += frames
        self._emit_all(answers)
        self._refresh(now)
        self._update_targets()

    # ------------------------------------------------------------------ physics clock
    def _clock_loop(self) -> None:
        min_gap = 0.2 * self.tick_s  # always leave the receive thread room, even when late
        due = self.clock()
        while self._running.is_set():
            delay = due - self.clock()
            if delay < min_gap and self._ticking:  # overrun (a slow machine): still yield
                delay = min_gap
            if delay > 0:
                self._wake.wait(delay)
            self._wake.clear()
            if not self._running.is_set():
                break
            with self._lock:
                now = self.clock()
                self._ticking = self._wants_ticks()
                self._tick(now, full=self._ticking or now >= self._next_full)
                due = self._next_due(now, self._ticking)

    def _wants_ticks(self) -> bool:
        return any(d.wants_ticks() and not self._inject[d.node_id].silent for d in self.drives)

    def _next_due(self, now: float, ticking: bool) -> float:
        """When the clock thread must run next: the earliest thing due, at most idle_s on."""
        due = now + (self.tick_s if ticking else self.idle_s)
        for task in self._periodic:
            if task.active and task.due < due:
                due = task.due
        if self._delayed and self._delayed[0].due < due:
            due = self._delayed[0].due
        for d in self.drives:
            deadline = d.host_heartbeat_deadline()
            if deadline is not None and deadline < due:
                due = deadline
        for delay in self._boot_delay.values():
            due = min(due, self._started_at + delay)
        if self._schedule:
            due = min(due, self._started_at + self._schedule[0][0])
        return due

    def _tick(self, now: float, full: bool = True) -> None:
        """What is due at `now`. full: also the physics, the drives' event-driven TPDOs and
        their demands (every tick_s while a drive needs it, else at a wake-up at least
        idle_s after the last full one)."""
        consumer_due = any(
            (dl := d.host_heartbeat_deadline()) is not None and now > dl for d in self.drives
        )
        if full or consumer_due:
            self._refresh(now)
        for d in self.drives:
            d.check_host_heartbeat(now)  # a silent drive's own watchdog still runs
            if full and not self._inject[d.node_id].silent:
                for cob, data in d.event_tpdos(now):
                    self._emit(cob, data)
        if full or consumer_due:
            self._update_targets()
        if full:
            self._next_full = now + self.idle_s
        # the producers due now (the heartbeats of one period share the grid) in one batch:
        # one datagram on the socket link, one read for the driver
        due_frames = []
        for task in self._periodic:
            if task.active and now >= task.due:
                task.due = task.next_due(now)
                due_frames.append((task.can_id, task.data))
        if len(due_frames) == 1:
            self._emit(*due_frames[0])
        elif due_frames:
            self._emit_all(due_frames)
        self._periodic = [t for t in self._periodic if t.active]
        while self._delayed and self._delayed[0].due <= now:
            item = heapq.heappop(self._delayed)
            self._emit(item.can_id, item.data)
        elapsed = now - self._started_at
        for node, delay in list(self._boot_delay.items()):
            if elapsed >= delay:
                del self._boot_delay[node]
                self._inject[node].silent = False
                self._by_node[node].boot()
                logger.info("simulator: node %d powered up after %.1f s", node, elapsed)
        while self._schedule and self._schedule[0][0] <= elapsed:
            _, _, spec, clear = heapq.heappop(self._schedule)
            if clear:
                self.clear(spec.node, kind=spec.kind)
            else:
                self.inject(spec)

    def _advance(self, now: float) -> bool:
        """The physics to `now` with the current demands; whether it moved."""
        physics = self.physics
        steps = int((now - physics.t) / physics.dt)
        if steps <= 0:
            return False
        physics.advance_to(now, self._target, self._ramp)
        return True

    def _refresh(self, now: float) -> None:
        """The physics to `now`; the drives' encoders, velocity demand (0x606B) and their
        reaction to the motor's velocity (quick stop complete at standstill)."""
        if not self._advance(now):
            return
        self._sample(now)
        cpr = self._cpr_list
        actual, demand = self.physics.velocities, self.physics.demands
        for i, d in enumerate(self.drives):
            d.after_physics(actual[i] * cpr[i])
            d.velocity_demand = round(demand[i] * cpr[i])

    def _update_targets(self) -> None:
        """The drives' demands for the physics; a quick stop begun (a controlword by RPDO,
        say) makes the clock thread tick, to see it reach standstill."""
        cpr = self._cpr_list
        stopping = False
        for i, d in enumerate(self.drives):
            target, ramp = d.motion()
            self._target[i] = target / cpr[i]
            self._ramp[i] = ramp / cpr[i]
            stopping = stopping or d.state is Cia402State.QUICK_STOP_ACTIVE
        if stopping and not self._ticking:
            self._wake.set()

    def _sample(self, now: float) -> None:
        """Encoders: the shafts `measurement_delay` ago, quantised to counts (int32)."""
        pos, vel = self.physics.delayed_values(now)
        if pos is self._sampled:
            return  # the same physics step as last time: the same readings
        self._sampled = pos
        for d, p, v, cpr in zip(self.drives, pos, vel, self._cpr_list, strict=True):
            d.position = ((math.floor(p * cpr) + 2**31) % 2**32) - 2**31
            d.velocity = round(v * cpr)

    # ------------------------------------------------------------------ fault injection
    def inject(self, spec: FaultSpec) -> None:
        """Inject a fault now (see `sim_backend.faults`); it stays until `clear`."""
        with self._lock:
            self._refresh(self.clock())  # the motion up to now, with the demands before it
            try:
                self._inject_now(spec)
            finally:
                self._changed()

    def _inject_now(self, spec: FaultSpec) -> None:
        logger.warning("simulator: injecting %s", spec)
        if spec.kind is FaultKind.BUS_OFF:
            self._bus_off = True
            self._send(CAN_ERR_BUSOFF, bytes(8), error=True)
            return
        if spec.node not in self._inject:
            raise ValueError(f"fault {spec}: no drive with node ID {spec.node}")
        inj, drive = self._inject[spec.node], self._by_node[spec.node]
        if spec.kind is FaultKind.SILENT:
            inj.silent = True
        elif spec.kind is FaultKind.FAULT:
            drive.enter_fault(int(spec.value))
        elif spec.kind is FaultKind.DROP:
            inj.drop += int(spec.value)
        elif spec.kind is FaultKind.DELAY:
            inj.delay_s, inj.delay_n = float(spec.value), inj.delay_n + 1

    def clear(self, node: int | None = None, *, kind: FaultKind | None = None) -> None:
        """Clear injected faults (all, or of one node, or of one kind). A drive fault's
        cause goes away; the drive stays in FAULT until the host resets it."""
        with self._lock:
            self._wake.set()  # a silent drive that speaks again may need ticks
            if (kind in (None, FaultKind.BUS_OFF)) and self._bus_off:
                self._bus_off = False
                self._send(CAN_ERR_RESTARTED, bytes(8), error=True)
            for n, inj in self._inject.items():
                if node is not None and n != node:
                    continue
                if kind in (None, FaultKind.SILENT):
                    inj.silent = False
                if kind in (None, FaultKind.DROP):
                    inj.drop = 0
                if kind in (None, FaultKind.DELAY):
                    inj.delay_n = 0
                if kind in (None, FaultKind.FAULT):
                    self._by_node[n].fault_condition = False

    def schedule(self, spec: FaultSpec) -> None:
        """Inject `spec` at spec.at s after start, clear it spec.duration s later."""
        with self._lock:
            self._seq += 1
            heapq.heappush(self._schedule, (spec.at, self._seq, spec, False))
            if spec.duration is not None:
                self._seq += 1
                heapq.heappush(self._schedule, (spec.at + spec.duration, self._seq, spec, True))
            self._wake.set()

    # convenience wrappers
    def inject_silent(self, node: int) -> None:
        self.inject(FaultSpec(FaultKind.SILENT, node, 0.0))

    def inject_fault(self, node: int, code: int = 0x2310) -> None:
        self.inject(FaultSpec(FaultKind.FAULT, node, float(code)))

    def inject_drop(self, node: int, syncs: int = 1) -> None:
        self.inject(FaultSpec(FaultKind.DROP, node, float(syncs)))

    def inject_delay(self, node: int, delay_s: float) -> None:
        self.inject(FaultSpec(FaultKind.DELAY, node, delay_s))

    def inject_bus_off(self) -> None:
        self.inject(FaultSpec(FaultKind.BUS_OFF, None, 0.0))

    # ------------------------------------------------------------------ observation
    def ground_truth(self) -> GroundTruth:
        """The true pose, twist and slip of the base now (physics advanced to now)."""
        with self._lock:
            self._refresh(self.clock())
            return self.physics.ground_truth()

    def drive_states(self) -> dict[int, c.Cia402State]:
        with self._lock:
            return {d.node_id: d.state for d in self.drives}

    def heartbeat_losses(self) -> dict[int, list[HeartbeatLoss]]:
        with self._lock:
            return {d.node_id: list(d.heartbeat_losses) for d in self.drives}

    def drive(self, node: int) -> EmulatedDrive:
        return self._by_node[node]
