"""A third drive protocol, for the tests only: CiA 402 with TPDO1 mapped velocity first.

Real CiA 402 drives are often shipped with another feedback mapping; this one maps TPDO1 as
(velocity actual 0x606C, position actual 0x6064) instead of the house's (position, velocity).
What it takes is what any new protocol takes: this module (the host side and its emulator)
and one registry entry (`ENTRY`, registered by the test that uses it).
"""

from __future__ import annotations

import struct

import canopen
import numpy as np
from numpy.typing import ArrayLike

from hw import cia402_codec as c
from hw.cia402 import Cia402Protocol, PdoLayout
from hw.config import HwConfig
from hw.protocols import ProtocolEntry
from sim_backend.drive import EmulatedDrive

NAME = "cia402-velocity-first"

_TPDO1 = struct.Struct("<ii")


def unpack_velocity_first(data: bytes) -> tuple[int, int]:
    """TPDO1 payload (velocity, position) -> (position counts, velocity counts/s)."""
    vel, pos = _TPDO1.unpack_from(data)
    return int(pos), int(vel)


class VelocityFirstProtocol(Cia402Protocol):
    """CiA 402 whose TPDO1 carries velocity then position."""

    layout = PdoLayout(
        tpdo1=((c.VELOCITY_ACTUAL, 0, 32), (c.POSITION_ACTUAL, 0, 32)),
        tpdo1_size=_TPDO1.size,
        unpack_tpdo1=unpack_velocity_first,
    )


class VelocityFirstDrive(EmulatedDrive):
    """The emulated drive: a CiA 402 drive (it packs TPDOs by the mapping the host wrote);
    it counts the TPDO1 mappings it was given, so a test can tell it was used."""

    def __init__(self, node_id: int, network: canopen.Network):
        super().__init__(node_id, network)
        self.velocity_first_mappings = 0

    def _parse_maps(self) -> None:
        super()._parse_maps()
        first = self._tpdos[0].objects[:1] if self._tpdos else ()
        if first == ((c.VELOCITY_ACTUAL, 0),):
            self.velocity_first_mappings += 1


def velocity_first_drives(
    config: HwConfig,
    network: canopen.Network,
    counts_per_rad: np.ndarray,
    home_switch_steer: ArrayLike | None,
) -> list[EmulatedDrive]:
    return [VelocityFirstDrive(mc.node_id, network) for mc in config.drives.motors]


ENTRY = ProtocolEntry(
    protocol=f"{__name__}:VelocityFirstProtocol",
    emulator=f"{__name__}:velocity_first_drives",
)
