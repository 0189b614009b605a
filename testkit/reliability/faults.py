"""The fault rows: each drives the sweep, injects one fault, measures the stop and recovers."""

from __future__ import annotations

import math
import socket
import threading
import time
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from ppf_driver.service.app import DriverService
from ppf_driver.service.client import PpfClient
from ppf_driver.service.zenoh_config import loopback_config
from testkit.net import free_port
from testkit.reliability.drive import (
    all_motors_turning,
    chain,
    commanding,
    consumer_s,
    fault_count,
    faults_since,
    loadavg,
    reset_and_drive,
    sweep,
    wait_all_turning,
)
from testkit.reliability.stops import (
    FaultRow,
    drive_and_inject,
    is_emcy_of,
    quick_stop_cycle,
    together,
)
from testkit.wait import DEADLINE, eventually, wait_for
from testkit.worker import Worker

if TYPE_CHECKING:
    from testkit.service_rig import Rig

_ZENOH_RESET = "clear + reset over Zenoh"


def _own_watchdog(rig: Rig) -> str:
    return f"each drive on its own watchdog ({consumer_s(rig) * 1e3:.0f} ms consumer)"


def row_drive_dropout(rig: Rig, index: int) -> FaultRow:
    """Motor `index` (0..2M-1) falls silent (no frames out, none taken in)."""
    mc = rig.config.hw.drives.motors[index]
    m = drive_and_inject(rig, lambda: rig.sim.inject_silent(mc.node_id), f"{mc.name} silent")
    qs = quick_stop_cycle(rig.frames())
    live = {x.node_id for x in rig.config.hw.drives.motors} - {mc.node_id}
    others = np.delete(m.t_stop, index)
    faults = rig.service.driver.faults()
    rec = reset_and_drive(rig, lambda: rig.sim.clear(mc.node_id))
    return FaultRow.of(
        m,
        fault=f"drive {mc.name} (node {mc.node_id}) drops out",
        together=(
            f"yes: the 7 others in one cycle, all standing at {np.max(others) * 1e3:.0f} ms"
            if qs is not None and live <= qs.nodes_in_first_cycle
            else "no"
        )
        + f"; the lost drive on its own watchdog at {m.t_stop[index] * 1e3:.0f} ms",
        recovery=_ZENOH_RESET,
        recovery_s=rec,
        quick_stop=qs,
        others_stop_s=float(np.max(others)),
        others_spread_s=float(np.max(others) - np.min(others)),
        faults=faults,
    )


def row_emcy(rig: Rig, node: int = 4, code: int = 0x2310) -> FaultRow:
    """The drive `node` reports a fault (EMCY `code`, CiA 402 FAULT)."""
    m = drive_and_inject(rig, lambda: rig.sim.inject_fault(node, code), f"EMCY 0x{code:04X}")
    qs = quick_stop_cycle(rig.frames(), trigger=is_emcy_of(node))
    faults = rig.service.driver.faults()
    rec = reset_and_drive(rig, lambda: rig.sim.clear(node))
    return FaultRow.of(
        m,
        fault=f"EMCY 0x{code:04X} + drive fault (node {node})",
        together=together(rig, qs),
        recovery=_ZENOH_RESET,
        recovery_s=rec,
        quick_stop=qs,
        faults=faults,
    )


class Duplicator(Worker):
    """Re-sends every TPDO and drive heartbeat once more (``ppf-duplicator``).

    stale=False: the copy right away (duplicated frames); stale=True: the copy of the previous
    frame of that COB-ID, so old data arrives after new (stale frames).
    """

    def __init__(self, channel: str, stale: bool = False) -> None:
        super().__init__("ppf-duplicator")
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.stale = stale
        self.sent = 0
        self._last: dict[int, bytes] = {}

    def work(self) -> None:
        while not self.halted.is_set():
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
        try:
            super().stop()
        finally:
            self.bus.shutdown()


def row_duplicates(rig: Rig, seconds: float = 3.0, stale: bool = False) -> dict[str, Any]:
    """Every TPDO and heartbeat twice (or a stale copy after each): the base keeps following
    the sweep, no fault. Returns the counts and the chain state."""
    dup = Duplicator(rig.channel, stale=stale)
    faults_before = fault_count(rig)
    with commanding(rig):
        wait_all_turning(rig)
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
        "new_faults": faults_since(rig, faults_before),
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
    n_late = missed + 5 if answers is None else answers
    late_s = (missed + 3) * rig.config.service.period_s if delay is None else delay

    def inject() -> None:
        for _ in range(n_late):
            rig.sim.inject_delay(node, late_s)

    m = drive_and_inject(rig, inject, "late TPDO answers")
    qs = quick_stop_cycle(rig.frames())
    rig.sim.clear(node)  # no new late answers; those on their way still come
    time.sleep(late_s + 0.2)  # every late frame has arrived, during the fault
    faults = rig.service.driver.faults()
    held = chain(rig)
    rec = reset_and_drive(rig)
    return FaultRow.of(
        m,
        fault=f"stale frames: node {node}'s answers {late_s * 1e3:.0f} ms late",
        together=together(rig, qs),
        recovery="reset over Zenoh",
        recovery_s=rec,
        quick_stop=qs,
        faults=faults,
        held=held,
    )


def row_bus_off(rig: Rig, off_s: float = 0.5) -> FaultRow:
    """The bus goes off: the host sees the error frame; the drives hear nothing, so they stop on
    their own heartbeat consumer. Then the controller restarts and a reset brings all back."""
    m = drive_and_inject(rig, rig.sim.inject_bus_off, "bus-off")
    faults = rig.service.driver.faults()
    bus = rig.service.driver.bus_state
    losses = {n: len(v) for n, v in rig.sim.heartbeat_losses().items()}
    rec = reset_and_drive(rig, rig.sim.clear)
    return FaultRow.of(
        m,
        fault="bus-off, then controller restart",
        together=_own_watchdog(rig),
        recovery="bus restart + reset over Zenoh",
        recovery_s=rec,
        faults=faults,
        bus=bus,
        losses=losses,
    )


def _restart_and_drive(rig: Rig) -> float:
    """A new service on the rig's bus (what systemd's restart does) drives the sweep until every
    motor turns; returns the seconds from its start."""
    port = free_port()
    t0 = time.monotonic()
    fresh = DriverService(rig.config, zenoh_config=loopback_config(listen_port=port))
    fresh.start()
    client = PpfClient(loopback_config(connect=[port]), source="reliability")
    try:
        assert client.wait_alive(DEADLINE), "the restarted service's token was never seen"
        try:
            wait_for(
                lambda: all_motors_turning(rig),
                "the restarted service to drive the base",
                lambda: client.send_twist(*sweep(time.monotonic() - t0)),
                poll=0.05,
            )
        except AssertionError as err:
            raise AssertionError(f"{err}: {fresh.driver.state}, {fresh.driver.faults()}") from None
        rec = time.monotonic() - t0
        for _ in range(3):
            client.send_twist(0.0, 0.0, 0.0)
    finally:
        client.close()
        fresh.stop()
    return rec


def row_frozen_service(rig: Rig) -> FaultRow:
    """The service freezes (its loop thread ends without any shutdown: no more set points,
    SYNC or host heartbeat, as after SIGKILL): every drive quick-stops on its own heartbeat
    consumer. Recovery is a new service on the same bus (what systemd's restart does)."""
    m = drive_and_inject(rig, rig.service.loop.stop, "the loop frozen")
    losses = rig.sim.heartbeat_losses()
    rig.service.zenoh.close()  # the dead process's session (and liveliness token) is gone
    rec = _restart_and_drive(rig)
    return FaultRow.of(
        m,
        fault="service frozen / killed (no shutdown)",
        together=_own_watchdog(rig),
        recovery="restart (new service on the same bus)",
        recovery_s=rec,
        detected=False,
        losses=losses,
        consumer=consumer_s(rig),
    )


class NotifyListener(Worker):
    """Receives sd_notify datagrams on `path` and time-stamps them (``ppf-notify-listener``)."""

    def __init__(self, path: str) -> None:
        super().__init__("ppf-notify-listener")
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(path)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []

    def work(self) -> None:
        while not self.halted.is_set():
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
        try:
            super().stop()
        finally:
            self.sock.close()


def row_stalled_loop(rig: Rig, notify: NotifyListener, stall_s: float | None = None) -> FaultRow:
    """A cycle blocks (the loop's Zenoh poll hangs): the watchdog pings stop, the drives stop
    on their own heartbeat consumer; under systemd, WatchdogSec then kills and restarts the
    service. Here the stall ends instead: the chain is in FAULT (the drives quick-stopped) and
    a reset recovers."""
    # Default: long enough for the drives' own watchdog and their quick stop.
    stall = consumer_s(rig) + 1.0 if stall_s is None else stall_s
    entered = threading.Event()
    release = threading.Event()
    stalled_at: list[float] = []
    original = rig.service.zenoh.poll

    def stalling_poll(*args: Any) -> Any:  # ZenohIO.poll: the loop's one Zenoh call a cycle
        if not release.is_set():
            stalled_at.append(time.monotonic())
            entered.set()
            release.wait(DEADLINE)
        return original(*args)

    def inject() -> None:
        rig.service.zenoh.poll = stalling_poll  # type: ignore[method-assign, assignment]
        entered.wait(5.0)

    m = drive_and_inject(rig, inject, "the stalled loop")
    wait_for(lambda: time.monotonic() - stalled_at[0] >= stall, "the stall to last")
    t_stall = stalled_at[0]
    t_release = time.monotonic()
    pings_during = notify.pings(after=t_stall, before=t_release)
    pings_before = notify.pings(before=t_stall)
    release.set()
    rig.service.zenoh.poll = original  # type: ignore[method-assign]
    losses = rig.sim.heartbeat_losses()
    wait_for(lambda: bool(notify.pings(after=t_release)), "watchdog pings after the stall")
    held = chain(rig)
    rec = reset_and_drive(rig)
    return FaultRow.of(
        m,
        fault=f"control loop stalled for {stall:.1f} s",
        together=_own_watchdog(rig),
        recovery="watchdog restart (systemd); here: stall ends, reset over Zenoh",
        recovery_s=rec,
        detected=False,
        pings_before=len(pings_before),
        pings_during=len(pings_during),
        losses=losses,
        held=held,
    )
