"""The convergence matrix (docs/controllers.md, "Convergence for every configuration").

fig5 with one knob changed at a time.

Each case runs the closed-loop fig5 study (3 s holds) with the horizon, the iteration count or
the loop rate changed from the defaults; at a rate other than 50 Hz the prediction step follows
it (h = 1/rate) and the plant integrates in substeps dividing the period
(`PlantParams.for_period`). Shared by tests/unit/test_convergence.py and
benchmarks/bench_convergence.py.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from ppf_driver.core import Undercarriage
from ppf_driver.core.controllers import ControllerKind, ControllerParams, ZoneField
from ppf_driver.sim.closed_loop import Trace, simulate
from ppf_driver.sim.metrics import section_metrics
from ppf_driver.sim.plant import PlantParams
from ppf_driver.sim.scenarios import fig5

MOVES = ("a->b", "b->c", "c->d")


@dataclass(frozen=True)
class ConvergenceCase:
    """One cell: name and the changes to the defaults (horizon/iterations) and rate (Hz)."""

    name: str
    changes: dict[str, int] = field(default_factory=dict)
    rate: float = 50.0


CASES: tuple[ConvergenceCase, ...] = (
    *(ConvergenceCase(f"horizon={n}", {"horizon": n}) for n in (4, 8, 16, 32, 48, 64, 128)),
    *(ConvergenceCase(f"iterations={i}", {"iterations": i}) for i in (1, 4, 16, 64)),
    *(ConvergenceCase(f"rate={hz}Hz", rate=float(hz)) for hz in (25, 50, 100, 200, 500)),
)


@dataclass(frozen=True)
class CaseResult:
    case: ConvergenceCase
    trace: Trace
    hold: float
    settle: dict[str, float]
    peak_steer_rate: float
    max_abs_theta: float
    min_zone_distance: float
    counters: dict[str, int | str]


def run_case(
    case: ConvergenceCase,
    undercarriage: Undercarriage | None = None,
    kind: ControllerKind = ControllerKind.PPF,
    base: ControllerParams | None = None,
) -> CaseResult:
    """Run one case; the descent monitor's counters come from the controller that ran."""
    uc = undercarriage or Undercarriage.care_o_bot_3()
    dt = 1.0 / case.rate
    params = (base or ControllerParams()).replace(h=dt, **case.changes)
    scenario = fig5()
    seen: list[dict[str, int | str]] = []
    trace = simulate(
        scenario,
        kind,
        params,
        uc,
        PlantParams.for_period(dt),
        dt,
        on_finish=lambda ctl: seen.append(ctl.controller.monitor.counters()),
    )
    zones = ZoneField.for_undercarriage(uc, params)
    metrics = {m.section: m for m in section_metrics(trace, zones, uc.max_steer_rate)}
    logging.getLogger(__name__).debug("%s: %s", case.name, seen)
    return CaseResult(
        case=case,
        trace=trace,
        hold=scenario.sections[1].duration,
        settle={m: metrics[m].settle_time for m in MOVES},
        peak_steer_rate=max(metrics[m].peak_steer_rate for m in MOVES),
        max_abs_theta=float(max(abs(trace.icm[:, 2].max()), abs(trace.icm[:, 2].min()))),
        min_zone_distance=min(metrics[m].min_zone_distance for m in MOVES),
        counters=seen[-1] if seen else {},
    )


def settled_all(result: CaseResult) -> bool:
    return all(math.isfinite(t) and t < result.hold for t in result.settle.values())
