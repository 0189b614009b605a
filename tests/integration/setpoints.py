"""What the host sent each drive per SYNC cycle, read off the spy bus, for either protocol.

CiA 402: RPDO1 (0x200 + node, 6 bytes) = controlword + target velocity; a stop is the
controlword QUICK_STOP with velocity 0. Elmo: the binary interpreter's ``JV[0] = v`` set
(0x300 + node, 8 bytes), followed by ``BG``; there is no quick-stop bit on the wire, a stop is
``JV = 0`` (the driver's fault stop and its last shutdown cycle send JV 0 + BG to every motor).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

import can

from hw import elmo_codec
from hw.cia402_codec import SYNC_COB_ID, Controlword

Protocol = Literal["cia402", "elmo"]


@dataclass(frozen=True)
class SetPoint:
    """One motor's set point in one cycle: velocity in counts/s; stop: commanded to stop."""

    velocity: int
    stop: bool
    enabled: bool  # CiA 402: controlword ENABLE_OPERATION; Elmo: a JV set (motor kept on)


def setpoint_cycles(frames: Iterable[can.Message], protocol: Protocol) -> list[dict[int, SetPoint]]:
    """The set points between SYNCs: one {node: SetPoint} per SYNC, in bus order.

    Only whole cycles: what came before the first SYNC (the recording may start in the middle
    of a cycle, with some drives' set points already sent) and after the last one is left out.
    """
    cycles: list[dict[int, SetPoint]] = []
    current: dict[int, SetPoint] = {}
    synced = False
    for msg in frames:
        cob, data = msg.arbitration_id, bytes(msg.data)
        if cob == SYNC_COB_ID:
            if synced:
                cycles.append(current)
            synced, current = True, {}
        elif protocol == "cia402" and 0x200 < cob < 0x280 and len(data) == 6:
            cw = int.from_bytes(data[0:2], "little")
            v = int.from_bytes(data[2:6], "little", signed=True)
            current[cob - 0x200] = SetPoint(
                v, cw == Controlword.QUICK_STOP and v == 0, cw == Controlword.ENABLE_OPERATION
            )
        elif protocol == "elmo" and 0x300 < cob < 0x380 and len(data) == 8:
            frame = elmo_codec.decode(data)
            if frame.command == "JV" and frame.value is not None:
                current[cob - 0x300] = SetPoint(frame.value, frame.value == 0, True)
    return cycles


def first_stop(cycles: list[dict[int, SetPoint]], moving: Iterable[int]) -> int | None:
    """Index of the first cycle in which any of the `moving` nodes is commanded to stop."""
    watched = list(moving)
    for k, cycle in enumerate(cycles):
        if any(cycle[n].stop for n in watched if n in cycle):
            return k
    return None


def host_sent_motor_off(frames: Iterable[can.Message]) -> set[int]:
    """Nodes the host sent ``MO = 0`` (Elmo motor off)."""
    nodes = set()
    for msg in frames:
        cob, data = msg.arbitration_id, bytes(msg.data)
        if 0x300 < cob < 0x380 and len(data) == 8:
            frame = elmo_codec.decode(data)
            if frame.command == "MO" and frame.value == 0:
                nodes.add(cob - 0x300)
    return nodes
