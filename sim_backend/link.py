"""The simulator's frame I/O: (COB-ID, data) in and out, without a python-can Message per frame.

`link_for(bus)` gives the link `SimUndercarriage` uses: for a `SimSocketBus` (one end of a
`hw.socket_bus.socket_pair()`, in the simulator's own process) it reads and writes the
socket's datagrams directly, draining every frame already queued after one wait; for any
other python-can bus it goes through `recv`/`send` as before. Either way a batch is a list
of (COB-ID, flags, data), flags: FLAG_REMOTE | FLAG_ERROR (remote and error frames carry
no drive traffic).

`SimSocketBus` speaks the wire format of `hw.socket_bus.SocketPairBus` (14-byte frames: id
u32 LE, flags u8 bit 0 extended / 1 remote / 2 error, dlc u8, 8 data bytes; a datagram holds
one frame or a batch of up to `hw.socket_bus.MAX_BATCH` back to back: the driver sends its
cycle's set points, SYNC and heartbeat as one, and the simulator its answers to a SYNC),
tested against it in tests/unit/test_sim_link.py; as a python-can bus it is interchangeable
with it.
"""

from __future__ import annotations

import collections
import contextlib
import select
import socket
import time
from typing import Any, Protocol

import can

from hw.socket_bus import FRAME as _FRAME
from hw.socket_bus import FRAME_ERROR as FLAG_ERROR
from hw.socket_bus import FRAME_EXTENDED as _EXTENDED
from hw.socket_bus import FRAME_REMOTE as FLAG_REMOTE
from hw.socket_bus import MAX_BATCH as _MAX_DATAGRAM_FRAMES
from hw.socket_bus import pack_message, socket_end

#: The largest datagram read: a longer one shows as malformed, not cut.
_RECV_SIZE = _FRAME.size * _MAX_DATAGRAM_FRAMES + 1
_MAX_BATCH = 256  # frames taken after one wait (the rest in the next batch)

Frame = tuple[int, int, bytes]


class FrameLink(Protocol):
    #: How long the receive thread waits for frames before it looks at its stop flag.
    idle_timeout_s: float

    def recv_frames(self, timeout: float) -> list[Frame]:
        """The frames queued now, after waiting up to `timeout` s for the first; [] if none."""
        ...

    def send_frame(self, can_id: int, data: bytes, error: bool = False) -> None:
        """Send one frame; can.CanError when it cannot be sent."""
        ...

    def send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        """Send frames in order (the answers to one SYNC); can.CanError when one cannot be
        sent (those before it went out)."""
        ...

    def interrupt(self) -> None:
        """Make a `recv_frames` waiting now return (empty) soon."""
        ...


class BusLink:
    """A link over any python-can bus (one can.Message per frame, as python-can works)."""

    idle_timeout_s = 0.05  # python-can's recv cannot be interrupted

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus

    def interrupt(self) -> None:
        return None

    def recv_frames(self, timeout: float) -> list[Frame]:
        msg = self.bus.recv(timeout=timeout)
        frames: list[Frame] = []
        while msg is not None:
            flags = (FLAG_REMOTE if msg.is_remote_frame else 0) | (
                FLAG_ERROR if msg.is_error_frame else 0
            )
            frames.append((msg.arbitration_id, flags, bytes(msg.data)))
            if len(frames) >= _MAX_BATCH:
                break
            msg = self.bus.recv(timeout=0.0)
        return frames

    def send_frame(self, can_id: int, data: bytes, error: bool = False) -> None:
        self.bus.send(
            can.Message(
                arbitration_id=can_id, data=data, is_extended_id=False, is_error_frame=error
            )
        )

    def send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        for can_id, data in frames:
            self.send_frame(can_id, data)


class SocketLink:
    """A link over a `SimSocketBus`'s socket: the datagrams themselves."""

    idle_timeout_s = 1.0  # `interrupt` wakes it at once

    def __init__(self, bus: SimSocketBus) -> None:
        self._bus = bus
        self._sock = bus.socket
        self._pack = _FRAME.pack
        self._unpack_from = _FRAME.unpack_from
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)

    def interrupt(self) -> None:
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")

    def close(self) -> None:
        self._wake_r.close()
        self._wake_w.close()

    def read(self, timeout: float | None) -> bytes | None:
        """One datagram: a queued one at once, else after waiting up to `timeout` s (None)."""
        sock = self._sock
        try:
            return sock.recv(_RECV_SIZE, socket.MSG_DONTWAIT)
        except BlockingIOError:
            pass
        except OSError as err:
            raise can.CanOperationError(f"SimSocketBus: receive failed: {err}") from err
        try:
            ready, _, _ = select.select([sock, self._wake_r], [], [], timeout)
        except (OSError, ValueError) as err:  # closed under us
            raise can.CanOperationError(f"SimSocketBus: receive failed: {err}") from err
        if self._wake_r in ready:
            with contextlib.suppress(OSError):
                self._wake_r.recv(64)
        if sock not in ready:
            return None
        try:
            return sock.recv(_RECV_SIZE)
        except OSError as err:
            raise can.CanOperationError(f"SimSocketBus: receive failed: {err}") from err

    def recv_frames(self, timeout: float) -> list[Frame]:
        raw = self.read(timeout)
        if raw is None:
            return []
        frames: list[Frame] = []
        while True:
            for cob, flags, data in self.decode_all(raw):
                frames.append((cob, flags & (FLAG_REMOTE | FLAG_ERROR), data))
            if len(frames) >= _MAX_BATCH:
                return frames
            try:
                raw = self._sock.recv(_RECV_SIZE, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return frames
            except OSError as err:
                raise can.CanOperationError(f"SimSocketBus: receive failed: {err}") from err

    def decode_all(self, raw: bytes) -> list[Frame]:
        """(COB-ID, wire flags, data) of each frame of one datagram, in order;
        can.CanOperationError if it is empty (the other end closed) or malformed."""
        size = _FRAME.size
        if not raw:
            raise can.CanOperationError("SimSocketBus: the other end closed")
        if len(raw) % size or len(raw) >= _RECV_SIZE:
            raise can.CanOperationError(
                f"SimSocketBus: malformed datagram of {len(raw)} bytes (want 1 to "
                f"{_MAX_DATAGRAM_FRAMES} times {size})"
            )
        unpack = self._unpack_from
        out: list[Frame] = []
        for k in range(0, len(raw), size):
            cob, flags, dlc, data = unpack(raw, k)
            out.append((cob, flags, b"" if flags & FLAG_REMOTE else data[: min(dlc, 8)]))
        return out

    def send_frame(self, can_id: int, data: bytes, error: bool = False) -> None:
        try:
            self._sock.send(self._pack(can_id, FLAG_ERROR if error else 0, len(data), data))
        except OSError as err:
            raise can.CanOperationError(f"SimSocketBus: send failed: {err}") from err

    def send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        # in one datagram (per MAX_BATCH frames): one system call and one wake-up of the
        # driver's receive thread for all the answers to a SYNC
        pack = self._pack
        packed = [pack(can_id, 0, len(data), data) for can_id, data in frames]
        try:
            for k in range(0, len(packed), _MAX_DATAGRAM_FRAMES):
                self._sock.send(b"".join(packed[k : k + _MAX_DATAGRAM_FRAMES]))
        except OSError as err:
            raise can.CanOperationError(f"SimSocketBus: send failed: {err}") from err


class SimSocketBus(can.BusABC):
    """One end of a `hw.socket_bus.socket_pair()` as a python-can bus, for the simulator's
    process (classic CAN frames only); `link_for` gives its fast `SocketLink`.

    fd: an inherited file descriptor of the end (or `sock`, the socket). The bus owns the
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
        sock = socket_end(sock, fd, "SimSocketBus")
        self.socket = sock
        self._closed = False
        self._backlog: collections.deque[Frame] = collections.deque()  # rest of a datagram
        self._link = SocketLink(self)
        self.link = self._link
        self.channel_info = f"socketpair fd {sock.fileno()}"
        super().__init__(channel=channel, **kwargs)

    def fileno(self) -> int:
        return self.socket.fileno()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        frame = pack_message(msg, "SimSocketBus")
        try:
            self.socket.send(frame)
        except OSError as err:
            raise can.CanOperationError(f"SimSocketBus: send failed: {err}") from err

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError("SimSocketBus: closed")
        if not self._backlog:
            raw = self._link.read(timeout)
            if raw is None:
                return None, False
            self._backlog.extend(self._link.decode_all(raw))
        cob, flags, data = self._backlog.popleft()
        msg = can.Message(
            timestamp=time.time(),
            arbitration_id=cob,
            is_extended_id=bool(flags & _EXTENDED),
            is_remote_frame=bool(flags & FLAG_REMOTE),
            is_error_frame=bool(flags & FLAG_ERROR),
            dlc=len(data),
            data=data,
            channel=self.channel_info,
        )
        return msg, False

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        super().shutdown()
        with contextlib.suppress(OSError):
            self.socket.shutdown(socket.SHUT_RDWR)
        self.socket.close()
        self._link.close()


def link_for(bus: can.BusABC) -> FrameLink:
    """The fast link of a `SimSocketBus`, else one over the bus's recv/send."""
    if isinstance(bus, SimSocketBus):
        return bus.link
    return BusLink(bus)
