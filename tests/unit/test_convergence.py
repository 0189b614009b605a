"""The PPF converges for every configuration of the issue's matrix (issue 14, "Done when").

fig5 (3 s holds, closed loop with the wheel-module plant, 10 ms measurement delay) settles every
target within 0.05 rad before its hold ends, theta stays within +-pi/2 and nothing is ever
non-finite, for horizon 4..128, iterations 1..64 and loop rates 25..500 Hz (one knob changed at
a time from the defaults; the prediction step follows the rate), without a stall or
divergence (the monitor's fallback is never needed).
`benchmarks/bench_convergence.py` prints the same matrix as a table.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ppf_driver.core import Undercarriage
from ppf_driver.core.controllers import (
    ControllerParams,
    ZoneField,
    forward_pass,
    ppf_direction,
)
from testkit.convergence import CASES, ConvergenceCase, run_case

UC = Undercarriage.care_o_bot_3()


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_fig5_settles_every_target(case: ConvergenceCase) -> None:
    result = run_case(case, UC)
    trace = result.trace
    for name, t in result.settle.items():
        assert math.isfinite(t) and t < result.hold, f"{case.name}: {name} unsettled ({t})"
    for arr in (trace.icm, trace.icm_rate, trace.steer_rate_demand, trace.steer_rate_servo):
        assert np.all(np.isfinite(arr)), case.name
    assert np.all(np.abs(trace.icm[:, 2]) <= math.pi / 2), case.name
    assert result.counters["divergences"] == 0 and result.counters["stalls"] == 0, result.counters


def test_the_matrix_is_the_issues() -> None:
    names = {c.name for c in CASES}
    for n in (4, 8, 16, 32, 48, 64, 128):
        assert f"horizon={n}" in names
    for i in (1, 4, 16, 64):
        assert f"iterations={i}" in names
    for hz in (25, 50, 100, 200, 500):
        assert f"rate={hz}Hz" in names


def test_plain_descent_would_diverge_at_horizon_64() -> None:
    """The rule the preconditioner makes: the old un-normalised step u -= alpha*g with the
    old tuned alpha (0.06) grows without bound at horizon 64 on the nominal model."""
    prm = ControllerParams(horizon=64)
    zones = ZoneField.for_undercarriage(UC, prm)

    u = np.zeros((64, 2))
    p0, v0, pc = np.zeros(2), np.zeros(2), np.array([0.0, 0.8])
    for _ in range(40):
        p, v = forward_pass(p0, v0, u, prm.h, prm.m)
        u = u - 0.06 * ppf_direction(zones, prm, p, v, u, pc)
    assert not np.all(np.abs(u) < 1e6)
