"""The typed values `hw` hands to the service: states, faults, EMCY records, measurements."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class DriveChainState(enum.Enum):
    """State of the whole undercarriage drive chain (all motors together).

    STOPPED: not started, or shut down. STARTING: `start()` is bringing the drives up.
    OPERATIONAL: every drive in operation enabled, set points are applied.
    HALTED: `stop_all()` was commanded; every motor is held in quick stop.
    FAULT: a fault was detected; every motor is held in quick stop until `reset_faults()`.
    """

    STOPPED = "stopped"
    STARTING = "starting"
    OPERATIONAL = "operational"
    HALTED = "halted"
    FAULT = "fault"


class FaultCause(enum.Enum):
    """Why the drive chain went to FAULT."""

    HEARTBEAT_LOST = "heartbeat lost"
    PDO_TIMEOUT = "PDO timeout"
    EMCY = "emergency message"
    DRIVE_FAULT = "drive in fault"
    DRIVE_STATE = "drive left operation enabled"
    NMT_STATE = "drive left NMT operational"
    BUS_OFF = "bus off"
    BUS_ERROR = "bus error"
    INTERNAL = "internal error"


class BusHealth(enum.Enum):
    """CAN controller state as far as the host can see it (error frames, bus.state, sends)."""

    ACTIVE = "error active"
    WARNING = "error warning"
    PASSIVE = "error passive"
    BUS_OFF = "bus off"


class MotorState(enum.Enum):
    """Protocol-independent state of one motor controller."""

    UNKNOWN = "unknown"
    DISABLED = "disabled"
    ENABLED = "enabled"
    QUICK_STOP = "quick stop"
    FAULT = "fault"


@dataclass(frozen=True)
class Fault:
    """One detected fault. node/motor are None for bus-wide faults; time on the driver clock."""

    node: int | None
    motor: str | None
    cause: FaultCause
    detail: str
    time: float

    def __str__(self) -> str:
        who = "bus" if self.node is None else f"node {self.node} ({self.motor})"
        return f"{who}: {self.cause.value}: {self.detail}"


@dataclass(frozen=True)
class EmcyRecord:
    """One EMCY frame: error code, error register, vendor bytes, a description."""

    node: int
    motor: str
    code: int
    register: int
    data: bytes
    description: str
    time: float

    def __str__(self) -> str:
        return (
            f"node {self.node} ({self.motor}): EMCY 0x{self.code:04X} {self.description} "
            f"(register 0x{self.register:02X}, data {self.data.hex()})"
        )


@dataclass(frozen=True)
class MotorStatus:
    """What the host knows about one motor controller."""

    name: str
    node: int
    state: MotorState
    detail: str
    heartbeat_age: float
    feedback_age: float


@dataclass(frozen=True, eq=False)
class WheelMeasurements:
    """The latest measured wheel states (wheel level, signs and gears removed), shape (M,) each.

    steer_angle (rad, the heading: `MotorScaling.heading_from_motor`), steer_rate (rad/s),
    drive_angle (rad), drive_rate (rad/s; the drive motor's rate, which includes the
    steer-drive coupling: the rolling rate is
    `ppf_driver.core.rolling_from_drive_rates(uc, drive_rate, steer_rate)`).
    steer_age, drive_age: seconds since that motor's feedback arrived, at `timestamp`
    (inf before the first; 0, never negative, for a frame read after `timestamp`, e.g. by
    the loop's own read of the bus at the start of its cycle). fresh: all 2M motors answered
    the last SYNC.
    """

    steer_angle: FloatArray
    steer_rate: FloatArray
    drive_angle: FloatArray
    drive_rate: FloatArray
    steer_age: FloatArray
    drive_age: FloatArray
    fresh: bool
    timestamp: float
