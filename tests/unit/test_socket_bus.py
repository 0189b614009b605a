"""hw.socket_bus: a CAN bus across processes over a Unix socket pair (real sockets)."""

from __future__ import annotations

import socket

import can
import pytest

from hw.socket_bus import FRAME, SocketPairBus, corked, socket_pair


@pytest.fixture
def ends() -> tuple[SocketPairBus, SocketPairBus]:
    a, b = socket_pair()
    bus_a, bus_b = SocketPairBus(sock=a), SocketPairBus(sock=b)
    yield bus_a, bus_b
    bus_a.shutdown()
    bus_b.shutdown()


def test_frames_cross_in_order_both_ways(ends: tuple[SocketPairBus, SocketPairBus]) -> None:
    a, b = ends
    for i in range(200):
        a.send(
            can.Message(arbitration_id=0x200 + i % 8, data=bytes([i, i >> 8]), is_extended_id=False)
        )
    got = [b.recv(1.0) for _ in range(200)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got if m] == [
        (0x200 + i % 8, bytes([i, i >> 8])) for i in range(200)
    ]
    b.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
    back = a.recv(1.0)
    assert back is not None and back.arbitration_id == 0x80 and back.dlc == 0


def test_flags_and_lengths_survive(ends: tuple[SocketPairBus, SocketPairBus]) -> None:
    a, b = ends
    a.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x01" * 8, is_extended_id=True))
    a.send(can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1, is_extended_id=False))
    a.send(
        can.Message(arbitration_id=0x040, is_error_frame=True, data=b"\0\x10", is_extended_id=False)
    )
    ext, rtr, err = (b.recv(1.0) for _ in range(3))
    assert ext is not None and ext.is_extended_id and bytes(ext.data) == b"\x01" * 8
    assert rtr is not None and rtr.is_remote_frame and rtr.dlc == 1 and bytes(rtr.data) == b""
    assert err is not None and err.is_error_frame and bytes(err.data) == b"\0\x10"


def test_no_echo_of_own_frames(ends: tuple[SocketPairBus, SocketPairBus]) -> None:
    a, _ = ends
    a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
    assert a.recv(0.05) is None


def test_other_end_closed_is_a_bus_error(ends: tuple[SocketPairBus, SocketPairBus]) -> None:
    a, b = ends
    b.shutdown()
    with pytest.raises(can.CanOperationError, match="other end closed"):
        a.recv(1.0)
    with pytest.raises(can.CanOperationError, match="send failed"):
        a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))


def test_malformed_datagram_is_refused() -> None:
    a, b = socket_pair()
    bus = SocketPairBus(sock=b)
    try:
        a.send(b"\x01\x02\x03")
        with pytest.raises(can.CanOperationError, match="malformed frame of 3 bytes"):
            bus.recv(1.0)
        # the next, well-formed frame still arrives
        SocketPairBus(sock=a).send(
            can.Message(arbitration_id=0x181, data=b"\x05", is_extended_id=False)
        )
        msg = bus.recv(1.0)
        assert msg is not None and msg.arbitration_id == 0x181
    finally:
        bus.shutdown()
        a.close()


def test_can_fd_and_wrong_sockets_are_refused(ends: tuple[SocketPairBus, SocketPairBus]) -> None:
    a, _ = ends
    with pytest.raises(can.CanOperationError, match="classic CAN only"):
        a.send(can.Message(arbitration_id=0x80, data=bytes(12), is_fd=True))
    s1, s2 = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    with pytest.raises(ValueError, match="SOCK_SEQPACKET"):
        SocketPairBus(sock=s1)
    with pytest.raises(ValueError, match="exactly one of sock or fd"):
        SocketPairBus()
    s1.close()
    s2.close()


def test_works_under_a_notifier(ends: tuple[SocketPairBus, SocketPairBus]) -> None:
    a, b = ends
    reader = can.BufferedReader()
    notifier = can.Notifier(b, [reader], timeout=0.05)
    try:
        for i in range(10):
            a.send(can.Message(arbitration_id=0x180 + i, data=b"", is_extended_id=False))
        ids = []
        for _ in range(10):
            msg = reader.get_message(1.0)
            assert msg is not None
            ids.append(msg.arbitration_id)
        assert ids == [0x180 + i for i in range(10)]
    finally:
        notifier.stop()


def test_a_corked_block_sends_one_datagram_read_frame_by_frame() -> None:
    a, b = socket_pair()
    bus = SocketPairBus(sock=a)
    try:
        with corked(bus):
            for i in range(3):
                bus.send(
                    can.Message(arbitration_id=0x181 + i, data=bytes([i]), is_extended_id=False)
                )
            b.setblocking(False)
            with pytest.raises(BlockingIOError):  # held until the block ends
                b.recv(1024)
        datagram = b.recv(1024)
        assert len(datagram) == 3 * FRAME.size
        b.setblocking(True)
        other = SocketPairBus(sock=b)
        with corked(bus):
            for i in range(3):
                bus.send(
                    can.Message(arbitration_id=0x181 + i, data=bytes([i]), is_extended_id=False)
                )
        got = [other.recv(1.0) for _ in range(3)]
        assert [(m.arbitration_id, bytes(m.data)) for m in got if m] == [
            (0x181, b"\0"),
            (0x182, b"\1"),
            (0x183, b"\2"),
        ]
        other.shutdown()
    finally:
        bus.shutdown()


def test_corked_changes_nothing_on_another_bus() -> None:
    bus = can.Bus(interface="virtual", channel="corked-other")
    reader = can.Bus(interface="virtual", channel="corked-other")
    try:
        with corked(bus):
            bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
            assert reader.recv(1.0) is not None  # sent at once
    finally:
        bus.shutdown()
        reader.shutdown()
