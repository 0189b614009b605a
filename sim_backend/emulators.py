"""The emulated drives of each registered drive protocol (`hw.protocols`, entry `emulator`).

A factory gets the config, the simulator's canopen network, the (N,) counts per radian of the
motors and the optional homing-switch headings, and returns the N drives, motor order (steer
W1..WM, then drive W1..WM). `SimUndercarriage` looks the factory up by `[drives] protocol`.
"""

from __future__ import annotations

import canopen
import numpy as np
from numpy.typing import ArrayLike

from hw.config import HwConfig
from sim_backend.drive import EmulatedDrive
from sim_backend.sim import SWITCH_WIDTH_RAD, homing_switch_steer


def cia402_drives(
    config: HwConfig,
    network: canopen.Network,
    counts_per_rad: np.ndarray,
    home_switch_steer: ArrayLike | None,
) -> list[EmulatedDrive]:
    """CiA 402 drives (the PDO mapping is whatever the host configures over SDO)."""
    return [EmulatedDrive(mc.node_id, network) for mc in config.drives.motors]


def elmo_drives(
    config: HwConfig,
    network: canopen.Network,
    counts_per_rad: np.ndarray,
    home_switch_steer: ArrayLike | None,
) -> list[EmulatedDrive]:
    """Elmo Harmonicas; the steering ones with a homing switch at `home_switch_steer` (true
    wheel headings, rad; default `homing_switch_steer`, the reference's convention)."""
    from sim_backend.elmo_drive import ElmoDrive

    elmo = config.drives.elmo
    if elmo is None:
        raise ValueError(f"{config.source}: elmo_drives needs [drives] protocol = 'elmo'")
    motors = config.drives.motors
    m, sc = config.num_wheels, config.motors
    switch = homing_switch_steer(config) if home_switch_steer is None else home_switch_steer
    # the physics' motor angles are sign * gear * true heading (absolute frame)
    motor, _ = sc.motor_from_wheel(np.asarray(switch, dtype=np.float64), np.zeros(m))
    switch_counts = motor * counts_per_rad[:m]
    search = np.sign(elmo.homing_rate) * sc.steer_sign
    width, _ = sc.motor_from_wheel(np.full(m, SWITCH_WIDTH_RAD), np.zeros(m))
    width_counts = np.abs(width) * counts_per_rad[:m] * search
    drives: list[EmulatedDrive] = []
    for i, mc in enumerate(motors):
        if i < m:
            turn = mc.counts_per_rev * float(sc.steer_gear[i])
            drives.append(
                ElmoDrive(
                    mc.node_id,
                    network,
                    switch_counts=float(switch_counts[i]),
                    counts_per_turn=turn,
                    switch_width=float(width_counts[i]),
                )
            )
        else:
            drives.append(ElmoDrive(mc.node_id, network))
    return drives
