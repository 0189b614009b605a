"""sim_backend.link: the simulator's frame I/O, against hw.socket_bus's end of the pair."""

from __future__ import annotations

import threading

import can
import pytest

from hw.socket_bus import SocketPairBus, socket_pair
from sim_backend.link import FLAG_ERROR, FLAG_REMOTE, BusLink, SimSocketBus, link_for


@pytest.fixture
def pair():
    host_sock, sim_sock = socket_pair()
    host, sim = SocketPairBus(sock=host_sock), SimSocketBus(sock=sim_sock)
    yield host, sim
    host.shutdown()
    sim.shutdown()


def test_a_batch_is_every_queued_frame_in_order(pair) -> None:
    host, sim = pair
    link = link_for(sim)
    sent = [(0x200 + k, bytes([k] * (k % 9))) for k in range(10)]
    for cob, data in sent:
        host.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
    host.send(can.Message(arbitration_id=0x601, is_remote_frame=True, is_extended_id=False))
    frames = link.recv_frames(1.0)
    assert frames[:10] == [(cob, 0, data) for cob, data in sent]
    assert frames[10] == (0x601, FLAG_REMOTE, b"")
    assert link.recv_frames(0.0) == []


def test_sent_frames_arrive_as_python_can_messages(pair) -> None:
    host, sim = pair
    link = link_for(sim)
    link.send_frame(0x181, b"\x01\x02\x03")
    link.send_frame(0x20000040, bytes(8), error=True)  # bus off, as the simulator says it
    first, second = host.recv(1.0), host.recv(1.0)
    assert first is not None and second is not None
    assert (first.arbitration_id, bytes(first.data), first.dlc) == (0x181, b"\x01\x02\x03", 3)
    assert not first.is_error_frame and not first.is_extended_id
    assert second.is_error_frame and second.arbitration_id == 0x20000040


def test_the_bus_itself_is_a_python_can_bus_both_ways(pair) -> None:
    host, sim = pair
    sim.send(can.Message(arbitration_id=0x1ABCDE, data=b"\xaa", is_extended_id=True))
    got = host.recv(1.0)
    assert got is not None and got.is_extended_id and got.arbitration_id == 0x1ABCDE
    host.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
    back = sim.recv(1.0)
    assert back is not None and back.arbitration_id == 0x80 and back.dlc == 0


def test_interrupt_ends_a_wait_and_the_other_end_closing_is_an_error(pair) -> None:
    host, sim = pair
    link = link_for(sim)
    result: list[object] = []
    waiter = threading.Thread(target=lambda: result.append(link.recv_frames(30.0)))
    waiter.start()
    link.interrupt()
    waiter.join(10.0)
    assert not waiter.is_alive() and result == [[]]
    host.shutdown()
    with pytest.raises(can.CanOperationError, match="closed"):
        link.recv_frames(1.0)


def test_any_other_bus_goes_through_python_can() -> None:
    a = can.Bus(interface="virtual", channel="test-sim-link")
    b = can.Bus(interface="virtual", channel="test-sim-link")
    try:
        link = link_for(b)
        assert isinstance(link, BusLink)
        a.send(can.Message(arbitration_id=0x700, data=b"\x05", is_extended_id=False))
        a.send(can.Message(arbitration_id=0x81, is_error_frame=True, is_extended_id=False))
        assert link.recv_frames(1.0) == [(0x700, 0, b"\x05"), (0x81, FLAG_ERROR, b"")]
        link.send_frame(0x581, b"\x60")
        got = a.recv(1.0)
        assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x581, b"\x60")
    finally:
        a.shutdown()
        b.shutdown()


def test_a_batch_sent_arrives_frame_by_frame_in_order(pair) -> None:
    host, sim = pair
    link = link_for(sim)
    frames = [(0x180 + k, bytes([k, 255 - k][: k % 3])) for k in range(40)]  # > one sendmmsg
    link.send_frames(frames)
    got = [host.recv(1.0) for _ in frames]
    assert [(m.arbitration_id, bytes(m.data)) for m in got if m is not None] == frames
    assert host.recv(0.0) is None
