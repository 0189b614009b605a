"""The driver's CAN frame I/O: its receive thread and its raw send, without python-can's
per-frame objects where the bus's socket can be read and written directly.

python-can's Notifier builds a `can.Message` per frame in its own thread and calls a listener
with it; at ~25 frames per cycle (8 TPDO1, the interpreter replies or TPDO2s, heartbeats)
that thread cost the service process more CPU than the whole budget of its CAN path. For the
two buses whose socket is at hand the driver reads and writes the frames itself:

* `hw.socket_bus.SocketPairBus` (the simulator in its own process): 14-byte datagrams;
* python-can's SocketCAN bus (`bus.socket`, classic CAN only): `struct can_frame`, 16 bytes,
  with the flags in the identifier (CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG).

`ReceiveThread` reads the socket with one blocking recv() per datagram (SO_RCVTIMEO bounds
the wait, so that the thread sees `stop()`): no select() and no exception per wake-up, and a
frame already queued costs one system call. A SocketPairBus datagram may carry a batch of
frames (`SocketPairBus.send_frames`). The plain data frames (11-bit identifier, no flag) of a
datagram go to `on_frames([(cob_id, data), ...], timestamp)` as one list (the protocol's bulk
decode, `DriveProtocol.receive_frames`), or one by one to `on_frame(cob_id, data, timestamp)`;
every other frame (error, remote, 29-bit: rare) is built into a `can.Message` for
`on_message`, the checked path, in order. Every other bus type (python-can's virtual bus in
the tests, vendor interfaces) is read with `bus.recv()` and goes to `on_message`.

The loop's drain (raw buses only). Waking the thread costs more than handling the frames it
wakes for (a thread that slept pays for cold caches), so in cyclic operation the control loop
reads the socket itself at the start of its cycle (`ReceiveThread.drain`: poll(0), then
non-blocking recv() until empty, at most DRAIN_MAX datagrams, through the same handlers) and
the thread is parked (`mode` LOOP: it waits on an event and reads nothing). Exactly one of
them reads at any time: the thread parks itself between two recv() when asked
(`request_park`); `unpark`, `hold` (nestable: start-up, SDO transfers, recovery, shutdown) and
the takeover below give it the socket back under the lock a drain holds while it reads. A
dead or stalled loop: the parked thread looks every TAKEOVER_S at the time of the last drain
and reads again when the loop is later than that (`takeovers`), so heartbeats, EMCY and SDO
answers are still handled (and stamped) within TAKEOVER_S, and a peer never blocks on a full
socket; the loop's next drain parks it again. A drain that finds the bus failed reports it to
`on_failure` as the thread would.

Failures keep their old meaning: a bus that fails (`can.CanError`, `OSError`, the other end
of a socket pair closed, a datagram of the wrong size) goes to `on_failure` (the driver
faults the chain) and the thread retries every 0.05 s; an exception of a frame's handler goes
to `on_bug` and the thread goes on; any other exception goes to `on_bug` and ends the thread
(`UndercarriageDriver.cycle` re-raises it).
"""

from __future__ import annotations

import contextlib
import enum
import functools
import logging
import select
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import TYPE_CHECKING, Protocol

import can
import numpy as np

from hw import cia402_codec
from hw.socket_bus import FRAME as PAIR_FRAME
from hw.socket_bus import FRAME_ERROR, FRAME_EXTENDED, FRAME_REMOTE, MAX_BATCH, SocketPairBus

if TYPE_CHECKING:
    from hw.protocol import CycleTemplate

logger = logging.getLogger(__name__)

FrameFn = Callable[[int, bytes, float], None]
FramesFn = Callable[[list[tuple[int, bytes]], float], None]
MessageFn = Callable[[can.Message], None]
ErrorFn = Callable[[BaseException], None]
SendFn = Callable[[int, bytes], None]


class RxCounters(Protocol):
    """Where the thread counts received frames (`hw.driver.TrafficStats`)."""

    rx_frames: int
    rx_bits: int


class TxCounters(Protocol):
    """Where `CycleSender` counts the frames it sent (`hw.driver.TrafficStats`)."""

    tx_frames: int
    tx_bits: int


#: struct can_frame (linux/can.h): can_id (u32, host order), len (u8), 2 bytes pad, len8_dlc
#: (u8; python-can writes the DLC there, the kernel reads it only in CC_LEN8_DLC mode), data[8].
CAN_FRAME = struct.Struct("=IB2xB8s")
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
_CAN_FLAGS = CAN_EFF_FLAG | CAN_RTR_FLAG | CAN_ERR_FLAG
#: Bits on the wire per data length (47 + 8 * dlc), for the traffic counters.
FRAME_BITS = tuple(cia402_codec.frame_bits(dlc) for dlc in range(9))
#: After a bus failure the thread tries again after this long (s): no spinning on a dead bus.
RETRY_S = 0.05
#: A parked thread reads the socket again when the loop has not drained it for this long (s).
TAKEOVER_S = 0.1
#: At most this many datagrams per `ReceiveThread.drain` (a flood waits for the next one).
DRAIN_MAX = 64


def _socketcan_bus_class() -> type | None:
    try:
        from can.interfaces.socketcan import SocketcanBus
    except ImportError:  # pragma: no cover - python-can always ships it (Linux only in use)
        return None
    return SocketcanBus


def raw_kind(bus: can.BusABC) -> str | None:
    """ "socketpair" or "socketcan" when the driver may read and write `bus`'s socket itself,
    else None (the python-can path). Only these exact classes (a subclass or a wrapper may
    change what send/recv do), SocketCAN only for classic CAN without software filters."""
    if type(bus) is SocketPairBus:
        return "socketpair"
    cls = _socketcan_bus_class()
    if cls is not None and type(bus) is cls:
        if bus.protocol is not can.CanProtocol.CAN_20 or bus.filters:
            return None
        return "socketcan"
    return None


def decode_socketcan(raw: bytes, timestamp: float) -> tuple[int, bytes] | can.Message:
    """One struct can_frame -> (cob_id, data) of a plain 11-bit data frame, or a can.Message
    (as python-can's SocketCAN bus builds it) for an error, remote or 29-bit frame;
    can.CanOperationError for a datagram that is no classic frame."""
    if len(raw) != CAN_FRAME.size:
        raise can.CanOperationError(
            f"SocketCAN: frame of {len(raw)} bytes (want {CAN_FRAME.size}, classic CAN)"
        )
    can_id, dlc, _, data = CAN_FRAME.unpack(raw)
    if not can_id & _CAN_FLAGS:
        return can_id, data[: min(dlc, 8)]
    remote = bool(can_id & CAN_RTR_FLAG)
    return can.Message(
        timestamp=timestamp,
        arbitration_id=can_id & CAN_EFF_MASK,
        is_extended_id=bool(can_id & CAN_EFF_FLAG),
        is_remote_frame=remote,
        is_error_frame=bool(can_id & CAN_ERR_FLAG),
        dlc=dlc,
        data=b"" if remote else data[: min(dlc, 8)],
    )


def decode_socketpair(raw: bytes, timestamp: float) -> tuple[int, bytes] | can.Message:
    """One SocketPairBus frame (14 bytes) -> as `decode_socketcan` (the same split, the same
    Message that `SocketPairBus.recv` gives); can.CanOperationError when the other end closed
    or the datagram has the wrong size."""
    if len(raw) != PAIR_FRAME.size:
        if not raw:
            raise can.CanOperationError("SocketPairBus: the other end closed")
        raise can.CanOperationError(
            f"SocketPairBus: malformed frame of {len(raw)} bytes (want {PAIR_FRAME.size})"
        )
    cob, flags, dlc, data = PAIR_FRAME.unpack(raw)
    if not flags:
        return cob, data[: min(dlc, 8)]
    remote = bool(flags & FRAME_REMOTE)
    return can.Message(
        timestamp=timestamp,
        arbitration_id=cob,
        is_extended_id=bool(flags & FRAME_EXTENDED),
        is_remote_frame=remote,
        is_error_frame=bool(flags & FRAME_ERROR),
        dlc=dlc,
        data=b"" if remote else data[: min(dlc, 8)],
    )


def encode_socketcan(cob_id: int, data: bytes) -> bytes:
    """A classic data frame with an 11-bit identifier as struct can_frame (as python-can's
    build_can_frame packs it)."""
    return CAN_FRAME.pack(cob_id, len(data), len(data), data)


def raw_sender(bus: can.BusABC) -> SendFn | None:
    """send(cob_id, data) of a classic 11-bit data frame straight onto `bus`'s socket (None:
    use bus.send). OSError when the socket fails; SocketCAN does not block on a full
    transmit queue (BlockingIOError), as python-can's send with no timeout."""
    kind = raw_kind(bus)
    if kind == "socketpair":
        assert isinstance(bus, SocketPairBus)
        pair_send, pair_pack = bus.socket.send, PAIR_FRAME.pack

        def send_pair(cob_id: int, data: bytes) -> None:
            pair_send(pair_pack(cob_id, 0, len(data), data))  # one datagram: atomic

        return send_pair
    if kind == "socketcan":
        sock: socket.socket = bus.socket  # type: ignore[attr-defined]
        can_send, dontwait = sock.send, socket.MSG_DONTWAIT

        def send_can(cob_id: int, data: bytes) -> None:
            can_send(encode_socketcan(cob_id, data), dontwait)

        return send_can
    return None


_I32 = struct.Struct("<i")
_F64 = np.dtype(np.float64)
_INT32_MAX = 2**31 - 1


class CycleSender:
    """The frames of every control cycle (a protocol's `CycleTemplate`) encoded once into two
    preallocated buffers in the bus's wire format, enabled and disabled (quick stop); each
    cycle `encode` writes the set points into the enabled one and `send` puts one of them
    onto the socket: one send() of the whole buffer on a SocketPairBus (one datagram per
    MAX_BATCH frames, as `SocketPairBus.send_frames`), one send() per frame on SocketCAN
    (memoryview slices of the buffer, MSG_DONTWAIT: as python-can's send with no timeout, a
    full transmit queue is an error). The bytes are those of the template's frames packed
    one by one (`encode_socketcan`, `hw.socket_bus.FRAME`); no objects are built per cycle.

    Build it with `cycle_sender` (None for a bus without a raw socket). `scaling`: per motor
    (scale, cpr, max_velocity), the set point in counts/s being round(wheel * scale * cpr)
    (round half to even), clipped to +-int(max_velocity): `hw.driver`'s set point arithmetic.
    `encode_arrays(steer, drive)` does `encode` from the loop's two (M,) float64 arrays:
    compiled (`hw.setpoint_kernel`, compiled=True) or in plain Python.
    """

    encode_arrays: Callable[[np.ndarray, np.ndarray], int]

    def __init__(
        self,
        template: CycleTemplate,
        kind: str,
        sock: socket.socket,
        scaling: Sequence[tuple[float, float, float]],
        stats: TxCounters,
        *,
        compiled: bool = False,
    ) -> None:
        if len(scaling) != len(template.setpoints):
            raise ValueError(
                f"CycleSender: {len(scaling)} motors scaled, {len(template.setpoints)} set points"
            )
        self.template = template
        self.kind = kind
        self.stats = stats
        self._pair = pair = kind == "socketpair"
        size = PAIR_FRAME.size if pair else CAN_FRAME.size
        data_at = PAIR_FRAME.size - 8 if pair else CAN_FRAME.size - 8
        #: pack_into(buf, at, cob_id, flags or dlc, dlc, data): one frame of the wire format
        self._pack_into = PAIR_FRAME.pack_into if pair else CAN_FRAME.pack_into
        self.frames = len(template.enabled)
        self._enabled = self._encode(template.enabled, size)
        self._disabled = self._encode(template.disabled, size)
        #: per motor: scale, cpr, max_velocity, the clipped value, where its int32 goes
        self._scaling = [
            (scale, cpr, vmax, int(vmax), k * size + data_at + offset)
            for (scale, cpr, vmax), (k, offset) in zip(scaling, template.setpoints, strict=True)
        ]
        self._pack_i32 = _I32.pack_into
        self._m = len(scaling) // 2
        self.compiled = compiled
        if compiled:
            from hw.setpoint_kernel import encode_setpoints

            table = np.array(self._scaling, dtype=np.float64)
            out = np.frombuffer(self._enabled, dtype=np.uint8)  # a view: writes go to the buffer
            self.encode_arrays = functools.partial(encode_setpoints, table, out)
        else:
            self.encode_arrays = self._encode_arrays
        self._poll_at = [k * size for k in template.polls]
        self._next_polls = template.next_polls
        self._bits = sum(
            FRAME_BITS[len(data)]
            for k, (_, data) in enumerate(template.enabled)
            if k not in template.polls
        )
        step = size * MAX_BATCH if pair else size
        #: what one send() takes, per enable: slices of the buffer (valid while it lives)
        self._parts = {
            enable: [memoryview(buf)[k : k + step] for k in range(0, len(buf), step)]
            for enable, buf in ((True, self._enabled), (False, self._disabled))
        }
        self._send = sock.send
        self._flags = 0 if pair else socket.MSG_DONTWAIT

    def _pack_frame(self, buf: bytearray, at: int, cob_id: int, data: bytes) -> None:
        """One frame at buf[at:]: SocketPairBus (cob_id, flags 0, dlc, data) or struct
        can_frame (can_id, len, len8_dlc = len, data), as `encode_socketcan`."""
        n = len(data)
        self._pack_into(buf, at, cob_id, 0 if self._pair else n, n, data)

    def _encode(self, frames: Sequence[tuple[int, bytes]], size: int) -> bytearray:
        buf = bytearray(size * len(frames))
        for k, (cob_id, data) in enumerate(frames):
            if not 0 <= cob_id <= 0x7FF or len(data) > 8:
                raise ValueError(f"CycleSender: 0x{cob_id:X} {data.hex()}: no 11-bit data frame")
            self._pack_frame(buf, k * size, cob_id, data)
        return buf

    def encode(self, wheel: Sequence[float]) -> int:
        """The (N,) set points (wheel level, rad/s) into the enabled buffer -> how many were
        clipped. ValueError or OverflowError for NaN, inf or a product that overflows (then
        the buffer holds some of the set points: `encode_counts` the checked ones), a
        ValueError or TypeError for a sequence of the wrong length or type."""
        buf, pack, clipped = self._enabled, self._pack_i32, 0
        for w, (scale, cpr, vmax, limit, at) in zip(wheel, self._scaling, strict=True):
            k = round(w * scale * cpr)
            if k > vmax or k < -vmax:
                clipped += 1
                k = limit if k > 0 else -limit
            pack(buf, at, k)
        return clipped

    def _encode_arrays(self, steer: np.ndarray, drive: np.ndarray) -> int:
        """`encode` of two (M,) float64 arrays -> how many were clipped; -1 (some written)
        for a value that is not finite or whose counts overflow a float; -2 (nothing
        written) for arrays of another shape or type: as the compiled twin
        (`hw.setpoint_kernel.encode_setpoints`; TypeError for another dtype, there)."""
        m = self._m
        if steer.shape != (m,) or drive.shape != (m,):
            return -2
        if steer.dtype != _F64 or drive.dtype != _F64:
            return -2
        try:
            return self.encode(steer.tolist() + drive.tolist())
        except (ValueError, OverflowError):
            return -1

    def encode_counts(self, counts: Sequence[int]) -> None:
        """(N,) set points already in counts/s and clipped into the enabled buffer."""
        for k, (_, _, _, _, at) in zip(counts, self._scaling, strict=True):
            self._pack_i32(self._enabled, at, k)

    def send(self, enable: bool, now: float) -> None:
        """The cycle's frames onto the socket (enable: the set points `encode` wrote, else the
        quick stop), the template's polls filled in first; `template.last_sent` = now.
        OSError when the socket fails (the frames sent until then are counted)."""
        buf = self._enabled if enable else self._disabled
        bits = self._bits
        if self._next_polls is not None:
            pack, pair = self._pack_into, self._pair
            for at, (cob_id, data) in zip(self._poll_at, self._next_polls(), strict=True):
                n = len(data)
                pack(buf, at, cob_id, 0 if pair else n, n, data)
                bits += FRAME_BITS[n]
        self.template.last_sent = now
        send, flags = self._send, self._flags
        if self._pair:
            for part in self._parts[enable]:
                send(part)
        else:
            sent = 0
            try:
                for part in self._parts[enable]:
                    send(part, flags)
                    sent += 1
            except OSError:
                self.stats.tx_frames += sent
                self.stats.tx_bits += sum(
                    FRAME_BITS[buf[k * CAN_FRAME.size + 4]] for k in range(sent)
                )
                raise
        self.stats.tx_frames += self.frames
        self.stats.tx_bits += bits


def cycle_sender(
    bus: can.BusABC,
    template: CycleTemplate | None,
    scaling: Sequence[tuple[float, float, float]],
    stats: TxCounters,
    *,
    compiled: bool | None = None,
) -> CycleSender | None:
    """A `CycleSender` on `bus`'s socket, or None (send each frame on its own): no template,
    a bus without a raw socket (`raw_kind`), or a max_velocity whose set points do not fit
    the int32 of the frames (the protocol's own packing then says so).

    compiled: encode with `hw.setpoint_kernel` (numba); None: where numba is loaded already
    (the compiled controller backend), so that the driver alone never loads numba. Without
    numba, or if it fails to compile, the plain-Python encoder (the same bytes)."""
    kind = raw_kind(bus)
    if template is None or kind is None:
        return None
    if any(not int(vmax) <= _INT32_MAX for _, _, vmax in scaling):
        return None
    sock: socket.socket = bus.socket  # type: ignore[attr-defined]
    if compiled is None:
        compiled = "numba" in sys.modules
    if compiled:
        try:
            return CycleSender(template, kind, sock, scaling, stats, compiled=True)
        except Exception as err:  # numba missing or broken: the plain encoder
            logger.warning("set point kernel unavailable (%r): plain-Python encoding", err)
    return CycleSender(template, kind, sock, scaling, stats)


def _set_receive_timeout(sock: socket.socket, seconds: float) -> None:
    """SO_RCVTIMEO (struct timeval; 0: wait for ever): a blocking recv() returns EAGAIN then."""
    whole = int(seconds)
    sock.setsockopt(
        socket.SOL_SOCKET,
        socket.SO_RCVTIMEO,
        struct.pack("@ll", whole, round((seconds - whole) * 1e6)),
    )


class RxMode(enum.Enum):
    """Who reads a raw bus's socket (`ReceiveThread.mode`)."""

    THREAD = "thread"  # the receive thread, blocking in recv()
    LOOP = "loop"  # the control loop, `ReceiveThread.drain()` each cycle; the thread is parked


class ReceiveThread:
    """The driver's receive thread on `bus` (see the module docstring). It counts every
    frame but the error frames in `stats` (rx_frames, rx_bits: 47 + 8 * dlc each).

    On a raw bus the control loop may read the socket itself instead (`drain`, the thread
    parked; the module docstring says when).
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        on_frame: FrameFn,
        on_message: MessageFn,
        on_failure: ErrorFn,
        on_bug: ErrorFn,
        stats: RxCounters,
        on_frames: FramesFn | None = None,
        name: str = "ppf-can-rx",
        poll_s: float = 0.1,
        clock: Callable[[], float] = time.monotonic,
        takeover_s: float = TAKEOVER_S,
    ) -> None:
        self.bus = bus
        self.kind = raw_kind(bus)
        self._on_frame = on_frame
        self._on_frames = on_frames
        self._on_message = on_message
        self._on_failure = on_failure
        self._on_bug = on_bug
        self._poll_s = poll_s
        self._running = False
        self.stats = stats
        self._clock = clock
        self.takeover_s = takeover_s
        #: Who reads the socket now. Only a drain (the loop) or the thread reads, never both:
        #: THREAD -> LOOP is the thread's own step, between two recv() (`_park`); LOOP ->
        #: THREAD happens under `_gate`, which a drain holds while it reads and handles.
        self.mode = RxMode.THREAD
        self._gate = threading.RLock()
        self._wake = threading.Event()  # set: the parked thread reads again (or stops)
        self._park_wanted = False
        self._holds = 0
        self._last_drain = -float("inf")
        #: Switches of `mode` so far (a reader can tell that nothing was read in between).
        self.mode_changes = 0
        #: Times the parked thread took the socket back from a late loop (`takeover_s`).
        self.takeovers = 0
        #: drain() calls that read the socket, and drains cut at DRAIN_MAX datagrams.
        self.drains = 0
        self.drains_cut = 0
        self._sock: socket.socket | None = None
        self._poller: select.poll | None = None  # drain(): is a datagram queued? (no EAGAIN)
        self._handle: Callable[[bytes, float, list[tuple[int, bytes]]], None] | None = None
        self._hand_over: Callable[[list[tuple[int, bytes]], float], None] = self._frame_by_frame
        self._size = 0
        self._bufsize = 0
        if self.kind == "socketpair":
            assert isinstance(bus, SocketPairBus)
            self._sock = bus.socket
            self._size, self._bufsize = PAIR_FRAME.size, PAIR_FRAME.size * MAX_BATCH + 1
            self._handle = self._datagram_handler(decode_socketpair)
        elif self.kind == "socketcan":
            self._sock = bus.socket  # type: ignore[attr-defined]
            self._size = self._bufsize = CAN_FRAME.size
            self._bufsize += 1  # too long shows, not cut
            self._handle = self._datagram_handler(decode_socketcan)
        if self._sock is not None:
            self._poller = select.poll()
            self._poller.register(self._sock, select.POLLIN)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self) -> ReceiveThread:
        self._running = True
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._running = False
        self._wake.set()  # a parked thread ends at once
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    # ------------------------------------------------------------------ park and drain
    @property
    def drainable(self) -> bool:
        """Whether the loop may read this bus itself (a raw bus: SocketPairBus, SocketCAN)."""
        return self._handle is not None

    def request_park(self) -> None:
        """Ask the thread to leave the socket to `drain` (it parks after the datagram it
        waits for, or after poll_s); nothing while a `hold` is on or on a python-can bus."""
        if self._handle is not None and not self._holds:
            self._park_wanted = True

    def unpark(self) -> None:
        """The thread reads the socket again from now (until the next `request_park`)."""
        with self._gate:  # a drain in progress ends first
            self._park_wanted = False
            if self.mode is RxMode.LOOP:
                self.mode = RxMode.THREAD
                self.mode_changes += 1
            self._wake.set()

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """The thread reads the socket for the block, whatever the loop asks (nestable): for
        traffic that needs prompt answers without the loop (SDO, start-up, recovery)."""
        with self._gate:
            self._holds += 1
        self.unpark()
        try:
            yield
        finally:
            with self._gate:
                self._holds -= 1

    def drain(self) -> bool:
        """Read and handle what the socket holds, now, on the caller's thread (the control
        loop): non-blocking recv() until it is empty, at most DRAIN_MAX datagrams (a flood
        waits for the next call). False, reading nothing, unless the thread is parked.

        A failing bus goes to on_failure as in the thread (a malformed datagram is
        dropped and the drain goes on; a closed peer or a failing socket ends it), a
        handler's exception to on_bug."""
        handle, sock, poll = self._handle, self._sock, self._poller
        if handle is None or sock is None or poll is None:
            return False
        plain: list[tuple[int, bytes]] = []  # every datagram's data frames: one hand-over
        with self._gate:
            if self.mode is not RxMode.LOOP:
                return False
            self._last_drain = self._clock()
            self.drains += 1
            recv, bufsize, dontwait = sock.recv, self._bufsize, socket.MSG_DONTWAIT
            try:
                # poll(0) before each recv: an empty socket costs no EAGAIN (an exception);
                # a closed peer shows as readable, and recv() then returns b""
                if not poll.poll(0):
                    return True
                now = time.time()
                try:
                    for _ in range(DRAIN_MAX):
                        try:
                            raw = recv(bufsize, dontwait)
                        except BlockingIOError:
                            break
                        try:
                            handle(raw, now, plain)
                        except can.CanError as exc:  # a malformed datagram, taken: go on
                            self._on_failure(exc)
                            if not raw:
                                break  # the other end closed: again next time
                        if not poll.poll(0):
                            break
                    else:
                        self.drains_cut += 1
                finally:
                    if plain:
                        self._hand_over(plain, now)
            except (can.CanError, OSError, ValueError) as exc:  # the bus failed, not our code
                self._on_failure(exc)
        return True

    def _park(self) -> None:
        """THREAD -> LOOP (the thread's own step, between two recv()), then wait: for
        `unpark`, `stop`, or a loop that has not drained for takeover_s (then the thread
        reads again, `takeovers` + 1, until the loop asks again)."""
        with self._gate:
            wanted, self._park_wanted = self._park_wanted, False
            if not wanted or self._holds or not self._running:
                return
            self.mode = RxMode.LOOP
            self.mode_changes += 1
            self._last_drain = self._clock()
            self._wake.clear()
        while self._running:
            left = self._last_drain + self.takeover_s - self._clock()
            if self._wake.wait(max(left, 0.001)):
                return  # unparked (mode THREAD) or stopped
            with self._gate:
                if self.mode is not RxMode.LOOP:
                    return
                late = self._clock() - self._last_drain
                if late > self.takeover_s:
                    self.mode = RxMode.THREAD
                    self.mode_changes += 1
                    self.takeovers += 1
                    logger.info("no drain for %.3f s: the receive thread reads again", late)
                    return

    # ------------------------------------------------------------------ the thread
    def _run(self) -> None:
        pump: Callable[[], None]
        sock = self._sock
        if sock is not None:
            pump = self._raw_pump(sock)
            _set_receive_timeout(sock, self._poll_s)
        else:
            pump = self._recv_pump
        try:
            self._loop(pump)
        finally:
            if sock is not None:  # python-can's own recv waits in select(): as before
                with contextlib.suppress(OSError):
                    _set_receive_timeout(sock, 0.0)

    def _loop(self, pump: Callable[[], None]) -> None:
        while self._running:
            try:
                pump()
            except (can.CanError, OSError, ValueError) as exc:  # the bus failed, not our code
                if not self._running:
                    break  # closed under us by stop(): no fault
                self._on_failure(exc)
                time.sleep(RETRY_S)
            except Exception as exc:
                self._on_bug(exc)
                return  # not handled: the thread ends, cycle() re-raises

    def _raw_pump(self, sock: socket.socket) -> Callable[[], None]:
        """Read datagrams until stopped: a blocking recv() per datagram (SO_RCVTIMEO, set by
        `_run`, bounds the wait to poll_s), no select() and no exception per wake-up; park
        when the loop asks (`request_park`)."""
        recv, bufsize, handle, hand_over = sock.recv, self._bufsize, self._handle, self._hand_over
        assert handle is not None

        def pump() -> None:
            while self._running:
                if self._park_wanted:
                    self._park()
                    continue
                try:
                    raw = recv(bufsize)
                except BlockingIOError:  # SO_RCVTIMEO: nothing for poll_s
                    continue
                plain: list[tuple[int, bytes]] = []
                now = time.time()
                handle(raw, now, plain)
                if plain:
                    hand_over(plain, now)

        return pump

    def _frame_by_frame(self, plain: list[tuple[int, bytes]], now: float) -> None:
        """Data frames to on_frame one by one (no on_frames given)."""
        for cob, data in plain:
            try:
                self._on_frame(cob, data, now)
            except Exception as exc:  # stored, re-raised by the next cycle()
                self._on_bug(exc)

    def _frames_at_once(self, plain: list[tuple[int, bytes]], now: float) -> None:
        """Data frames to on_frames in one call."""
        assert self._on_frames is not None
        try:
            self._on_frames(plain, now)
        except Exception as exc:  # stored, re-raised by the next cycle()
            self._on_bug(exc)

    def _datagram_handler(
        self, decode: Callable[[bytes, float], tuple[int, bytes] | can.Message]
    ) -> Callable[[bytes, float, list[tuple[int, bytes]]], None]:
        """handle(raw, timestamp, plain): one datagram's frames, counted: its plain data
        frames appended to `plain` (the caller hands them over: to on_frames as one list,
        or one by one to on_frame without it; a drain's datagrams in one hand-over), every
        other frame to on_message, after the data frames before it, in order. Raises
        can.CanOperationError for a closed or malformed datagram (`decode`), taking none of
        its frames."""
        if self._on_frames is not None:
            self._hand_over = self._frames_at_once
        on_message, on_bug = self._on_message, self._on_bug
        bits_of, stats = FRAME_BITS, self.stats
        size = self._size
        # a SocketPairBus datagram may hold a batch of frames (`SocketPairBus.send_frames`)
        pair = self.kind == "socketpair"
        iter_unpack = PAIR_FRAME.iter_unpack if pair else CAN_FRAME.iter_unpack

        def handle(raw: bytes, now: float, plain: list[tuple[int, bytes]]) -> None:
            n = len(raw)
            if not n or n % size or (not pair and n != size):
                decode(raw, now)  # raises: closed, or the wrong size
                raise can.CanOperationError(f"malformed datagram of {n} bytes")  # not reached
            bits = count = 0
            for fields in iter_unpack(raw):
                if pair:
                    cob, flags, dlc, data = fields
                else:
                    cob, dlc, _, data = fields
                    flags = cob & _CAN_FLAGS
                if not flags:  # a plain data frame: no Message
                    if dlc < 8:
                        data = data[:dlc]
                    bits += bits_of[len(data)]
                    count += 1
                    plain.append((cob, data))
                    continue
                if plain:  # in order: the data frames before this one first
                    self._hand_over(plain, now)
                    del plain[:]
                one = PAIR_FRAME.pack(*fields) if pair else raw  # (one frame: raw)
                got = decode(one, now)
                assert isinstance(got, can.Message)
                if not got.is_error_frame:
                    stats.rx_frames += 1
                    stats.rx_bits += bits_of[min(got.dlc, 8)]
                try:
                    on_message(got)
                except Exception as exc:
                    on_bug(exc)
            stats.rx_frames += count
            stats.rx_bits += bits

        return handle

    def _recv_pump(self) -> None:
        """python-can's recv: one frame (waiting up to poll_s), then whatever is queued."""
        msg = self.bus.recv(self._poll_s)
        while msg is not None:
            if not msg.is_error_frame:
                self.stats.rx_frames += 1
                self.stats.rx_bits += FRAME_BITS[min(msg.dlc, 8)]
            try:
                self._on_message(msg)
            except Exception as exc:
                self._on_bug(exc)
            if not self._running:
                return
            msg = self.bus.recv(0)
