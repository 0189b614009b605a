"""Safety behaviour of the running service, judged by the simulator's ground truth.

Silence stops the base within stale_timeout + ramp; the e-stop within 0.5 s (issue 5) and holds;
NaN, Inf, out-of-range and garbage leave a standing base standing and the service running,
counted per reason in ppf/status; an injected drive fault stops every motor together and is
reported with its node until a reset brings the base back.

The only timing bounds asserted are those of issue 5, each with the margin stated; the times
are taken by polling the simulator, which can only make them later, never earlier.
"""

from __future__ import annotations

import json
import math
import time
from typing import TYPE_CHECKING

import can
import numpy as np
import pytest

from hw.cia402_codec import SYNC_COB_ID, Cia402State
from ppf_driver.service.codecs import twist_to_cdr
from ppf_driver.service.zenoh_io import ROS_TWIST_HASH, ROS_TWIST_TYPE
from tests.integration.setpoints import first_stop, host_sent_motor_off, setpoint_cycles

if TYPE_CHECKING:
    from testkit.service_rig import Rig

CRUISE = (0.3, 0.0, 0.0)  # m/s: a moderate speed (issue 5: e-stop from 0.3 m/s)
#: Margin on the issue's stale bound: the drives' own ramp and velocity loop, the measurement
#: delay, a few loop cycles and the polling; generous for two shared cores.
STALE_MARGIN = 0.4  # s
ESTOP_BOUND = 0.5  # s (issue 5)


def _first_time(rig: Rig, predicate: object, deadline: float = 10.0) -> float:
    """Poll the simulator until predicate(); return time.monotonic() then (an upper bound)."""
    end = time.monotonic() + deadline
    while time.monotonic() < end:
        if predicate():  # type: ignore[operator]
            return time.monotonic()
        time.sleep(0.005)
    raise AssertionError(f"not reached within {deadline} s")


def _still(rig: Rig) -> bool:
    return rig.true_speed() < 0.01


def test_silence_ramps_the_base_to_a_stop(rig: Rig) -> None:
    cf = rig.config.command_filter
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed")
    last_put = rig.drive(CRUISE, 0.3)
    stopped_at = _first_time(rig, lambda: _still(rig))
    ramp = math.hypot(CRUISE[0], CRUISE[1]) / cf.linear_accel
    bound = cf.stale_timeout_s + ramp + STALE_MARGIN
    took = stopped_at - last_put
    assert took <= bound, f"stopped {took:.3f} s after the last command (bound {bound:.3f} s)"
    # It was the stale timeout that stopped it, and it stays stopped.
    rig.state_where(lambda s: s["command"]["state"] == "stale", "command state 'stale'")
    time.sleep(0.3)
    assert rig.standing()
    assert rig.service.driver.state.value == "operational"


def test_estop_stops_within_half_a_second_holds_and_releases(rig: Rig) -> None:
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed")
    rig.send(CRUISE)
    put_at = time.monotonic()
    rig.client.estop(True)
    stopped_at = _first_time(rig, lambda: _still(rig))
    took = stopped_at - put_at
    assert took <= ESTOP_BOUND, f"e-stop took {took:.3f} s (bound {ESTOP_BOUND} s)"

    # Held: commands keep coming and are rejected; the base does not move.
    before = rig.counters()["rejected_during_estop"]
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        rig.send(CRUISE)
        time.sleep(0.05)
        assert rig.true_speed() < 0.01, "the base moved while the e-stop was held"
    rig.wait_for(
        lambda: rig.counters()["rejected_during_estop"] >= before + 5,
        "the held e-stop to reject the commands",
    )
    status = rig.status()
    assert status["health"]["estop"] is True
    assert rig.telemetry.last_state()["command"]["state"] == "estop"  # type: ignore[index]

    # Released: only a command sent after the release moves the base again.
    time.sleep(0.5)  # [estop] release_quiet_s after the last stop message
    rig.client.estop(False)
    rig.wait_for(lambda: rig.status()["health"]["estop"] is False, "the release")
    assert rig.standing()
    rig.send((0.0, 0.0, 0.0))  # the re-arm gate: a zero twist, then the new command
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed after the release")


def _garbage(rig: Rig) -> list[tuple[str, bytes, str]]:
    """(key, payload, expected reason) for every kind of bad command."""
    rmw = f"0/cmd_vel/{ROS_TWIST_TYPE}/{ROS_TWIST_HASH}"
    rng = np.random.default_rng(5)
    random_bytes = bytes(rng.integers(0, 256, 37, dtype=np.uint8))
    cdr_ok = twist_to_cdr(0.2, 0.0, 0.0)
    bad_header = b"\x07\x07\x07\x07" + cdr_ok[4:]
    return [
        ("ppf/cmd_vel", b'{"vx": NaN, "vy": 0.0, "wz": 0.0}', "non_finite"),
        ("ppf/cmd_vel", b'{"vx": 0.1, "vy": Infinity, "wz": 0.0}', "non_finite"),
        ("ppf/cmd_vel", b'{"vx": 0.0, "vy": 0.0, "wz": -Infinity}', "non_finite"),
        ("ppf/cmd_vel", b'{"vx": 1e400, "vy": 0.0, "wz": 0.0}', "non_finite"),
        ("cmd_vel", twist_to_cdr(math.nan, 0.0, 0.0), "non_finite"),
        (rmw, twist_to_cdr(0.0, 0.0, math.inf), "non_finite"),
        ("ppf/cmd_vel", json.dumps({"vx": 50.0, "vy": 0.0, "wz": 0.0}).encode(), "out_of_range"),
        ("ppf/cmd_vel", json.dumps({"vx": 0.0, "vy": 0.0, "wz": 90.0}).encode(), "out_of_range"),
        ("cmd_vel", twist_to_cdr(0.0, 300.0, 0.0), "out_of_range"),
        ("ppf/cmd_vel", b'{"vx": 0.2, "vy": 0.0', "malformed"),
        ("ppf/cmd_vel", b'{"vx": "fast", "vy": 0.0, "wz": 0.0}', "malformed"),
        ("ppf/cmd_vel", b'{"vx": true, "vy": 0.0, "wz": 0.0}', "malformed"),
        ("ppf/cmd_vel", b"[0.2, 0.0, 0.0]", "malformed"),
        ("ppf/cmd_vel", b"\xff\xfe\x00garbage", "malformed"),
        ("ppf/cmd_vel", b"", "malformed"),
        ("cmd_vel", cdr_ok[:40], "malformed"),
        # 56 bytes: neither a Twist (52) nor a valid TwistStamped
        ("cmd_vel", cdr_ok + b"\x00\x00\x00\x00", "malformed"),
        ("cmd_vel", cdr_ok + bytes(1000), "oversize"),  # over the 1024-byte cap (TwistStamped)
        (rmw, bad_header, "malformed"),
        (rmw, random_bytes, "malformed"),
    ]


def test_garbage_leaves_the_base_standing_and_is_counted(rig: Rig) -> None:
    rig.drive(CRUISE, 0.0)  # one valid command, then let it go stale
    rig.wait_for(
        lambda: rig.telemetry.last_state()["command"]["state"] == "stale",  # type: ignore[index]
        "the valid command to go stale",
    )
    rig.wait_standing()
    before = rig.counters()
    sent: dict[str, int] = {}

    def rejected() -> int:
        return sum(n for k, n in rig.service.filter.counters().items() if k != "accepted")

    for _ in range(3):
        for key, payload, reason in _garbage(rig):
            total = rejected()
            # rmw_zenoh samples carry an attachment (without one they are dropped unread).
            att = rig.client.rmw_attachment() if key.startswith("0/") else None
            rig.client.put(key, payload, attachment=att)
            sent[reason] = sent.get(reason, 0) + 1
            # One at a time: the edge keeps only the newest decoded twist per cycle (latest
            # wins), so an out-of-range twist replaced before the loop looked is not counted.
            rig.wait_for(lambda t=total: rejected() > t, f"{payload[:40]!r} on {key} counted")
            assert rig.true_speed() < 0.01, f"the base moved on {payload[:40]!r} to {key}"

    rig.wait_for(lambda: rig.counters() == rig.service.filter.counters(), "ppf/status to catch up")
    after = rig.counters()
    for reason, n in sent.items():
        key = f"rejected_{reason}"
        assert after[key] - before[key] == n, (reason, before, after, sent)
    assert after["accepted"] == before["accepted"], "a bad command was accepted"
    assert rig.standing()
    assert rig.service.loop.running and rig.service.error is None
    health = rig.status()["health"]
    assert health["ok"] is True, health
    state = rig.telemetry.last_state()
    assert state is not None and state["command"]["state"] == "stale"
    assert state["command"]["requested"] == [0.0, 0.0, 0.0]


def test_garbage_while_driving_keeps_the_last_valid_command(rig: Rig) -> None:
    """A NaN among valid commands is dropped: the base keeps the last valid command."""
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed")
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        rig.send(CRUISE)
        rig.client.put("ppf/cmd_vel", b'{"vx": NaN, "vy": 0.0, "wz": 0.0}')
        rig.client.put("cmd_vel", twist_to_cdr(9.9, 0.0, 0.0))
        time.sleep(0.05)
    assert rig.reaches(CRUISE)(), f"true twist {rig.truth().twist} left {CRUISE}"
    counters = rig.counters()
    assert counters["rejected_non_finite"] > 0 and counters["rejected_out_of_range"] > 0


def _from_host(cob: int, host_heartbeat: int) -> bool:
    """NMT, SYNC, RPDOs (CiA 402 RPDO1, Elmo interpreter RPDO2), SDO requests and the host
    heartbeat: what only the host sends."""
    rpdo = 0x200 < cob < 0x280 or 0x300 < cob < 0x380
    return cob in (0x000, SYNC_COB_ID, host_heartbeat) or rpdo or 0x600 < cob < 0x680


FAULT_NODE = 4  # drive2
FAULT_KINDS = ["fault", "silent"]


def _fault_while_cruising(rig: Rig, kind: str) -> list[can.Message]:
    """Cruise, then drive FAULT_NODE faults (EMCY 0x2310) or falls silent while the command
    goes on (the fault, not silence, must stop the base); returns the frames from a few
    cruising cycles before the fault to every motor standing."""
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed")
    rig.frames()
    rig.drive(CRUISE, 0.1)  # a few cruising cycles on record before the fault
    if kind == "fault":
        rig.sim.inject_fault(FAULT_NODE, 0x2310)
    else:
        rig.sim.inject_silent(FAULT_NODE)
    rig.drive_until(CRUISE, rig.standing, "every motor to stop")
    return rig.frames()


@pytest.mark.parametrize("kind", FAULT_KINDS)
def test_drive_fault_stops_every_motor_in_one_cycle(rig: Rig, kind: str) -> None:
    frames = _fault_while_cruising(rig, kind)
    gt = rig.truth()
    assert np.all(np.abs(gt.motor_velocity) < 0.05), gt.motor_velocity

    # Every motor got its stop in the same cycle (one SYNC), none kept its set point.
    nodes = [mc.node_id for mc in rig.config.hw.drives.motors]
    cycles = [c for c in setpoint_cycles(frames, rig.protocol) if c]
    live = [n for n in nodes if not (kind == "silent" and n == FAULT_NODE)]
    drive_nodes = [mc.node_id for mc in rig.config.hw.drives.motors if mc.kind.value == "drive"]
    # CiA 402 marks the stop (QUICK_STOP) on every motor; Elmo's stop is JV 0, which a steer
    # at cruise gets anyway, so there the first drive motor sent JV 0 marks the stop cycle.
    watched = live if rig.protocol == "cia402" else [n for n in drive_nodes if n in live]
    k = first_stop(cycles, watched)
    assert k is not None, "no stop set point on the bus"
    first = cycles[k]
    assert all(first[n].stop for n in live), first
    assert k > 0 and all(not cycles[k - 1][n].stop for n in drive_nodes if n in live), (
        "the drive motors were not all cruising in the cycle before the stop",
        cycles[k - 1],
    )
    assert all(c[n].stop for c in cycles[k:] for n in live if n in c), (
        "a motor got a set point again while the chain was in FAULT"
    )


@pytest.mark.parametrize("kind", FAULT_KINDS)
def test_drive_fault_is_reported_with_its_node(rig: Rig, kind: str) -> None:
    _fault_while_cruising(rig, kind)
    node = FAULT_NODE
    index = [mc.node_id for mc in rig.config.hw.drives.motors].index(node)
    state = rig.state_where(lambda s: s["drive_chain"] == "fault", "ppf/state drive_chain fault")
    assert state["drives"][index]["fault"] is not None, state["drives"]
    status = rig.status()
    assert status["health"]["ok"] is False
    assert status["health"]["drive_chain"] == "fault"
    assert any(f"node {node} " in f for f in status["health"]["faults"]), status["health"]
    if kind == "fault" and rig.protocol == "cia402":  # the EMCY of the injected fault
        assert any("0x2310" in e and f"node {node} " in e for e in status["emcy"]), status["emcy"]
    if kind == "fault" and rig.protocol == "elmo":  # SR polling found it; MF says what
        health = status["health"]["faults"]
        assert any(f"node {node} " in f and "peak current" in f for f in health), health
    if kind == "fault":  # the drive's own state follows its next status answer
        rig.wait_for(
            lambda: rig.status()["drives"][index]["state"] == "fault", "the drive state 'fault'"
        )


@pytest.mark.parametrize("kind", FAULT_KINDS)
def test_reset_recovers_from_a_drive_fault_once_its_cause_is_cleared(rig: Rig, kind: str) -> None:
    _fault_while_cruising(rig, kind)
    rig.wait_for(lambda: rig.status()["health"]["drive_chain"] == "fault", "the fault")
    if kind == "fault":
        # A reset while the cause persists does not bring the chain back, and the loop lives.
        rig.client.put("ppf/reset", b'{"reset": true}')
        time.sleep(2.0)  # the reset gives up after its own timeout (1.5 s)
        assert rig.status()["health"]["drive_chain"] == "fault"
        assert rig.service.loop.running and rig.standing()
    # Clear the cause, then reset over Zenoh: the base drives again.
    rig.sim.clear(FAULT_NODE)
    time.sleep(0.2)
    rig.client.put("ppf/reset", b'{"reset": true}')
    rig.wait_for(
        lambda: rig.status()["health"]["drive_chain"] == "operational", "the chain back up"
    )
    assert rig.sim.drive_states()[FAULT_NODE] is Cia402State.OPERATION_ENABLED
    rig.wait_for(
        lambda: rig.service.filter.is_armed(rig.client.source),
        "the re-arm after the reset",
        action=lambda: rig.send((0.0, 0.0, 0.0)),
    )
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed after the reset")
    status = rig.status()
    assert status["health"]["ok"] is True and status["health"]["faults"] == []


def test_bad_reset_messages_are_ignored(rig: Rig) -> None:
    rig.sim.inject_fault(2)
    rig.wait_for(lambda: rig.service.driver.state.value == "fault", "the fault")
    rig.sim.clear(2)
    for payload in (b"reset", b'{"reset": 1}', b'{"reset": "true"}', b"[]", b'{"reset": false}'):
        rig.client.put("ppf/reset", payload)
    time.sleep(0.5)
    assert rig.service.driver.state.value == "fault"
    assert rig.service.loop.running
    rig.client.put("ppf/reset", b'{"reset": true}')
    rig.wait_for(lambda: rig.service.driver.state.value == "operational", "the reset")


def test_graceful_stop_while_moving(rig: Rig) -> None:
    svc = rig.service
    zero_cycles = rig.config.service.shutdown_zero_cycles
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed")
    rig.send(CRUISE)
    rig.frames()
    svc.request_stop()
    assert svc.wait(10.0), "the loop did not end after request_stop()"
    svc.stop()
    frames = rig.frames()
    time.sleep(0.3)
    host = 0x700 + rig.config.hw.bus.host_node_id
    late = [m for m in rig.frames() if _from_host(m.arbitration_id, host)]
    assert late == [], f"the host sent {late[:3]} after stop(): the bus is still in use"
    assert svc.mode.value == "stopped" and svc.driver.state.value == "stopped"

    cycles = [c for c in setpoint_cycles(frames, rig.protocol) if c]
    nodes = [mc.node_id for mc in rig.config.hw.drives.motors]
    drive_nodes = [mc.node_id for mc in rig.config.hw.drives.motors if mc.kind.value == "drive"]
    k = first_stop(cycles, nodes if rig.protocol == "cia402" else drive_nodes)
    assert k is not None, "no stop of all motors"
    assert all(cycles[k][n].stop for n in nodes), cycles[k]
    enabled = cycles[:k]
    # Zero command for a few cycles: the loop kept cycling with enabled drives and ramped the
    # set points down (at least shutdown_zero_cycles cycles), then a stop for all at once.
    assert len(enabled) >= zero_cycles, f"{len(enabled)} enabled cycles after request_stop()"
    assert all(all(c[n].enabled for n in nodes) for c in enabled)
    first_v = max(abs(enabled[0][n].velocity) for n in drive_nodes)
    last_v = max(abs(enabled[-1][n].velocity) for n in drive_nodes)
    assert last_v < 0.2 * first_v, f"drive set points {first_v} -> {last_v}: not ramped down"
    if rig.protocol == "cia402":
        # Then disable by SDO (controlword 0x0000) on every drive.
        disable = {
            m.arbitration_id - 0x600
            for m in frames
            if 0x600 < m.arbitration_id < 0x680 and bytes(m.data[:6]) == b"\x2b\x40\x60\x00\x00\x00"
        }
        assert disable == set(nodes), disable
    else:
        # Then motor off (MO = 0) to every drive.
        assert host_sent_motor_off(frames) == set(nodes)
    # Every drive's heartbeat consumer of the host cleared (SDO 0x1016:1 = 0), NMT pre-op.
    consumer_off = {
        m.arbitration_id - 0x600
        for m in frames
        if 0x600 < m.arbitration_id < 0x680 and bytes(m.data) == b"\x23\x16\x10\x01" + bytes(4)
    }
    assert consumer_off == set(nodes), consumer_off
    assert any(m.arbitration_id == 0 and m.data[0] == 0x80 for m in frames), "no NMT pre-op"
    states = rig.sim.drive_states()
    assert all(s is Cia402State.SWITCH_ON_DISABLED for s in states.values()), states
    rig.wait_standing()
