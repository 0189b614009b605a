"""Fault injection and measurement on a running service rig (tests and benchmark share it).

A row of the fault table is one function ``row_*(rig, ...) -> FaultRow``: it drives the base
with a sweeping command (every one of the eight motors turning), injects the fault, samples the
simulator's ground truth until every motor stands, then recovers the way an operator would
(clear the cause, ``{prefix}/reset`` over Zenoh) and drives again. The tests assert what must
hold (all stopped, quick stop to every motor in one cycle, recovery); the benchmark prints the
times. Times are taken by polling the simulator, which can only make them later, never earlier.

The rig is `tests.integration.conftest.Rig` (service + SimUndercarriage on one python-can
virtual channel + a loopback Zenoh client).
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from hw.cia402_codec import EMCY_BASE, RPDO_BASE, SYNC_COB_ID, Controlword
from hw.types import DriveChainState

if TYPE_CHECKING:
    from tests.integration.conftest import Rig

#: A motor shaft counts as standing below this (rad/s), as in the integration rig.
MOTOR_STILL = 0.05
#: How long every motor must stay below MOTOR_STILL to count as stopped (s).
HOLD_S = 0.2
#: Bounds a failing wait only (s).
DEADLINE = 20.0
#: Sweeping command: speed (m/s) and turn rate of its direction (rad/s), so the steering
#: motors turn as well as the drive motors when a fault hits.
SWEEP_SPEED = 0.3
SWEEP_RATE = 1.5
RESET = b'{"reset": true}'


def _packaged_drives() -> dict[str, Any]:
    import tomllib

    from ppf_driver.service.config import DEFAULT_CONFIG

    drives = tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))["drives"]
    keys = (
        "pdo_max_missed",
        "steer_heartbeat_timeout_ms",
        "drive_heartbeat_timeout_ms",
        "host_heartbeat_timeout_ms",
    )
    return {k: drives[k] for k in keys if k in drives}


#: The packaged supervision settings (ppf_driver/data/care-o-bot-3.toml [drives]); the
#: integration rig relaxes them for two shared cores, the benchmark measures with these.
PACKAGED_DRIVES: dict[str, Any] = _packaged_drives()


def loadavg() -> tuple[float, float, float]:
    """os.getloadavg(), reported with every figure (2 cores shared with other jobs)."""
    one, five, fifteen = os.getloadavg()
    return (round(one, 2), round(five, 2), round(fifteen, 2))


def eventually(predicate: Callable[[], bool], deadline: float = 10.0) -> bool:
    """`predicate()` became true within `deadline` s (polled), for checks that report."""
    end = time.monotonic() + deadline
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.02)
    return True


def wait_for(predicate: Callable[[], bool], what: str, deadline: float = DEADLINE) -> float:
    """Poll until `predicate()`; returns time.monotonic() then; AssertionError after deadline."""
    end = time.monotonic() + deadline
    while True:
        if predicate():
            return time.monotonic()
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {deadline} s waiting for {what}")
        time.sleep(0.005)


# ------------------------------------------------------------------------------ commanding
class Commander(threading.Thread):
    """Sends a command every `period` s on the rig's client until stopped (``ppf-commander``).

    twist: a fixed (vx, vy, wz), or None for the sweep: SWEEP_SPEED m/s in a direction that
    turns at SWEEP_RATE rad/s, which keeps every steering motor moving.
    """

    def __init__(
        self, rig: Rig, twist: tuple[float, float, float] | None = None, period: float = 0.05
    ) -> None:
        super().__init__(name="ppf-commander", daemon=True)
        self.rig, self.twist, self.period = rig, twist, period
        self._halt = threading.Event()
        self.sent = 0
        self.error: BaseException | None = None

    def command(self, t: float) -> tuple[float, float, float]:
        if self.twist is not None:
            return self.twist
        a = SWEEP_RATE * t
        return (SWEEP_SPEED * math.cos(a), SWEEP_SPEED * math.sin(a), 0.0)

    def run(self) -> None:
        t0 = time.monotonic()
        try:
            while not self._halt.is_set():
                self.rig.client.send_twist(*self.command(time.monotonic() - t0))
                self.sent += 1
                self._halt.wait(self.period)
        except BaseException as err:  # reported by stop()
            self.error = err

    def stop(self) -> None:
        self._halt.set()
        self.join(5.0)
        if self.error is not None:
            raise AssertionError(f"the commander failed: {self.error!r}") from self.error


@contextmanager
def commanding(rig: Rig, twist: tuple[float, float, float] | None = None) -> Iterator[Commander]:
    cmd = Commander(rig, twist)
    cmd.start()
    try:
        yield cmd
    finally:
        cmd.stop()


def all_motors_turning(rig: Rig, threshold: float = 1.0) -> bool:
    """Every one of the 2M motor shafts turns faster than `threshold` rad/s."""
    return bool(np.all(np.abs(rig.truth().motor_velocity) > threshold))


def chain(rig: Rig) -> DriveChainState:
    return rig.service.driver.state


def fresh_timing(rig: Rig) -> None:
    """Start the loop's timing statistics afresh (the loop records into `loop.timing`)."""
    from ppf_driver.service.timing import LoopTiming

    rig.service.loop.timing = LoopTiming(rig.service.loop.period_s)


# ------------------------------------------------------------------------------ measuring
@dataclass
class StopMeasurement:
    """Per motor, seconds from the injection to standing for good (nan: never stood).

    t_stop: (2M,); moving: (2M,) the motor turned (> 10 * MOTOR_STILL) at the injection;
    detected_s: injection to the chain leaving OPERATIONAL (nan: it never did).
    """

    t_stop: np.ndarray
    moving: np.ndarray
    detected_s: float
    samples: int

    @property
    def all_stopped(self) -> bool:
        return bool(np.all(np.isfinite(self.t_stop)))

    @property
    def time_to_safe_stop(self) -> float:
        """Injection to the last motor standing (s)."""
        return float(np.max(self.t_stop))

    @property
    def spread(self) -> float:
        """Last minus first stop time of the motors that were moving (s)."""
        t = self.t_stop[self.moving]
        return float(np.max(t) - np.min(t)) if t.size else 0.0


class StopRecorder(threading.Thread):
    """Samples the simulator's motor velocities and the chain state (``ppf-stop-recorder``)."""

    def __init__(self, rig: Rig, poll: float = 0.002) -> None:
        super().__init__(name="ppf-stop-recorder", daemon=True)
        self.rig, self.poll = rig, poll
        self.samples: list[tuple[float, np.ndarray, DriveChainState]] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            gt = self.rig.truth()
            self.samples.append(
                (time.monotonic(), np.abs(gt.motor_velocity), self.rig.service.driver.state)
            )
            time.sleep(self.poll)

    def stop(self) -> None:
        self._halt.set()
        self.join(5.0)

    def standing_for(self, hold: float) -> bool:
        """Every motor below MOTOR_STILL for the last `hold` s of samples."""
        if not self.samples:
            return False
        t_end = self.samples[-1][0]
        recent = [v for t, v, _ in self.samples if t >= t_end - hold]
        return (
            self.samples[0][0] <= t_end - hold
            and len(recent) > 3
            and all(np.all(v < MOTOR_STILL) for v in recent)
        )

    def result(self, t0: float) -> StopMeasurement:
        t = np.array([s[0] for s in self.samples])
        v = np.array([s[1] for s in self.samples])
        states = [s[2] for s in self.samples]
        before = np.nonzero(t <= t0)[0]
        at = v[before[-1]] if before.size else v[0]
        moving = at > 10 * MOTOR_STILL
        n = v.shape[1]
        t_stop = np.full(n, np.nan)
        for k in range(n):
            over = np.nonzero(v[:, k] >= MOTOR_STILL)[0]
            last_over = over[-1] if over.size else -1
            if last_over + 1 < len(t) and v[-1, k] < MOTOR_STILL:
                t_stop[k] = max(0.0, float(t[last_over + 1] - t0))
        detected = next(
            (
                float(ts - t0)
                for ts, st in zip(t, states, strict=True)
                if ts >= t0 and st is not DriveChainState.OPERATIONAL
            ),
            math.nan,
        )
        return StopMeasurement(t_stop, moving, detected, len(t))


def measure_stop(rig: Rig, inject: Callable[[], None], what: str) -> StopMeasurement:
    """Record, call `inject` (t0 just before it), wait until every motor stands HOLD_S."""
    rec = StopRecorder(rig)
    rec.start()
    try:
        time.sleep(0.05)
        t0 = time.monotonic()
        inject()
        wait_for(lambda: rec.standing_for(HOLD_S), f"every motor to stand after {what}")
    finally:
        rec.stop()
    return rec.result(t0)


# ------------------------------------------------------------------------------ CAN frames
@dataclass
class QuickStopCycle:
    """What the bus shows about the stop: SYNCs from the trigger frame to the first quick-stop
    RPDO, and the nodes that got quick stop in that first cycle (before the next SYNC)."""

    syncs_to_quick_stop: int
    nodes_in_first_cycle: set[int]


def quick_stop_cycle(
    frames: list[can.Message], trigger: Callable[[can.Message], bool] | None = None
) -> QuickStopCycle | None:
    """Find the first quick-stop RPDO1 (after the first `trigger` frame, if given)."""
    start = 0
    if trigger is not None:
        hits = [k for k, m in enumerate(frames) if trigger(m)]
        if not hits:
            return None
        start = hits[0]
    syncs = 0
    first: int | None = None
    nodes: set[int] = set()
    for m in frames[start:]:
        cob = m.arbitration_id
        if cob == SYNC_COB_ID:
            if first is not None:
                break
            syncs += 1
        elif RPDO_BASE[0] < cob < RPDO_BASE[0] + 0x80 and len(m.data) >= 2:
            cw = int.from_bytes(m.data[:2], "little")
            if cw == Controlword.QUICK_STOP:
                first = syncs if first is None else first
                nodes.add(cob - RPDO_BASE[0])
    if first is None:
        return None
    return QuickStopCycle(first, nodes)


def is_emcy_of(node: int) -> Callable[[can.Message], bool]:
    return lambda m: m.arbitration_id == EMCY_BASE + node and not m.is_error_frame


# ------------------------------------------------------------------------------ recovery
def rearm(rig: Rig) -> None:
    """After a reset or release: a zero twist re-arms the client's commands (the gate)."""
    source = rig.client.source
    end = time.monotonic() + DEADLINE
    while not rig.service.filter.is_armed(source):
        if time.monotonic() > end:
            raise AssertionError("the client's zero twist never re-armed its commands")
        rig.client.send_twist(0.0, 0.0, 0.0)
        time.sleep(0.02)


def reset_and_drive(rig: Rig, clear: Callable[[], None] | None = None) -> float:
    """Clear the cause, put {prefix}/reset until the chain is back, drive again.

    Returns seconds from the first reset to every motor turning under the sweep again.
    """
    if clear is not None:
        clear()
        time.sleep(0.2)
    key = f"{rig.config.zenoh.prefix}/reset"
    t0 = time.monotonic()
    rig.client.put(key, RESET)
    end = time.monotonic() + DEADLINE
    while chain(rig) is not DriveChainState.OPERATIONAL:
        if time.monotonic() > end:
            raise AssertionError(
                f"no recovery: chain {chain(rig).value}, {rig.service.driver.faults()}"
            )
        time.sleep(0.05)
        if time.monotonic() - t0 > 2.0 and chain(rig) is DriveChainState.FAULT:
            rig.client.put(key, RESET)  # the figure still counts from the first reset
    rearm(rig)
    with commanding(rig):
        wait_for(lambda: all_motors_turning(rig), "every motor turning again after the reset")
    return time.monotonic() - t0


# ------------------------------------------------------------------------------ the rows
@dataclass
class FaultRow:
    """One row of the fault table (times in s)."""

    fault: str
    detected_s: float
    safe_stop_s: float
    spread_s: float
    together: str
    recovery: str
    recovery_s: float
    load: tuple[float, float, float] = field(default_factory=loadavg)
    extra: dict[str, Any] = field(default_factory=dict)


def drive_and_inject(rig: Rig, inject: Callable[[], None], what: str) -> StopMeasurement:
    """Sweep until every motor turns, then inject and measure the stop (the sweep goes on:
    the fault, not silence, must stop the base)."""
    with commanding(rig):
        wait_for(lambda: all_motors_turning(rig), "every motor turning")
        rig.frames()
        return measure_stop(rig, inject, what)


def row_drive_dropout(rig: Rig, index: int) -> FaultRow:
    """Motor `index` (0..2M-1) falls silent (no frames out, none taken in)."""
    mc = rig.config.hw.drives.motors[index]
    m = drive_and_inject(rig, lambda: rig.sim.inject_silent(mc.node_id), f"{mc.name} silent")
    frames = rig.frames()
    qs = quick_stop_cycle(frames)
    live = {x.node_id for x in rig.config.hw.drives.motors} - {mc.node_id}
    others = np.delete(m.t_stop, index)
    faults = rig.service.driver.faults()
    rec = reset_and_drive(rig, lambda: rig.sim.clear(mc.node_id))
    return FaultRow(
        fault=f"drive {mc.name} (node {mc.node_id}) drops out",
        detected_s=m.detected_s,
        safe_stop_s=m.time_to_safe_stop,
        spread_s=m.spread,
        together=(
            f"yes: the 7 others in one cycle, all standing at {np.max(others) * 1e3:.0f} ms"
            if qs is not None and live <= qs.nodes_in_first_cycle
            else "no"
        )
        + f"; the lost drive on its own watchdog at {m.t_stop[index] * 1e3:.0f} ms",
        recovery="clear + reset over Zenoh",
        recovery_s=rec,
        extra={
            "measurement": m,
            "quick_stop": qs,
            "others_stop_s": float(np.max(others)),
            "others_spread_s": float(np.max(others) - np.min(others)),
            "faults": faults,
        },
    )


def row_emcy(rig: Rig, node: int = 4, code: int = 0x2310) -> FaultRow:
    """The drive `node` reports a fault (EMCY `code`, CiA 402 FAULT)."""
    m = drive_and_inject(rig, lambda: rig.sim.inject_fault(node, code), f"EMCY 0x{code:04X}")
    qs = quick_stop_cycle(rig.frames(), trigger=is_emcy_of(node))
    faults = rig.service.driver.faults()
    rec = reset_and_drive(rig, lambda: rig.sim.clear(node))
    return FaultRow(
        fault=f"EMCY 0x{code:04X} + drive fault (node {node})",
        detected_s=m.detected_s,
        safe_stop_s=m.time_to_safe_stop,
        spread_s=m.spread,
        together=_together(rig, qs, set()),
        recovery="clear + reset over Zenoh",
        recovery_s=rec,
        extra={"measurement": m, "quick_stop": qs, "faults": faults},
    )


def _together(rig: Rig, qs: QuickStopCycle | None, lost: set[int]) -> str:
    nodes = {x.node_id for x in rig.config.hw.drives.motors} - lost
    if qs is None:
        return "no quick stop RPDO seen"
    if nodes <= qs.nodes_in_first_cycle:
        return f"yes: {len(nodes)} in one cycle ({qs.syncs_to_quick_stop} SYNC after the trigger)"
    return f"no: {sorted(qs.nodes_in_first_cycle)} first"


class Duplicator(threading.Thread):
    """Re-sends every TPDO and drive heartbeat once more (``ppf-duplicator``).

    stale=False: the copy right away (duplicated frames); stale=True: the copy of the previous
    frame of that COB-ID, so old data arrives after new (stale frames).
    """

    def __init__(self, channel: str, stale: bool = False) -> None:
        super().__init__(name="ppf-duplicator", daemon=True)
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.stale = stale
        self.sent = 0
        self._last: dict[int, bytes] = {}
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None or msg.is_error_frame:
                continue
            cob = msg.arbitration_id
            if not (0x181 <= cob <= 0x2FF or 0x701 <= cob <= 0x77F):
                continue
            data = bytes(msg.data)
            copy = self._last.get(cob) if self.stale else data
            self._last[cob] = data
            if copy is not None:
                self.bus.send(can.Message(arbitration_id=cob, data=copy, is_extended_id=False))
                self.sent += 1

    def stop(self) -> None:
        self._halt.set()
        self.join(5.0)
        self.bus.shutdown()


def row_duplicates(rig: Rig, seconds: float = 3.0, stale: bool = False) -> dict[str, Any]:
    """Every TPDO and heartbeat twice (or a stale copy after each): the base keeps following
    the sweep, no fault. Returns the counts and the chain state."""
    dup = Duplicator(rig.channel, stale=stale)
    faults_before = len(rig.service.driver.fault_log())
    with commanding(rig):
        wait_for(lambda: all_motors_turning(rig), "every motor turning")
        dup.start()
        try:
            end = time.monotonic() + seconds
            turning = 0
            polls = 0
            while time.monotonic() < end:
                polls += 1
                turning += all_motors_turning(rig)
                time.sleep(0.05)
        finally:
            dup.stop()
        still_turning = eventually(lambda: all_motors_turning(rig))
    return {
        "copies": dup.sent,
        "state": chain(rig),
        "new_faults": rig.service.driver.fault_log()[faults_before:],
        "turning_fraction": turning / max(polls, 1),
        "still_turning": still_turning,
        "load": loadavg(),
    }


def row_late_answers(
    rig: Rig, node: int = 6, delay: float | None = None, answers: int | None = None
) -> FaultRow:
    """The drive's TPDO answers come `delay` s late (stale when they arrive), pdo_max_missed
    + 5 times in a row: a PDO timeout once pdo_max_missed cycles passed without an answer; the
    late frames arriving afterwards do not undo it. Default delay: pdo_max_missed + 3 cycles
    (a shorter steady delay is not detected: see test_faults, the xfail test)."""
    missed = rig.config.hw.drives.pdo_max_missed
    if answers is None:
        answers = missed + 5
    if delay is None:
        delay = (missed + 3) * rig.config.service.period_s

    def inject() -> None:
        for _ in range(answers):
            rig.sim.inject_delay(node, delay)

    m = drive_and_inject(rig, inject, "late TPDO answers")
    qs = quick_stop_cycle(rig.frames())
    rig.sim.clear(node)  # no new late answers; those on their way still come
    time.sleep(delay + 0.2)  # every late frame has arrived, during the fault
    faults = rig.service.driver.faults()
    held = chain(rig)
    rec = reset_and_drive(rig)
    return FaultRow(
        fault=f"stale frames: node {node}'s answers {delay * 1e3:.0f} ms late",
        detected_s=m.detected_s,
        safe_stop_s=m.time_to_safe_stop,
        spread_s=m.spread,
        together=_together(rig, qs, set()),
        recovery="reset over Zenoh",
        recovery_s=rec,
        extra={"measurement": m, "quick_stop": qs, "faults": faults, "held": held},
    )


def row_bus_off(rig: Rig, off_s: float = 0.5) -> FaultRow:
    """The bus goes off: the host sees the error frame; the drives hear nothing, so they stop on
    their own heartbeat consumer. Then the controller restarts and a reset brings all back."""
    m = drive_and_inject(rig, rig.sim.inject_bus_off, "bus-off")
    faults = rig.service.driver.faults()
    bus = rig.service.driver.bus_state
    losses = {n: len(v) for n, v in rig.sim.heartbeat_losses().items()}
    rec = reset_and_drive(rig, rig.sim.clear)
    consumer = rig.config.hw.drives.host_heartbeat_timeout_ms / 1000.0
    return FaultRow(
        fault="bus-off, then controller restart",
        detected_s=m.detected_s,
        safe_stop_s=m.time_to_safe_stop,
        spread_s=m.spread,
        together=f"each drive on its own watchdog ({consumer * 1e3:.0f} ms consumer)",
        recovery="bus restart + reset over Zenoh",
        recovery_s=rec,
        extra={"measurement": m, "faults": faults, "bus": bus, "losses": losses},
    )


def row_frozen_service(rig: Rig) -> FaultRow:
    """The service freezes (its loop thread ends without any shutdown: no more set points,
    SYNC or host heartbeat, as after SIGKILL): every drive quick-stops on its own heartbeat
    consumer. Recovery is a new service on the same bus (what systemd's restart does)."""
    from ppf_driver.service.app import DriverService
    from ppf_driver.service.client import PpfClient
    from ppf_driver.service.zenoh_config import loopback_config
    from tests.helpers import free_port

    m = drive_and_inject(rig, rig.service.loop.stop, "the loop frozen")
    losses = rig.sim.heartbeat_losses()
    rig.service.zenoh.close()  # the dead process's session (and liveliness token) is gone
    port = free_port()
    t0 = time.monotonic()
    fresh = DriverService(rig.config, zenoh_config=loopback_config(listen_port=port))
    fresh.start()
    client = PpfClient(loopback_config(connect=[port]), source="reliability")
    try:
        assert client.wait_alive(DEADLINE), "the restarted service's token was never seen"
        end = time.monotonic() + DEADLINE
        while not all_motors_turning(rig):
            if time.monotonic() > end:
                raise AssertionError(
                    f"the restarted service does not drive the base: {fresh.driver.state}, "
                    f"{fresh.driver.faults()}"
                )
            a = SWEEP_RATE * (time.monotonic() - t0)
            client.send_twist(SWEEP_SPEED * math.cos(a), SWEEP_SPEED * math.sin(a), 0.0)
            time.sleep(0.05)
        rec = time.monotonic() - t0
        for _ in range(3):
            client.send_twist(0.0, 0.0, 0.0)
    finally:
        client.close()
        fresh.stop()
    consumer = rig.config.hw.drives.host_heartbeat_timeout_ms / 1000.0
    return FaultRow(
        fault="service frozen / killed (no shutdown)",
        detected_s=math.nan,
        safe_stop_s=m.time_to_safe_stop,
        spread_s=m.spread,
        together=f"each drive on its own watchdog ({consumer * 1e3:.0f} ms consumer)",
        recovery="restart (new service on the same bus)",
        recovery_s=rec,
        extra={"measurement": m, "losses": losses, "consumer": consumer},
    )


class NotifyListener(threading.Thread):
    """Receives sd_notify datagrams on `path` and time-stamps them (``ppf-notify-listener``)."""

    def __init__(self, path: str) -> None:
        import socket

        super().__init__(name="ppf-notify-listener", daemon=True)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            now = time.monotonic()
            self.messages.extend((now, line) for line in data.decode().splitlines())

    def pings(self, after: float = -math.inf, before: float = math.inf) -> list[float]:
        return [t for t, line in list(self.messages) if line == "WATCHDOG=1" and after < t < before]

    def stop(self) -> None:
        self._halt.set()
        self.join(5.0)
        self.sock.close()


def row_stalled_loop(rig: Rig, notify: NotifyListener, stall_s: float | None = None) -> FaultRow:
    """A cycle blocks (the loop's Zenoh check hangs): the watchdog pings stop, the drives stop
    on their own heartbeat consumer; under systemd, WatchdogSec then kills and restarts the
    service. Here the stall ends instead: the chain is in FAULT (the drives quick-stopped) and
    a reset recovers."""
    consumer = rig.config.hw.drives.host_heartbeat_timeout_ms / 1000.0
    if stall_s is None:  # long enough for the drives' own watchdog and their quick stop
        stall_s = consumer + 1.0
    entered = threading.Event()
    release = threading.Event()
    stalled_at: list[float] = []
    original = rig.service.zenoh.check

    def stalling_check() -> None:
        if not release.is_set():
            stalled_at.append(time.monotonic())
            entered.set()
            release.wait(DEADLINE)
        original()

    def inject() -> None:
        rig.service.zenoh.check = stalling_check  # type: ignore[method-assign]
        entered.wait(5.0)

    m = drive_and_inject(rig, inject, "the stalled loop")
    wait_for(lambda: time.monotonic() - stalled_at[0] >= stall_s, "the stall to last")
    t_stall = stalled_at[0]
    t_release = time.monotonic()
    pings_during = notify.pings(after=t_stall, before=t_release)
    pings_before = notify.pings(before=t_stall)
    release.set()
    rig.service.zenoh.check = original  # type: ignore[method-assign]
    losses = rig.sim.heartbeat_losses()
    wait_for(lambda: bool(notify.pings(after=t_release)), "watchdog pings after the stall")
    held = chain(rig)
    rec = reset_and_drive(rig)
    return FaultRow(
        fault=f"control loop stalled for {stall_s:.1f} s",
        detected_s=math.nan,
        safe_stop_s=m.time_to_safe_stop,
        spread_s=m.spread,
        together=f"each drive on its own watchdog ({consumer * 1e3:.0f} ms consumer)",
        recovery="watchdog restart (systemd); here: stall ends, reset over Zenoh",
        recovery_s=rec,
        extra={
            "measurement": m,
            "pings_before": len(pings_before),
            "pings_during": len(pings_during),
            "losses": losses,
            "held": held,
        },
    )


def row_peers(rig: Rig, rounds: int = 20, per_round: int = 5) -> dict[str, Any]:
    """Zenoh sessions come and go (each subscribes to telemetry and queries ppf/status) while
    the base follows the sweep: the loop keeps running, the liveliness never drops, no fault."""
    from ppf_driver.service.client import PpfClient
    from ppf_driver.service.zenoh_config import loopback_config

    seen_alive: list[bool] = []
    rig.client.watch_alive(seen_alive.append)
    fresh_timing(rig)
    faults_before = len(rig.service.driver.fault_log())
    states: set[str] = set()

    def on_state(s: dict[str, Any]) -> None:
        states.add(s["command"]["state"])

    rig.client.subscribe_state(on_state)
    received = 0
    t0 = time.monotonic()
    with commanding(rig):
        wait_for(lambda: all_motors_turning(rig), "every motor turning")
        for _ in range(rounds):
            peers = [
                PpfClient(loopback_config(connect=[rig.port]), source="peer")
                for _ in range(per_round)
            ]
            got: list[int] = [0]

            def count(_msg: object, got: list[int] = got) -> None:
                got[0] += 1

            for p in peers:
                p.subscribe_state(count)
            for p in peers[:1]:
                p.get_status(timeout=5.0)
            time.sleep(0.1)
            for p in peers:
                p.close()
            received += got[0]
        turning = eventually(lambda: all_motors_turning(rig))
    after = rig.service.loop.summary()
    return {
        "sessions": rounds * per_round,
        "seconds": time.monotonic() - t0,
        "telemetry_received_by_peers": received,
        "liveliness_lost": [a for a in seen_alive if not a],
        "command_states": states,
        "new_faults": rig.service.driver.fault_log()[faults_before:],
        "still_turning": turning,
        "missed_deadlines": after.missed_deadlines,
        "cycles": after.cycles,
        "jitter_p99_ms": after.jitter_p99 * 1e3,
        "jitter_max_ms": after.jitter_max * 1e3,
        "load": loadavg(),
    }


@contextmanager
def busy_cores() -> Iterator[list[Any]]:
    """One busy-looping process pinned to each core (``os.sched_setaffinity``)."""
    import subprocess
    import sys

    procs = []
    for core in sorted(os.sched_getaffinity(0)):
        code = f"import os\nos.sched_setaffinity(0, {{{core}}})\nwhile True:\n    pass\n"
        procs.append(subprocess.Popen([sys.executable, "-c", code]))
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
            p.wait(5.0)


def row_cpu_load(rig: Rig, seconds: float = 4.0) -> dict[str, Any]:
    """A busy process on each core while driving: the base still follows the command."""
    twist = (0.3, 0.1, 0.3)
    fresh_timing(rig)
    faults_before = len(rig.service.driver.fault_log())
    with busy_cores() as procs, commanding(rig, twist):
        follows = True
        try:
            wait_for(rig.reaches(twist, rel=0.05), "the commanded twist under load")
        except AssertionError:
            follows = False
        time.sleep(seconds)
        err = rig.speed(rig.truth().twist - np.asarray(twist))
        alive = all(p.poll() is None for p in procs)
        summary = rig.service.loop.summary()
        load = loadavg()
    return {
        "follows": follows,
        "twist_error": err,
        "busy_procs_alive": alive,
        "state": chain(rig),
        "new_faults": rig.service.driver.fault_log()[faults_before:],
        "cycles": summary.cycles,
        "missed_deadlines": summary.missed_deadlines,
        "jitter_p50_ms": summary.jitter_p50 * 1e3,
        "jitter_p99_ms": summary.jitter_p99 * 1e3,
        "jitter_max_ms": summary.jitter_max * 1e3,
        "cycle_p99_ms": summary.cycle_p99 * 1e3,
        "load": load,
    }


# ------------------------------------------------------------------------------ load
def rss_mib() -> float:
    """Resident set size of this process (MiB), from /proc/self/status."""
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def row_flood(rig: Rig, rate: float = 10_000.0, seconds: float = 3.0) -> dict[str, Any]:
    """cmd_vel at `rate` Hz from another process while the service runs: loop deadlines,
    what the filter holds afterwards (the newest command), memory before and after."""
    import json
    import subprocess
    import sys

    fresh_timing(rig)
    received0 = rig.service.zenoh.stats()["received"]["json"]
    rss0 = rss_mib()
    peak = rss0
    requested: list[list[float]] = []
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tests.reliability.flood",
            "--port",
            str(rig.port),
            "--prefix",
            rig.config.zenoh.prefix,
            "--rate",
            str(rate),
            "--seconds",
            str(seconds),
            "--hold",
            "1.5",
        ],
        stdout=subprocess.PIPE,
        text=True,
        cwd=os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))),
    )
    while proc.poll() is None:
        peak = max(peak, rss_mib())
        s = rig.telemetry.last_state()
        if s is not None:
            requested.append(s["command"]["requested"])
        time.sleep(0.02)
    out, _ = proc.communicate(timeout=30)
    if proc.returncode != 0:
        raise AssertionError(f"the flood process failed ({proc.returncode}): {out}")
    sent = json.loads(out.strip().splitlines()[-1])
    summary = rig.service.loop.summary()
    stats = rig.service.zenoh.stats()
    return {
        "sent": sent["sent"],
        "achieved_rate": sent["rate"],
        "last": tuple(sent["last"]),
        "received": stats["received"]["json"] - received0,
        "twist_replaced": stats["twist_replaced"],
        "requested_seen": requested,
        "state": chain(rig),
        "cycles": summary.cycles,
        "missed_deadlines": summary.missed_deadlines,
        "overruns": summary.overruns,
        "jitter_p99_ms": summary.jitter_p99 * 1e3,
        "jitter_max_ms": summary.jitter_max * 1e3,
        "cycle_p99_ms": summary.cycle_p99 * 1e3,
        "rss_before_mib": rss0,
        "rss_peak_mib": peak,
        "rss_after_mib": rss_mib(),
        "load": loadavg(),
        "sender_load": tuple(sent["load"]),
    }


def row_subscribers(rig: Rig, sessions: int = 20, seconds: float = 3.0) -> dict[str, Any]:
    """`sessions` Zenoh sessions subscribed to ppf/state and ppf/odom while the base follows a
    command: every one gets telemetry, the loop keeps its deadlines."""
    from ppf_driver.service.client import PpfClient
    from ppf_driver.service.zenoh_config import loopback_config

    twist = (0.2, 0.0, 0.2)
    counts = [[0, 0] for _ in range(sessions)]
    clients = []
    try:
        for k in range(sessions):
            cl = PpfClient(loopback_config(connect=[rig.port]), source=f"sub{k}")

            def on_state(_m: object, k: int = k) -> None:
                counts[k][0] += 1

            def on_odom(_m: object, k: int = k) -> None:
                counts[k][1] += 1

            cl.subscribe_state(on_state)
            cl.subscribe_odom(on_odom)
            clients.append(cl)
        with commanding(rig, twist):
            wait_for(lambda: all(c[0] > 0 and c[1] > 0 for c in counts), "telemetry to all")
            fresh_timing(rig)
            before = [list(c) for c in counts]
            time.sleep(seconds)
            after = [list(c) for c in counts]
            follows = eventually(rig.reaches(twist, rel=0.05))
    finally:
        for cl in clients:
            cl.close()
    summary = rig.service.loop.summary()
    rate = rig.config.service.rate_hz / rig.config.service.telemetry_divisor
    per_s = [(a[0] - b[0]) / seconds for a, b in zip(after, before, strict=True)]
    return {
        "sessions": sessions,
        "state_rate_min_hz": min(per_s),
        "state_rate_median_hz": float(np.median(per_s)),
        "published_hz": rate,
        "every_session_got_both": all(c[0] > 0 and c[1] > 0 for c in after),
        "follows": follows,
        "state": chain(rig),
        "cycles": summary.cycles,
        "missed_deadlines": summary.missed_deadlines,
        "jitter_p99_ms": summary.jitter_p99 * 1e3,
        "jitter_max_ms": summary.jitter_max * 1e3,
        "load": loadavg(),
    }
