"""The CAN drive chain on a real SocketCAN vcan0 (runs in the VM harness where vcan exists).

    python -m tests.vm.run -- .venv/bin/python -m pytest -m vcan tests/vcan -p no:cacheprovider

Every timeout is widened and the simulator's clock slowed: under software emulation Python
runs tens of times slower than natively, a send + receive takes about a millisecond, and the
simulator shares the guest's two CPUs with the driver.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.vcan

REPO = Path(__file__).resolve().parents[2]
M = 4
CONSUMER_S = 3.0  # host_heartbeat_timeout_ms written above
SLOW_SIM = {"tick_s": 0.01, "physics_dt": 0.005}


def write_config(tmp_path: Path, channel: str) -> Path:
    """The packaged profile on `channel`, with supervision times for software emulation."""
    import tomllib

    from hw.config import DEFAULT_CONFIG_PATH
    from ppf_driver.core.toml_out import dumps_toml

    doc = tomllib.loads(DEFAULT_CONFIG_PATH.read_text())
    doc["bus"]["channel"] = f"socketcan:{channel}"
    doc["drives"].update(
        pdo_answer_timeout_s=0.3,
        pdo_max_missed=3,
        sdo_timeout_s=3.0,
        state_timeout_s=10.0,
        steer_heartbeat_period_ms=200,
        drive_heartbeat_period_ms=200,
        steer_heartbeat_timeout_ms=3000,
        drive_heartbeat_timeout_ms=3000,
        host_heartbeat_timeout_ms=int(CONSUMER_S * 1000),
    )
    path = tmp_path / "vcan.toml"
    path.write_text(dumps_toml(doc))
    return path


@pytest.fixture
def cfg_path(tmp_path: Path, vcan_channel: str) -> Path:
    return write_config(tmp_path, vcan_channel)


@pytest.fixture
def sim(cfg_path: Path) -> Iterator[object]:
    from hw.bus import open_bus
    from hw.config import load_hw_config
    from sim_backend.sim import SimUndercarriage

    cfg = load_hw_config(cfg_path)
    sim = SimUndercarriage(cfg, open_bus(cfg.bus), own_bus=True, **SLOW_SIM).start()
    yield sim
    sim.stop()


def lockstep(drv, n: int, drive: float = 0.0) -> None:
    for _ in range(n):
        drv.cycle(np.zeros(M), np.full(M, drive), time.monotonic())
        drv.wait_for_feedback(1.0)
        time.sleep(0.02)


def test_driver_and_simulator_on_vcan(cfg_path: Path, sim) -> None:
    from hw.config import load_hw_config
    from hw.driver import UndercarriageDriver
    from hw.types import DriveChainState, FaultCause

    drv = UndercarriageDriver(load_hw_config(cfg_path))
    try:
        drv.start(timeout_s=60.0)
        lockstep(drv, 60, drive=2.0)
        assert drv.state is DriveChainState.OPERATIONAL, drv.faults()
        assert drv.measurements().drive_rate == pytest.approx(np.full(M, 2.0), abs=0.05)
        assert drv.stats.tx_frames >= 60 * 10 and drv.stats.rx_frames >= 60 * 16
        sim.inject_fault(6, 0x2310)
        for _ in range(3):
            lockstep(drv, 1, drive=2.0)
        assert (6, FaultCause.EMCY) in [(f.node, f.cause) for f in drv.faults()]
        sim.clear()
        drv.reset_faults(timeout_s=30.0)
        lockstep(drv, 5)
        assert drv.state is DriveChainState.OPERATIONAL, drv.faults()
    finally:
        drv.shutdown()


def test_bus_off_injection_on_vcan(cfg_path: Path, sim) -> None:
    from hw.config import load_hw_config
    from hw.driver import UndercarriageDriver
    from hw.types import BusHealth, DriveChainState, FaultCause

    drv = UndercarriageDriver(load_hw_config(cfg_path))
    try:
        drv.start(timeout_s=60.0)
        lockstep(drv, 10)
        sim.inject_bus_off()
        for _ in range(6):
            lockstep(drv, 1)
        assert drv.state is DriveChainState.FAULT
        causes = {(f.node, f.cause) for f in drv.faults()}
        print("bus-off on vcan reported as:", sorted({f.cause.value for f in drv.faults()}))
        assert (None, FaultCause.BUS_OFF) in causes  # the error frame crosses vcan
        assert drv.bus_state is BusHealth.BUS_OFF
        sim.clear()
        time.sleep(0.5)
        drv.reset_faults(timeout_s=30.0)
        lockstep(drv, 5)
        assert drv.state is DriveChainState.OPERATIONAL, drv.faults()
        assert drv.bus_state is BusHealth.ACTIVE
    finally:
        drv.shutdown()


HOST = """
import sys, time
import numpy as np
from hw.config import load_hw_config
from hw.driver import UndercarriageDriver
drv = UndercarriageDriver(load_hw_config(sys.argv[1]))
drv.start(timeout_s=120.0)
print("READY", flush=True)
due = time.monotonic()
while True:
    due += 0.02
    time.sleep(max(0.0, due - time.monotonic()))
    drv.cycle(np.zeros(4), np.full(4, 3.0), time.monotonic())
"""


def test_killed_host_process_makes_the_drives_quick_stop(cfg_path: Path, sim) -> None:
    from hw.cia402_codec import Cia402State

    host = subprocess.Popen(
        [sys.executable, "-c", HOST, str(cfg_path)],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert host.stdout is not None and host.stderr is not None
        line = host.stdout.readline().strip()
        if line != "READY":
            host.wait(timeout=30)
            pytest.fail(f"host did not start: {host.stderr.read()[-3000:]}")
        until = time.monotonic() + 60
        while time.monotonic() < until:
            if np.all(np.abs(sim.ground_truth().motor_velocity[M:]) > 50):
                break
            time.sleep(0.05)
        assert np.all(np.abs(sim.ground_truth().motor_velocity[M:]) > 50)
        assert not any(sim.heartbeat_losses().values())
        os.kill(host.pid, signal.SIGKILL)
        host.wait(timeout=30)
    finally:
        if host.poll() is None:
            host.kill()
    until = time.monotonic() + 60
    while time.monotonic() < until and not all(sim.heartbeat_losses().values()):
        time.sleep(0.05)
    consumer = CONSUMER_S
    for node, losses in sim.heartbeat_losses().items():
        assert len(losses) == 1, node
        assert losses[0].deadline - losses[0].last_heartbeat == pytest.approx(consumer)
        assert losses[0].detected >= losses[0].deadline
        assert losses[0].reaction is Cia402State.QUICK_STOP_ACTIVE
        print(
            f"node {node}: quick stop {losses[0].detected - losses[0].last_heartbeat:.3f} s "
            "after the last host heartbeat"
        )
    until = time.monotonic() + 30
    while time.monotonic() < until:
        if np.all(np.abs(sim.ground_truth().motor_velocity) < 0.05):
            break
        time.sleep(0.05)
    assert np.all(np.abs(sim.ground_truth().motor_velocity) < 0.05)


def test_sim_command_answers_a_driver(cfg_path: Path, vcan_channel: str) -> None:
    from hw.config import load_hw_config
    from hw.driver import UndercarriageDriver
    from hw.types import DriveChainState

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ppf_driver.cli",
            "sim",
            "--bus",
            f"socketcan:{vcan_channel}",
            "--config",
            str(cfg_path),
            "--tick",
            str(SLOW_SIM["tick_s"]),
            "--physics-dt",
            str(SLOW_SIM["physics_dt"]),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
    )
    drv = UndercarriageDriver(load_hw_config(cfg_path))
    try:
        assert proc.stdout is not None
        assert "drives" in proc.stdout.readline()
        drv.start(timeout_s=60.0)
        lockstep(drv, 30, drive=1.0)
        assert drv.state is DriveChainState.OPERATIONAL, drv.faults()
        assert drv.measurements().drive_rate == pytest.approx(np.full(M, 1.0), abs=0.05)
    finally:
        drv.shutdown()
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0
    assert "stopped after" in out
