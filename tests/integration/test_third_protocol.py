"""A protocol registered from the test (tests/integration/velocity_first_protocol.py) drives the
undercarriage end to end on a python-can virtual bus: config, driver and simulator pick it by
name from the registry, and nothing else in the house changes."""

from __future__ import annotations

import struct
import time
import tomllib
import uuid
from collections.abc import Iterator

import numpy as np
import pytest

from hw import protocols
from hw.config import DEFAULT_CONFIG_PATH, HwConfig, hw_config_from_dict
from hw.types import DriveChainState
from ppf_driver.errors import ConfigError
from testkit.driver_rig import DriverRig as Rig
from testkit.driver_rig import close_rig, rig_on
from tests.integration import velocity_first_protocol as vf

M = 4


def _config(channel: str, protocol: str) -> HwConfig:
    data = tomllib.loads(DEFAULT_CONFIG_PATH.read_text())
    data["bus"]["channel"] = f"virtual:{channel}"
    data["drives"].update(
        protocol=protocol,
        steer_heartbeat_timeout_ms=1000,
        drive_heartbeat_timeout_ms=1000,
        host_heartbeat_timeout_ms=600,
    )
    return hw_config_from_dict(data, "test.toml")


@pytest.fixture
def registered() -> Iterator[str]:
    protocols.register(vf.NAME, vf.ENTRY)
    try:
        yield vf.NAME
    finally:
        protocols.unregister(vf.NAME)


@pytest.fixture
def rig(registered: str) -> Iterator[Rig]:
    channel = f"ppf-third-{uuid.uuid4().hex[:12]}"
    cfg = _config(channel, registered)
    r = rig_on(cfg)
    try:
        r.drv.start()
        yield r
    finally:
        close_rig(r)


def test_an_unregistered_protocol_is_refused_by_name() -> None:
    with pytest.raises(ConfigError, match=r"drives\.protocol = 'cia402-velocity-first'"):
        _config("unused", vf.NAME)


def test_the_registered_protocol_drives_the_wheels_end_to_end(rig: Rig) -> None:
    assert rig.cfg.drives.protocol == vf.NAME
    assert rig.drv.state is DriveChainState.OPERATIONAL
    assert all(isinstance(d, vf.VelocityFirstDrive) for d in rig.sim.drives)
    assert all(d.velocity_first_mappings >= 1 for d in rig.sim.drives)
    rig.step(drive=np.full(M, 3.0), n=60)
    meas = rig.drv.measurements()
    assert meas.drive_rate == pytest.approx(np.full(M, 3.0), abs=0.01)
    assert meas.steer_angle == pytest.approx(rig.cfg.undercarriage.neutral_steer, abs=1e-3)
    truth = rig.sim.ground_truth()
    assert truth.rolling == pytest.approx(np.full(M, 3.0), abs=0.01)


def test_its_tpdo1_frames_carry_velocity_first(rig: Rig) -> None:
    rig.step(drive=np.full(M, 3.0), n=40)
    rig.frames()
    rig.step(drive=np.full(M, 3.0), n=2)
    time.sleep(0.05)
    node = rig.cfg.drives.drive[0].node_id
    frames = [m for m in rig.frames() if m.arbitration_id == 0x180 + node]
    assert frames
    vel, pos = struct.unpack_from("<ii", bytes(frames[-1].data))
    mc = rig.cfg.drives.drive[0]
    gear = float(rig.cfg.motors.drive_gear[0])
    # 3 rad/s at the wheel: |motor velocity| = 3 * gear * counts/rad (the sign is the motor's)
    assert abs(vel) == pytest.approx(3.0 * gear * mc.counts_per_rad, rel=0.02)
    assert abs(pos) > abs(vel) * 0.2  # the position has run up for over 0.2 s of that speed
