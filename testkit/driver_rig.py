"""The drive chain alone on a virtual bus: an UndercarriageDriver, the SimUndercarriage answering
on the same python-can channel, and a spy bus recording every frame (both protocols' driver
tests and the host-heartbeat benchmark use it; the service tests use `service_rig.Rig`).

`open_rig(protocol)` builds one with the host-heartbeat settings (consumer time WATCHDOG_MS).
"""

from __future__ import annotations

import time
import tomllib
import uuid
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from hw.config import DEFAULT_CONFIG_PATH, HwConfig, hw_config_from_dict
from hw.driver import UndercarriageDriver
from hw.types import DriveChainState
from sim_backend.sim import SimUndercarriage, homing_start_steer
from testkit.configs import ELMO_CONFIG


@dataclass
class DriverRig:
    cfg: HwConfig
    sim: SimUndercarriage
    drv: UndercarriageDriver
    spy: can.BusABC

    def step(self, steer: Any = None, drive: Any = None, n: int = 1, wait: float = 0.3) -> None:
        """`n` cycles with these wheel rates (rad/s; default zero), each waiting for answers."""
        m = self.cfg.num_wheels
        steer = np.zeros(m) if steer is None else np.asarray(steer, dtype=float)
        drive = np.zeros(m) if drive is None else np.asarray(drive, dtype=float)
        for _ in range(n):
            self.drv.cycle(steer, drive, time.monotonic())
            self.drv.wait_for_feedback(wait)
            time.sleep(0.01)

    def cycles_until_fault(self, limit: int = 5, **step: Any) -> int:
        """Cycles run until the chain is in FAULT (limit + 1: it never was)."""
        for k in range(1, limit + 1):
            self.step(**step)
            if self.drv.state is DriveChainState.FAULT:
                return k
        return limit + 1

    def frames(self) -> list[can.Message]:
        """Every frame the spy bus has received since the last call."""
        out = []
        while (msg := self.spy.recv(timeout=0)) is not None:
            out.append(msg)
        return out

    def wait_all_still(self, timeout: float = 5.0) -> bool:
        """Wait until no simulated motor turns (< 0.05 rad/s); False after `timeout` s."""
        until = time.monotonic() + timeout
        while time.monotonic() < until:
            if np.all(np.abs(self.sim.ground_truth().motor_velocity) < 0.05):
                return True
            time.sleep(0.02)
        return False


CONFIG_OF = {"cia402": DEFAULT_CONFIG_PATH, "elmo": ELMO_CONFIG}
WATCHDOG_MS = 300  # the drives' consumer time in these tests


def config(protocol: str, channel: str, **drives: object) -> HwConfig:
    data = tomllib.loads(CONFIG_OF[protocol].read_text())
    data["bus"]["channel"] = f"virtual:{channel}"
    data["drives"].update(
        {
            "host_heartbeat_timeout_ms": WATCHDOG_MS,
            "steer_heartbeat_timeout_ms": 1000,
            "drive_heartbeat_timeout_ms": 1000,
            "pdo_max_missed": 3,
        }
    )
    data["drives"].update(drives)
    return hw_config_from_dict(data, f"test-{protocol}.toml")


def rig_on(cfg: HwConfig, **sim_kw: object) -> DriverRig:
    """The simulator (owning its bus), a spy bus and a driver (not started) on cfg's bus."""
    bus = cfg.bus
    sim_bus = can.Bus(interface=bus.interface, channel=bus.channel)
    sim = SimUndercarriage(cfg, sim_bus, own_bus=True, **sim_kw).start()  # type: ignore[arg-type]
    spy = can.Bus(interface=bus.interface, channel=bus.channel)
    return DriverRig(cfg, sim, UndercarriageDriver(cfg), spy)


def open_rig(protocol: str, **sim_kw: object) -> DriverRig:
    channel = f"ppf-hb-{uuid.uuid4().hex[:12]}"
    cfg = config(protocol, channel)
    if protocol == "elmo":
        sim_kw.setdefault("initial_steer", homing_start_steer(cfg))
    return rig_on(cfg, **sim_kw)


def close_rig(rig: DriverRig) -> None:
    rig.drv.shutdown()
    rig.sim.stop()
    rig.spy.shutdown()
