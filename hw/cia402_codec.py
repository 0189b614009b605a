"""CiA 301 / CiA 402 wire facts and codecs: object indices, controlword, statusword, PDOs.

Pure functions and constants, no I/O: the driver (`hw.cia402`) and the drive emulator
(`sim_backend`) both use them; the protocol tests check them against hand-written bytes.
"""

from __future__ import annotations

import enum
import struct

# ---------------------------------------------------------------- COB-IDs (function code + node)
NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
TPDO_BASE = (0x180, 0x280, 0x380, 0x480)
RPDO_BASE = (0x200, 0x300, 0x400, 0x500)
SDO_TX_BASE = 0x580  # server -> client
SDO_RX_BASE = 0x600  # client -> server
HEARTBEAT_BASE = 0x700
COB_ID_INVALID = 0x8000_0000  # bit 31 of a PDO COB-ID: PDO disabled

# ---------------------------------------------------------------- NMT
NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """NMT state as sent in a heartbeat (toggle bit masked off)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F
    UNKNOWN = 0xFF


#: NmtState by the heartbeat's state byte (toggle bit masked off): a dict lookup, where
#: NmtState(value) runs Enum's Python-level __call__ and __new__ for every heartbeat.
_NMT_BY_VALUE: dict[int, NmtState] = {s.value: s for s in NmtState if s is not NmtState.UNKNOWN}


def nmt_state_from_byte(state: int) -> NmtState:
    """A heartbeat's state byte (the toggle bit masked off here) -> NmtState (UNKNOWN for
    any other value)."""
    return _NMT_BY_VALUE.get(state & 0x7F, NmtState.UNKNOWN)


def nmt_state_from_heartbeat(data: bytes) -> NmtState:
    """Heartbeat payload (1 byte) -> NmtState (UNKNOWN for anything else)."""
    if len(data) < 1:
        return NmtState.UNKNOWN
    return nmt_state_from_byte(data[0])


# ---------------------------------------------------------------- object dictionary indices
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017
RPDO_COMM = 0x1400
RPDO_MAP = 0x1600
TPDO_COMM = 0x1800
TPDO_MAP = 0x1A00
ABORT_CONNECTION_OPTION = 0x6007
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
MODES_OF_OPERATION = 0x6060
MODES_OF_OPERATION_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
MAX_PROFILE_VELOCITY = 0x607F
PROFILE_ACCELERATION = 0x6083
PROFILE_DECELERATION = 0x6084
QUICK_STOP_DECELERATION = 0x6085
TARGET_VELOCITY = 0x60FF
IDENTITY = 0x1018  # sub 1 vendor ID, 2 product code, 3 revision, 4 serial number
SHUTDOWN_OPTION = 0x605B
DISABLE_OPERATION_OPTION = 0x605C
HALT_OPTION = 0x605D
FAULT_REACTION_OPTION = 0x605E
VELOCITY_DEMAND = 0x606B
VELOCITY_WINDOW = 0x606D
VELOCITY_WINDOW_TIME = 0x606E
VELOCITY_THRESHOLD = 0x606F
VELOCITY_THRESHOLD_TIME = 0x6070
SUPPORTED_DRIVE_MODES = 0x6502
#: 0x6502 bits of the modes the driver uses: 2 profile velocity (3), 8 cyclic sync velocity (9).
SUPPORTED_MODE_BIT = {3: 1 << 2, 9: 1 << 8}
#: Statusword bits beside the state: 10 target reached, 12 speed zero (pv) / drive follows (csv).
SW_TARGET_REACHED = 1 << 10
SW_SPEED_ZERO = 1 << 12
#: SDO abort codes (CiA 301) the emulated drive uses.
SDO_ABORT_NO_SUBINDEX = 0x06090011
SDO_ABORT_VALUE_RANGE = 0x06090030

#: Device type 0x1000: low 16 bits hold the device profile number.
CIA402_PROFILE = 402
#: 0x6007 abort connection option: 1 fault, 2 disable voltage, 3 quick stop.
ABORT_QUICK_STOP = 3
#: 0x605A quick stop option: 2 = stop on the quick stop ramp, then switch on disabled.
QUICK_STOP_RAMP_THEN_DISABLE = 2
#: EMCY error code of a heartbeat (life guard) consumer timeout (CiA 301).
EMCY_HEARTBEAT_LOST = 0x8130


def consumer_heartbeat_entry(producer_node: int, time_ms: int) -> int:
    """0x1016 sub-entry: producer node in bits 16-23, time (ms) in bits 0-15."""
    return ((producer_node & 0x7F) << 16) | (time_ms & 0xFFFF)


def pdo_map_entry(index: int, subindex: int, bits: int) -> int:
    """0x16xx / 0x1Axx mapping entry: index << 16 | subindex << 8 | length in bits."""
    return (index << 16) | (subindex << 8) | bits


# ---------------------------------------------------------------- PDO layout used by hw
#: RPDO1: controlword (u16) + target velocity (i32, counts/s); TPDO1: position actual (i32,
#: counts) + velocity actual (i32, counts/s); TPDO2: statusword (u16). All synchronous (type 1).
RPDO1_MAPPING = ((CONTROLWORD, 0, 16), (TARGET_VELOCITY, 0, 32))
TPDO1_MAPPING = ((POSITION_ACTUAL, 0, 32), (VELOCITY_ACTUAL, 0, 32))
TPDO2_MAPPING = ((STATUSWORD, 0, 16),)
SYNC_EVERY_CYCLE = 1

RPDO1 = struct.Struct("<Hi")
TPDO1 = struct.Struct("<ii")
TPDO2 = struct.Struct("<H")


def pack_rpdo1(controlword: int, target_velocity: int) -> bytes:
    return RPDO1.pack(controlword, target_velocity)


def unpack_tpdo1(data: bytes) -> tuple[int, int]:
    """TPDO1 payload -> (position counts, velocity counts/s)."""
    pos, vel = TPDO1.unpack_from(data)
    return int(pos), int(vel)


# ---------------------------------------------------------------- controlword (0x6040)
class Controlword(enum.IntEnum):
    """The controlword commands the driver sends (bits: 0 switch on, 1 enable voltage,
    2 quick stop (active low), 3 enable operation, 7 fault reset)."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


# ---------------------------------------------------------------- statusword (0x6041)
class Cia402State(enum.Enum):
    """The CiA 402 power state machine."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"
    UNKNOWN = "unknown"


_STATE_MASKS = (
    (0x4F, 0x00, Cia402State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, Cia402State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, Cia402State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, Cia402State.SWITCHED_ON),
    (0x6F, 0x27, Cia402State.OPERATION_ENABLED),
    (0x6F, 0x07, Cia402State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, Cia402State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, Cia402State.FAULT),
)

#: A statusword for each state (bit 4 voltage enabled, bit 5 quick stop not active, bit 9 remote).
STATUSWORD_OF_STATE = {
    Cia402State.NOT_READY_TO_SWITCH_ON: 0x0000,
    Cia402State.SWITCH_ON_DISABLED: 0x0240,
    Cia402State.READY_TO_SWITCH_ON: 0x0231,
    Cia402State.SWITCHED_ON: 0x0233,
    Cia402State.OPERATION_ENABLED: 0x0237,
    Cia402State.QUICK_STOP_ACTIVE: 0x0217,
    Cia402State.FAULT_REACTION_ACTIVE: 0x021F,
    Cia402State.FAULT: 0x0218,
}


def state_from_statusword(statusword: int) -> Cia402State:
    """Decode the CiA 402 state from a statusword (0x6041)."""
    for mask, value, state in _STATE_MASKS:
        if statusword & mask == value:
            return state
    return Cia402State.UNKNOWN


# ---------------------------------------------------------------- bus load
def frame_bits(dlc: int, *, worst_case_stuffing: bool = False) -> int:
    """Bits on the wire of one classic CAN frame with an 11-bit ID and `dlc` data bytes.

    47 + 8*dlc bits (SOF, ID, RTR, IDE, r0, DLC, data, CRC, delimiters, ACK, EOF, 3 bits
    intermission); worst-case bit stuffing adds floor((34 + 8*dlc - 1)/4) bits.
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"dlc: expected 0..8, got {dlc!r}")
    bits = 47 + 8 * dlc
    if worst_case_stuffing:
        bits += (34 + 8 * dlc - 1) // 4
    return bits
