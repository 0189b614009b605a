"""The simulated undercarriage: 2M emulated CiA 402 drives and their physics on a CAN bus.

Two named threads: ``ppf-sim-rx`` receives every frame and answers it (NMT, SDO, RPDOs, SYNC:
TPDOs with the measurements as they were `measurement_delay` ago), ``ppf-sim-clock`` runs the
physics clock, the drives' heartbeat producers and consumers, delayed frames and scheduled
faults. All frames leave through one seam, `_emit`, where injected faults act. An exception in
either thread is stored and re-raised by `check()` and `stop()`.
"""

from __future__ import annotations

import heapq
import logging
import math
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
from hw.config import HwConfig
from ppf_driver.errors import PpfError
from sim_backend.drive import EmulatedDrive, HeartbeatLoss
from sim_backend.faults import FaultKind, FaultSpec
from sim_backend.physics import GroundTruth, UndercarriagePhysics

logger = logging.getLogger(__name__)


class _Periodic:
    """Stands in for canopen's PeriodicMessageTask: sent by the sim clock thread."""

    def __init__(self, sim: SimUndercarriage, can_id: int, data: bytes, period: float):
        self.sim, self.can_id, self.data, self.period = sim, can_id, bytes(data), period
        self.due = sim.clock()
        self.active = True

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
        own_bus: bool = False,
        clock: Callable[[], float] | None = None,
        home_switch_steer: ArrayLike | None = None,
        boot_delay: Mapping[int, float] | None = None,
    ):
        self.config = config
        self.bus = bus
        self.own_bus = own_bus
        self.clock: Callable[[], float] = clock or time.monotonic
        self.tick_s = tick_s
        self._lock = threading.RLock()
        self._network = _SimNetwork(self)
        self._periodic: list[_Periodic] = []
        self._delayed: list[_Delayed] = []
        self._seq = 0
        self._bus_off = False
        self._schedule: list[tuple[float, int, FaultSpec, bool]] = []
        motors = config.drives.motors
        self._cpr = np.array([mc.counts_per_rad for mc in motors])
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
        )
        self._target = np.zeros(len(motors))
        self._ramp = np.ones(len(motors))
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
        node = can_id & 0x7F
        inj = self._inject.get(node)
        if can_id >= 0x80 and inj is not None and inj.silent:
            return
        self._send(can_id, data)

    def _send(self, can_id: int, data: bytes, error: bool = False) -> None:
        msg = can.Message(
            arbitration_id=can_id, data=data, is_extended_id=False, is_error_frame=error
        )
        try:
            self.bus.send(msg)
            self.frames_out += 1
        except can.CanError as err:
            logger.warning("simulator: send 0x%03X failed: %s", can_id, err)

    # ------------------------------------------------------------------ receiving
    def _rx_loop(self) -> None:
        while self._running.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None or msg.is_error_frame or msg.is_remote_frame:
                continue
            with self._lock:
                self._dispatch(msg, self.clock())

    def _dispatch(self, msg: can.Message, now: float) -> None:
        if self._bus_off:
            return
        cob, data = msg.arbitration_id, bytes(msg.data)
        if cob == c.SYNC_COB_ID:
            self._on_sync(now)
        elif cob == c.NMT_COB_ID:
            for d in self.drives:
                if not self._inject[d.node_id].silent:
                    d.on_nmt(data)
            self._rpdo_dirty = True
        elif c.HEARTBEAT_BASE <= cob < c.HEARTBEAT_BASE + 0x80:
            for d in self.drives:
                if not self._inject[d.node_id].silent:
                    d.on_heartbeat(cob - c.HEARTBEAT_BASE, now)
        elif c.SDO_RX_BASE < cob < c.SDO_RX_BASE + 0x80:
            drive = self._by_node.get(cob - c.SDO_RX_BASE)
            if drive is not None and drive.sdo_allowed and not self._inject[drive.node_id].silent:
                self._network.notify(cob, bytearray(data), msg.timestamp)
                self._rpdo_dirty = True
        else:
            if self._rpdo_dirty:
                self._rpdo_of = {
                    cob_id: (d, k) for d in self.drives for cob_id, k in d.rpdo_cob_ids().items()
                }
                self._rpdo_dirty = False
            hit = self._rpdo_of.get(cob)
            if hit is not None and not self._inject[hit[0].node_id].silent:
                hit[0].on_rpdo(hit[1], data)

    def _on_sync(self, now: float) -> None:
        self.syncs += 1
        self._advance(now)
        self._sample(now)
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
                continue
            for cob, data in frames:
                self._emit(cob, data)
        self._update_targets()

    # ------------------------------------------------------------------ physics clock
    def _clock_loop(self) -> None:
        due = self.clock()
        min_gap = 0.2 * self.tick_s  # always leave the receive thread room, even when late
        while self._running.is_set():
            due += self.tick_s
            delay = due - self.clock()
            if delay < min_gap:  # overrun (a slow machine): resynchronise, still yield
                delay = min_gap
                due = self.clock() + min_gap
            time.sleep(delay)
            with self._lock:
                self._tick(self.clock())

    def _tick(self, now: float) -> None:
        self._advance(now)
        self._sample(now)  # a drive's actual values run without SYNC (0x6064/0x606C by SDO)
        actual = self.physics.vel * self._cpr
        demand = self.physics.demand * self._cpr
        for i, d in enumerate(self.drives):
            d.after_physics(float(actual[i]))
            d.velocity_demand = round(float(demand[i]))
            d.check_host_heartbeat(now)  # a silent drive's own watchdog still runs
            if not self._inject[d.node_id].silent:
                for cob, data in d.event_tpdos(now):
                    self._emit(cob, data)
        self._update_targets()
        for task in self._periodic:
            if task.active and now >= task.due:
                task.due = max(task.due + task.period, now - task.period)
                self._emit(task.can_id, task.data)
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

    def _advance(self, now: float) -> None:
        self.physics.advance(now, self._target, self._ramp)

    def _update_targets(self) -> None:
        for i, d in enumerate(self.drives):
            target, ramp = d.motion()
            self._target[i] = target / self._cpr[i]
            self._ramp[i] = ramp / self._cpr[i]

    def _sample(self, now: float) -> None:
        """Encoders: the shafts `measurement_delay` ago, quantised to counts (int32)."""
        pos, vel = self.physics.delayed(now)
        counts = np.floor(pos * self._cpr).astype(np.int64)
        wrapped = ((counts + 2**31) % 2**32) - 2**31
        for i, d in enumerate(self.drives):
            d.position = int(wrapped[i])
            d.velocity = round(float(vel[i] * self._cpr[i]))

    # ------------------------------------------------------------------ fault injection
    def inject(self, spec: FaultSpec) -> None:
        """Inject a fault now (see `sim_backend.faults`); it stays until `clear`."""
        with self._lock:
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
            self._advance(self.clock())
            return self.physics.ground_truth()

    def drive_states(self) -> dict[int, c.Cia402State]:
        with self._lock:
            return {d.node_id: d.state for d in self.drives}

    def heartbeat_losses(self) -> dict[int, list[HeartbeatLoss]]:
        with self._lock:
            return {d.node_id: list(d.heartbeat_losses) for d in self.drives}

    def drive(self, node: int) -> EmulatedDrive:
        return self._by_node[node]
