"""hw.frame_io: the control loop's drain of a raw bus and the parked receive thread, from a
misbehaving peer's view (a real SocketPairBus, the peer is the test's end of the pair): a
flood between drains, a malformed datagram, frames while the reader changes hands, a loop that
stops draining. A frame is never lost nor handled twice; the counters stay right."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest

from hw import cia402_codec as c
from hw.cia402 import Cia402Protocol
from hw.config import DEFAULT_CONFIG_PATH, load_hw_config
from hw.frame_io import DRAIN_MAX, ReceiveThread, RxMode
from hw.socket_bus import FRAME, SocketPairBus, socket_pair


class Stats:
    def __init__(self) -> None:
        self.rx_frames = 0
        self.rx_bits = 0


class Rig:
    """The driver's side (a protocol behind a ReceiveThread) and the peer's end."""

    def __init__(self, takeover_s: float = 10.0, seen: list[int] | None = None) -> None:
        a, b = socket_pair()
        self.peer, self.bus = SocketPairBus(sock=a), SocketPairBus(sock=b)
        cfg = load_hw_config(DEFAULT_CONFIG_PATH).with_bus("virtual:unused")
        self.proto = Cia402Protocol(cfg, lambda cob, data: None, clock=time.monotonic)
        self.failures: list[BaseException] = []
        self.bugs: list[BaseException] = []
        self.stats = Stats()
        inner = self.proto.receive_frames

        def record(frames: list[tuple[int, bytes]], timestamp: float) -> None:
            """The TPDO1 positions in the order they are handed over."""
            if seen is not None:
                seen.extend(c.TPDO1.unpack(data)[0] for _, data in frames)
            inner(frames, timestamp)

        self.rx = ReceiveThread(
            self.bus,
            on_frame=self.proto.receive_frame,
            on_frames=record,
            on_message=self.proto.receive,
            on_failure=self.failures.append,
            on_bug=self.bugs.append,
            stats=self.stats,
            poll_s=0.02,
            takeover_s=takeover_s,
        ).start()

    def close(self) -> None:
        self.rx.stop()
        self.peer.shutdown()
        self.bus.shutdown()

    def send_tpdo1(self, motor: int, position: int, count: int = 1) -> None:
        """`count` TPDO1 frames of motor 0..7 in one datagram."""
        node = self.proto.motors[motor].node_id
        frame = FRAME.pack(c.TPDO_BASE[0] + node, 0, 8, c.TPDO1.pack(position, 0))
        self.peer.send_frames([frame] * count)

    def park(self) -> None:
        self.rx.request_park()
        until = time.monotonic() + 5.0
        while self.rx.mode is not RxMode.LOOP and time.monotonic() < until:
            time.sleep(0.002)
        assert self.rx.mode is RxMode.LOOP

    def counts(self) -> list[int]:
        return self.proto.feedback().position_count.tolist()

    def wait_counts(self, motor: int, n: int) -> None:
        until = time.monotonic() + 5.0
        while self.counts()[motor] < n and time.monotonic() < until:
            time.sleep(0.002)


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()


def test_a_parked_thread_reads_nothing_and_the_drain_reads_everything(rig: Rig) -> None:
    rig.park()
    for k in range(5):
        rig.send_tpdo1(0, k)
    time.sleep(0.1)
    assert rig.counts()[0] == 0  # nobody read: the thread is parked
    assert rig.rx.drain()
    assert rig.counts()[0] == 5 and rig.stats.rx_frames == 5
    assert rig.proto.feedback().position[0] == 4  # the last one, in order
    assert rig.rx.drain() and rig.counts()[0] == 5  # nothing twice
    assert rig.rx.takeovers == 0 and not rig.failures and not rig.bugs


def test_the_drain_reads_nothing_while_the_thread_reads(rig: Rig) -> None:
    rig.send_tpdo1(1, 7)
    rig.wait_counts(1, 1)
    assert rig.rx.mode is RxMode.THREAD
    assert not rig.rx.drain()
    assert rig.counts()[1] == 1


def test_a_flood_between_drains_is_read_in_bounded_drains_without_loss(rig: Rig) -> None:
    rig.park()
    n = 5 * DRAIN_MAX
    # the peer floods from its own thread (its socket blocks once the queue is full)
    flood = threading.Thread(target=lambda: [rig.send_tpdo1(2, k, 8) for k in range(n)])
    flood.start()
    drains = 0
    until = time.monotonic() + 20.0
    while (flood.is_alive() or rig.counts()[2] < 8 * n) and time.monotonic() < until:
        assert rig.rx.drain()
        drains += 1
        time.sleep(0.001)
    flood.join()
    assert rig.counts()[2] == 8 * n
    assert rig.stats.rx_frames == 8 * n
    assert rig.stats.rx_bits == 8 * n * c.frame_bits(8)
    assert rig.proto.feedback().position[2] == n - 1
    assert rig.rx.drains_cut >= 1  # at most DRAIN_MAX datagrams per drain
    assert not rig.failures


def test_a_malformed_datagram_is_a_failure_and_the_frames_around_it_are_read(rig: Rig) -> None:
    rig.park()
    rig.send_tpdo1(3, 1)
    rig.peer.socket.send(b"\x01" * (FRAME.size + 1))  # no whole number of frames
    rig.send_tpdo1(3, 2)
    assert rig.rx.drain()
    assert len(rig.failures) == 1 and isinstance(rig.failures[0], can.CanOperationError)
    assert "malformed" in str(rig.failures[0])
    assert rig.counts()[3] == 2 and rig.proto.feedback().position[3] == 2  # in order
    assert rig.stats.rx_frames == 2
    assert rig.rx.drain()
    assert rig.counts()[3] == 2 and len(rig.failures) == 1


def test_a_flood_of_malformed_datagrams_does_not_back_up(rig: Rig) -> None:
    rig.park()
    for _ in range(40):
        rig.peer.socket.send(b"\x02" * 5)
    rig.send_tpdo1(3, 9)
    assert rig.rx.drain()
    assert len(rig.failures) == 40 and rig.counts()[3] == 1


def test_frames_while_the_reader_changes_hands_are_read_once_in_order() -> None:
    n = 3000
    seen: list[int] = []
    rig = Rig(seen=seen)
    try:
        _change_hands_under_traffic(rig, n)
    finally:
        rig.close()
    assert seen == list(range(n))  # never two readers at once: in order, each once


def _change_hands_under_traffic(rig: Rig, n: int) -> None:
    def peer() -> None:
        for k in range(n):
            rig.send_tpdo1(4, k)
            if k % 50 == 0:
                time.sleep(0.001)

    sender = threading.Thread(target=peer)
    sender.start()
    k = 0
    while sender.is_alive():  # the loop side: park, drain, unpark, hold, over and over
        k += 1
        if k % 4 == 0:
            rig.rx.unpark()
        elif k % 4 == 1:
            rig.rx.request_park()
        elif k % 7 == 0:
            with rig.rx.hold():
                rig.rx.request_park()  # refused while held
                assert not rig.rx.drain()
        rig.rx.drain()
        time.sleep(0.0005)
    sender.join()
    rig.rx.unpark()
    rig.wait_counts(4, n)
    assert rig.counts()[4] == n and rig.stats.rx_frames == n
    assert rig.rx.mode_changes > 2
    assert not rig.failures and not rig.bugs


def test_a_hold_keeps_the_thread_reading(rig: Rig) -> None:
    with rig.rx.hold():
        rig.rx.request_park()
        rig.send_tpdo1(5, 1)
        rig.wait_counts(5, 1)
        assert rig.rx.mode is RxMode.THREAD and rig.counts()[5] == 1
    rig.park()  # and parks again after it


def test_a_loop_that_stops_draining_gets_the_thread_back() -> None:
    rig = Rig(takeover_s=0.05)
    try:
        rig.park()
        assert rig.rx.drain()
        time.sleep(0.2)  # the loop is late: the thread reads again
        assert rig.rx.mode is RxMode.THREAD and rig.rx.takeovers == 1
        node = rig.proto.motors[0].node_id
        rig.peer.send(can.Message(arbitration_id=0x700 + node, data=b"\x05", is_extended_id=False))
        until = time.monotonic() + 5.0
        while rig.proto.feedback().heartbeat_count[0] < 1 and time.monotonic() < until:
            time.sleep(0.002)
        assert rig.proto.feedback().heartbeat_count[0] == 1  # read without the loop
        rig.park()  # the loop is back
        assert rig.rx.drain()
    finally:
        rig.close()


def test_the_peer_closing_while_parked_is_a_failure_of_the_drain(rig: Rig) -> None:
    rig.park()
    rig.peer.shutdown()
    assert rig.rx.drain()
    assert len(rig.failures) == 1 and "closed" in str(rig.failures[0])


def test_a_python_can_bus_keeps_the_thread() -> None:
    bus = can.Bus(interface="virtual", channel="drain-test")
    rx = ReceiveThread(
        bus,
        on_frame=lambda cob, data, t: None,
        on_message=lambda msg: None,
        on_failure=lambda exc: None,
        on_bug=lambda exc: None,
        stats=Stats(),
        poll_s=0.02,
    ).start()
    try:
        assert not rx.drainable
        rx.request_park()
        time.sleep(0.1)
        assert rx.mode is RxMode.THREAD and not rx.drain()
    finally:
        rx.stop()
        bus.shutdown()


def _protocol() -> Cia402Protocol:
    cfg = load_hw_config(DEFAULT_CONFIG_PATH).with_bus("virtual:unused")
    return Cia402Protocol(cfg, lambda cob, data: None, clock=time.monotonic)


def test_the_bulk_path_decodes_like_the_frame_by_frame_path() -> None:
    bulk, single = _protocol(), _protocol()
    frames = [
        (c.TPDO_BASE[0] + 1, c.TPDO1.pack(2**31 - 5, -300)),
        (c.TPDO_BASE[1] + 1, c.TPDO2.pack(0x0237)),
        (0x701, b"\x05"),  # heartbeat, operational
        (c.TPDO_BASE[0] + 1, c.TPDO1.pack(-(2**31) + 5, 120)),  # int32 wrap: +10 counts
        (c.TPDO_BASE[0] + 2, c.TPDO1.pack(7, 8)[:5]),  # too short: ignored
        (c.TPDO_BASE[1] + 3, c.TPDO2.pack(0x0008)),  # fault
        (0x704, b"\x42"),  # heartbeat with no NMT state: counted as malformed
        (0x000, b"\x01\x00"),  # NMT command of another master: malformed
        (c.TPDO_BASE[1] + 8, b"\x37"),  # too short
    ]
    bulk.receive_frames(frames, 1.0)
    for cob, data in frames:
        single.receive_frame(cob, data, 1.0)
    a, b = bulk.feedback(), single.feedback()
    assert a.position[0] == 2**31 + 5 and a.velocity[0] == 120
    for name in ("position", "velocity", "position_count", "status_count", "heartbeat_count"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.motor_state == b.motor_state and a.comm_ok == b.comm_ok
    assert [bulk.describe(i) for i in range(8)] == [single.describe(i) for i in range(8)]
    assert bulk.malformed_frames == single.malformed_frames == 2
    assert bulk.feedback_lists().feedback().position.tolist() == a.position.tolist()


def test_the_socketcan_drain_reads_can_frames_in_order() -> None:
    """The SocketCAN drain on a real socket carrying struct can_frame bytes (as in
    test_frame_io: a SocketcanBus object, not opened, on one end of a datagram pair)."""
    from can.interfaces.socketcan import SocketcanBus
    from can.interfaces.socketcan.socketcan import build_can_frame

    ours, theirs = socket_pair()
    bus = object.__new__(SocketcanBus)
    bus.socket = ours
    bus._can_protocol = can.CanProtocol.CAN_20
    bus._filters = None
    got: list[tuple[int, bytes, bool]] = []  # (cob, data, as a Message)
    failures: list[BaseException] = []
    stats = Stats()
    rx = ReceiveThread(
        bus,
        on_frame=lambda cob, data, t: got.append((cob, data, False)),
        on_frames=lambda frames, t: got.extend((cob, data, False) for cob, data in frames),
        on_message=lambda msg: got.append((msg.arbitration_id, bytes(msg.data), True)),
        on_failure=failures.append,
        on_bug=lambda exc: None,
        stats=stats,
        poll_s=0.02,
    ).start()
    try:
        rx.request_park()
        theirs.send(build_can_frame(can.Message(arbitration_id=0x100, is_extended_id=False)))
        until = time.monotonic() + 5.0
        while rx.mode is not RxMode.LOOP and time.monotonic() < until:
            time.sleep(0.002)
        assert rx.mode is RxMode.LOOP and len(got) == 1  # the thread read that one
        frames = [
            can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
            can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True),
            can.Message(arbitration_id=0x281, data=b"\x37\x02", is_extended_id=False),
        ]
        for msg in frames:
            theirs.send(build_can_frame(msg))
        theirs.send(b"\0" * 15)  # no struct can_frame
        assert rx.drain()
    finally:
        rx.stop()
        ours.close()
        theirs.close()
    assert got[1:] == [
        (0x181, bytes(range(8)), False),
        (0x1ABCDE, b"\x01", True),
        (0x281, b"\x37\x02", False),
    ]
    assert len(failures) == 1 and "15 bytes" in str(failures[0])
    assert stats.rx_frames == 4
