"""Per-section figures of a closed-loop trace (what the issue asks to report).

settle_time: s from the section start until the commanded (phi, theta) is within `tolerance`
    (rad, wrapped distance) of the section's target and stays there to the section end (NaN:
    never settled); peak_steer_rate: max |steering-rate demand| of any wheel (rad/s);
    over_limit_share: share of steps where any wheel's demand exceeds the limit;
    min_zone_distance: smallest elliptic distance of the commanded ICM to a singular point;
    reversals: sign changes of phi' and theta' (counted with a dead band, summed).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ppf_driver.core import icm_distance
from ppf_driver.core.angles import wrap_angle
from ppf_driver.core.controllers import ZoneField
from ppf_driver.core.slip import great_circle, icm_disagreement, icm_fit, steer_inconsistency
from ppf_driver.sim.closed_loop import Trace

SETTLE_TOLERANCE = 0.05
REVERSAL_DEAD_BAND = 0.1  # rad/s


@dataclass(frozen=True)
class SectionMetrics:
    section: str
    settle_time: float
    peak_steer_rate: float
    over_limit_share: float
    min_zone_distance: float
    reversals: int

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def count_reversals(rate: np.ndarray, dead_band: float = REVERSAL_DEAD_BAND) -> int:
    """Sign changes of `rate` (T,), ignoring samples with |rate| <= dead_band."""
    signs = np.sign(rate[np.abs(rate) > dead_band])
    return int(np.count_nonzero(signs[1:] != signs[:-1]))


def settle_time(
    t: np.ndarray, phi_theta: np.ndarray, target: np.ndarray, tolerance: float
) -> float:
    """Time from t[0] after which the distance stays within tolerance (NaN if it never does)."""
    inside = icm_distance(phi_theta, target) <= tolerance
    if not inside[-1]:
        return math.nan
    outside = np.flatnonzero(~inside)
    first = 0 if outside.size == 0 else int(outside[-1]) + 1
    return float(t[first] - t[0])


def section_metrics(
    trace: Trace,
    zones: ZoneField,
    steer_rate_limit: float,
    tolerance: float = SETTLE_TOLERANCE,
) -> list[SectionMetrics]:
    """One entry per section, in order."""
    out = []
    dists = np.min(zones.distances(trace.icm[:, 1:]), axis=1)
    for index, name in enumerate(trace.sections):
        rows = trace.section == index
        if not np.any(rows):
            continue
        t = trace.t[rows]
        demand = np.abs(trace.steer_rate_demand[rows])
        rate = trace.icm_rate[rows]
        out.append(
            SectionMetrics(
                section=name,
                settle_time=settle_time(
                    t, trace.icm[rows, 1:], trace.target_used[rows, 1:], tolerance
                ),
                peak_steer_rate=float(np.max(demand)),
                over_limit_share=float(np.mean(np.any(demand > steer_rate_limit, axis=1))),
                min_zone_distance=float(np.min(dists[rows])),
                reversals=count_reversals(rate[:, 1]) + count_reversals(rate[:, 2]),
            )
        )
    return out


def total_metrics(sections: list[SectionMetrics], skip: tuple[str, ...] = ()) -> SectionMetrics:
    """All sections (except `skip`) together: settle times summed (NaN if any is NaN)."""
    use = [s for s in sections if s.section not in skip]
    n = len(use)
    return SectionMetrics(
        section="total",
        settle_time=float(sum(s.settle_time for s in use)),
        peak_steer_rate=max(s.peak_steer_rate for s in use),
        over_limit_share=float(sum(s.over_limit_share for s in use) / n),
        min_zone_distance=min(s.min_zone_distance for s in use),
        reversals=sum(s.reversals for s in use),
    )


@dataclass(frozen=True)
class AgreementMetrics:
    """Do the measured wheels agree on one rigid motion (a whole run, or one section)?

    slip_p99 (m/s): 99th percentile of the trace's `slip_residual`; slip_over_share: share of
    steps with slip above `SLIP_REPORT_LEVEL`; inconsistency_p99 (rad): 99th percentile of the
    measured angles' `steer_inconsistency`; max_steer_rate_meas (rad/s): largest measured
    |steering rate| of any wheel; settle_time (s, summed): of the commanded ICM;
    settle_measured (s, summed): of the ICM the measured angles fit (`measured_settle_time`);
    lower_bound (s): the sum over the sections of great-circle distance between consecutive
    targets / v_max.
    """

    run: str
    slip_p99: float
    slip_over_share: float
    inconsistency_p99: float
    max_steer_rate_meas: float
    settle_time: float
    settle_measured: float
    lower_bound: float

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


#: Slip level (m/s) whose share of steps is reported (the issue's "steps > 20 mm/s").
SLIP_REPORT_LEVEL = 0.020


def measured_icm(trace: Trace) -> np.ndarray:
    """(T, 2): the (phi, theta) the measured steering angles fit best, as the representation
    (it or its antipode: angles alone cannot tell them apart) nearer the target used."""
    fit, _ = icm_fit(trace.undercarriage, trace.steer_meas)
    other = np.stack([wrap_angle(fit[:, 0] + np.pi), -fit[:, 1]], axis=-1)
    target = trace.target_used[:, 1:]
    use_other = icm_distance(other, target) < icm_distance(fit, target)
    return np.where(use_other[:, None], other, fit)


def measured_settle_times(trace: Trace, tolerance: float = SETTLE_TOLERANCE) -> list[float]:
    """Per section: settle time (s, as `settle_time`) of the ICM of the measured angles."""
    meas = measured_icm(trace)
    out = []
    for index in range(len(trace.sections)):
        rows = trace.section == index
        if not np.any(rows):
            out.append(math.nan)
            continue
        out.append(settle_time(trace.t[rows], meas[rows], trace.target_used[rows, 1:], tolerance))
    return out


def section_lower_bounds(trace: Trace, v_max: float, projective: bool) -> list[float]:
    """Per section: great-circle angle from the previous target (the start ICM for the
    first) to this one, over v_max (s); modulo the antipode when `projective`."""
    out = []
    prev = trace.icm[0, 1:]
    for index in range(len(trace.sections)):
        rows = np.flatnonzero(trace.section == index)
        if rows.size == 0:
            out.append(0.0)
            continue
        target = trace.target_used[rows[-1], 1:]
        dist = icm_disagreement(prev, target) if projective else great_circle(prev, target)
        out.append(float(dist) / v_max)
        prev = target
    return out


def agreement_metrics(
    trace: Trace,
    run: str,
    sections: list[SectionMetrics],
    v_max: float,
    *,
    projective: bool,
    skip: tuple[str, ...] = (),
) -> AgreementMetrics:
    """The whole run's figures from the measured columns of `trace`."""
    uc = trace.undercarriage
    slip = trace.slip_residual
    incons = steer_inconsistency(uc, trace.steer_meas)
    bounds = section_lower_bounds(trace, v_max, projective)
    measured = measured_settle_times(trace)
    use = [i for i, s in enumerate(sections) if s.section not in skip]
    return AgreementMetrics(
        run=run,
        slip_p99=float(np.percentile(slip, 99)),
        slip_over_share=float(np.mean(slip > SLIP_REPORT_LEVEL)),
        inconsistency_p99=float(np.percentile(incons, 99)),
        max_steer_rate_meas=float(np.max(np.abs(trace.steer_rate_meas))),
        settle_time=float(sum(sections[i].settle_time for i in use)),
        settle_measured=float(sum(measured[i] for i in use)),
        lower_bound=float(sum(bounds[i] for i in use)),
    )
