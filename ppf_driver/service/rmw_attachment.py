"""The attachment rmw_zenoh puts on every published sample: who sent it, and in which order.

rmw_zenoh (Jazzy and later) serialises it with Zenoh's serializer (zenoh-ext): the sequence
number (int64, little endian), the source timestamp (int64 ns, little endian) and the
publisher's GID (16 bytes), the GID as a sequence: its length as LEB128 (one byte, 0x10)
before the bytes; 33 bytes in all. A 32-byte form without the length byte (a fixed array) is
read too. Anything else (Humble's key/value map, garbage) is not an identity. (The service's
rmw cmd_vel screening, ros_io.RosEdge with ros_messages.attachment_from_bytes, accepts only
the 33-byte form rmw_zenoh's own deserialiser reads, and drops every other sample first.)
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from ppf_driver.errors import MalformedCommandError

GID_BYTES = 16
_HEAD = struct.Struct("<qq")
ATTACHMENT_BYTES = _HEAD.size + 1 + GID_BYTES


@dataclass(frozen=True, slots=True)
class RmwAttachment:
    """sequence_number: per publisher, from 1. source_timestamp: ns. gid: 16 bytes."""

    sequence_number: int
    source_timestamp: int
    gid: bytes

    @property
    def gid_hex(self) -> str:
        """The GID as 32 lowercase hex digits: the sender's name in arbitration and status."""
        return self.gid.hex()


def attachment_from_bytes(data: bytes) -> RmwAttachment:
    """Decode an rmw_zenoh attachment (33 bytes, or 32 without the GID's length byte).

    Raises MalformedCommandError naming the length (or the length byte) otherwise.
    """
    data = bytes(data)
    if len(data) == ATTACHMENT_BYTES:
        if data[_HEAD.size] != GID_BYTES:
            raise MalformedCommandError(
                f"rmw attachment: GID length byte {data[_HEAD.size]:#04x}, expected 0x10"
            )
        gid = data[_HEAD.size + 1 :]
    elif len(data) == _HEAD.size + GID_BYTES:
        gid = data[_HEAD.size :]
    else:
        raise MalformedCommandError(
            f"rmw attachment: {len(data)} bytes, expected {ATTACHMENT_BYTES} "
            f"(int64, int64, GID of {GID_BYTES}): {data[:40].hex()}"
        )
    seq, stamp = _HEAD.unpack_from(data)
    return RmwAttachment(seq, stamp, gid)


def attachment_to_bytes(sequence_number: int, source_timestamp: int, gid: bytes) -> bytes:
    """Encode an rmw_zenoh attachment (33 bytes); `gid` must be 16 bytes."""
    if len(gid) != GID_BYTES:
        raise ValueError(f"attachment_to_bytes: gid must be {GID_BYTES} bytes, got {len(gid)}")
    return _HEAD.pack(sequence_number, source_timestamp) + bytes([GID_BYTES]) + bytes(gid)
