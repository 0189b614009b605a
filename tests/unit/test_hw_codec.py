"""CiA 301/402 codec facts against the numbers in the standards."""

from __future__ import annotations

import can
import pytest

from hw import cia402_codec as c
from hw.bus import health_from_error_frame
from hw.cia402_codec import Cia402State as S
from hw.types import BusHealth


@pytest.mark.parametrize(
    ("statusword", "state"),
    [
        (0x0000, S.NOT_READY_TO_SWITCH_ON),
        (0x0250, S.SWITCH_ON_DISABLED),  # typical drive: voltage + remote bits set
        (0x0040, S.SWITCH_ON_DISABLED),
        (0x0221, S.READY_TO_SWITCH_ON),
        (0x0231, S.READY_TO_SWITCH_ON),
        (0x0233, S.SWITCHED_ON),
        (0x0637, S.OPERATION_ENABLED),  # + target reached
        (0x0027, S.OPERATION_ENABLED),
        (0x0217, S.QUICK_STOP_ACTIVE),
        (0x001F, S.FAULT_REACTION_ACTIVE),
        (0x0008, S.FAULT),
        (0x0218, S.FAULT),
    ],
)
def test_state_from_statusword(statusword, state):
    assert c.state_from_statusword(statusword) is state


def test_statusword_of_state_round_trips():
    for state, sw in c.STATUSWORD_OF_STATE.items():
        assert c.state_from_statusword(sw) is state


def test_object_entries():
    assert c.pdo_map_entry(0x6040, 0, 16) == 0x60400010
    assert c.pdo_map_entry(0x606C, 0, 32) == 0x606C0020
    assert c.consumer_heartbeat_entry(0, 1000) == 0x000003E8
    assert c.consumer_heartbeat_entry(0x7F, 250) == 0x007F00FA
    assert c.pack_rpdo1(0x0F, -1) == bytes.fromhex("0f00ffffffff")
    assert c.unpack_tpdo1(bytes.fromhex("0100000002000000")) == (1, 2)


def test_frame_bits():
    assert c.frame_bits(0) == 47
    assert c.frame_bits(8) == 111
    assert c.frame_bits(8, worst_case_stuffing=True) == 111 + 24
    with pytest.raises(ValueError, match="dlc"):
        c.frame_bits(9)


def test_nmt_state_from_heartbeat():
    assert c.nmt_state_from_heartbeat(b"\x85") is c.NmtState.OPERATIONAL  # toggle bit
    assert c.nmt_state_from_heartbeat(b"\x00") is c.NmtState.BOOT_UP
    assert c.nmt_state_from_heartbeat(b"\x33") is c.NmtState.UNKNOWN
    assert c.nmt_state_from_heartbeat(b"") is c.NmtState.UNKNOWN


def test_nmt_state_from_byte_is_the_enum_of_every_byte():
    # the lookup table against NmtState's own conversion, for every byte a heartbeat can carry
    for byte in range(256):
        try:
            expected = c.NmtState(byte & 0x7F)
        except ValueError:
            expected = c.NmtState.UNKNOWN
        assert c.nmt_state_from_byte(byte) is expected, byte
        assert c.nmt_state_from_heartbeat(bytes([byte])) is expected, byte


def err(cls: int, d1: int = 0) -> can.Message:
    return can.Message(
        arbitration_id=cls, data=bytes([0, d1, 0, 0, 0, 0, 0, 0]), is_error_frame=True
    )


def test_error_frames():
    assert health_from_error_frame(err(0x040)) is BusHealth.BUS_OFF
    assert health_from_error_frame(err(0x100)) is BusHealth.ACTIVE
    assert health_from_error_frame(err(0x004, 0x20)) is BusHealth.PASSIVE
    assert health_from_error_frame(err(0x004, 0x08)) is BusHealth.WARNING
    assert health_from_error_frame(err(0x008)) is None
