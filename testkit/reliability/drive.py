"""Commanding a service rig (the sweep), recovering it after a fault, and the figures every
row reports (load, loop timing, new faults)."""

from __future__ import annotations

import math
import os
import time
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import numpy as np

from hw.types import DriveChainState
from ppf_driver.service.config import DEFAULT_CONFIG
from ppf_driver.service.timing import LoopTiming
from testkit.wait import DEADLINE, wait_for
from testkit.worker import Worker

if TYPE_CHECKING:
    from collections.abc import Callable

    from testkit.service_rig import Rig

#: A motor shaft counts as standing below this (rad/s), as in the integration rig.
MOTOR_STILL = 0.05
#: How long every motor must stay below MOTOR_STILL to count as stopped (s).
HOLD_S = 0.2
#: Sweeping command: speed (m/s) and turn rate of its direction (rad/s), so the steering
#: motors turn as well as the drive motors when a fault hits.
SWEEP_SPEED = 0.3
SWEEP_RATE = 1.5
RESET = b'{"reset": true}'

Twist = tuple[float, float, float]


def _packaged_drives() -> dict[str, Any]:
    drives = tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))["drives"]
    keys = (
        "pdo_max_missed",
        "steer_heartbeat_timeout_ms",
        "drive_heartbeat_timeout_ms",
        "host_heartbeat_timeout_ms",
    )
    return {k: drives[k] for k in keys if k in drives}


#: The packaged supervision settings (ppf_driver/data/care-o-bot-3.toml [drives]); the
#: integration rig relaxes them for two shared cores, the benchmark measures with these.
PACKAGED_DRIVES: dict[str, Any] = _packaged_drives()


def loadavg() -> tuple[float, float, float]:
    """os.getloadavg(), reported with every figure (2 cores shared with other jobs)."""
    one, five, fifteen = os.getloadavg()
    return (round(one, 2), round(five, 2), round(fifteen, 2))


def sweep(t: float) -> Twist:
    """The sweep at `t` s: SWEEP_SPEED m/s in a direction turning at SWEEP_RATE rad/s, which
    keeps every steering motor moving."""
    a = SWEEP_RATE * t
    return (SWEEP_SPEED * math.cos(a), SWEEP_SPEED * math.sin(a), 0.0)


class Commander(Worker):
    """Sends a command every `period` s on the rig's client until stopped (``ppf-commander``).

    twist: a fixed (vx, vy, wz), or None for the sweep.
    """

    def __init__(self, rig: Rig, twist: Twist | None = None, period: float = 0.05) -> None:
        super().__init__("ppf-commander")
        self.rig, self.twist, self.period = rig, twist, period
        self.sent = 0

    def command(self, t: float) -> Twist:
        return self.twist if self.twist is not None else sweep(t)

    def work(self) -> None:
        t0 = time.monotonic()
        while not self.halted.is_set():
            self.rig.client.send_twist(*self.command(time.monotonic() - t0))
            self.sent += 1
            self.halted.wait(self.period)


@contextmanager
def commanding(rig: Rig, twist: Twist | None = None) -> Iterator[Commander]:
    cmd = Commander(rig, twist)
    cmd.start()
    try:
        yield cmd
    finally:
        cmd.stop()


def all_motors_turning(rig: Rig, threshold: float = 1.0) -> bool:
    """Every one of the 2M motor shafts turns faster than `threshold` rad/s."""
    return bool(np.all(np.abs(rig.truth().motor_velocity) > threshold))


def wait_all_turning(rig: Rig, what: str = "every motor turning") -> float:
    return wait_for(lambda: all_motors_turning(rig), what)


def chain(rig: Rig) -> DriveChainState:
    return rig.service.driver.state


def fresh_timing(rig: Rig) -> None:
    """Start the loop's timing statistics afresh (the loop records into `loop.timing`)."""
    rig.service.loop.timing = LoopTiming(rig.service.loop.period_s)


def loop_figures(rig: Rig) -> dict[str, Any]:
    """The loop's timing since `fresh_timing` (ms where named so) and the load."""
    s = rig.service.loop.summary()
    return {
        "cycles": s.cycles,
        "missed_deadlines": s.missed_deadlines,
        "overruns": s.overruns,
        "jitter_p50_ms": s.jitter_p50 * 1e3,
        "jitter_p99_ms": s.jitter_p99 * 1e3,
        "jitter_max_ms": s.jitter_max * 1e3,
        "cycle_p99_ms": s.cycle_p99 * 1e3,
        "load": loadavg(),
    }


def fault_count(rig: Rig) -> int:
    return len(rig.service.driver.fault_log())


def faults_since(rig: Rig, count: int) -> list[Any]:
    """The faults logged after `fault_count(rig)` returned `count`."""
    return list(rig.service.driver.fault_log()[count:])


def consumer_s(rig: Rig) -> float:
    """The drives' host heartbeat consumer time (s)."""
    return rig.config.hw.drives.host_heartbeat_timeout_ms / 1000.0


def rearm(rig: Rig) -> None:
    """After a reset or release: a zero twist re-arms the client's commands (the gate)."""
    source = rig.client.source
    wait_for(
        lambda: rig.service.filter.is_armed(source),
        "the client's zero twist to re-arm its commands",
        lambda: rig.client.send_twist(0.0, 0.0, 0.0),
    )


def reset_and_drive(rig: Rig, clear: Callable[[], None] | None = None) -> float:
    """Clear the cause, put {prefix}/reset until the chain is back, drive again.

    Returns seconds from the first reset to every motor turning under the sweep again.
    """
    if clear is not None:
        clear()
        time.sleep(0.2)
    key = f"{rig.config.zenoh.prefix}/reset"
    t0 = time.monotonic()
    rig.client.put(key, RESET)
    end = time.monotonic() + DEADLINE
    while chain(rig) is not DriveChainState.OPERATIONAL:
        if time.monotonic() > end:
            raise AssertionError(
                f"no recovery: chain {chain(rig).value}, {rig.service.driver.faults()}"
            )
        time.sleep(0.05)
        if time.monotonic() - t0 > 2.0 and chain(rig) is DriveChainState.FAULT:
            rig.client.put(key, RESET)  # the figure still counts from the first reset
    rearm(rig)
    with commanding(rig):
        wait_all_turning(rig, "every motor turning again after the reset")
    return time.monotonic() - t0
