"""The comparison protocol: sequences, the slip metric and the score (issue 14)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ppf_driver.core import Undercarriage, twist_from_icm, wheel_states_from_twist
from ppf_driver.core.controllers import ControllerKind, ControllerParams, ZoneField
from ppf_driver.core.slip import slip_fit
from ppf_driver.sim.closed_loop import simulate
from ppf_driver.sim.scenarios import fig5
from testkit.tuning import run_figures, sequences

UC = Undercarriage.care_o_bot_3()


def test_sequences_are_seeded_outside_the_zones_and_differ_by_seed() -> None:
    zones = ZoneField.for_undercarriage(UC, ControllerParams())
    train, again, held = sequences(1, 3, UC), sequences(1, 3, UC), sequences(2, 3, UC)
    assert [s.sections for s in train] == [s.sections for s in again]
    targets = {s.target for sc in train for s in sc.sections[1:]}
    assert targets.isdisjoint({s.target for sc in held for s in sc.sections[1:]})
    for sc in train + held:
        assert len(sc.sections) == 5 and sc.sections[0].target == (0.5, 0.0, 0.0)
        pts = np.array([s.target[1:] for s in sc.sections[1:]])
        assert np.all(zones.distances(pts) >= zones.r_0)


def test_slip_is_zero_for_wheels_on_one_icm_and_not_for_a_fighting_wheel() -> None:
    trace = simulate(fig5(hold=1.0), ControllerKind.PPF)
    k = len(trace.t) - 1
    twist = twist_from_icm(np.array([0.5, 0.0, -1.4]), UC.d_max)
    steer, unit = wheel_states_from_twist(UC, twist, trace.steer_target[k], trace.steer_meas[k])
    drive = unit  # the rolling rates of rho = 1 m/s; the wheels do not steer: drive = rolling
    steady = dataclasses.replace(
        trace,
        t=np.array([0.0, 0.02]),
        steer_meas=np.array([steer, steer]),
        steer_rate_meas=np.zeros((2, UC.num_wheels)),
        drive_rate_meas=np.array([drive, drive]),
    )
    assert np.max(steady.slip_residual) < 1e-9
    fight = drive.copy()
    fight[0] = -fight[0]
    fighting = dataclasses.replace(steady, drive_rate_meas=np.array([fight, fight]))
    assert np.min(fighting.slip_residual) > 0.01
    _, rms = slip_fit(UC, fighting.steer_meas, fighting.steer_rate_meas, fighting.drive_rate_meas)
    assert np.array_equal(rms, fighting.slip_residual)


def test_score_counts_unsettled_moves_as_the_hold() -> None:
    prm = ControllerParams()
    good = run_figures(simulate(fig5(), ControllerKind.PPF, prm), UC, prm)
    assert good.unsettled == 0 and good.score == pytest.approx(good.settle_sum)
    assert good.too_close == 0 and good.min_zone_distance >= 0.5
    short = run_figures(simulate(fig5(hold=0.5), ControllerKind.PPF, prm), UC, prm)
    assert short.unsettled >= 2  # half a second is too short for b -> c and c -> d
    assert short.score >= 0.5 * short.unsettled


def test_tuning_budget_is_equal_and_distinct_per_controller() -> None:
    """Every controller gets the same number of distinct settings, its default first (the
    default is usually an earlier run's draw: counted twice, its score would double)."""
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "tune_controllers.py"
    spec = importlib.util.spec_from_file_location("tune_controllers", path)
    assert spec is not None and spec.loader is not None
    tune = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tune)
    default = ControllerParams().to_toml_table()
    for kind in tune.KINDS:
        chosen = tune.settings(kind, tune.BUDGET, tune.TRAIN_SEED)
        assert len(chosen) == tune.BUDGET
        assert len({json.dumps(c, sort_keys=True) for c in chosen}) == tune.BUDGET
        assert chosen[0] == {k: float(default[k]) for k in tune.SPACES[kind]}
