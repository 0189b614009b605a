"""The driver's loop reads the bus itself (`UndercarriageDriver.poll`, the receive thread
parked) against the simulated drives in their own process: supervision still catches lost
heartbeats and a silent drive, SDO transfers during operation still complete, a loop that
stops gets the receive thread back."""

from __future__ import annotations

import os
import signal
import threading
import time
import tomllib
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from hw.config import hw_config_from_dict
from hw.driver import UndercarriageDriver
from hw.frame_io import TAKEOVER_S, RxMode
from hw.types import DriveChainState, FaultCause
from ppf_driver.service.config import DEFAULT_CONFIG
from sim_backend.process import SimProcess


def _doc(**drives: Any) -> dict:
    doc = tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))
    doc["drives"].update(drives)
    return doc


class Loop:
    """The service loop's calls, on a thread of its own: measurements(now), cycle(now)."""

    def __init__(self, drv: UndercarriageDriver, period: float = 0.02) -> None:
        self.drv, self.period = drv, period
        self.running = threading.Event()
        self.cycles = 0
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.running.set()
        self._stop = False
        self._thread.start()

    def _run(self) -> None:
        m = self.drv.config.num_wheels
        zero = np.zeros(m)
        try:
            while not self._stop:
                if not self.running.is_set():
                    time.sleep(0.001)
                    continue
                now = time.monotonic()
                self.drv.measurements(now)
                self.drv.cycle(zero, zero, now)
                self.cycles += 1
                time.sleep(self.period)
        except BaseException as exc:
            self.error = exc

    def wait_cycles(self, n: int) -> None:
        target = self.cycles + n
        until = time.monotonic() + 10.0
        while self.cycles < target and time.monotonic() < until:
            time.sleep(0.005)
        assert self.cycles >= target, self.error

    def stop(self) -> None:
        self._stop = True
        self._thread.join(5.0)
        assert self.error is None, self.error


@pytest.fixture
def sim() -> Iterator[SimProcess]:
    proc = SimProcess(_doc()).start()
    yield proc
    if proc.alive():
        os.kill(proc.pid, signal.SIGCONT)
    proc.stop()


def _start(sim: SimProcess) -> UndercarriageDriver:
    assert sim.bus is not None
    drv = UndercarriageDriver(hw_config_from_dict(_doc(), "test"), sim.bus)
    drv.start(timeout_s=10.0)
    return drv


def _causes(drv: UndercarriageDriver) -> set[tuple[int | None, FaultCause]]:
    return {(f.node, f.cause) for f in drv.faults()}


def test_the_loop_reads_the_bus_and_the_thread_is_parked(sim: SimProcess) -> None:
    drv = _start(sim)
    loop = Loop(drv)
    try:
        loop.wait_cycles(40)
        rx = drv._receiver
        assert rx is not None and rx.mode is RxMode.LOOP and rx.drains >= 30
        assert rx.takeovers == 0
        assert drv.state is DriveChainState.OPERATIONAL, drv.faults()
        meas = drv.measurements()  # another thread: the latest the loop read
        assert np.all(np.isfinite(meas.steer_angle)) and np.all(meas.steer_age < 1.0)
        assert drv.stats.rx_frames > 16 * 30
    finally:
        loop.stop()
        drv.shutdown()


def test_lost_heartbeats_are_caught_while_the_loop_drains(sim: SimProcess) -> None:
    drv = _start(sim)
    loop = Loop(drv)
    try:
        loop.wait_cycles(10)
        assert drv._receiver is not None and drv._receiver.mode is RxMode.LOOP
        os.kill(sim.pid, signal.SIGSTOP)  # every drive falls silent
        until = time.monotonic() + 5.0
        want = {FaultCause.HEARTBEAT_LOST, FaultCause.PDO_TIMEOUT}
        while not want <= {cause for _, cause in _causes(drv)} and time.monotonic() < until:
            time.sleep(0.02)
        causes = _causes(drv)
        nodes = {mc.node_id for mc in drv.config.drives.motors}
        assert {n for n, cause in causes if cause is FaultCause.HEARTBEAT_LOST} == nodes
        assert {n for n, cause in causes if cause is FaultCause.PDO_TIMEOUT} == nodes
        assert drv.state is DriveChainState.FAULT
    finally:
        os.kill(sim.pid, signal.SIGCONT)
        loop.stop()
        drv.shutdown()


def test_a_silent_drive_is_a_pdo_timeout_while_the_loop_drains(sim: SimProcess) -> None:
    drv = _start(sim)
    loop = Loop(drv)
    try:
        loop.wait_cycles(10)
        i = 3
        node = drv.config.drives.motors[i].node_id
        drv._protocol.nodes[i].nmt.send_command(0x02)  # NMT stop: no more PDOs from it
        until = time.monotonic() + 5.0
        while (node, FaultCause.PDO_TIMEOUT) not in _causes(drv) and time.monotonic() < until:
            time.sleep(0.02)
        causes = _causes(drv)
        assert (node, FaultCause.PDO_TIMEOUT) in causes
        assert {n for n, cause in causes if cause is FaultCause.PDO_TIMEOUT} == {node}
    finally:
        loop.stop()
        drv.shutdown()


def test_sdo_transfers_while_the_loop_runs_complete(sim: SimProcess) -> None:
    """A recovery (SDO reads of every statusword, the state machine by SDO) from another
    thread while the loop cycles: the receive thread reads for it, then parks again. (The
    host takes no SDO answer while it supervises: `Cia402Protocol._malformed`.)"""
    drv = _start(sim)
    loop = Loop(drv)
    try:
        loop.wait_cycles(10)
        rx = drv._receiver
        assert rx is not None and rx.mode is RxMode.LOOP
        i = 2
        node = drv.config.drives.motors[i].node_id
        drv._protocol.nodes[i].nmt.send_command(0x80)  # to pre-operational: a fault
        until = time.monotonic() + 5.0  # its heartbeat says so (the recovery restarts it)
        while (node, FaultCause.NMT_STATE) not in _causes(drv) and time.monotonic() < until:
            time.sleep(0.01)
        assert (node, FaultCause.NMT_STATE) in _causes(drv)
        drains = rx.drains
        drv.reset_faults(timeout_s=5.0)  # reconfigures node 3 by SDO, enables all by SDO
        assert drv.state is DriveChainState.OPERATIONAL, drv.faults()
        loop.wait_cycles(10)
        assert rx.mode is RxMode.LOOP and rx.drains > drains  # parked again after it
        assert drv.state is DriveChainState.OPERATIONAL, drv.faults()
    finally:
        loop.stop()
        drv.shutdown()


def test_a_stopped_loop_gets_the_thread_back_and_the_heartbeats_are_counted(
    sim: SimProcess,
) -> None:
    drv = _start(sim)
    loop = Loop(drv)
    try:
        loop.wait_cycles(10)
        rx = drv._receiver
        assert rx is not None and rx.mode is RxMode.LOOP
        loop.running.clear()  # the loop stalls (no drain, no SYNC)
        time.sleep(0.05)
        beats = drv._protocol.feedback().heartbeat_count.sum()
        time.sleep(TAKEOVER_S + 0.25)
        assert rx.mode is RxMode.THREAD and rx.takeovers == 1
        assert drv._protocol.feedback().heartbeat_count.sum() > beats  # read by the thread
        loop.running.set()
        loop.wait_cycles(10)
        assert rx.mode is RxMode.LOOP
    finally:
        loop.stop()
        drv.shutdown()
