"""Driver + simulated undercarriage on python-can's virtual bus, in one process.

Every test steps the loop in lock-step (one cycle, then wait for the answers) so that nothing
depends on how fast the shared machine is; a spy bus on the same channel sees every frame.
"""

from __future__ import annotations

import time
import tomllib
import uuid
from collections.abc import Iterator

import can
import numpy as np
import pytest

from hw.cia402_codec import Cia402State
from hw.config import DEFAULT_CONFIG_PATH, HwConfig, hw_config_from_dict
from hw.driver import UndercarriageDriver
from hw.types import BusHealth, DriveChainState, FaultCause
from ppf_driver.errors import DriveError
from sim_backend.sim import SimUndercarriage
from testkit.driver_rig import DriverRig as Rig
from testkit.driver_rig import close_rig, rig_on

M = 4
MOVING_STEER_QS = (Cia402State.QUICK_STOP_ACTIVE, Cia402State.SWITCH_ON_DISABLED, Cia402State.FAULT)


#: Heartbeat timeouts with room for a loaded shared machine (a stalled process is not what
#: these tests are about); the tests read the values back from the config.
ROOMY = {
    "steer_heartbeat_timeout_ms": 1000,
    "drive_heartbeat_timeout_ms": 1000,
    "host_heartbeat_timeout_ms": 600,
}


def config(channel: str, **drives: object) -> HwConfig:
    data = tomllib.loads(DEFAULT_CONFIG_PATH.read_text())
    data["bus"]["channel"] = f"virtual:{channel}"
    data["drives"].update(ROOMY)
    data["drives"].update(drives)
    return hw_config_from_dict(data, "test.toml")


@pytest.fixture
def rig() -> Iterator[Rig]:
    channel = f"ppf-test-{uuid.uuid4().hex[:12]}"
    # The strictest supervision (the packaged profile allows 2): one missing answer is a fault,
    # so a single dropped or delayed frame must be caught too.
    cfg = config(channel, pdo_max_missed=1)
    r = rig_on(cfg)
    try:
        r.drv.start()
        yield r
    finally:
        close_rig(r)


def test_start_brings_all_eight_drives_to_operation_enabled(rig: Rig):
    assert rig.drv.state is DriveChainState.OPERATIONAL
    assert set(rig.sim.drive_states().values()) == {Cia402State.OPERATION_ENABLED}
    assert all(d.nmt_operational for d in rig.sim.drives)
    rig.step(n=3)
    assert rig.drv.faults() == [] and rig.drv.measurements().fresh


def test_one_sync_per_cycle_and_every_drive_answers(rig: Rig):
    rig.step()
    rig.frames()
    n = 10
    tx0, rx0 = rig.drv.stats.tx_frames, rig.drv.stats.rx_frames
    rig.step(drive=np.full(M, 1.0), n=n)
    assert rig.drv.stats.tx_frames - tx0 == 10 * n  # 8 RPDOs, SYNC, heartbeat
    assert rig.drv.stats.rx_frames - rx0 >= 16 * n
    time.sleep(0.05)
    ids = [m.arbitration_id for m in rig.frames()]
    assert ids.count(0x080) == n
    assert ids.count(0x700 + rig.cfg.bus.host_node_id) == n  # host heartbeat (node 127)
    assert 0x700 not in ids
    for node in range(1, 9):
        assert ids.count(0x200 + node) == n
        assert ids.count(0x180 + node) == n and ids.count(0x280 + node) == n
    assert rig.drv.stats.cycles >= n


def test_set_points_reach_the_wheels_and_come_back_as_measurements(rig: Rig):
    rig.step(drive=np.full(M, 3.0), n=60)
    meas = rig.drv.measurements()
    assert meas.drive_rate == pytest.approx(np.full(M, 3.0), abs=0.01)
    assert meas.steer_rate == pytest.approx(np.zeros(M), abs=1e-3)
    assert meas.steer_angle == pytest.approx(rig.cfg.undercarriage.neutral_steer, abs=1e-3)
    assert np.all(meas.drive_age < 1.0) and meas.fresh
    truth = rig.sim.ground_truth()
    assert truth.rolling == pytest.approx(np.full(M, 3.0), abs=0.01)


def test_steering_measured_against_ground_truth(rig: Rig):
    from ppf_driver.core import drive_rates_from_rolling

    uc = rig.cfg.undercarriage
    steer_rate = np.array([0.5, -0.5, 0.5, -0.5])
    drive = drive_rates_from_rolling(uc, np.zeros(M), steer_rate)
    rig.step(steer=steer_rate, drive=drive, n=40)
    rig.step(n=20)
    meas, truth = rig.drv.measurements(), rig.sim.ground_truth()
    moved = meas.steer_angle - uc.neutral_steer
    assert np.all(np.abs(moved) > 0.05) and np.all(np.sign(moved) == np.sign(steer_rate))
    assert np.abs(moved) == pytest.approx(np.full(M, np.abs(moved[0])), abs=1e-3)  # together
    assert meas.steer_angle == pytest.approx(truth.steer, abs=2e-3)  # at rest: quantisation only
    assert truth.rolling == pytest.approx(np.zeros(M), abs=1e-3)  # coupling compensated
    # encoder quantisation: whole counts at the motor
    cpr = rig.cfg.drives.steer[0].counts_per_rad
    counts = meas.steer_angle * rig.cfg.motors.steer_sign * rig.cfg.motors.steer_gear * cpr
    assert counts == pytest.approx(np.round(counts), abs=1e-6)


def assert_stopped_together(rig: Rig, frames: list[can.Message]) -> None:
    """The first cycle in FAULT commands quick stop with zero velocity to all 8 drives."""
    rpdo = [m for m in frames if 0x201 <= m.arbitration_id <= 0x208]
    last8 = rpdo[-8:]
    assert sorted(m.arbitration_id for m in last8) == list(range(0x201, 0x209))
    assert all(bytes(m.data) == bytes.fromhex("020000000000") for m in last8)


def check_fault(rig: Rig, node: int | None, cause: FaultCause) -> None:
    found = [(f.node, f.cause) for f in rig.drv.faults()]
    assert (node, cause) in found, found
    f = next(f for f in rig.drv.faults() if (f.node, f.cause) == (node, cause))
    if node is not None:
        assert f.motor == rig.cfg.drives.motors[rig.drv.motor_index(node)].name
        assert f"node {node}" in str(f)


def recover(rig: Rig) -> None:
    rig.drv.reset_faults()
    assert rig.drv.state is DriveChainState.OPERATIONAL and rig.drv.faults() == []
    rig.step(drive=np.full(M, 2.0), n=40)
    assert rig.drv.state is DriveChainState.OPERATIONAL, rig.drv.faults()
    assert rig.drv.measurements().drive_rate == pytest.approx(np.full(M, 2.0), abs=0.02)
    assert set(rig.sim.drive_states().values()) == {Cia402State.OPERATION_ENABLED}


@pytest.mark.parametrize(
    ("kind", "cause", "persists"),
    [
        ("silent", FaultCause.PDO_TIMEOUT, True),
        ("fault", FaultCause.EMCY, True),
        ("drop", FaultCause.PDO_TIMEOUT, False),
        ("delay", FaultCause.PDO_TIMEOUT, False),
        ("bus-off", FaultCause.BUS_OFF, True),
    ],
)
def test_injected_fault_detected_within_two_cycles_stops_all_and_recovers(
    rig: Rig, kind: str, cause: FaultCause, persists: bool
):
    node = 4
    rig.step(drive=np.full(M, 3.0), n=30)
    rig.frames()
    if kind == "silent":
        rig.sim.inject_silent(node)
    elif kind == "fault":
        rig.sim.inject_fault(node, 0x4310)
    elif kind == "drop":
        rig.sim.inject_drop(node)
    elif kind == "delay":
        rig.sim.inject_delay(node, 1.0)
    else:
        rig.sim.inject_bus_off()
    k = rig.cycles_until_fault(drive=np.full(M, 3.0))
    assert k <= 2
    check_fault(rig, None if kind == "bus-off" else node, cause)
    time.sleep(0.02)
    assert_stopped_together(rig, rig.frames())
    rig.step(drive=np.full(M, 3.0), n=3)  # the service keeps asking: still all stopped
    assert_stopped_together(rig, rig.frames())
    assert rig.wait_all_still()
    assert set(rig.sim.drive_states().values()) <= set(MOVING_STEER_QS)
    if kind == "fault":
        emcy = [r for r in rig.drv.emcy_log() if r.node == node]
        assert emcy and emcy[0].code == 0x4310 and "Temperature" in emcy[0].description
        check_fault(rig, node, FaultCause.DRIVE_FAULT)
    if kind == "bus-off":
        assert rig.drv.bus_state is BusHealth.BUS_OFF
    if persists:
        with pytest.raises(DriveError, match=f"node {node}|node 1"):
            rig.drv.reset_faults(timeout_s=1.0)
        assert rig.drv.state is DriveChainState.FAULT
    else:
        time.sleep(1.1)  # the delayed frame arrives, nothing is pending any more
    rig.sim.clear()
    time.sleep(0.05)
    recover(rig)
    assert rig.drv.bus_state is BusHealth.ACTIVE


def test_heartbeat_loss_is_detected_at_its_configured_time(rig: Rig):
    node = 5
    i = rig.drv.motor_index(node)
    rig.step(n=20)  # > 200 ms: heartbeats seen since start() armed the supervision
    rig.sim.inject_silent(node)
    time.sleep(0.45)
    t_ref = time.monotonic()
    last_hb = t_ref - rig.drv.motor_status(t_ref)[i].heartbeat_age
    timeout = rig.cfg.drives.motors[i].heartbeat_timeout_ms / 1000.0
    rig.drv.cycle(np.zeros(M), np.zeros(M), last_hb + timeout - 0.002)
    assert FaultCause.HEARTBEAT_LOST not in [f.cause for f in rig.drv.faults()]
    rig.drv.cycle(np.zeros(M), np.zeros(M), last_hb + timeout + 0.002)
    lost = [f for f in rig.drv.faults() if f.cause is FaultCause.HEARTBEAT_LOST]
    assert [f.node for f in lost] == [node]
    assert rig.drv.state is DriveChainState.FAULT


def test_motor_status_ages_are_never_negative(rig: Rig):
    """The loop asks for the status as of its cycle's start; the answers to that cycle's SYNC
    arrive after it. Such a frame has age 0, not a negative age (seen in ppf/status)."""
    rig.step(n=2)
    t = time.monotonic()
    rig.step(n=2)  # TPDO answers (and maybe heartbeats) after t
    early = rig.drv.motor_status(t)
    assert all(s.feedback_age == 0.0 for s in early), early
    assert all(s.heartbeat_age >= 0.0 for s in early), early
    now = rig.drv.motor_status()
    assert all(0.0 < s.feedback_age < 1.0 for s in now), now


def test_silent_host_makes_every_drive_quick_stop_after_its_consumer_time(rig: Rig):
    rig.step(drive=np.full(M, 5.0), n=40)
    assert np.all(np.abs(rig.sim.ground_truth().motor_velocity[M:]) > 100)
    # the host dies: no goodbye, no more frames
    rig.drv._receiver.stop()  # type: ignore[union-attr]
    rig.drv._bus.shutdown()  # type: ignore[union-attr]
    rig.drv._bus = None
    until = time.monotonic() + 5.0
    while time.monotonic() < until and not all(rig.sim.heartbeat_losses().values()):
        time.sleep(0.02)
    consumer = rig.cfg.drives.host_heartbeat_timeout_ms / 1000.0
    for node, losses in rig.sim.heartbeat_losses().items():
        assert len(losses) == 1, node
        loss = losses[0]
        assert loss.deadline - loss.last_heartbeat == pytest.approx(consumer)
        assert loss.detected >= loss.deadline
        assert loss.reaction is Cia402State.QUICK_STOP_ACTIVE
    assert rig.wait_all_still()
    # The quick stop completes (to switch on disabled) once a drive's own standstill window
    # (50 counts/s) is reached, which can be a few ticks after the rig's 0.05 rad/s.
    until = time.monotonic() + 2.0
    while time.monotonic() < until and set(rig.sim.drive_states().values()) != {
        Cia402State.SWITCH_ON_DISABLED
    }:
        time.sleep(0.02)
    assert set(rig.sim.drive_states().values()) == {Cia402State.SWITCH_ON_DISABLED}
    emcy = [m for m in rig.frames() if 0x081 <= m.arbitration_id <= 0x088]
    assert sorted(m.arbitration_id for m in emcy) == list(range(0x081, 0x089))
    assert all(bytes(m.data[:2]) == b"\x30\x81" for m in emcy)


def test_stop_all_stops_every_motor_together_and_resumes_by_command(rig: Rig):
    rig.step(drive=np.full(M, 3.0), n=30)
    rig.frames()
    rig.drv.stop_all()
    assert rig.drv.state is DriveChainState.HALTED
    time.sleep(0.02)
    frames = rig.frames()
    assert_stopped_together(rig, frames)
    ids = [m.arbitration_id for m in frames]
    last_rpdo = max(k for k, cob in enumerate(ids) if 0x201 <= cob <= 0x208)
    assert ids[last_rpdo + 1] == 0x080  # applied together at one SYNC
    rig.step(drive=np.full(M, 3.0), n=5)
    assert rig.drv.state is DriveChainState.HALTED and rig.drv.faults() == []
    assert rig.wait_all_still()
    recover(rig)


def test_a_restarted_drive_is_a_fault_and_is_reconfigured_on_reset(rig: Rig):
    rig.step(n=5)
    with rig.sim._lock:
        rig.sim.drive(6).boot()
    assert rig.cycles_until_fault() <= 2
    causes = {f.cause for f in rig.drv.faults() if f.node == 6}
    assert FaultCause.NMT_STATE in causes
    recover(rig)


def test_start_names_a_missing_drive():
    channel = f"ppf-test-{uuid.uuid4().hex[:12]}"
    sim_bus = can.Bus(interface="virtual", channel=channel)
    sim = SimUndercarriage(config(channel), sim_bus).start()
    drv = UndercarriageDriver(config(channel, drive_node_ids=[2, 4, 6, 9], sdo_timeout_s=0.05))
    try:
        with pytest.raises(DriveError, match=r"node 9 \(drive4\).*does not answer"):
            drv.start()
        assert drv.state is DriveChainState.STOPPED
    finally:
        drv.shutdown()
        sim.stop()
        sim_bus.shutdown()


def test_cycle_rejects_bad_set_points_and_needs_start(rig: Rig):
    with pytest.raises(ValueError, match="drive"):
        rig.drv.cycle(np.zeros(M), np.array([0.0, np.nan, 0.0, 0.0]), time.monotonic())
    with pytest.raises(ValueError, match="steer"):
        rig.drv.cycle(np.zeros(3), np.zeros(M), time.monotonic())
    other = UndercarriageDriver(rig.cfg)
    with pytest.raises(DriveError, match="start"):
        other.cycle(np.zeros(M), np.zeros(M), time.monotonic())


def test_cyclic_synchronous_velocity_mode():
    channel = f"ppf-test-{uuid.uuid4().hex[:12]}"
    cfg = config(channel, mode="cyclic_sync_velocity")
    sim_bus = can.Bus(interface="virtual", channel=channel)
    sim = SimUndercarriage(cfg, sim_bus).start()
    drv = UndercarriageDriver(cfg)
    try:
        drv.start()
        assert {d.u(0x6060, signed=True) for d in sim.drives} == {9}
        rig = Rig(cfg, sim, drv, sim_bus)
        rig.step(drive=np.full(M, -1.5), n=30)
        assert drv.state is DriveChainState.OPERATIONAL
        assert drv.measurements().drive_rate == pytest.approx(np.full(M, -1.5), abs=0.01)
    finally:
        drv.shutdown()
        sim.stop()
        sim_bus.shutdown()


def test_set_points_on_the_wire_in_counts(rig: Rig):
    rig.step()
    rig.frames()
    rig.drv.cycle(np.array([1.0, 0.0, 0.0, 0.0]), np.array([1.0, 1.0, 0.0, 0.0]), time.monotonic())
    time.sleep(0.02)
    frames: dict[int, bytes] = {}
    for m in rig.frames():
        frames.setdefault(m.arbitration_id, bytes(m.data))
    # drive: 1 rad/s * gear 30 * 4096 / (2 pi) = 19557 counts/s, signs +1, -1
    assert frames[0x202] == bytes.fromhex("0f00654c0000")
    assert frames[0x204] == bytes.fromhex("0f009bb3ffff")
    # steer W1: 1 rad/s * -1 * 12.6667 * 4096 / (2 pi) = -8257 counts/s
    assert frames[0x201] == bytes.fromhex("0f00bfdfffff")
    assert frames[0x203] == bytes.fromhex("0f0000000000")


def test_a_bus_that_goes_away_is_a_bus_error_fault_not_an_exception(rig: Rig):
    rig.step(n=3)
    rig.drv._bus.shutdown()  # type: ignore[union-attr]  # e.g. the interface went down
    time.sleep(0.2)
    rig.drv.cycle(np.zeros(M), np.zeros(M), time.monotonic())
    rig.drv.cycle(np.zeros(M), np.zeros(M), time.monotonic())
    assert rig.drv.state is DriveChainState.FAULT
    errors = [f for f in rig.drv.faults() if f.cause is FaultCause.BUS_ERROR]
    assert len(errors) == 1 and errors[0].node is None
    assert "failed" in errors[0].detail
    rig.drv._close_bus()


def test_a_bus_that_reports_the_error_state_is_a_bus_off_fault(rig: Rig):
    # Interfaces that know their controller's state (PCAN, Kvaser...) override BusABC.state;
    # the driver asks it every cycle. Here the virtual bus is given such a `state`.
    rig.step(drive=np.full(M, 1.0), n=10)
    assert rig.drv.state is DriveChainState.OPERATIONAL
    bus = rig.drv._bus
    plain = type(bus)

    class ErrorStateBus(plain):  # type: ignore[misc,valid-type]
        @property
        def state(self) -> can.BusState:
            return can.BusState.ERROR

    bus.__class__ = ErrorStateBus
    try:
        assert rig.cycles_until_fault(drive=np.full(M, 1.0)) <= 1
    finally:
        bus.__class__ = plain
    check_fault(rig, None, FaultCause.BUS_OFF)
    assert any("bus.state is ERROR" in f.detail for f in rig.drv.faults())
    time.sleep(0.05)
    recover(rig)
