"""Driver + emulated Elmo Harmonicas on python-can's virtual bus, in one process.

The loop is stepped in lock-step (one cycle, then wait for the answers), so nothing depends
on the speed of the shared machine; a spy bus on the channel sees every frame. The simulator's
ground truth is the judge of homing and motion.

Most tests home quickly: the configured homing offsets put each switch 0.2 rad (encoder
angle) from the module's neutral heading and the wheels start `HOMING_LEAD_RAD` before it in
the search direction (a real Care-O-bot 3 turns up to one steering turn;
`test_homing_with_the_cob3_3_offsets` uses its offsets). Headings follow the reference's
convention: encoder angle + neutral angle (W1, W2 at pi after homing, W3, W4 at 0).
"""

from __future__ import annotations

import math
import threading
import time
import tomllib
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from hw.config import HwConfig, hw_config_from_dict
from hw.driver import UndercarriageDriver
from hw.elmo_codec import DriveErrorCode, MotorFailure
from hw.types import DriveChainState, FaultCause, MotorState
from ppf_driver.errors import DriveError
from sim_backend.sim import (
    HOMING_LEAD_RAD,
    SWITCH_WIDTH_RAD,
    SimUndercarriage,
    homing_start_steer,
    homing_switch_steer,
)
from testkit.driver_rig import DriverRig as Rig

M = 4
ELMO_CONFIG = Path(__file__).resolve().parents[2] / "config" / "care-o-bot-3-elmo.toml"
STEER_SIGN = np.array([-1.0, 1.0, -1.0, 1.0])
STEER_CPR = 12.6667 * 4096 / (2 * math.pi)  # counts per steering rad (motor counts)
SWITCH = 0.2  # rad: where the test config's offsets put the homing switch
ROOMY = {
    "steer_heartbeat_timeout_ms": 1000,
    "drive_heartbeat_timeout_ms": 1000,
    "host_heartbeat_timeout_ms": 600,
    "pdo_max_missed": 3,
}
COB3_3_OFFSETS = np.array([25412, 26771, 25459, 26831])
NEUTRAL = np.array([math.pi, math.pi, 0.0, 0.0])  # cob3-3 Platform.ini WheelNeutralPosition


def config(channel: str, **drives: object) -> HwConfig:
    data = tomllib.loads(ELMO_CONFIG.read_text())
    data["bus"]["channel"] = f"virtual:{channel}"
    data["drives"].update(ROOMY)
    data["drives"]["homing_offsets"] = [round(s * SWITCH * STEER_CPR) for s in STEER_SIGN]
    data["drives"]["homing_timeout_s"] = 8.0
    data["drives"].update(drives)
    return hw_config_from_dict(data, "test-elmo.toml")


def open_rig(cfg: HwConfig, channel: str, **sim_kw) -> tuple[Rig, can.BusABC]:
    sim_bus = can.Bus(interface="virtual", channel=channel)
    spy = can.Bus(interface="virtual", channel=channel)
    sim_kw.setdefault("initial_steer", homing_start_steer(cfg))
    sim = SimUndercarriage(cfg, sim_bus, **sim_kw).start()
    return Rig(cfg, sim, UndercarriageDriver(cfg), spy), sim_bus


def close_rig(rig: Rig, sim_bus: can.BusABC) -> None:
    rig.drv.shutdown()
    rig.sim.stop()
    sim_bus.shutdown()
    rig.spy.shutdown()


@pytest.fixture
def rig() -> Iterator[Rig]:
    channel = f"ppf-elmo-{uuid.uuid4().hex[:12]}"
    r, sim_bus = open_rig(config(channel), channel)
    try:
        r.drv.start(timeout_s=20.0)
        yield r
    finally:
        close_rig(r, sim_bus)


def wrap(a: np.ndarray) -> np.ndarray:
    return np.remainder(np.asarray(a) + np.pi, 2 * np.pi) - np.pi


# ------------------------------------------------------------------------------- start-up
def test_start_homes_every_steer_to_its_neutral_heading_and_enables_every_motor(rig: Rig):
    assert rig.drv.state is DriveChainState.OPERATIONAL
    assert all(d.mo == 1 and d.um == 2 for d in rig.sim.drives)  # type: ignore[attr-defined]
    for node in (1, 3, 5, 7):
        assert len(rig.sim.drive(node).homing_events) == 1  # type: ignore[attr-defined]
    rig.step(n=5)
    meas = rig.drv.measurements()
    truth = rig.sim.ground_truth()
    dead_band = rig.cfg.drives.elmo.homing_dead_band  # type: ignore[union-attr]
    assert np.all(np.abs(wrap(meas.steer_angle - NEUTRAL)) < dead_band + 0.005)
    # truly there (the physics), W1 and W2 turned round: the reference's meaning
    assert np.all(np.abs(wrap(truth.steer - NEUTRAL)) < dead_band + 0.005)
    # the drive loaded the offset at the switch: measured = true angle (to an encoder count)
    assert np.abs(wrap(meas.steer_angle - truth.steer)).max() < 3 / STEER_CPR + 1e-3
    assert all(s.state is MotorState.ENABLED for s in rig.drv.motor_status())
    assert rig.drv.faults() == []


def test_the_drives_are_counter_driven_while_the_steers_search_the_switch():
    channel = f"ppf-elmo-{uuid.uuid4().hex[:12]}"
    cfg = config(channel)
    r, sim_bus = open_rig(cfg, channel, initial_steer=homing_start_steer(cfg) + 0.4)
    samples = []
    try:
        th = threading.Thread(target=r.drv.start, kwargs={"timeout_s": 20.0})
        th.start()
        while th.is_alive():
            g = r.sim.ground_truth()
            steer_rate = g.motor_velocity[:M] / (STEER_SIGN * 12.6667)
            samples.append((steer_rate.copy(), g.rolling.copy()))
            time.sleep(0.01)
        th.join()
        assert r.drv.state is DriveChainState.OPERATIONAL
        searching = [(s, roll) for s, roll in samples if np.all(np.abs(s + 1.0) < 0.05)]
        assert len(searching) >= 5, "never saw all steers turning at -1 rad/s"
        # the drive motors turned with the coupling factor: the wheels did not roll
        worst = max(np.abs(roll).max() for _, roll in searching)
        assert worst < 0.03, f"wheels rolled at {worst:.3f} rad/s while homing"
        factor = r.cfg.undercarriage.drive_coupling_factor
        assert abs(factor) > 0.15  # without the counter-drive they would roll at ~0.2 rad/s
    finally:
        close_rig(r, sim_bus)


def test_homing_with_the_cob3_3_offsets():
    """The cob3-3 profile as shipped: the switches where its offsets and neutral angles say
    (written out here from CanCtrl.ini and Platform.ini), PX loaded there."""
    channel = f"ppf-elmo-{uuid.uuid4().hex[:12]}"
    cfg = config(channel, homing_offsets=COB3_3_OFFSETS.tolist())
    switch = NEUTRAL + COB3_3_OFFSETS / (STEER_SIGN * STEER_CPR)  # heading = encoder + neutral
    np.testing.assert_allclose(np.degrees(wrap(switch)), [3.7, 5.8, -176.7, -173.8], atol=0.1)
    np.testing.assert_allclose(wrap(homing_switch_steer(cfg) - switch), 0.0, atol=1e-9)
    r, sim_bus = open_rig(cfg, channel, initial_steer=switch + HOMING_LEAD_RAD)
    try:
        r.drv.start(timeout_s=20.0)
        r.step(n=5)
        meas, truth = r.drv.measurements(), r.sim.ground_truth()
        assert np.all(np.abs(wrap(meas.steer_angle - NEUTRAL)) < 0.035)
        assert np.all(np.abs(wrap(truth.steer - NEUTRAL)) < 0.035)
        assert np.abs(wrap(meas.steer_angle - truth.steer)).max() < 3 / STEER_CPR + 1e-3
    finally:
        close_rig(r, sim_bus)


def test_homing_on_a_wrong_input_times_out_naming_the_node():
    channel = f"ppf-elmo-{uuid.uuid4().hex[:12]}"
    cfg = config(channel, homing_input=5, homing_timeout_s=0.5)  # the switch is on DIN1 (9)
    r, sim_bus = open_rig(cfg, channel)
    try:
        with pytest.raises(DriveError, match=r"node 1 \(steer1\): homing: no event on input"):
            r.drv.start(timeout_s=20.0)
        assert r.drv.state is DriveChainState.STOPPED
        time.sleep(0.1)
        assert all(d.mo == 0 for d in r.sim.drives)  # type: ignore[attr-defined]
    finally:
        close_rig(r, sim_bus)


def test_start_without_homing_keeps_the_power_on_zero():
    channel = f"ppf-elmo-{uuid.uuid4().hex[:12]}"
    r, sim_bus = open_rig(config(channel, homing=False), channel)
    try:
        r.drv.start(timeout_s=20.0)
        r.step(n=3)
        # counts from 0 at power-on, read as the neutral heading (the reference's meaning)
        assert np.all(np.abs(r.drv.measurements().steer_angle - NEUTRAL) < 1e-3)
        assert all(not d.homing_events for d in r.sim.drives)  # type: ignore[attr-defined]
    finally:
        close_rig(r, sim_bus)


# ------------------------------------------------------------------------------- cyclic
def test_one_sync_per_cycle_jv_bg_per_motor_and_round_robin_sr(rig: Rig):
    rig.step()
    time.sleep(0.05)
    rig.frames()
    n = 16
    tx0 = rig.drv.stats.tx_frames
    rig.step(drive=np.full(M, 1.0), n=n)
    assert rig.drv.stats.tx_frames - tx0 == 19 * n  # 8 JV, 8 BG, 1 SR, SYNC, heartbeat
    time.sleep(0.05)
    frames = rig.frames()
    ids = [m.arbitration_id for m in frames]
    assert ids.count(0x080) == n and ids.count(0x700 + rig.cfg.bus.host_node_id) == n
    for node in range(1, 9):
        to_drive = [bytes(m.data) for m in frames if m.arbitration_id == 0x300 + node]
        assert sum(d[:2] == b"JV" for d in to_drive) == n
        assert sum(d == b"BG\x00\x00" for d in to_drive) == n
        assert sum(d == b"SR\x00\x00" for d in to_drive) == n // 8  # round-robin
        assert ids.count(0x180 + node) == n
        assert ids.count(0x280 + node) == 2 * n + n // 8  # JV and BG echoed, SR answered
    assert 0x201 not in ids  # no CiA 402 RPDO1


def test_set_points_reach_the_wheels_and_come_back_as_measurements(rig: Rig):
    rig.step(drive=np.full(M, 3.0), n=60)
    meas = rig.drv.measurements()
    assert meas.drive_rate == pytest.approx(np.full(M, 3.0), abs=0.01)
    assert meas.fresh
    truth = rig.sim.ground_truth()
    assert truth.rolling == pytest.approx(np.full(M, 3.0), abs=0.01)
    jv = [
        int.from_bytes(bytes(m.data)[4:8], "little", signed=True)
        for m in rig.frames()
        if m.arbitration_id == 0x302 and bytes(m.data)[:2] == b"JV"
    ]
    assert jv[-1] == round(3.0 * 30.0 * 4096 / (2 * math.pi))  # drive1: sign +1, gear 30


def test_steering_follows_the_set_points(rig: Rig):
    from ppf_driver.core import drive_rates_from_rolling

    rate = np.array([0.5, -0.5, 0.5, -0.5])
    drive = drive_rates_from_rolling(rig.cfg.undercarriage, np.zeros(M), rate)
    start = rig.drv.measurements().steer_angle.copy()
    rig.step(steer=rate, drive=drive, n=40)
    rig.step(n=10)
    moved = rig.drv.measurements().steer_angle - start
    truth = rig.sim.ground_truth()
    assert np.all(np.sign(moved) == np.sign(rate)) and np.all(np.abs(moved) > 0.1)
    assert np.abs(wrap(rig.drv.measurements().steer_angle - truth.steer)).max() < 0.01


# ------------------------------------------------------------------------------- faults
@pytest.mark.parametrize(
    ("code", "words"),
    [
        (0x3220, "under-voltage"),
        (0x3210, "over-voltage"),
        (0x2320, "short-circuit"),
        (0x4310, "over-temperature"),
    ],
)
def test_sr_drive_error_is_found_by_the_round_robin_and_named(rig: Rig, code: int, words: str):
    rig.step(drive=np.full(M, 2.0), n=5)
    rig.sim.inject_fault(6, code)  # the simulator's generic fault -> SR drive error
    assert rig.sim.drive(6).drive_error is DriveErrorCode[words.upper().replace("-", "_")]  # type: ignore[attr-defined]
    assert (
        rig.cycles_until_fault(limit=40, drive=np.full(M, 2.0)) <= 10
    )  # every motor's SR in 8 cycles
    faults = [f for f in rig.drv.faults() if f.node == 6]
    assert faults and faults[0].cause in (FaultCause.DRIVE_FAULT,)
    assert f"drive error: {words}" in faults[0].detail
    assert "SR 0x" in faults[0].detail


@pytest.mark.parametrize("failure", list(MotorFailure))
def test_mf_failures_are_read_and_named(rig: Rig, failure: MotorFailure):
    from hw.elmo_codec import describe_mf

    rig.step(n=3)
    rig.sim.drive(3).fail_motor(failure)  # type: ignore[attr-defined]
    assert rig.cycles_until_fault(limit=40) <= 12
    faults = [f for f in rig.drv.faults() if f.node == 3]
    assert faults and faults[0].cause is FaultCause.DRIVE_FAULT
    assert describe_mf(int(failure)) in faults[0].detail
    assert "motor failure latched" in faults[0].detail
    # every motor got JV=0 + BG in the fault cycle: the others stop too
    rig.step(n=3)
    last_jv = {}
    for msg in rig.frames():
        if 0x301 <= msg.arbitration_id <= 0x308 and bytes(msg.data)[:2] == b"JV":
            last_jv[msg.arbitration_id] = int.from_bytes(bytes(msg.data)[4:8], "little")
    assert set(last_jv.values()) == {0}


def test_a_silent_drive_is_a_pdo_timeout_then_recovers(rig: Rig):
    rig.step(n=3)
    rig.sim.inject_silent(4)
    assert rig.cycles_until_fault(limit=10) <= 6
    causes = {f.cause for f in rig.drv.faults() if f.node == 4}
    assert FaultCause.PDO_TIMEOUT in causes
    rig.sim.clear(4)
    rig.drv.reset_faults()
    assert rig.drv.state is DriveChainState.OPERATIONAL
    rig.step(drive=np.full(M, 1.0), n=30)
    assert rig.drv.faults() == []
    assert rig.sim.ground_truth().rolling == pytest.approx(np.full(M, 1.0), abs=0.02)


def test_host_silence_switches_every_motor_off(rig: Rig):
    rig.step(drive=np.full(M, 3.0), n=40)
    assert rig.sim.ground_truth().rolling == pytest.approx(np.full(M, 3.0), abs=0.02)
    timeout = rig.cfg.drives.host_heartbeat_timeout_ms / 1000.0
    time.sleep(timeout + 0.4)  # the host falls silent (no cycle, no heartbeat)
    assert all(d.mo == 0 for d in rig.sim.drives)  # type: ignore[attr-defined]
    assert all(d.heartbeat_losses for d in rig.sim.drives)
    assert all(not d.nmt_operational for d in rig.sim.drives)  # 0x1029 = 2: NMT stopped
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        if np.all(np.abs(rig.sim.ground_truth().motor_velocity) < 0.05):
            break
        time.sleep(0.02)
    assert np.all(np.abs(rig.sim.ground_truth().motor_velocity) < 0.05)
    # the host comes back: it sees the drives stopped (heartbeats, EMCY) and faults
    assert rig.cycles_until_fault(limit=20) <= 20
    causes = {f.cause for f in rig.drv.faults()}
    assert causes & {FaultCause.NMT_STATE, FaultCause.EMCY, FaultCause.PDO_TIMEOUT}
    # recovery: NMT start, velocity mode, MO=1 again; the wheels follow again
    rig.drv.reset_faults()
    assert rig.drv.state is DriveChainState.OPERATIONAL
    rig.step(drive=np.full(M, 1.0), n=40)
    assert rig.sim.ground_truth().rolling == pytest.approx(np.full(M, 1.0), abs=0.02)
    assert rig.drv.faults() == []


def test_recovery_after_a_drive_error_and_refusal_while_it_persists(rig: Rig):
    rig.step(n=3)
    rig.sim.drive(5).fail_drive(DriveErrorCode.OVER_TEMPERATURE)  # type: ignore[attr-defined]
    assert rig.cycles_until_fault(limit=40) <= 12
    with pytest.raises(DriveError, match=r"node 5 \(steer3\): MO=1 refused.*over-temperature"):
        rig.drv.reset_faults()
    assert rig.drv.state is DriveChainState.FAULT
    rig.sim.clear(5)  # the drive cooled down
    rig.drv.reset_faults()
    assert rig.drv.state is DriveChainState.OPERATIONAL
    rig.step(n=10)
    assert rig.drv.faults() == [] and rig.sim.drive(5).mo == 1
    assert rig.drv.motor_status()[2].state is MotorState.ENABLED


def test_stop_all_sends_jv_zero_and_the_base_stops(rig: Rig):
    rig.step(drive=np.full(M, 3.0), n=40)
    rig.drv.stop_all()
    rig.step(drive=np.full(M, 3.0), n=40)
    assert rig.drv.state is DriveChainState.HALTED
    assert np.all(np.abs(rig.sim.ground_truth().rolling) < 0.05)
    assert all(d.mo == 1 for d in rig.sim.drives)  # type: ignore[attr-defined]


def test_a_rebooted_steer_is_configured_and_homed_again(rig: Rig):
    rig.step(n=3)
    drive = rig.sim.drive(3)
    with rig.sim._lock:  # power cycle of node 3 (steer2): boot-up, defaults, encoder at 0
        drive.boot()
    assert rig.cycles_until_fault(limit=20) <= 20
    causes = {f.cause for f in rig.drv.faults() if f.node == 3}
    assert FaultCause.NMT_STATE in causes or FaultCause.DRIVE_STATE in causes
    rig.drv.reset_faults(timeout_s=15.0)
    assert rig.drv.state is DriveChainState.OPERATIONAL
    assert len(drive.homing_events) == 2  # type: ignore[attr-defined]
    rig.step(n=5)
    meas, truth = rig.drv.measurements(), rig.sim.ground_truth()
    assert abs(wrap(meas.steer_angle[1] - NEUTRAL[1])) < 0.035
    assert np.abs(wrap(meas.steer_angle - truth.steer)).max() < 3 / STEER_CPR + 1e-3
    assert rig.drv.faults() == []


@pytest.mark.parametrize("escape_s", [0.5, 0.001])
def test_a_steer_starting_on_its_switch_leaves_it_before_the_homing_is_armed(escape_s: float):
    """Each steer starts 0.05 rad inside its closed switch. Turning first (0.5 s, the
    reference's order) it leaves the switch unarmed and homes on the switch's edge a turn
    later: measured = true heading. Armed at once (escape 1 ms, the old order) a drive takes
    the event where it stands: every heading is off by the 0.05 rad, which this test sees."""
    channel = f"ppf-elmo-{uuid.uuid4().hex[:12]}"
    cfg = config(channel, homing_timeout_s=14.0, homing_escape_s=escape_s)
    rate_sign = math.copysign(1.0, cfg.drives.elmo.homing_rate)  # type: ignore[union-attr]
    inside = homing_switch_steer(cfg) + rate_sign * 0.05
    assert SWITCH_WIDTH_RAD > 0.05
    r, sim_bus = open_rig(cfg, channel, initial_steer=inside)
    try:
        assert all(r.sim.drive(n).din1_closed() for n in (1, 3, 5, 7))  # type: ignore[attr-defined]
        r.drv.start(timeout_s=30.0)
        r.step(n=5)
        error = np.abs(wrap(r.drv.measurements().steer_angle - r.sim.ground_truth().steer))
        if escape_s >= 0.5:
            assert error.max() < 3 / STEER_CPR + 1e-3, error
            assert np.all(np.abs(wrap(r.sim.ground_truth().steer - NEUTRAL)) < 0.035)
        else:
            assert np.all(error > 0.04), f"arming on the closed switch went unnoticed: {error}"
    finally:
        close_rig(r, sim_bus)
