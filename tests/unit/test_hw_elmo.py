"""Elmo Harmonica protocol on scripted frame exchanges: no bus, no threads.

The responder answers every frame the protocol sends synchronously with hand-written bytes
(SDO expedited replies, heartbeats, binary interpreter replies: letters, index, int32 LE), so
each wait of the protocol returns at once. Expected frames are written out by hand too.
"""

from __future__ import annotations

import math
import struct
import tomllib
from pathlib import Path

import can
import numpy as np
import pytest

from hw.config import hw_config_from_dict
from hw.elmo import ElmoProtocol
from hw.types import MotorState
from ppf_driver.errors import DriveError

ELMO_CONFIG = Path(__file__).resolve().parents[2] / "config" / "care-o-bot-3-elmo.toml"
NODES = [1, 3, 5, 7, 2, 4, 6, 8]  # motor order: steers W1..W4, then drives W1..W4


def make_config(**drives: object):
    data = tomllib.loads(ELMO_CONFIG.read_text())
    data["bus"]["channel"] = "virtual:unused"
    data["drives"].update({"homing": False, "sdo_timeout_s": 0.01})
    data["drives"].update(drives)
    return hw_config_from_dict(data, "test-elmo.toml")


def i32(v: int) -> bytes:
    return struct.pack("<i", v)


def cmd(letters: bytes, value: int | None = None, index: int = 0) -> bytes:
    """A binary interpreter frame written out: letters, index LE u16, value LE i32."""
    head = letters + struct.pack("<H", index)
    return head if value is None else head + i32(value)


class Harmonicas:
    """Eight scripted Elmo Harmonicas; records every frame the host sends (cob, data)."""

    def __init__(self, nodes: list[int]):
        self.proto: ElmoProtocol | None = None
        self.sent: list[tuple[int, bytes]] = []
        self.written: dict[int, list[tuple[int, int, int]]] = {n: [] for n in nodes}
        self.sr = dict.fromkeys(nodes, 0x00)
        self.mf = dict.fromkeys(nodes, 0)
        self.mo = dict.fromkeys(nodes, 0)
        self.silent: set[int] = set()
        self.mute: set[int] = set()  # the interpreter does not answer (SDO still does)
        self.never_on: set[int] = set()  # MO=1 is echoed, but the motor stays off
        self.no_heartbeat: set[int] = set()
        self.refuse: dict[tuple[int, bytes], int] = {}  # (node, frame) -> error code
        self.hm_armed_queries = dict.fromkeys(nodes, 0)  # HM[1]? answered 1 this often, then 0
        self.pos = dict.fromkeys(nodes, 0)
        self.jv = dict.fromkeys(nodes, 0)
        self.hm2: dict[int, int | None] = dict.fromkeys(nodes, 0)
        self.dt = 0.05  # s of motion per SYNC (the scripted steers move faster than real time)

    def reply(self, cob: int, data: bytes) -> None:
        assert self.proto is not None
        self.proto.receive(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def frames_to(self, node: int, base: int = 0x300) -> list[bytes]:
        return [d for c, d in self.sent if c == base + node]

    def __call__(self, cob: int, data: bytes) -> None:
        data = bytes(data)
        self.sent.append((cob, data))
        if cob == 0x000:
            for node in self.sr:
                if data == b"\x01\x00" and node not in self.no_heartbeat | self.silent:
                    self.reply(0x700 + node, b"\x05")
        elif cob == 0x080:
            for node in self.sr:
                if node in self.silent:
                    continue
                self.pos[node] += round(self.jv[node] * self.dt)
                self.reply(0x180 + node, i32(self.pos[node]) + i32(self.jv[node]))
        elif 0x600 < cob < 0x680:
            node = cob - 0x600
            if node in self.silent:
                return
            head = data[1:4]
            index, sub = int.from_bytes(data[1:3], "little"), data[3]
            if data[0] & 0xE0 == 0x20:  # expedited download
                size = 4 - ((data[0] >> 2) & 3)
                self.written[node].append(
                    (index, sub, int.from_bytes(data[4 : 4 + size], "little"))
                )
                self.reply(0x580 + node, b"\x60" + head + b"\0\0\0\0")
            elif data[0] & 0xE0 == 0x40:  # upload request: the device type (a drive answers)
                self.reply(0x580 + node, b"\x43" + head + struct.pack("<I", 0x00020192))
        elif 0x300 < cob < 0x380:
            self.interpret(cob - 0x300, data)

    def interpret(self, node: int, data: bytes) -> None:
        if node in self.silent | self.mute:
            return
        out = 0x280 + node
        if (node, data) in self.refuse:
            flagged = data[:2] + struct.pack("<H", int.from_bytes(data[2:4], "little") | 0x4000)
            self.reply(out, flagged + i32(self.refuse[node, data]))
            return
        letters, index = data[:2], int.from_bytes(data[2:4], "little")
        if len(data) == 8:
            value = struct.unpack("<i", data[4:8])[0]
            if letters == b"MO":
                self.mo[node] = value
                on = 0x10 if value and node not in self.never_on else 0
                self.sr[node] = (self.sr[node] & ~0x10) | on
            elif letters == b"JV":
                self.jv[node] = value
            elif letters == b"HM" and index == 2:
                self.hm2[node] = value
            self.reply(out, data)  # a set is echoed
        elif letters in (b"BG", b"ST"):
            self.reply(out, data)  # an execute is echoed
        elif letters == b"SR":
            self.reply(out, data + i32(self.sr[node]))
        elif letters == b"MF":
            self.reply(out, data + i32(self.mf[node]))
        elif letters == b"HM" and index == 1:
            armed = 1 if self.hm_armed_queries[node] > 0 else 0
            if armed:
                self.hm_armed_queries[node] -= 1
            elif (px := self.hm2[node]) is not None:
                self.pos[node], self.hm2[node] = px, None  # PX = HM[2] at the event
            self.reply(out, data + i32(armed))


@pytest.fixture
def rig():
    cfg = make_config()
    resp = Harmonicas(NODES)
    proto = ElmoProtocol(cfg, resp)
    resp.proto = proto
    return proto, resp


def test_start_sdo_setup_per_drive_in_order(rig):
    proto, resp = rig
    proto.start(deadline=1e12)
    for node in NODES:
        assert resp.written[node] == [
            (0x1017, 0, 100),  # heartbeat producer 100 ms
            (0x1800, 1, 0x80000180 + node),  # TPDO1 off while mapping
            (0x1800, 2, 1),  # on every SYNC
            (0x1A00, 0, 0),
            (0x1A00, 1, 0x60640020),  # position actual, 32 bit
            (0x1A00, 2, 0x60690020),  # velocity sensor actual, 32 bit
            (0x1A00, 0, 2),
            (0x1800, 1, 0x180 + node),
            (0x1016, 1, (127 << 16) | 1000),  # consumer: host node 127, 1000 ms
            (0x6007, 0, 3),
            (0x1029, 1, 2),
            (0x2F21, 0, 0x08),  # the heartbeat event raises the EMCY (and the stop)
        ]


def test_start_nmt_start_all_once_then_velocity_mode_per_motor(rig):
    proto, resp = rig
    proto.start(deadline=1e12)
    assert [d for c, d in resp.sent if c == 0x000] == [b"\x01\x00"]
    for i, node in enumerate(NODES):
        ac = 1_000_000 if i < 4 else 500_000
        turn = 4096 * (12.6667 if i < 4 else 30.0)  # counts per wheel turn
        xm = int(turn * 3) * 5000  # the reference's XM[2]: 15000 wheel turns
        assert resp.frames_to(node) == [
            b"MO\x00\x00" + i32(0),
            b"XM\x02\x00" + i32(xm),
            b"XM\x01\x00" + i32(-xm),
            b"UM\x00\x00" + i32(2),
            b"PM\x00\x00" + i32(1),
            b"AC\x00\x00" + i32(ac),
            b"DC\x00\x00" + i32(ac),
            b"JV\x00\x00" + i32(0),
            b"PX\x00\x00" + i32(0),
            b"MO\x00\x00" + i32(1),
            b"SR\x00\x00",
        ]
    assert proto.feedback().motor_state == (MotorState.ENABLED,) * 8
    # the SDO set-up of every drive comes before NMT start all, the interpreter after it
    kinds = [
        "sdo" if 0x600 < c < 0x680 else "nmt" if c == 0 else "int"
        for c, _ in resp.sent
        if c != 0x77F  # the host heartbeat (node 127) goes on while start-up blocks
    ]
    first_nmt = kinds.index("nmt")
    assert set(kinds[:first_nmt]) == {"sdo"} and "sdo" not in kinds[first_nmt:]


def test_cycle_jv_then_bg_per_motor_one_status_query_one_sync_and_heartbeat(rig):
    proto, resp = rig
    proto.start(deadline=1e12)
    resp.sent.clear()
    velocity = np.array([100, -200, 300, -400, 70000, -70000, 123456, -1], dtype=np.int64)
    proto.write_setpoints(velocity, True)
    proto.sync()
    expected = []
    for node, v in zip(NODES, velocity.tolist(), strict=True):
        expected += [(0x300 + node, b"JV\x00\x00" + i32(v)), (0x300 + node, b"BG\x00\x00")]
    expected += [(0x301, b"SR\x00\x00"), (0x080, b""), (0x77F, b"\x05")]
    assert resp.sent == expected


def test_status_queries_round_robin_every_motor_once_in_eight_cycles(rig):
    proto, resp = rig
    proto.start(deadline=1e12)
    resp.sent.clear()
    for _ in range(16):
        proto.write_setpoints(np.zeros(8, np.int64), True)
        proto.sync()
    polled = [c - 0x300 for c, d in resp.sent if d == b"SR\x00\x00"]
    assert polled == NODES + NODES
    assert [c for c, _ in resp.sent].count(0x080) == 16


def test_disabled_cycle_sends_jv_zero_and_bg(rig):
    proto, resp = rig
    proto.start(deadline=1e12)
    resp.sent.clear()
    proto.write_setpoints(np.full(8, 5000, np.int64), False)
    assert resp.frames_to(4) == [b"JV\x00\x00" + i32(0), b"BG\x00\x00"]


def test_tpdo1_feedback_and_int32_unwrap(rig):
    proto, resp = rig
    proto.start(deadline=1e12)
    resp.reply(0x183, i32(2**31 - 10) + i32(-2500))
    resp.reply(0x183, i32(-(2**31) + 5) + i32(-2600))
    fb = proto.feedback()
    assert fb.position[1] == 2**31 + 5 and fb.velocity[1] == -2600
    assert fb.position_count[1] == 2


@pytest.mark.parametrize(
    ("sr", "words"),
    [
        (0x0000_0003, "drive error: under-voltage"),
        (0x0000_0005, "drive error: over-voltage"),
        (0x0000_000B, "drive error: short-circuit"),
        (0x0000_000D, "drive error: over-temperature"),
    ],
)
def test_sr_drive_error_codes_become_fault_with_the_cause_named(rig, sr, words):
    proto, resp = rig
    proto.start(deadline=1e12)
    resp.reply(0x285, b"SR\x00\x00" + i32(sr))
    i = NODES.index(5)
    assert proto.feedback().motor_state[i] is MotorState.FAULT
    assert words in proto.describe(i) and "motor off" in proto.describe(i)


def test_sr_motor_on_off_and_current_limit(rig):
    proto, resp = rig
    proto.start(deadline=1e12)
    resp.reply(0x282, b"SR\x00\x00" + i32(0x2010))
    i = NODES.index(2)
    assert proto.feedback().motor_state[i] is MotorState.ENABLED
    assert "current limit" in proto.describe(i)
    resp.reply(0x282, b"SR\x00\x00" + i32(0x0000))
    assert proto.feedback().motor_state[i] is MotorState.DISABLED


@pytest.mark.parametrize(
    ("bit", "words"),
    [
        (2, "feedback loss"),
        (3, "peak current exceeded"),
        (7, "speed tracking error"),
        (8, "position tracking error"),
        (17, "speed limit exceeded"),
        (21, "motor stuck"),
    ],
)
def test_latched_failure_asks_mf_next_cycle_and_faults_once_mf_is_in(rig, bit, words):
    proto, resp = rig
    proto.start(deadline=1e12)
    i = NODES.index(6)
    resp.mf[6] = 1 << bit
    resp.reply(0x286, b"SR\x00\x00" + i32(0x40))  # failure latched, motor off
    assert proto.feedback().motor_state[i] is MotorState.ENABLED  # held until MF is known
    resp.sent.clear()
    proto.write_setpoints(np.zeros(8, np.int64), True)  # the status slot asks MF of node 6
    assert (0x306, b"MF\x00\x00") in resp.sent
    assert not any(d == b"SR\x00\x00" for _, d in resp.sent)
    assert proto.feedback().motor_state[i] is MotorState.FAULT
    text = proto.describe(i)
    assert words in text and "motor failure latched" in text
    assert f"MF 0x{1 << bit:08X}" in text


def test_refused_motor_on_names_node_command_error_and_status(rig):
    proto, resp = rig
    resp.refuse[(4, b"MO\x00\x00" + i32(1))] = 58
    resp.sr[4], resp.mf[4] = 0x40, 1 << 21
    with pytest.raises(DriveError) as err:
        proto.start(deadline=1e12)
    text = str(err.value)
    assert "node 4 (drive2)" in text and "MO=1 refused" in text
    assert "EC 58" in text and "motor stuck" in text


def test_silent_interpreter_names_node_and_reply_channel(rig):
    proto, resp = rig
    resp.mute.add(7)
    with pytest.raises(  # PX=0 is the set whose echo the start-up needs (3 s, the reference)
        DriveError, match=r"node 7 \(steer4\): no interpreter reply to PX=0 on TPDO2 0x287"
    ):
        proto.start(deadline=1e12)


def test_missing_heartbeat_after_nmt_start_names_node(rig):
    proto, resp = rig
    resp.no_heartbeat.add(8)
    with pytest.raises(DriveError, match=r"node 8 \(drive4\): no heartbeat in NMT operational"):
        proto.start(deadline=proto.clock() + 0.05)


def test_motor_not_on_after_mo1_is_an_error(rig):
    proto, resp = rig
    resp.never_on.add(1)
    resp.sr[1] = 0x03  # under-voltage
    with pytest.raises(DriveError, match=r"node 1 \(steer1\): motor not on after MO=1: .*under"):
        proto.start(deadline=1e12)


def test_recover_switches_motors_off_and_on_again(rig):
    proto, resp = rig
    proto.start(deadline=1e12)
    resp.reply(0x281, b"SR\x00\x00" + i32(0x03))
    assert proto.feedback().motor_state[0] is MotorState.FAULT
    resp.sr[1] = 0x00
    resp.sent.clear()
    proto.recover(deadline=1e12)
    assert resp.frames_to(1)[0] == b"MO\x00\x00" + i32(0)
    assert b"MO\x00\x00" + i32(1) in resp.frames_to(1)
    assert proto.feedback().motor_state == (MotorState.ENABLED,) * 8
    # all still operational: no SDO set-up again, one NMT start all (fresh heartbeats)
    assert [d for c, d in resp.sent if c == 0] == [b"\x01\x00"]
    assert not [c for c, _ in resp.sent if 0x600 < c < 0x680]


def test_recover_fails_naming_the_node_whose_failure_persists(rig):
    proto, resp = rig
    proto.start(deadline=1e12)
    resp.refuse[(3, b"MO\x00\x00" + i32(1))] = 58
    resp.sr[3], resp.mf[3] = 0x40, 1 << 3
    with pytest.raises(DriveError, match=r"node 3 \(steer2\): MO=1 refused.*peak current"):
        proto.recover(deadline=1e12)


def steer_counts(rate_wheel: float, sign: float) -> int:
    """JV of a steer motor (hand formula): sign * gear * rate * 4096 / (2 pi)."""
    return round(sign * 12.6667 * rate_wheel * 4096 / (2 * math.pi))


def test_homing_frames_counter_drive_and_p_controller_to_zero():
    cfg = make_config(homing=True, homing_timeout_s=10.0)
    resp = Harmonicas(NODES)
    proto = ElmoProtocol(cfg, resp)
    resp.proto = proto
    resp.hm_armed_queries.update({1: 3, 3: 5, 5: 1, 7: 2})
    proto.start(deadline=1e12)
    offsets = {1: 25412, 3: 26771, 5: 25459, 7: 26831}
    for node, offset in offsets.items():
        hm = [f for f in resp.frames_to(node) if f[:2] == b"HM" and len(f) == 8]
        assert hm == [
            cmd(b"HM", 0, 1),  # disarm
            cmd(b"HM", offset, 2),  # PX at the event
            cmd(b"HM", 9, 3),  # event: DIN1
            cmd(b"HM", 2, 4),  # after the event: nothing (the host stops the motor)
            cmd(b"HM", 0, 5),  # absolute
            cmd(b"HM", 1, 1),  # arm
        ]
    # while searching: steer1 (sign -1) at -1 rad/s, drive1 (sign +1) counter-driven by
    # the coupling factor -0.5 + 0.022/0.075 = -0.20667 (rolling 0): 0.20667 rad/s at the wheel
    jv1 = [struct.unpack("<i", f[4:])[0] for f in resp.frames_to(1) if f[:2] == b"JV"]
    jv2 = [struct.unpack("<i", f[4:])[0] for f in resp.frames_to(2) if f[:2] == b"JV"]
    assert jv1[1] == steer_counts(-1.0, -1.0) == 8257
    factor = -0.5 + 0.022 / 0.075
    assert jv2[1] == round(1.0 * 30.0 * (factor * -1.0) * 4096 / (2 * math.pi)) == 4042
    # the P-controller took each steer from its offset into the dead band around zero
    for node in offsets:
        assert abs(resp.pos[node]) < 0.03 * 12.6667 * 4096 / (2 * math.pi)
    assert proto.homed == [True] * 4
    # each steer's first P-step rate: -2.5 * angle, angle = offset / counts per wheel rad
    for node, sign in ((1, -1.0), (3, 1.0)):
        angle = offsets[node] / (sign * 12.6667 * 4096 / (2 * math.pi))
        jv = [struct.unpack("<i", f[4:])[0] for f in resp.frames_to(node) if f[:2] == b"JV"]
        assert steer_counts(-2.5 * angle, sign) in jv
    assert proto.feedback().motor_state == (MotorState.ENABLED,) * 8


def test_homing_timeout_names_the_node_that_saw_no_event():
    cfg = make_config(homing=True, homing_timeout_s=0.2)
    resp = Harmonicas(NODES)
    proto = ElmoProtocol(cfg, resp)
    resp.proto = proto
    resp.hm_armed_queries.update({1: 0, 3: 0, 5: 10**9, 7: 0})
    with pytest.raises(DriveError, match=r"node 5 \(steer3\): homing: no event on input HM\[3\]=9"):
        proto.start(deadline=1e12)
    # the motors were stopped on the way out
    for node in NODES:
        assert [f for f in resp.frames_to(node) if f[:2] == b"JV"][-1] == b"JV\x00\x00" + i32(0)


def test_malformed_interpreter_reply_is_dropped_and_counted(rig):
    proto, resp = rig
    proto.start(deadline=1e12)
    before = proto.feedback().status_count.copy()
    resp.reply(0x281, b"S")  # too short
    resp.reply(0x281, b"SR\x00\x80" + i32(1))  # float flag
    assert proto.malformed_frames == 2
    assert np.array_equal(proto.feedback().status_count, before)


def test_error_reply_is_counted_and_described(rig):
    proto, resp = rig
    proto.start(deadline=1e12)
    resp.reply(0x288, b"BG\x00\x40" + i32(58))
    assert proto.interpreter_errors == 1
    assert "BG: error: motor must be on (EC 58)" in proto.describe(7)


def test_homing_holds_the_steers_while_the_positions_are_stale():
    cfg = make_config(homing=True, homing_timeout_s=2.5)
    resp = Harmonicas(NODES)
    proto = ElmoProtocol(cfg, resp)
    resp.proto = proto
    resp.hm_armed_queries.update({1: 0, 3: 0, 5: 0, 7: 0})
    original = resp.__call__
    state = {"events": 0, "syncs": 0}

    def stale_after_the_event(cob: int, data: bytes) -> None:
        if cob == 0x080 and state["events"] >= 4:
            state["syncs"] += 1  # 3 settling cycles and one P step are answered, then none
            if state["syncs"] > 4:
                resp.sent.append((cob, bytes(data)))
                return
        original(cob, data)
        if data[:4] == b"HM\x01\x00" and len(data) == 4:
            state["events"] += 1

    proto.send = stale_after_the_event
    with pytest.raises(DriveError, match=r"homing: steer still at"):
        proto.start(deadline=1e12)
    jv = [struct.unpack("<i", f[4:])[0] for f in resp.frames_to(1) if f[:2] == b"JV"]
    # after the escape turn and the search (nonzero), 3 settling cycles at 0, then P steps
    settle = next(k for k in range(1, len(jv)) if jv[k] == 0 and jv[k - 1] != 0)
    p_steps = [v for v in jv[settle:] if v != 0]
    # two P steps: one on fresh positions, one whose answer never came; then the steer is held
    assert len(p_steps) == 2, jv
    assert jv[-3:] == [0, 0, 0], jv
