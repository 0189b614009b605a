"""CiA 402 protocol on scripted frame exchanges: no bus, no threads.

The responder answers every frame the protocol sends synchronously with hand-written CANopen
bytes (SDO expedited replies, heartbeats), so the SDO client's wait returns at once.
"""

from __future__ import annotations

import tomllib

import can
import numpy as np
import pytest

from hw.cia402 import Cia402Protocol
from hw.config import DEFAULT_CONFIG_PATH, hw_config_from_dict
from hw.types import FaultCause, MotorState
from ppf_driver.errors import DriveError


def make_config(**drives: object):
    data = tomllib.loads(DEFAULT_CONFIG_PATH.read_text())
    data["bus"]["channel"] = "virtual:unused"
    data["drives"].update(drives)
    return hw_config_from_dict(data, "test.toml")


class Clock:
    def __init__(self) -> None:
        self.t = 100.0
        self.step = 0.0001  # time passes a little with every look at the clock

    def __call__(self) -> float:
        self.t += self.step
        return self.t


# statusword after a controlword, written out by hand from the CiA 402 state table
SW_AFTER = {0x06: 0x0231, 0x07: 0x0233, 0x0F: 0x0237, 0x00: 0x0240, 0x02: 0x0240}


class Responder:
    """Eight scripted CiA 402 drives; records every frame sent (cob, data)."""

    def __init__(self, nodes: list[int]):
        self.proto: Cia402Protocol | None = None
        self.sent: list[tuple[int, bytes]] = []
        self.statusword = dict.fromkeys(nodes, 0x0240)
        self.written: dict[int, list[tuple[int, int, bytes]]] = {n: [] for n in nodes}
        self.silent: set[int] = set()
        self.abort: dict[tuple[int, int, int], int] = {}
        self.device_type = 0x00020192
        self.identity = {1: 0x0000_009A, 2: 0x0001_2345, 3: 0x0002_0003}  # 0x1018 subs
        self.supported_modes = (1 << 2) | (1 << 8)  # 0x6502: pv and csv
        self.fault_persists: set[int] = set()

    def reply(self, cob: int, data: bytes) -> None:
        assert self.proto is not None
        self.proto.receive(can.Message(arbitration_id=cob, data=data, is_extended_id=False))

    def __call__(self, cob: int, data: bytes) -> None:
        self.sent.append((cob, data))
        if 0x600 < cob < 0x680:
            node = cob - 0x600
            if node in self.silent or node not in self.statusword:
                return
            index, sub = int.from_bytes(data[1:3], "little"), data[3]
            head = data[1:4]
            if (node, index, sub) in self.abort:
                self.reply(
                    0x580 + node,
                    b"\x80" + head + self.abort[node, index, sub].to_bytes(4, "little"),
                )
            elif data[0] & 0xE0 == 0x40:  # upload request
                if index == 0x1000:
                    self.reply(
                        0x580 + node, b"\x43" + head + self.device_type.to_bytes(4, "little")
                    )
                elif index == 0x1018 and sub in self.identity:
                    value = self.identity[sub].to_bytes(4, "little")
                    self.reply(0x580 + node, b"\x43" + head + value)
                elif index == 0x6502:
                    value = self.supported_modes.to_bytes(4, "little")
                    self.reply(0x580 + node, b"\x43" + head + value)
                elif index == 0x6041:
                    sw = self.statusword[node].to_bytes(2, "little")
                    self.reply(0x580 + node, b"\x4b" + head + sw + b"\0\0")
            elif data[0] & 0xE0 == 0x20:  # expedited download
                size = 4 - ((data[0] >> 2) & 3)
                value = data[4 : 4 + size]
                self.written[node].append((index, sub, value))
                if index == 0x6040:
                    cw = int.from_bytes(value, "little")
                    if self.statusword[node] == 0x0218:
                        if cw == 0x80 and node not in self.fault_persists:
                            self.statusword[node] = 0x0240
                    elif cw in SW_AFTER:
                        self.statusword[node] = SW_AFTER[cw]
                self.reply(0x580 + node, b"\x60" + head + b"\0\0\0\0")
        elif cob == 0x000:
            for node in self.statusword:
                if data[1] in (0, node) and node not in self.silent:
                    state = {0x01: 0x05, 0x80: 0x7F}.get(data[0])
                    if state is not None:
                        self.reply(0x700 + node, bytes([state]))


@pytest.fixture
def rig():
    cfg = make_config(sdo_timeout_s=0.005, state_timeout_s=0.02)
    nodes = [mc.node_id for mc in cfg.drives.motors]
    responder = Responder(nodes)
    proto = Cia402Protocol(cfg, responder, Clock())
    responder.proto = proto
    return proto, responder


def downloads(written: list[tuple[int, int, bytes]]) -> list[tuple[int, int, int]]:
    return [(i, s, int.from_bytes(v, "little")) for i, s, v in written]


def test_start_configures_each_drive_by_sdo_in_order(rig):
    proto, resp = rig
    proto.start(deadline=1e9)
    got = downloads(resp.written[3])
    expected_head = [
        (0x1017, 0, 100),  # producer heartbeat 100 ms
        (0x1016, 1, 0x007F00FA),  # consumer: host node 127, 250 ms
        (0x6007, 0, 3),  # quick stop on heartbeat loss
        (0x605A, 0, 2),
        (0x6060, 0, 3),  # profile velocity
        (0x607F, 0, 240000),
        (0x6083, 0, 1000000),
        (0x6084, 0, 1000000),
        (0x6085, 0, 2000000),
        (0x60FF, 0, 0),
        # RPDO1: disable, synchronous, clear, controlword + target velocity, count, enable
        (0x1400, 1, 0x80000203),
        (0x1400, 2, 1),
        (0x1600, 0, 0),
        (0x1600, 1, 0x60400010),
        (0x1600, 2, 0x60FF0020),
        (0x1600, 0, 2),
        (0x1400, 1, 0x203),
        # TPDO1: position actual + velocity actual
        (0x1800, 1, 0x80000183),
        (0x1800, 2, 1),
        (0x1A00, 0, 0),
        (0x1A00, 1, 0x60640020),
        (0x1A00, 2, 0x606C0020),
        (0x1A00, 0, 2),
        (0x1800, 1, 0x183),
        # TPDO2: statusword
        (0x1801, 1, 0x80000283),
        (0x1801, 2, 1),
        (0x1A01, 0, 0),
        (0x1A01, 1, 0x60410010),
        (0x1A01, 0, 1),
        (0x1801, 1, 0x283),
    ]
    assert got[: len(expected_head)] == expected_head
    # the CiA 402 state machine: shutdown, switch on, enable operation
    assert [v for i, s, v in got if i == 0x6040] == [0x06, 0x07, 0x0F]
    # NMT: pre-operational, then start, addressed to node 3
    nmt = [d for cob, d in resp.sent if cob == 0]
    assert b"\x80\x03" in nmt and b"\x01\x03" in nmt
    assert nmt.index(b"\x80\x03") < nmt.index(b"\x01\x03")


def test_start_fault_resets_a_drive_that_is_in_fault(rig):
    proto, resp = rig
    resp.statusword[6] = 0x0218
    proto.start(deadline=1e9)
    assert [v for i, s, v in downloads(resp.written[6]) if i == 0x6040] == [0, 0x80, 6, 7, 0x0F]


def test_start_names_the_node_when_an_sdo_write_is_aborted(rig):
    proto, resp = rig
    resp.abort[(5, 0x6060, 0)] = 0x06090030
    with pytest.raises(DriveError, match=r"node 5 \(steer3\).*0x6060.*aborted"):
        proto.start(deadline=1e9)


def test_start_names_the_node_that_does_not_answer(rig):
    proto, resp = rig
    resp.silent.add(4)  # waited for until the deadline (a drive may still be booting)
    with pytest.raises(DriveError, match=r"node 4 \(drive2\): not booted.*does not answer"):
        proto.start(deadline=proto.clock() + 0.02)


def test_start_rejects_a_device_that_is_not_cia402(rig):
    proto, resp = rig
    resp.device_type = 0x00000191  # CiA 401 I/O module
    with pytest.raises(DriveError, match=r"node 1 \(steer1\).*not a CiA 402"):
        proto.start(deadline=1e9)


def test_start_logs_each_drives_identity(rig, caplog):
    proto, _resp = rig
    with caplog.at_level("INFO", logger="hw.cia402"):
        proto.start(deadline=1e9)
    assert (
        "node 3 (steer2): vendor 0x0000009A, product 0x00012345, revision 0x00020003" in caplog.text
    )


def test_start_goes_on_without_an_identity_object_but_warns(rig, caplog):
    proto, resp = rig
    for sub in (1, 2, 3):
        resp.abort[(2, 0x1018, sub)] = 0x06020000  # object does not exist
    proto.start(deadline=1e9)
    assert "node 2 (drive1): no identity object 0x1018" in caplog.text


def test_start_refuses_a_drive_without_the_configured_mode(rig):
    proto, resp = rig
    resp.supported_modes = 1 << 8  # cyclic sync velocity only; the profile uses mode 3
    with pytest.raises(DriveError, match=r"node 1 \(steer1\).*does not support mode 3.*0x6502"):
        proto.start(deadline=1e9)
    # nothing enabled: no controlword was written to any drive
    assert all(index != 0x6040 for w in resp.written.values() for index, _s, _v in w)


def test_start_names_the_node_stuck_in_fault(rig):
    proto, resp = rig
    resp.statusword[8] = 0x0218
    resp.fault_persists.add(8)
    with pytest.raises(DriveError, match=r"node 8 \(drive4\): still fault .*fault reset"):
        proto.start(deadline=1e9)


def test_cyclic_frames_are_exact(rig):
    proto, resp = rig
    resp.sent.clear()
    vel = np.array([1000, -1000, 0, 1, 2, 3, 240000, -240000], dtype=np.int64)
    proto.write_setpoints(vel, enable=True)
    proto.sync()
    assert resp.sent[0] == (0x201, bytes.fromhex("0f00e8030000"))
    assert resp.sent[1] == (0x203, bytes.fromhex("0f0018fcffff"))
    assert resp.sent[6] == (0x206, bytes.fromhex("0f0080a90300"))  # drive3 = node 6, 240000
    assert [cob for cob, _ in resp.sent] == [
        0x201,
        0x203,
        0x205,
        0x207,
        0x202,
        0x204,
        0x206,
        0x208,
        0x080,
        0x77F,  # host heartbeat, node 127
    ]
    assert resp.sent[8][1] == b"" and resp.sent[9][1] == b"\x05"
    resp.sent.clear()
    proto.write_setpoints(vel, enable=False)
    assert all(d == bytes.fromhex("020000000000") for _, d in resp.sent)  # quick stop, zero
    assert len(resp.sent) == 8


def test_tpdos_decode_and_unwrap_int32(rig):
    proto, resp = rig
    resp.reply(0x182, bytes.fromhex("f0ffff7f10270000"))  # node 2 = drive1 (index 4)
    resp.reply(0x182, bytes.fromhex("10000080f0d8ffff"))  # wrapped by +32 counts
    resp.reply(0x282, bytes.fromhex("3702"))
    fb = proto.feedback()
    assert fb.position[4] == 0x7FFFFFF0 + 32
    assert fb.velocity[4] == -10000
    assert fb.position_count[4] == 2 and fb.status_count[4] == 1
    assert fb.motor_state[4] is MotorState.ENABLED
    assert fb.position_count.sum() == 2


def test_emcy_is_decoded_logged_and_a_fault(rig):
    proto, resp = rig
    resp.reply(0x083, bytes.fromhex("1023010000000000"))
    resp.reply(0x083, bytes.fromhex("0000000000000000"))  # error reset: logged, no fault
    log = proto.emcy_log()
    assert [(r.node, r.motor, r.code) for r in log] == [(3, "steer2", 0x2310), (3, "steer2", 0)]
    assert "Current" in log[0].description
    faults = proto.drain_faults()
    assert [(f.node, f.cause) for f in faults] == [(3, FaultCause.EMCY)]
    assert "0x2310" in faults[0].detail
    assert proto.drain_faults() == []


def test_boot_up_after_start_is_a_fault(rig):
    proto, resp = rig
    proto.start(deadline=1e9)
    resp.reply(0x707, b"\x00")
    faults = proto.drain_faults()
    assert [(f.node, f.cause) for f in faults] == [(7, FaultCause.NMT_STATE)]


def test_heartbeat_updates_time_and_nmt_state(rig):
    proto, resp = rig
    resp.reply(0x705, b"\x7f")
    fb = proto.feedback()
    assert np.isfinite(fb.heartbeat_time[2]) and not fb.comm_ok[2]
    resp.reply(0x705, b"\x05")
    assert proto.feedback().comm_ok[2]


def test_recover_reconfigures_a_restarted_drive_only(rig):
    proto, resp = rig
    proto.start(deadline=1e9)
    for w in resp.written.values():
        w.clear()
    resp.reply(0x702, b"\x7f")  # node 2 restarted: pre-operational
    resp.statusword[2] = 0x0240
    resp.statusword[4] = 0x0218  # node 4 faulted
    proto.recover(deadline=1e9)
    assert (0x1016, 1, (127 << 16) | 0xFA) in downloads(resp.written[2])
    assert downloads(resp.written[1]) == []  # untouched, already enabled
    assert [v for i, s, v in downloads(resp.written[4]) if i == 0x6040] == [0, 0x80, 6, 7, 0x0F]


def test_recover_keeps_the_host_heartbeat_going_but_start_does_not():
    cfg = make_config(sdo_timeout_s=0.05, state_timeout_s=5.0)
    resp = Responder([mc.node_id for mc in cfg.drives.motors])
    clock = Clock()
    clock.step = 0.01  # a slow recovery: 10 ms per look at the clock
    proto = Cia402Protocol(cfg, resp, clock)
    resp.proto = proto
    proto.start(deadline=1e9)
    assert 0x77F not in [cob for cob, _ in resp.sent]  # drives arm at the first cycle
    resp.sent.clear()
    resp.statusword[2] = 0x0218
    t0 = clock.t
    proto.recover(deadline=1e9)
    elapsed = clock.t - t0
    beats = [d for cob, d in resp.sent if cob == 0x77F]
    assert elapsed > 0.2  # longer than the 62.5 ms keep-alive period, several times
    assert all(d == b"\x05" for d in beats)
    assert len(beats) >= int(elapsed / 0.0625) - 1  # every 1/4 of the 250 ms consumer time
    resp.sent.clear()
    proto.write_setpoints(np.zeros(8, dtype=np.int64), enable=True)
    assert 0x77F not in [cob for cob, _ in resp.sent]  # only while recovering
