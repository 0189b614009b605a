"""The drive-protocol interface: what the undercarriage driver needs from any motor protocol.

A protocol speaks to the N = 2M motor controllers (steering motors, then drive motors, as in
`hw.config.DrivesConfig.motors`) through exactly one seam each way:

* out: the `send(cob_id, data)` callable given to the constructor (the only way to the bus);
* in: `receive(msg)` (every non-error frame from the bus goes here), or its fast form
  `receive_frame(cob_id, data, timestamp)` for a plain data frame with an 11-bit identifier
  (the driver's raw reader, `hw.frame_io`, has no can.Message to give; by default it builds
  one for `receive`).

So protocol tests run on scripted frame exchanges without threads or a bus. The
implementations are listed in the registry `hw.protocols.PROTOCOLS` (this module imports none
of them): `hw.cia402.Cia402Protocol` (CiA 402 over CANopen) and `hw.elmo.ElmoProtocol` (Elmo
Harmonica, binary interpreter on RPDO2/TPDO2: MO/UM/PM/AC/DC at start-up, JV + BG each cycle,
the SR register mapped onto `MotorState`, steering homing; docs/elmo.md).
"""

from __future__ import annotations

import abc
import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import can
import numpy as np
from numpy.typing import NDArray

from hw import protocols
from hw.config import HwConfig
from hw.types import EmcyRecord, Fault, FloatArray, MotorState

SendFn = Callable[[int, bytes], None]
ClockFn = Callable[[], float]
IntArray = NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class Feedback:
    """A consistent copy of everything received from the N motors (motor level, counts).

    position: (N,) counts, unwrapped past int32 overflow; velocity: (N,) counts/s;
    position_time: (N,) clock time of the last position/velocity frame (-inf before the first);
    position_count, status_count: (N,) frames received so far (feedback freshness);
    heartbeat_time: (N,) clock time of the last heartbeat (-inf before the first);
    motor_state: (N,) the drive's power state; comm_ok: (N,) the node reports itself
    operational (NMT). `DriveProtocol.describe(i)` words it for people.
    """

    position: IntArray
    velocity: IntArray
    position_time: FloatArray
    position_count: IntArray
    status_count: IntArray
    heartbeat_time: FloatArray
    heartbeat_count: IntArray
    motor_state: tuple[MotorState, ...]
    comm_ok: tuple[bool, ...]


class FeedbackLists(NamedTuple):
    """`Feedback` as plain Python lists (one consistent copy): what the driver's control
    cycle reads, without numpy's per-call cost (`DriveProtocol.feedback_lists`).

    ints: [position, velocity, position_count, status_count, heartbeat_count], each (N,)
    ints; times: [position_time, heartbeat_time], each (N,) floats; motor_state, comm_ok as in
    `Feedback`.
    """

    ints: list[list[int]]
    times: list[list[float]]
    motor_state: tuple[MotorState, ...]
    comm_ok: tuple[bool, ...]

    def feedback(self) -> Feedback:
        """The same copy as a `Feedback` (numpy arrays)."""
        ints = np.array(self.ints, dtype=np.int64)
        times = np.array(self.times, dtype=np.float64)
        return Feedback(
            position=ints[0],
            velocity=ints[1],
            position_time=times[0],
            position_count=ints[2],
            status_count=ints[3],
            heartbeat_time=times[1],
            heartbeat_count=ints[4],
            motor_state=self.motor_state,
            comm_ok=self.comm_ok,
        )


Frames = tuple[tuple[int, bytes], ...]


@dataclass(eq=False)
class CycleTemplate:
    """The frames a protocol sends each control cycle (what `write_setpoints` then `sync`
    send), as a template that the driver encodes once into its send buffers
    (`hw.frame_io.CycleSender`); each cycle it writes only the set points (and the polls)
    and sends the buffer.

    enabled: (cob_id, data) of every frame of a cycle in send order, every set point 0;
    disabled: the same for `write_setpoints(..., enable=False)` (quick stop), as many frames.
    setpoints: per motor, (frame index, byte offset in the frame's data) of its set point
    (counts/s, int32 little endian) in `enabled`.
    polls: indexes of the frames that change from cycle to cycle (a protocol's status
    queries); `next_polls()` gives them for the cycle being sent, one (cob_id, data) per index
    (the driver calls it once per cycle, with its lock held, as it calls `write_setpoints`).
    last_sent: clock time of the last cycle sent through the template (the driver sets it):
    the cycle's host heartbeat went out then.
    """

    enabled: Frames
    disabled: Frames
    setpoints: tuple[tuple[int, int], ...]
    polls: tuple[int, ...] = ()
    next_polls: Callable[[], list[tuple[int, bytes]]] | None = None
    last_sent: float = -math.inf

    def __post_init__(self) -> None:
        n = len(self.enabled)
        if len(self.disabled) != n:
            raise ValueError(f"CycleTemplate: {n} enabled but {len(self.disabled)} disabled frames")
        for k, off in self.setpoints:
            if not (0 <= k < n and 0 <= off <= len(self.enabled[k][1]) - 4):
                raise ValueError(f"CycleTemplate: set point at frame {k} byte {off}: not in it")
        if any(not 0 <= k < n for k in self.polls) or (self.next_polls is None) != (not self.polls):
            raise ValueError("CycleTemplate: polls need frames and next_polls, both or neither")


class DriveProtocol(abc.ABC):
    """One drive protocol spoken to all motors of the undercarriage over one CAN bus."""

    def __init__(self, config: HwConfig, send: SendFn, clock: ClockFn):
        self.config = config
        self.send = send
        self.clock = clock
        #: A block that needs the bus's answers promptly (an SDO transfer: the driver's
        #: receive thread then reads the bus, not only the control loop's drain of each
        #: cycle, `hw.frame_io.ReceiveThread.hold`); set by the driver, nothing by default.
        self.receive_hold: Callable[[], contextlib.AbstractContextManager[None]] = (
            contextlib.nullcontext
        )

    @abc.abstractmethod
    def receive(self, msg: can.Message) -> None:
        """The receive seam: one frame from the bus (never an error frame)."""

    def receive_frame(self, cob_id: int, data: bytes, timestamp: float) -> None:
        """The receive seam for a plain data frame (11-bit identifier, neither remote nor an
        error frame): the same as `receive` of that frame. A protocol may override it with a
        cheaper path for its cyclic frames (`hw.cia402.Cia402Protocol` does)."""
        self.receive(
            can.Message(timestamp=timestamp, arbitration_id=cob_id, data=data, is_extended_id=False)
        )

    def receive_frames(self, frames: list[tuple[int, bytes]], timestamp: float) -> None:
        """Several plain data frames, in order (a datagram's batch, e.g. the answers to a
        SYNC): `receive_frame` of each; every frame is handed on even if one raises (the
        first exception is raised after the last frame). A protocol may override it with a
        bulk path for its cyclic frames (`hw.cia402.Cia402Protocol` does)."""
        first: Exception | None = None
        for cob_id, data in frames:
            try:
                self.receive_frame(cob_id, data, timestamp)
            except Exception as exc:
                if first is None:
                    first = exc
        if first is not None:
            raise first

    @abc.abstractmethod
    def start(self, deadline: float) -> None:
        """Configure every motor and bring it to the enabled state by `deadline` (clock time).

        Raises DriveError naming the node and the cause, BusError when the bus fails.
        """

    @abc.abstractmethod
    def write_setpoints(self, velocity: IntArray, enable: bool) -> None:
        """Send the (N,) velocity set points (counts/s); enable=False: quick stop, all motors."""

    @abc.abstractmethod
    def sync(self) -> None:
        """End of a cycle's writes: the one SYNC (drives sample and answer) and host heartbeat."""

    @abc.abstractmethod
    def cycle_template(self) -> CycleTemplate | None:
        """The frames of `write_setpoints` + `sync` as a `CycleTemplate` (the same object on
        every call), or None: the driver then calls those two each cycle."""

    @abc.abstractmethod
    def feedback(self) -> Feedback:
        """A consistent copy of the latest feedback (thread-safe)."""

    def feedback_lists(self) -> FeedbackLists:
        """`feedback()` as plain lists (thread-safe): for the driver's control cycle. A
        protocol may override it with a cheaper copy (`hw.cia402.Cia402Protocol` does)."""
        fb = self.feedback()
        return FeedbackLists(
            ints=[
                fb.position.tolist(),
                fb.velocity.tolist(),
                fb.position_count.tolist(),
                fb.status_count.tolist(),
                fb.heartbeat_count.tolist(),
            ],
            times=[fb.position_time.tolist(), fb.heartbeat_time.tolist()],
            motor_state=fb.motor_state,
            comm_ok=fb.comm_ok,
        )

    @abc.abstractmethod
    def answer_counts(self) -> tuple[IntArray, IntArray]:
        """Copies of (position_count, status_count): cheap, for the freshness bookkeeping."""

    @abc.abstractmethod
    def describe(self, i: int) -> str:
        """Motor i's state in words (drive state, raw status, communication state)."""

    @abc.abstractmethod
    def drain_faults(self) -> list[Fault]:
        """Faults the receive path detected (EMCY, restarts) since the last call."""

    @abc.abstractmethod
    def emcy_log(self) -> list[EmcyRecord]:
        """Every EMCY received (bounded, oldest first)."""

    @abc.abstractmethod
    def recover(self, deadline: float) -> None:
        """Fault-reset and re-enable every motor (reconfiguring restarted ones) by `deadline`.

        Raises DriveError naming the node that does not recover, and why.
        """

    @abc.abstractmethod
    def shutdown(self, deadline: float) -> None:
        """Best effort: disable every motor and stop the drives' watchdogs; never raises."""


def make_protocol(config: HwConfig, send: SendFn, clock: ClockFn) -> DriveProtocol:
    """The protocol registered (`hw.protocols`) under `config.drives.protocol`."""
    cls = protocols.resolve(protocols.entry(config.drives.protocol).protocol)
    protocol = cls(config, send, clock)
    if not isinstance(protocol, DriveProtocol):
        raise TypeError(
            f"{cls!r} (drives.protocol = {config.drives.protocol!r}) is not a DriveProtocol"
        )
    return protocol
