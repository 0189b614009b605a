"""Recording a stop (per motor, from the simulator's ground truth), reading the quick stop off
the bus, and the `FaultRow` a fault row returns."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from hw.cia402_codec import EMCY_BASE, RPDO_BASE, SYNC_COB_ID, Controlword
from hw.types import DriveChainState
from testkit.reliability.drive import HOLD_S, MOTOR_STILL, commanding, loadavg, wait_all_turning
from testkit.wait import wait_for
from testkit.worker import Worker

if TYPE_CHECKING:
    from testkit.service_rig import Rig


@dataclass
class StopMeasurement:
    """Per motor, seconds from the injection to standing for good (nan: never stood).

    t_stop: (2M,); moving: (2M,) the motor turned (> 10 * MOTOR_STILL) at the injection;
    detected_s: injection to the chain leaving OPERATIONAL (nan: it never did).
    """

    t_stop: np.ndarray
    moving: np.ndarray
    detected_s: float
    samples: int

    @property
    def all_stopped(self) -> bool:
        return bool(np.all(np.isfinite(self.t_stop)))

    @property
    def time_to_safe_stop(self) -> float:
        """Injection to the last motor standing (s)."""
        return float(np.max(self.t_stop))

    @property
    def spread(self) -> float:
        """Last minus first stop time of the motors that were moving (s)."""
        t = self.t_stop[self.moving]
        return float(np.max(t) - np.min(t)) if t.size else 0.0


class StopRecorder(Worker):
    """Samples the simulator's motor velocities and the chain state (``ppf-stop-recorder``)."""

    def __init__(self, rig: Rig, poll: float = 0.002) -> None:
        super().__init__("ppf-stop-recorder")
        self.rig, self.poll = rig, poll
        self.samples: list[tuple[float, np.ndarray, DriveChainState]] = []

    def work(self) -> None:
        while not self.halted.is_set():
            gt = self.rig.truth()
            self.samples.append(
                (time.monotonic(), np.abs(gt.motor_velocity), self.rig.service.driver.state)
            )
            time.sleep(self.poll)

    def standing_for(self, hold: float) -> bool:
        """Every motor below MOTOR_STILL for the last `hold` s of samples."""
        if not self.samples:
            return False
        t_end = self.samples[-1][0]
        recent = [v for t, v, _ in self.samples if t >= t_end - hold]
        return (
            self.samples[0][0] <= t_end - hold
            and len(recent) > 3
            and all(np.all(v < MOTOR_STILL) for v in recent)
        )

    def result(self, t0: float) -> StopMeasurement:
        t = np.array([s[0] for s in self.samples])
        v = np.array([s[1] for s in self.samples])
        states = [s[2] for s in self.samples]
        before = np.nonzero(t <= t0)[0]
        at = v[before[-1]] if before.size else v[0]
        moving = at > 10 * MOTOR_STILL
        n = v.shape[1]
        t_stop = np.full(n, np.nan)
        for k in range(n):
            over = np.nonzero(v[:, k] >= MOTOR_STILL)[0]
            last_over = over[-1] if over.size else -1
            if last_over + 1 < len(t) and v[-1, k] < MOTOR_STILL:
                t_stop[k] = max(0.0, float(t[last_over + 1] - t0))
        detected = next(
            (
                float(ts - t0)
                for ts, st in zip(t, states, strict=True)
                if ts >= t0 and st is not DriveChainState.OPERATIONAL
            ),
            math.nan,
        )
        return StopMeasurement(t_stop, moving, detected, len(t))


def measure_stop(rig: Rig, inject: Callable[[], None], what: str) -> StopMeasurement:
    """Record, call `inject` (t0 just before it), wait until every motor stands HOLD_S."""
    rec = StopRecorder(rig)
    rec.start()
    try:
        time.sleep(0.05)
        t0 = time.monotonic()
        inject()
        wait_for(lambda: rec.standing_for(HOLD_S), f"every motor to stand after {what}")
    finally:
        rec.stop()
    return rec.result(t0)


def drive_and_inject(rig: Rig, inject: Callable[[], None], what: str) -> StopMeasurement:
    """Sweep until every motor turns, then inject and measure the stop (the sweep goes on:
    the fault, not silence, must stop the base)."""
    with commanding(rig):
        wait_all_turning(rig)
        rig.frames()
        return measure_stop(rig, inject, what)


@dataclass
class QuickStopCycle:
    """What the bus shows about the stop: SYNCs from the trigger frame to the first quick-stop
    RPDO, and the nodes that got quick stop in that first cycle (before the next SYNC)."""

    syncs_to_quick_stop: int
    nodes_in_first_cycle: set[int]


def quick_stop_cycle(
    frames: list[can.Message], trigger: Callable[[can.Message], bool] | None = None
) -> QuickStopCycle | None:
    """Find the first quick-stop RPDO1 (after the first `trigger` frame, if given)."""
    start = 0
    if trigger is not None:
        hits = [k for k, m in enumerate(frames) if trigger(m)]
        if not hits:
            return None
        start = hits[0]
    syncs = 0
    first: int | None = None
    nodes: set[int] = set()
    for m in frames[start:]:
        cob = m.arbitration_id
        if cob == SYNC_COB_ID:
            if first is not None:
                break
            syncs += 1
        elif RPDO_BASE[0] < cob < RPDO_BASE[0] + 0x80 and len(m.data) >= 2:
            cw = int.from_bytes(m.data[:2], "little")
            if cw == Controlword.QUICK_STOP:
                first = syncs if first is None else first
                nodes.add(cob - RPDO_BASE[0])
    if first is None:
        return None
    return QuickStopCycle(first, nodes)


def is_emcy_of(node: int) -> Callable[[can.Message], bool]:
    return lambda m: m.arbitration_id == EMCY_BASE + node and not m.is_error_frame


def together(rig: Rig, qs: QuickStopCycle | None, lost: set[int] | None = None) -> str:
    """Whether every drive but `lost` got its quick stop in the first cycle, in words."""
    nodes = {x.node_id for x in rig.config.hw.drives.motors} - (lost or set())
    if qs is None:
        return "no quick stop RPDO seen"
    if nodes <= qs.nodes_in_first_cycle:
        return f"yes: {len(nodes)} in one cycle ({qs.syncs_to_quick_stop} SYNC after the trigger)"
    return f"no: {sorted(qs.nodes_in_first_cycle)} first"


@dataclass
class FaultRow:
    """One row of the fault table (times in s)."""

    fault: str
    detected_s: float
    safe_stop_s: float
    spread_s: float
    together: str
    recovery: str
    recovery_s: float
    load: tuple[float, float, float] = field(default_factory=loadavg)
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(
        cls,
        m: StopMeasurement,
        *,
        fault: str,
        together: str,
        recovery: str,
        recovery_s: float,
        detected: bool = True,
        **extra: Any,
    ) -> FaultRow:
        """The row of measurement `m` (in `extra["measurement"]`, beside `extra`); detected:
        the host saw the fault (else detected_s is nan: the drives stopped on their own)."""
        return cls(
            fault=fault,
            detected_s=m.detected_s if detected else math.nan,
            safe_stop_s=m.time_to_safe_stop,
            spread_s=m.spread,
            together=together,
            recovery=recovery,
            recovery_s=recovery_s,
            extra={"measurement": m, **extra},
        )
