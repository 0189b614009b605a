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
import math
from collections.abc import Callable
from dataclasses import dataclass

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
