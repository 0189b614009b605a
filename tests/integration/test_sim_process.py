"""sim_backend.process: the simulated drives in their own process, on a socket-pair bus."""

from __future__ import annotations

import time
import tomllib

import numpy as np
import pytest

from hw.config import hw_config_from_dict
from hw.driver import UndercarriageDriver
from hw.types import DriveChainState
from ppf_driver.errors import PpfError
from ppf_driver.service.config import DEFAULT_CONFIG
from sim_backend.process import SimProcess


def _doc() -> dict:
    return tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))


def test_driver_drives_the_simulator_in_another_process() -> None:
    doc = _doc()
    sim = SimProcess(doc).start()
    try:
        assert sim.alive() and sim.bus is not None
        drv = UndercarriageDriver(hw_config_from_dict(doc, "test"), sim.bus)
        drv.start(timeout_s=10.0)
        m = drv.config.num_wheels
        steer = np.zeros(m)
        drive = np.full(m, 2.0)
        for _ in range(30):
            drv.cycle(steer, drive, time.monotonic())
            assert drv.wait_for_feedback(1.0)
            time.sleep(0.02)
        assert drv.state is DriveChainState.OPERATIONAL, drv.faults()
        # the wheels turn in the other process: the measured drive rates follow the command
        assert np.allclose(drv.measurements().drive_rate, 2.0, atol=0.3)
        assert drv.motor_states() == tuple(s.state for s in drv.motor_status())
        drv.shutdown()
    finally:
        code = sim.stop()
    assert code == 0
    assert not sim.alive()


def test_a_dead_simulator_process_faults_the_chain() -> None:
    doc = _doc()
    sim = SimProcess(doc).start()
    try:
        assert sim.bus is not None
        drv = UndercarriageDriver(hw_config_from_dict(doc, "test"), sim.bus)
        drv.start(timeout_s=10.0)
        m = drv.config.num_wheels
        drv.cycle(np.zeros(m), np.zeros(m), time.monotonic())
        assert drv.wait_for_feedback(1.0)
        sim._kill()  # the drives' process dies: no more answers, no heartbeats
        until = time.monotonic() + 5.0
        while drv.state is not DriveChainState.FAULT and time.monotonic() < until:
            drv.cycle(np.zeros(m), np.zeros(m), time.monotonic())
            time.sleep(0.02)
        assert drv.state is DriveChainState.FAULT
        drv.shutdown()
    finally:
        sim.stop()


def test_a_bad_configuration_fails_start_clearly() -> None:
    doc = _doc()
    del doc["drives"]
    with pytest.raises(PpfError, match="did not start"):
        SimProcess(doc, ready_timeout_s=20.0).start()
    with pytest.raises(PpfError, match="not JSON-serialisable"):
        SimProcess({"x": object()})
