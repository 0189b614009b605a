"""The tuning/evaluation protocol of the controller comparison, used by
benchmarks/tune_controllers.py and tests/unit/test_protocol.py (so in testkit, not shipped).

See docs/controllers.md, "Tuning and the held-out comparison".

Sequences: seeded random sequences of held (phi, theta) targets, each outside every zone
(elliptic distance >= r_0 from every singular point, so every controller can reach it exactly),
steered directly in the ICM space from (0, 0) as fig5 is. Training sequences and held-out
sequences come from different seeds; fig5 is held out too.

Score of a run (lower is better): for every move, its settle time, or the hold if it does not
settle within 0.05 rad before the hold ends, or the hold if any wheel's steering-rate demand
exceeds the limit during it, or the hold if the ICM comes closer than MIN_ZONE_DISTANCE (0.5,
elliptic) to a singular point (a move that violates the limit or the distance counts as failed;
the fig5 criteria of tests/unit/test_sim.py).

Measured slip: per step, the trace's slip residual (`ppf_driver.core.slip.slip_fit` of the
measured steering angles, steering rates and drive rates; m/s): the RMS residual of the 2M
no-slip equations around their least-squares twist. Zero while the wheels agree on one ICM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ppf_driver.core import Undercarriage
from ppf_driver.core.controllers import ControllerParams, ZoneField
from ppf_driver.core.slip import slip_fit
from ppf_driver.sim.closed_loop import Trace
from ppf_driver.sim.metrics import section_metrics
from ppf_driver.sim.scenarios import FIG5_HOLD, FIG5_RHO, Scenario, Section, TargetKind

THETA_RANGE = 1.4
MIN_ZONE_DISTANCE = 0.5


def random_sequence(
    rng: np.random.Generator,
    zones: ZoneField,
    name: str,
    targets: int = 4,
    hold: float = FIG5_HOLD,
) -> Scenario:
    """`targets` random (phi, theta) targets outside the zones, each held `hold` s."""
    sections = [Section("start", hold, (FIG5_RHO, 0.0, 0.0))]
    while len(sections) <= targets:
        phi = float(rng.uniform(-math.pi, math.pi))
        theta = float(rng.uniform(-THETA_RANGE, THETA_RANGE))
        if float(np.min(zones.distances(np.array([[phi, theta]])))) < zones.r_0:
            continue
        sections.append(Section(f"t{len(sections)}", hold, (FIG5_RHO, phi, theta)))
    return Scenario(
        name=name,
        kind=TargetKind.ICM,
        sections=tuple(sections),
        choose_antipode=False,
        description=f"{targets} random targets outside the zones",
    )


def sequences(seed: int, count: int, undercarriage: Undercarriage) -> list[Scenario]:
    """`count` sequences from one seed (names '<seed>-<i>')."""
    zones = ZoneField.for_undercarriage(undercarriage, ControllerParams())
    rng = np.random.default_rng(seed)
    return [random_sequence(rng, zones, f"seq{seed}-{i}") for i in range(count)]


@dataclass(frozen=True)
class RunFigures:
    """One run's figures over its moves (every section after the first)."""

    moves: int
    unsettled: int
    violating: int
    too_close: int
    min_zone_distance: float
    score: float
    settle_sum: float
    peak_demand: float
    reversals: int
    slip_mean: float
    slip_peak: float
    finite: bool


def run_figures(trace: Trace, undercarriage: Undercarriage, params: ControllerParams) -> RunFigures:
    """The protocol's figures of one closed-loop run."""
    uc = undercarriage
    zones = ZoneField.for_undercarriage(uc, params)
    finite = bool(np.all(np.isfinite(trace.icm)) and np.all(np.isfinite(trace.steer_rate_demand)))
    metrics = section_metrics(trace, zones, uc.max_steer_rate)[1:]
    hold = float(trace.t[1] - trace.t[0]) * int(np.sum(trace.section == 1))
    unsettled = violating = too_close = reversals = 0
    score = settle_sum = peak = 0.0
    for m in metrics:
        bad_settle = not math.isfinite(m.settle_time)
        over = m.over_limit_share > 0 or not math.isfinite(m.peak_steer_rate)
        close = m.min_zone_distance < MIN_ZONE_DISTANCE
        unsettled += bad_settle
        violating += over
        too_close += close
        score += hold if (bad_settle or over or close) else m.settle_time
        settle_sum += hold if bad_settle else m.settle_time
        peak = max(peak, m.peak_steer_rate if math.isfinite(m.peak_steer_rate) else math.inf)
        reversals += m.reversals
    if finite:
        _, slip = slip_fit(uc, trace.steer_meas, trace.steer_rate_meas, trace.drive_rate_meas)
    else:
        slip = np.array([math.inf])
    return RunFigures(
        moves=len(metrics),
        unsettled=unsettled,
        violating=violating,
        too_close=too_close,
        min_zone_distance=min((m.min_zone_distance for m in metrics), default=math.inf),
        score=score if finite else math.inf,
        settle_sum=settle_sum,
        peak_demand=peak,
        reversals=reversals,
        slip_mean=float(np.mean(slip)),
        slip_peak=float(np.max(slip)),
        finite=finite,
    )
