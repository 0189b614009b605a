"""hw.frame_io: the driver's raw CAN reader and sender, on real socket pairs and against
python-can's own SocketCAN codec; malformed frames on the fast path still counted and dropped."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame

from hw import cia402_codec as c
from hw.cia402 import Cia402Protocol
from hw.config import DEFAULT_CONFIG_PATH, load_hw_config
from hw.frame_io import (
    CAN_FRAME,
    ReceiveThread,
    decode_socketcan,
    encode_socketcan,
    raw_kind,
    raw_sender,
)
from hw.socket_bus import SocketPairBus, socket_pair


class Stats:
    rx_frames = 0
    rx_bits = 0


class Collector:
    """What the receive thread hands over, in order, as (cob, data, extended, remote, error)."""

    def __init__(self) -> None:
        self.got: list[tuple[int, bytes, bool, bool, bool]] = []
        self.failures: list[BaseException] = []
        self.bugs: list[BaseException] = []
        self.lock = threading.Lock()

    def on_frame(self, cob: int, data: bytes, timestamp: float) -> None:
        assert type(data) is bytes and timestamp > 0
        with self.lock:
            self.got.append((cob, data, False, False, False))

    def on_message(self, msg: can.Message) -> None:
        with self.lock:
            self.got.append(
                (
                    msg.arbitration_id,
                    bytes(msg.data),
                    msg.is_extended_id,
                    msg.is_remote_frame,
                    msg.is_error_frame,
                )
            )

    def thread(self, bus: can.BusABC, stats: Stats | None = None) -> ReceiveThread:
        return ReceiveThread(
            bus,
            on_frame=self.on_frame,
            on_message=self.on_message,
            on_failure=self.failures.append,
            on_bug=self.bugs.append,
            stats=stats or Stats(),
            poll_s=0.02,
        )

    def wait(self, n: int, timeout: float = 5.0) -> None:
        until = time.monotonic() + timeout
        while len(self.got) < n and time.monotonic() < until:
            time.sleep(0.005)
        assert len(self.got) >= n, self.got


FRAMES = [
    can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False),
    can.Message(arbitration_id=0x281, data=b"\x37\x02", is_extended_id=False),
    can.Message(arbitration_id=0x080, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x1ABCDE, data=b"\x01\x02\x03", is_extended_id=True),
    can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False),
    can.Message(arbitration_id=0x040, is_error_frame=True, data=b"\0\x10", is_extended_id=False),
    can.Message(arbitration_id=0x705, data=b"\x05", is_extended_id=False),
]


def _fields(msg: can.Message) -> tuple[int, bytes, bool, bool, bool]:
    return (
        msg.arbitration_id,
        bytes(msg.data),
        msg.is_extended_id,
        msg.is_remote_frame,
        msg.is_error_frame,
    )


@pytest.fixture
def pairs() -> Iterator[list[tuple[SocketPairBus, SocketPairBus]]]:
    made = []
    for _ in range(2):
        a, b = socket_pair()
        made.append((SocketPairBus(sock=a), SocketPairBus(sock=b)))
    yield made
    for a, b in made:
        a.shutdown()
        b.shutdown()


def test_raw_reader_gives_what_python_can_recv_gives(
    pairs: list[tuple[SocketPairBus, SocketPairBus]],
) -> None:
    (tx1, rx1), (tx2, rx2) = pairs
    for msg in FRAMES:
        tx1.send(msg)
        tx2.send(msg)
    by_recv = [rx1.recv(1.0) for _ in FRAMES]
    assert all(m is not None for m in by_recv)
    got = Collector()
    stats = Stats()
    thread = got.thread(rx2, stats).start()
    try:
        assert thread.kind == "socketpair"
        got.wait(len(FRAMES))
    finally:
        thread.stop()
    assert got.got == [_fields(m) for m in by_recv if m is not None]
    # counted as python-can delivered them: every frame but the error frame
    plain = [m for m in FRAMES if not m.is_error_frame]
    assert stats.rx_frames == len(plain)
    assert stats.rx_bits == sum(47 + 8 * min(m.dlc, 8) for m in plain)


def test_raw_sender_writes_what_bus_send_writes(
    pairs: list[tuple[SocketPairBus, SocketPairBus]],
) -> None:
    (tx, rx), _ = pairs
    send = raw_sender(tx)
    assert send is not None
    send(0x301, b"JV\0\0\x10\x27\0\0")
    send(0x080, b"")
    first, second = rx.recv(1.0), rx.recv(1.0)
    assert first is not None and second is not None
    assert _fields(first) == (0x301, b"JV\0\0\x10\x27\0\0", False, False, False)
    assert _fields(second) == (0x080, b"", False, False, False)


def test_socketcan_codec_matches_python_cans() -> None:
    for msg in FRAMES:
        raw = build_can_frame(msg)
        assert len(raw) == CAN_FRAME.size
        got = decode_socketcan(raw, 1.0)
        if isinstance(got, can.Message):
            assert _fields(got) == _fields(msg)
            assert got.dlc == msg.dlc
        else:
            assert (got[0], got[1], False, False, False) == _fields(msg)
    for cob, data in [(0x201, b"\x0f\0\x10\x27\0\0"), (0x080, b""), (0x7FF, bytes(8))]:
        assert encode_socketcan(cob, data) == build_can_frame(
            can.Message(arbitration_id=cob, data=data, is_extended_id=False)
        )
    with pytest.raises(can.CanOperationError, match="72 bytes"):
        decode_socketcan(bytes(72), 1.0)


def test_only_the_exact_bus_classes_are_read_raw(
    pairs: list[tuple[SocketPairBus, SocketPairBus]],
) -> None:
    class Spy(SocketPairBus):
        pass

    (a, _), _ = pairs
    assert raw_kind(a) == "socketpair"
    x, y = socket_pair()
    spy = Spy(sock=x)
    virtual = can.Bus(interface="virtual", channel="frame-io-kind")
    try:
        assert raw_kind(spy) is None and raw_sender(spy) is None
        assert raw_kind(virtual) is None and raw_sender(virtual) is None
    finally:
        spy.shutdown()
        y.close()
        virtual.shutdown()


def test_other_end_closed_is_a_failure_and_the_thread_goes_on(
    pairs: list[tuple[SocketPairBus, SocketPairBus]],
) -> None:
    (tx, rx), _ = pairs
    got = Collector()
    thread = got.thread(rx).start()
    try:
        tx.shutdown()
        until = time.monotonic() + 5.0
        while len(got.failures) < 2 and time.monotonic() < until:
            time.sleep(0.01)
        assert len(got.failures) >= 2  # reported again on every retry, not spinning
        assert "other end closed" in str(got.failures[0])
        assert thread.alive and got.bugs == []
    finally:
        thread.stop()
    assert not thread.alive


def test_a_handler_exception_is_handed_over_and_the_thread_goes_on(
    pairs: list[tuple[SocketPairBus, SocketPairBus]],
) -> None:
    (tx, rx), _ = pairs
    seen: list[int] = []
    bugs: list[BaseException] = []

    def on_frame(cob: int, data: bytes, timestamp: float) -> None:
        seen.append(cob)
        if cob == 0x181:
            raise RuntimeError("a bug in a handler")

    thread = ReceiveThread(
        rx,
        on_frame=on_frame,
        on_message=lambda msg: None,
        on_failure=lambda exc: None,
        on_bug=bugs.append,
        stats=Stats(),
        poll_s=0.02,
    ).start()
    try:
        for cob in (0x181, 0x182):
            tx.send(can.Message(arbitration_id=cob, data=bytes(8), is_extended_id=False))
        until = time.monotonic() + 5.0
        while len(seen) < 2 and time.monotonic() < until:
            time.sleep(0.005)
    finally:
        thread.stop()
    assert seen == [0x181, 0x182]
    assert [str(b) for b in bugs] == ["a bug in a handler"]


def _protocol() -> Cia402Protocol:
    cfg = load_hw_config(DEFAULT_CONFIG_PATH).with_bus("virtual:unused")
    return Cia402Protocol(cfg, lambda cob, data: None, clock=time.monotonic)


def test_the_fast_path_decodes_tpdos_like_the_checked_path() -> None:
    fast, checked = _protocol(), _protocol()
    frames = [
        (c.TPDO_BASE[0] + 1, c.TPDO1.pack(2**31 - 5, -300)),
        (c.TPDO_BASE[0] + 1, c.TPDO1.pack(-(2**31) + 5, 120)),  # int32 wrap: +10 counts
        (c.TPDO_BASE[1] + 1, c.TPDO2.pack(0x0237)),
        (c.TPDO_BASE[0] + 2, c.TPDO1.pack(7, 8)[:5]),  # too short: ignored
    ]
    for cob, data in frames:
        fast.receive_frame(cob, data, 1.0)
        checked.receive(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
    a, b = fast.feedback(), checked.feedback()
    assert a.position[0] == 2**31 + 5 and a.velocity[0] == 120
    for name in ("position", "velocity", "position_count", "status_count"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.motor_state == b.motor_state
    assert a.position_count.tolist() == [2, 0, 0, 0, 0, 0, 0, 0]


@pytest.mark.parametrize(
    ("cob", "data"),
    [
        (0x705, b"\x42"),  # heartbeat with no NMT state
        (0x705, b""),  # empty heartbeat
        (0x585, b"\x43\0\0"),  # short SDO response
        (0x000, b"\x01\x00"),  # NMT command of another master
    ],
)
def test_a_malformed_frame_on_the_fast_path_is_counted_and_dropped(cob: int, data: bytes) -> None:
    proto = _protocol()
    proto.receive_frame(cob, data, 1.0)
    assert proto.malformed_frames == 1
    fb = proto.feedback()
    assert fb.heartbeat_count.sum() == 0 and fb.status_count.sum() == 0


def test_a_malformed_frame_through_the_raw_reader_is_counted_and_dropped(
    pairs: list[tuple[SocketPairBus, SocketPairBus]],
) -> None:
    (tx, rx), _ = pairs
    proto = _protocol()
    thread = ReceiveThread(
        rx,
        on_frame=proto.receive_frame,
        on_message=proto.receive,
        on_failure=lambda exc: None,
        on_bug=lambda exc: None,
        stats=Stats(),
        poll_s=0.02,
    ).start()
    try:
        tx.send(can.Message(arbitration_id=0x703, data=b"\x42", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x703, data=b"\x05", is_extended_id=True))
        tx.send(can.Message(arbitration_id=0x703, data=b"\x05", is_extended_id=False))
        until = time.monotonic() + 5.0
        while proto.feedback().heartbeat_count.sum() < 1 and time.monotonic() < until:
            time.sleep(0.005)
    finally:
        thread.stop()
    assert proto.malformed_frames == 2  # the bad state, the 29-bit identifier
    assert proto.feedback().heartbeat_count.tolist() == [0, 1, 0, 0, 0, 0, 0, 0]


def test_the_socketcan_reader_on_a_socket_carrying_can_frames() -> None:
    """The SocketCAN read path on a real socket: a python-can SocketcanBus object (not opened:
    no SocketCAN here) whose socket is one end of a datagram pair carrying struct can_frame
    bytes as python-can builds them."""
    from can.interfaces.socketcan import SocketcanBus

    ours, theirs = socket_pair()
    bus = object.__new__(SocketcanBus)
    bus.socket = ours
    bus._can_protocol = can.CanProtocol.CAN_20
    bus._filters = None
    assert raw_kind(bus) == "socketcan"
    got = Collector()
    thread = got.thread(bus).start()
    try:
        for msg in FRAMES:
            theirs.send(build_can_frame(msg))
        got.wait(len(FRAMES))
        send = raw_sender(bus)
        assert send is not None
        send(0x201, b"\x0f\0\x10\x27\0\0")
        assert theirs.recv(64) == build_can_frame(
            can.Message(arbitration_id=0x201, data=b"\x0f\0\x10\x27\0\0", is_extended_id=False)
        )
    finally:
        thread.stop()
        ours.close()
        theirs.close()
    assert got.got == [_fields(m) for m in FRAMES]
