"""Elmo Harmonica wire facts and codecs: the binary interpreter over CANopen, SR and MF.

Pure functions and constants, no I/O: the host protocol (`hw.elmo`) and the emulated drive
(`sim_backend.elmo_drive`) both use them; the unit tests check them against hand-written bytes.

Binary interpreter frame (RPDO2 0x300 + n to the drive, TPDO2 0x280 + n back)::

    byte 0-1  two ASCII letters, e.g. b"JV"
    byte 2-3  index, uint16 little endian (bits 0-13 the index, JV[0] -> 0)
    byte 4-7  value, int32 little endian (only in frames of length 8)

Length 8 sets (``JV[0] = 1000``), length 4 queries (``SR?``) or executes (``BG``, ``ST``: the
commands that take no value). Replies carry the same letters and index. Reading used here
(Elmo's documentation words the flags per command set; this is the subset the driver needs):
a set or execute is echoed, a query is answered with the value in bytes 4-7; bit 14 of the
index (byte 3 bit 6) set in a reply means the command failed, bytes 4-7 then hold the
interpreter's error code; bit 15 (byte 3 bit 7) marks a float value, which the driver never
uses and rejects.

Status register SR (query ``SR``), as the Care-O-bot 3 driver decoded it: bit 0 drive error,
whose kind is ``SR & 0x0E`` (bits 1-3 in place: 2 under-voltage, 4 over-voltage, 10 short
circuit, 12 over-temperature, i.e. the 3-bit field values 1, 2, 5, 6); bit 4 motor on; bit 6
motor failure latched (details in MF); bit 13 current limit active. Motor failure register MF
(query ``MF``): bit 2 feedback loss, 3 peak current exceeded, 7 speed tracking error, 8
position tracking error, 17 speed limit exceeded, 21 motor stuck.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

from hw.types import MotorState

# ---------------------------------------------------------------- COB-IDs and objects
TPDO1_BASE = 0x180  # position (0x6064) + velocity (0x6069), on SYNC
TPDO2_BASE = 0x280  # interpreter replies
RPDO2_BASE = 0x300  # interpreter commands
NMT_START_ALL = bytes([0x01, 0x00])
#: Velocity sensor actual value (counts/s), mapped into TPDO1 beside position actual 0x6064.
VELOCITY_SENSOR_ACTUAL = 0x6069
#: CiA 301 error behaviour; sub 1 = communication error: 2 -> NMT stopped.
ERROR_BEHAVIOUR = 0x1029
ERROR_BEHAVIOUR_STOPPED = 2
#: 0x6007 abort connection option: 3 quick stop (the Harmonica: motor off).
ABORT_QUICK_STOP = 3
#: Elmo's "emergency events" object: which events raise an EMCY; bit 3 the heartbeat event
#: (Care-O-bot's driver writes 0x08 beside 0x1016/0x6007, CanDriveHarmonica.cpp).
EMERGENCY_EVENTS = 0x2F21
EMERGENCY_EVENT_HEARTBEAT = 0x08

INDEX_MASK = 0x3FFF
ERROR_FLAG = 0x4000
FLOAT_FLAG = 0x8000
_HEAD = struct.Struct("<2sH")
_FULL = struct.Struct("<2sHi")

#: Commands that take no value: length 4 means execute, not query.
EXECUTE_COMMANDS = frozenset({"BG", "ST"})
#: The commands the driver uses (and the emulator understands).
KNOWN_COMMANDS = frozenset(
    {"MO", "UM", "PM", "AC", "DC", "SD", "JV", "BG", "ST", "SR", "MF", "PX", "VX", "HM", "EC", "XM"}
)


class UnitMode(enum.IntEnum):
    """UM: the drive's control mode (the driver uses SPEED)."""

    TORQUE = 1
    SPEED = 2
    STEPPER = 3
    DUAL_POSITION = 4
    SINGLE_POSITION = 5


class HomingIndex(enum.IntEnum):
    """HM[i]: the homing-on-event parameters.

    ARM: 1 arms, 0 disarms; the drive sets it back to 0 when the event happened.
    ABSOLUTE: the value loaded into PX at the event. EVENT: which input (Care-O-bot 3: 9, DIN1).
    AFTER: what the drive does after the event (2: nothing, the host stops the motor).
    MODE: 0 absolute (PX = HM[2]), 1 relative.
    """

    ARM = 1
    ABSOLUTE = 2
    EVENT = 3
    AFTER = 4
    MODE = 5


class PositionRange(enum.IntEnum):
    """XM[i]: the position counter's modulo range (PX counts from XM[1] up to XM[2])."""

    LOW = 1
    HIGH = 2


def position_range(counts_per_wheel_turn: float) -> int:
    """XM[2] as Care-O-bot's driver computes it: int(counts per wheel turn * 3) * 5000 (the
    counter then wraps only after 15000 wheel turns); ValueError when it exceeds int32."""
    high = int(counts_per_wheel_turn * 3) * 5000
    if not 0 < high < 2**31:
        raise ValueError(
            f"position range XM[2] = {high}: {counts_per_wheel_turn} counts per wheel turn "
            "* 15000 does not fit an int32"
        )
    return high


HOMING_AFTER_NOTHING = 2
HOMING_MODE_ABSOLUTE = 0
#: HM[3] of Care-O-bot 3: the homing switch on digital input 1.
HOMING_EVENT_DIN1 = 9


class InterpreterError(enum.IntEnum):
    """Error codes (EC) of failed replies, named as in Elmo's command reference (SimplIQ
    error-code table, see docs/elmo.md); the emulator sends these, a real Harmonica may send
    others: the host reports the number and, when known here, the name."""

    BAD_COMMAND = 2
    BAD_INDEX = 3
    NOT_IN_THIS_UNIT_MODE = 12
    OPERAND_OUT_OF_RANGE = 21
    MOTOR_COULD_NOT_START = 48
    MOTOR_MUST_BE_OFF = 57
    MOTOR_MUST_BE_ON = 58
    BAD_UNIT_MODE = 60


def error_text(code: int) -> str:
    try:
        return f"{InterpreterError(code).name.lower().replace('_', ' ')} (EC {code})"
    except ValueError:
        return f"interpreter error code {code}"


@dataclass(frozen=True)
class InterpreterFrame:
    """One binary interpreter frame: command letters, index, value (None: length 4), error."""

    command: str
    index: int = 0
    value: int | None = None
    error: bool = False

    def __str__(self) -> str:
        idx = f"[{self.index}]" if self.index else ""
        if self.error:
            return f"{self.command}{idx}: error: {error_text(self.value or 0)}"
        if self.value is None:
            return f"{self.command}{idx}"
        return f"{self.command}{idx}={self.value}"


def _letters(command: str) -> bytes:
    raw = command.encode("ascii", "strict") if command.isascii() else b""
    if len(raw) != 2 or not raw.isalpha():
        raise ValueError(f"interpreter command {command!r}: expected two ASCII letters")
    return raw.upper()


def _index(index: int) -> int:
    if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index <= INDEX_MASK:
        raise ValueError(f"interpreter index {index!r}: expected an integer in 0..{INDEX_MASK}")
    return index


def pack_set(command: str, value: int, index: int = 0) -> bytes:
    """``CMD[index] = value`` (8 bytes). value: int32."""
    if isinstance(value, bool) or not isinstance(value, int) or not -(2**31) <= value < 2**31:
        raise ValueError(f"{command}[{index}] = {value!r}: expected an int32")
    return _FULL.pack(_letters(command), _index(index), value)


def pack_query(command: str, index: int = 0) -> bytes:
    """``CMD[index]?`` (4 bytes); also the execute form of BG and ST."""
    return _HEAD.pack(_letters(command), _index(index))


def pack_execute(command: str) -> bytes:
    """``BG`` / ``ST`` (4 bytes)."""
    if command.upper() not in EXECUTE_COMMANDS:
        raise ValueError(f"{command!r}: not an execute command ({sorted(EXECUTE_COMMANDS)})")
    return pack_query(command)


def pack_reply(command: str, index: int, value: int | None, *, error: bool = False) -> bytes:
    """A drive's reply (the emulator's side): value None -> 4 bytes (an executed command)."""
    flags = ERROR_FLAG if error else 0
    if value is None:
        return _HEAD.pack(_letters(command), _index(index) | flags)
    return _FULL.pack(_letters(command), _index(index) | flags, value)


_ALPHA = [bytes([ch]) for ch in range(256) if bytes([ch]).isalpha() and bytes([ch]).isascii()]
#: Every two ASCII letters -> the command they name (upper case): decoding is one lookup.
_COMMAND_OF = {a + b: (a + b).decode("ascii").upper() for a in _ALPHA for b in _ALPHA}


def split(data: bytes) -> tuple[str, int, int | None, bool]:
    """A frame -> (command, index, value or None, error flag), as `decode` but without
    building the InterpreterFrame (the host's receive path); ValueError as `decode`."""
    length = len(data)
    if length == 8:
        letters, raw_index, value = _FULL.unpack(data)
    elif length == 4:
        letters, raw_index = _HEAD.unpack(data)
        value = None
    else:
        raise ValueError(f"interpreter frame {bytes(data).hex()}: length {length}, not 4 or 8")
    command = _COMMAND_OF.get(letters)
    if command is None:
        raise ValueError(f"interpreter frame {bytes(data).hex()}: {letters!r} are no letters")
    if raw_index & FLOAT_FLAG:
        raise ValueError(f"interpreter frame {bytes(data).hex()}: float values are not used")
    return command, raw_index & INDEX_MASK, value, bool(raw_index & ERROR_FLAG)


def decode(data: bytes) -> InterpreterFrame:
    """A frame (command or reply) -> InterpreterFrame; ValueError naming the bad bytes."""
    return InterpreterFrame(*split(bytes(data)))


# ---------------------------------------------------------------- status register SR
class SrBit(enum.IntFlag):
    DRIVE_ERROR = 1 << 0
    MOTOR_ON = 1 << 4
    FAILURE_LATCHED = 1 << 6
    CURRENT_LIMIT = 1 << 13


SR_ERROR_CODE_MASK = 0x0E


class DriveErrorCode(enum.IntEnum):
    """SR & 0x0E when SR bit 0 (drive error) is set."""

    UNDER_VOLTAGE = 2
    OVER_VOLTAGE = 4
    SHORT_CIRCUIT = 10
    OVER_TEMPERATURE = 12


class MotorFailure(enum.IntFlag):
    """MF bits."""

    FEEDBACK_LOSS = 1 << 2
    PEAK_CURRENT = 1 << 3
    SPEED_TRACKING = 1 << 7
    POSITION_TRACKING = 1 << 8
    SPEED_LIMIT = 1 << 17
    MOTOR_STUCK = 1 << 21


_MF_WORDS = {
    MotorFailure.FEEDBACK_LOSS: "feedback loss",
    MotorFailure.PEAK_CURRENT: "peak current exceeded",
    MotorFailure.SPEED_TRACKING: "speed tracking error",
    MotorFailure.POSITION_TRACKING: "position tracking error",
    MotorFailure.SPEED_LIMIT: "speed limit exceeded",
    MotorFailure.MOTOR_STUCK: "motor stuck",
}


@dataclass(frozen=True)
class StatusRegister:
    """SR decoded. drive_error: the kind (None: none; `code` holds an unknown kind's value)."""

    raw: int
    drive_error: DriveErrorCode | None
    error_code: int
    motor_on: bool
    failure_latched: bool
    current_limit: bool

    @property
    def faulted(self) -> bool:
        return bool(self.raw & (SrBit.DRIVE_ERROR | SrBit.FAILURE_LATCHED))

    def __str__(self) -> str:
        parts = [f"SR 0x{self.raw & 0xFFFFFFFF:08X}", "motor on" if self.motor_on else "motor off"]
        if self.raw & SrBit.DRIVE_ERROR:
            kind = (
                self.drive_error.name.lower().replace("_", "-")
                if self.drive_error is not None
                else f"unknown code {self.error_code}"
            )
            parts.append(f"drive error: {kind}")
        if self.failure_latched:
            parts.append("motor failure latched")
        if self.current_limit:
            parts.append("current limit")
        return ", ".join(parts)


def decode_sr(raw: int) -> StatusRegister:
    """SR value (int32 as received) -> StatusRegister."""
    sr = raw & 0xFFFFFFFF
    code = sr & SR_ERROR_CODE_MASK
    error: DriveErrorCode | None = None
    if sr & SrBit.DRIVE_ERROR:
        try:
            error = DriveErrorCode(code)
        except ValueError:
            error = None
    return StatusRegister(
        raw=sr,
        drive_error=error,
        error_code=code,
        motor_on=bool(sr & SrBit.MOTOR_ON),
        failure_latched=bool(sr & SrBit.FAILURE_LATCHED),
        current_limit=bool(sr & SrBit.CURRENT_LIMIT),
    )


def encode_sr(
    *,
    motor_on: bool,
    drive_error: DriveErrorCode | None = None,
    failure_latched: bool = False,
    current_limit: bool = False,
) -> int:
    """The SR value a drive in that condition reports (the emulator's side)."""
    sr = SrBit.MOTOR_ON if motor_on else 0
    if drive_error is not None:
        sr |= SrBit.DRIVE_ERROR | int(drive_error)
    if failure_latched:
        sr |= SrBit.FAILURE_LATCHED
    if current_limit:
        sr |= SrBit.CURRENT_LIMIT
    return int(sr)


def describe_mf(raw: int) -> str:
    """MF value -> the failures in words, e.g. "MF 0x00000004: feedback loss"."""
    mf = raw & 0xFFFFFFFF
    words = [w for bit, w in _MF_WORDS.items() if mf & bit]
    rest = mf & ~sum(int(b) for b in _MF_WORDS)
    if rest:
        words.append(f"other bits 0x{rest:08X}")
    return f"MF 0x{mf:08X}: {', '.join(words) if words else 'no failure'}"


def motor_failures(raw: int) -> MotorFailure:
    """The known MF bits set in `raw`."""
    return MotorFailure(raw & sum(int(b) for b in _MF_WORDS))


def motor_state(sr: StatusRegister) -> MotorState:
    """SR -> protocol-independent state: error or latched failure FAULT, motor on ENABLED."""
    if sr.faulted:
        return MotorState.FAULT
    return MotorState.ENABLED if sr.motor_on else MotorState.DISABLED


# ---------------------------------------------------------------- the watchdog
def consumer_heartbeat_entry(producer_node: int, time_ms: int) -> int:
    """0x1016 sub 1: (producer node << 16) | time in ms."""
    return ((producer_node & 0x7F) << 16) | (time_ms & 0xFFFF)
