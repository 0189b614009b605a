"""The Elmo protocol on a real SocketCAN vcan0 (kernel CAN): driver and emulated Harmonicas on
two socketcan sockets, a third one observing. Marked `vcan`: skipped without vcan0, a failure
under PPF_REQUIRE_VCAN=1; CI runs it in the VM with the rest of tests/vcan (docs/vcan.md)::

    .venv/bin/python -m tests.vm.run --timeout 1500 -- env PPF_REQUIRE_VCAN=1 \
        .venv/bin/python -m pytest -q -p no:cacheprovider -m vcan tests/vcan/test_elmo_vcan.py

Supervision timeouts are roomy: everything in the VM is emulated and slow.
"""

from __future__ import annotations

import math
import time
import tomllib
from pathlib import Path

import can
import numpy as np
import pytest

from hw.bus import open_bus
from hw.config import HwConfig, hw_config_from_dict
from hw.driver import UndercarriageDriver
from hw.elmo_codec import DriveErrorCode
from hw.types import DriveChainState, FaultCause
from sim_backend.sim import SimUndercarriage, homing_start_steer

pytestmark = pytest.mark.vcan

ELMO_CONFIG = Path(__file__).resolve().parents[2] / "config" / "care-o-bot-3-elmo.toml"
M = 4
STEER_SIGN = np.array([-1.0, 1.0, -1.0, 1.0])
STEER_CPR = 12.6667 * 4096 / (2 * math.pi)
SWITCH = 0.2


def _config(channel: str) -> HwConfig:
    """The shipped Elmo profile on `channel`, homing switches SWITCH rad from the start,
    supervision times roomy for the emulated VM."""
    data = tomllib.loads(ELMO_CONFIG.read_text())
    data["bus"]["channel"] = f"socketcan:{channel}"
    data["drives"].update(
        {
            "homing": True,
            "homing_offsets": [round(s * SWITCH * STEER_CPR) for s in STEER_SIGN],
            "homing_timeout_s": 60.0,
            "sdo_timeout_s": 2.0,
            "steer_heartbeat_timeout_ms": 3000,
            "drive_heartbeat_timeout_ms": 3000,
            "host_heartbeat_timeout_ms": 3000,
            "pdo_max_missed": 20,
            "pdo_answer_timeout_s": 0.05,
        }
    )
    return hw_config_from_dict(data, "vcan-elmo.toml")


def _record_cycles(drv: UndercarriageDriver, observer: can.BusABC, n: int) -> list[can.Message]:
    """Run `n` idle cycles; every frame the observer saw during them."""
    while observer.recv(timeout=0) is not None:
        pass
    # a reader thread keeps the observer's socket drained (its buffer holds ~200 frames)
    reader = can.BufferedReader()
    notifier = can.Notifier(observer, [reader], timeout=0.1)
    try:
        for _ in range(n):
            drv.cycle(np.zeros(M), np.full(M, 2.0), time.monotonic())
            drv.wait_for_feedback(2.0)
            time.sleep(0.02)
        t_end = time.time()
        frames = []
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline:
            msg = reader.get_message(0.5)
            if msg is None:
                continue
            if msg.timestamp > t_end + 1.0:  # everything of the cycles is in
                break
            frames.append(msg)
    finally:
        notifier.stop()
    return frames


def _check_drive_error_found_and_recovered(drv: UndercarriageDriver, sim: SimUndercarriage) -> None:
    """An SR drive error is found by the round-robin and named; after it clears, a reset
    brings the chain back to OPERATIONAL."""
    sim.drive(2).fail_drive(DriveErrorCode.UNDER_VOLTAGE)  # type: ignore[attr-defined]
    for _ in range(40):
        drv.cycle(np.zeros(M), np.full(M, 2.0), time.monotonic())
        drv.wait_for_feedback(2.0)
        if drv.state is DriveChainState.FAULT:
            break
    faults = [f for f in drv.faults() if f.node == 2]
    assert faults and faults[0].cause is FaultCause.DRIVE_FAULT
    assert "under-voltage" in faults[0].detail
    sim.clear(2)
    drv.reset_faults(timeout_s=60.0)
    assert drv.state is DriveChainState.OPERATIONAL


def test_elmo_start_homing_cycle_fault_and_recovery_on_vcan0(vcan_channel: str) -> None:
    cfg = _config(vcan_channel)
    sim = SimUndercarriage(
        cfg, open_bus(cfg.bus), own_bus=True, initial_steer=homing_start_steer(cfg)
    ).start()
    observer = open_bus(cfg.bus)
    drv = UndercarriageDriver(cfg)
    try:
        t0 = time.monotonic()
        drv.start(timeout_s=120.0)
        print(f"elmo start-up with homing on vcan0: {time.monotonic() - t0:.1f} s")
        assert drv.state is DriveChainState.OPERATIONAL
        for node in (1, 3, 5, 7):
            assert len(sim.drive(node).homing_events) == 1  # type: ignore[attr-defined]
        n = 16
        frames = _record_cycles(drv, observer, n)
        ids = [m.arbitration_id for m in frames]
        assert ids.count(0x080) == n
        for node in range(1, 9):
            assert ids.count(0x180 + node) == n
            assert sum(1 for m in frames if m.arbitration_id == 0x300 + node) == 2 * n + n // 8
        assert drv.faults() == []
        meas = drv.measurements()
        neutral = cfg.undercarriage.neutral_steer  # homed to encoder 0: the neutral heading
        assert np.all(np.abs(meas.steer_angle - neutral) < 0.04), meas.steer_angle
        _check_drive_error_found_and_recovered(drv, sim)
    finally:
        drv.shutdown()
        sim.stop()
        observer.shutdown()
