"""A two-ended CAN bus across processes: python-can `BusABC` over a Unix socket pair.

python-can's `virtual` bus joins buses of one process only; its cross-process choices are
`udp_multicast` (a multicast group on a real network interface: other machines on the LAN
would see it, and other runs on this machine would share the group) and `socketcand` (a
daemon in front of a real SocketCAN interface). Neither fits "the simulated drives in their
own process, on this machine only". `SocketPairBus` is the missing piece: the two ends of an
AF_UNIX SOCK_SEQPACKET socket pair (no address, no network, no file system name; reliable,
ordered, one datagram per frame), one end in each process. What one end sends the other
receives, in order, like two nodes on a CAN bus; an end does not receive its own frames
(as SocketCAN without receive_own_messages).

Wire format of one frame (14 bytes): arbitration id (u32 LE), flags (u8: bit 0 extended id,
bit 1 remote frame, bit 2 error frame), dlc (u8), data (8 bytes, zero padded). A datagram
holds one frame, or up to MAX_BATCH frames back to back (`send_frames`: the driver's cycle,
set points + SYNC + heartbeat, in one system call; received one by one, in order, as if sent
one by one). The receive timestamp is time.time() on arrival, as the virtual bus stamps frames.

When the other end closes (its process ended), `recv` raises `can.CanOperationError`, so a
Notifier's listener sees a dead bus (the driver then faults the chain: dead drives stop the
motors) and a simulator process sees its host gone.
"""

from __future__ import annotations

import collections
import contextlib
import select
import socket
import struct
import threading
import time
from collections.abc import Iterator
from typing import Any

import can

#: One frame on the wire (one datagram) and its flag bits (public: `hw.frame_io` reads and
#: writes the socket directly, without building can.Message objects).
FRAME = struct.Struct("<IBB8s")
FRAME_EXTENDED, FRAME_REMOTE, FRAME_ERROR = 0x01, 0x02, 0x04
_FRAME = FRAME
#: At most this many frames in one datagram (`send_frames` splits longer batches).
MAX_BATCH = 64
_RECV_SIZE = FRAME.size * MAX_BATCH + 1  # a longer datagram shows as malformed, not cut
_EXTENDED, _REMOTE, _ERROR = FRAME_EXTENDED, FRAME_REMOTE, FRAME_ERROR


def socket_pair() -> tuple[socket.socket, socket.socket]:
    """A connected AF_UNIX SOCK_SEQPACKET pair: one end for each process."""
    return socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)


def socket_end(sock: socket.socket | None, fd: int | None, owner: str) -> socket.socket:
    """The end a bus over a `socket_pair()` is given: `sock`, or a socket on the inherited
    file descriptor `fd` (exactly one of them); ValueError naming `owner` otherwise, or if it
    is not an AF_UNIX SOCK_SEQPACKET socket."""
    if (sock is None) == (fd is None):
        raise ValueError(f"{owner}: give exactly one of sock or fd")
    if sock is None:
        assert fd is not None
        sock = socket.socket(fileno=fd)
    if sock.family != socket.AF_UNIX or sock.type != socket.SOCK_SEQPACKET:
        raise ValueError(
            f"{owner}: needs an AF_UNIX SOCK_SEQPACKET socket, got {sock.family!r}, {sock.type!r}"
        )
    return sock


def pack_message(msg: can.Message, owner: str) -> bytes:
    """One python-can frame in the wire format (`FRAME`); can.CanOperationError naming
    `owner` for a CAN FD or over-long frame."""
    if msg.is_fd or msg.dlc > 8:
        raise can.CanOperationError(f"{owner}: classic CAN only, got {msg!r}")
    flags = (
        (_EXTENDED if msg.is_extended_id else 0)
        | (_REMOTE if msg.is_remote_frame else 0)
        | (_ERROR if msg.is_error_frame else 0)
    )
    return _FRAME.pack(msg.arbitration_id, flags, msg.dlc, bytes(msg.data))  # padded to 8


def corked(bus: can.BusABC) -> contextlib.AbstractContextManager[None]:
    """`SocketPairBus.corked()` of `bus`, or a block that changes nothing on any other bus."""
    if isinstance(bus, SocketPairBus):
        return bus.corked()
    return contextlib.nullcontext()


class SocketPairBus(can.BusABC):
    """One end of a `socket_pair()` as a python-can bus (classic CAN frames only).

    sock: this process's end (or `fd`, an inherited file descriptor of one). The bus owns the
    socket and closes it on `shutdown()`.
    """

    def __init__(
        self,
        channel: Any = "socketpair",
        *,
        sock: socket.socket | None = None,
        fd: int | None = None,
        **kwargs: Any,
    ) -> None:
        sock = socket_end(sock, fd, "SocketPairBus")
        self._sock = sock
        self._send_lock = threading.Lock()
        self._closed = False
        self._backlog: collections.deque[bytes] = collections.deque()  # rest of a batch
        self._cork = threading.local()  # .frames: this thread's frames held by `corked()`
        self.channel_info = f"socketpair fd {sock.fileno()}"
        super().__init__(channel=channel, **kwargs)

    def fileno(self) -> int:
        return self._sock.fileno()

    @property
    def socket(self) -> socket.socket:
        """This end's socket (for `hw.frame_io`'s raw reader and sender; the bus owns it)."""
        return self._sock

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        frame = pack_message(msg, "SocketPairBus")
        held = getattr(self._cork, "frames", None)
        if held is not None:
            held.append(frame)
            return
        try:
            with self._send_lock:
                self._sock.send(frame)
        except OSError as err:
            raise can.CanOperationError(f"SocketPairBus: send failed: {err}") from err

    @contextlib.contextmanager
    def corked(self) -> Iterator[None]:
        """The frames this thread sends inside the block go out at its end, in one datagram
        (per MAX_BATCH frames), in order: e.g. a simulator's answers to one SYNC, so that the
        other end reads them with one system call. Other threads' frames are not held."""
        if getattr(self._cork, "frames", None) is not None:  # nested: the outer block sends
            yield
            return
        held: list[bytes] = []
        self._cork.frames = held
        try:
            yield
        finally:
            self._cork.frames = None
            if held:
                try:
                    self.send_frames(held)
                except OSError as err:
                    raise can.CanOperationError(f"SocketPairBus: send failed: {err}") from err

    def send_frames(self, frames: list[bytes]) -> None:
        """Already packed frames (`FRAME`, 14 bytes each) in as few datagrams as MAX_BATCH
        allows; OSError when the socket fails."""
        for k in range(0, len(frames), MAX_BATCH):
            self._sock.send(b"".join(frames[k : k + MAX_BATCH]))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError("SocketPairBus: closed")
        if self._backlog:
            return self._message(self._backlog.popleft()), False
        try:
            # A frame already queued is taken without a select() (the drives' answers to one
            # SYNC arrive as a burst); select() only to wait for the next one.
            frame = self._sock.recv(_RECV_SIZE, socket.MSG_DONTWAIT)
        except BlockingIOError:
            try:
                ready, _, _ = select.select([self._sock], [], [], timeout)
            except (OSError, ValueError) as err:  # closed under us
                raise can.CanOperationError(f"SocketPairBus: receive failed: {err}") from err
            if not ready:
                return None, False
            try:
                frame = self._sock.recv(_RECV_SIZE)
            except OSError as err:
                raise can.CanOperationError(f"SocketPairBus: receive failed: {err}") from err
        except OSError as err:
            raise can.CanOperationError(f"SocketPairBus: receive failed: {err}") from err
        if not frame:
            raise can.CanOperationError("SocketPairBus: the other end closed")
        size = _FRAME.size
        if len(frame) % size or len(frame) >= _RECV_SIZE:
            raise can.CanOperationError(
                f"SocketPairBus: malformed frame of {len(frame)} bytes (want {size}, or up to "
                f"{MAX_BATCH} times {size})"
            )
        if len(frame) > size:
            self._backlog.extend(frame[k : k + size] for k in range(size, len(frame), size))
            frame = frame[:size]
        return self._message(frame), False

    def _message(self, frame: bytes) -> can.Message:
        cob, flags, dlc, data = _FRAME.unpack(frame)
        return can.Message(
            timestamp=time.time(),
            arbitration_id=cob,
            is_extended_id=bool(flags & _EXTENDED),
            is_remote_frame=bool(flags & _REMOTE),
            is_error_frame=bool(flags & _ERROR),
            dlc=dlc,
            data=b"" if flags & _REMOTE else data[: min(dlc, 8)],
            channel=self.channel_info,
        )

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)
        self._sock.close()
