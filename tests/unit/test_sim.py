"""The closed-loop kinematic simulation: plant, trace contract, the Fig. 5 study, the seam."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from ppf_driver.cli import main
from ppf_driver.core import Undercarriage
from ppf_driver.core.controllers import ControllerKind, ControllerParams, ZoneField
from ppf_driver.core.controllers.limits import MotionLimits
from ppf_driver.sim.closed_loop import Trace, simulate, trace_header
from ppf_driver.sim.metrics import count_reversals, section_metrics, settle_time, total_metrics
from ppf_driver.sim.plant import PlantParams, WheelModulePlant
from ppf_driver.sim.scenarios import fig5, reversal_seam

UC = Undercarriage.care_o_bot_3()
PARAMS = ControllerParams()
ZONES = ZoneField.for_undercarriage(UC, PARAMS)
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def fig5_runs() -> dict[ControllerKind, Trace]:
    return {kind: simulate(fig5(), kind, PARAMS, UC) for kind in ControllerKind}


def metrics_of(trace: Trace) -> dict[str, object]:
    return {m.section: m for m in section_metrics(trace, ZONES, UC.max_steer_rate)}


# ---------------------------------------------------------------------- plant
def test_plant_enforces_rate_and_acceleration_limits() -> None:
    prm = PlantParams()
    plant = WheelModulePlant(UC, prm, np.zeros(4))
    plant.advance(np.full(4, 100.0), np.full(4, -100.0), 0.02)
    np.testing.assert_allclose(plant.steer_rate, prm.steer_max_accel * 0.02)
    np.testing.assert_allclose(plant.drive_rate, -prm.drive_max_accel * 0.02)
    for _ in range(100):
        plant.advance(np.full(4, 100.0), np.full(4, -100.0), 0.02)
    np.testing.assert_allclose(plant.steer_rate, UC.max_steer_rate)
    np.testing.assert_allclose(plant.drive_rate, -UC.max_drive_rate)


def test_plant_measurement_is_delayed() -> None:
    prm = PlantParams(delay=0.01, substep=0.005)
    plant = WheelModulePlant(UC, prm, np.zeros(4))
    plant.advance(np.full(4, 1.0), np.zeros(4), 0.02)
    meas = plant.measure()
    # 10 ms ago: two 5 ms ramp substeps into the 20 ms step.
    expect_rate = min(1.0, 2 * prm.steer_max_accel * 0.005)
    np.testing.assert_allclose(meas.steer_rate, expect_rate)
    assert np.all(meas.steer < plant.steer)
    with pytest.raises(ValueError, match="delay"):
        PlantParams(delay=0.012, substep=0.005)


# ---------------------------------------------------------------------- metrics
def test_metrics_helpers() -> None:
    assert count_reversals(np.array([0.5, 0.6, 0.05, -0.5, -0.01, 0.3, 0.2])) == 2
    t = np.arange(5) * 0.5
    pt = np.array([[0, 0], [0.5, 0], [0.01, 0], [0.2, 0], [0.01, 0]], dtype=float)
    assert settle_time(t, pt, np.zeros((5, 2)), 0.05) == pytest.approx(2.0)
    assert math.isnan(settle_time(t, pt + np.array([0.0, 1.0]), np.zeros((5, 2)), 0.05))


# ---------------------------------------------------------------------- Fig. 5
def test_ppf_meets_the_fig5_criteria(fig5_runs: dict[ControllerKind, Trace]) -> None:
    m = metrics_of(fig5_runs[ControllerKind.PPF])
    for move in ("a->b", "b->c", "c->d"):
        assert not math.isnan(m[move].settle_time), f"PPF did not settle on {move}"
        assert m[move].over_limit_share == 0.0
        assert m[move].peak_steer_rate <= UC.max_steer_rate
        assert m[move].min_zone_distance >= 0.5
    trace = fig5_runs[ControllerKind.PPF]
    assert np.max(np.abs(trace.steer_rate_demand)) <= UC.max_steer_rate


def test_ppf_is_at_least_as_fast_as_mpc_with_no_higher_peak(
    fig5_runs: dict[ControllerKind, Trace],
) -> None:
    moves = ("a",)
    ppf = total_metrics(
        section_metrics(fig5_runs[ControllerKind.PPF], ZONES, UC.max_steer_rate), moves
    )
    mpc = total_metrics(
        section_metrics(fig5_runs[ControllerKind.MPC], ZONES, UC.max_steer_rate), moves
    )
    # (MPC within the servo limits may not settle a move within the 3 s hold: NaN)
    assert math.isnan(mpc.settle_time) or ppf.settle_time <= mpc.settle_time
    assert math.isfinite(ppf.settle_time)
    # Within the servo limits the limits, not the controller, bound the peak demand (demand +
    # the servo's feedback within max_rate; the demand alone may exceed it by the feedback's
    # small share). The paper's claim of a lower peak is about the controllers themselves: it
    # is checked without the limits.
    plan_limit = 1.05 * MotionLimits.from_undercarriage(UC).steer_rate
    assert max(ppf.peak_steer_rate, mpc.peak_steer_rate) <= plan_limit
    ppf_free, mpc_free = (
        total_metrics(
            section_metrics(
                simulate(fig5(), kind, PARAMS, UC, unlimited=True), ZONES, UC.max_steer_rate
            ),
            moves,
        )
        for kind in (ControllerKind.PPF, ControllerKind.MPC)
    )
    assert ppf_free.settle_time <= mpc_free.settle_time
    assert ppf_free.peak_steer_rate <= mpc_free.peak_steer_rate


def test_pf_baseline_oscillates_or_violates(fig5_runs: dict[ControllerKind, Trace]) -> None:
    pf = total_metrics(
        section_metrics(fig5_runs[ControllerKind.PF], ZONES, UC.max_steer_rate), ("a",)
    )
    ppf = total_metrics(
        section_metrics(fig5_runs[ControllerKind.PPF], ZONES, UC.max_steer_rate), ("a",)
    )
    oscillates = pf.reversals >= 2 * max(ppf.reversals, 1)
    violates = pf.over_limit_share > 0 or pf.min_zone_distance < 0.5
    assert oscillates or violates


def test_defaults_are_the_sweep_choice() -> None:
    summary = json.loads((REPO / "benchmarks/results/tune_summary.json").read_text())
    chosen = summary["chosen"]
    assert PARAMS.alpha == chosen["ppf"]["alpha"] and PARAMS.r == chosen["ppf"]["r"]
    assert PARAMS.mpc_alpha == chosen["mpc"]["mpc_alpha"]
    assert PARAMS.mpc_r == chosen["mpc"]["mpc_r"]
    assert PARAMS.k_v_star == chosen["mpc"]["k_v_star"]


# ---------------------------------------------------------------------- reversal and seam
@pytest.mark.parametrize("kind", list(ControllerKind))
@pytest.mark.parametrize("unlimited", [False, True])
def test_reversal_seam_scenario(kind: ControllerKind, unlimited: bool) -> None:
    scenario = reversal_seam()
    trace = simulate(scenario, kind, PARAMS, UC, unlimited=unlimited)
    # The same run with every reversal and the stop replaced by "carry on as before".
    carry_on = list(scenario.sections)
    for i, sec in enumerate(carry_on):
        if sec.name in ("reverse", "reverse-2", "stop"):
            carry_on[i] = dataclasses.replace(sec, target=carry_on[i - 1].target)
    same = simulate(
        dataclasses.replace(scenario, sections=tuple(carry_on)),
        kind,
        PARAMS,
        UC,
        unlimited=unlimited,
    )
    names = list(trace.sections)
    for name in ("reverse", "reverse-2", "stop"):
        rows = trace.section == names.index(name)
        # The steering does what it would have done without the reversal (exactly) or the stop
        # (which holds the ICM where it is instead of where it was heading: MPC still creeps).
        # Within the servo and drive limits, rho' uses the drive ramps during a reversal and
        # the last creep of the ICM is slowed a little: the wheels then turn less, not more.
        tol = 1e-3 if name == "stop" else (1e-9 if unlimited else 2e-3)
        np.testing.assert_allclose(trace.steer_meas[rows], same.steer_meas[rows], atol=tol)
        np.testing.assert_allclose(trace.steer_target[rows], same.steer_target[rows], atol=tol)
        assert np.max(np.ptp(trace.steer_meas[rows], axis=0)) < 0.05
    rev = trace.section == names.index("reverse")
    assert trace.icm[rev][-1, 0] < -0.39  # rho went negative, the twist reversed
    np.testing.assert_allclose(trace.twist[rev][-1], scenario.sections[1].target, atol=5e-3)
    stop = trace.section == names.index("stop")
    assert abs(trace.icm[stop][-1, 0]) < 1e-3
    seam = trace.section == names.index("across-seam")
    phi = trace.icm[seam, 1]
    assert np.all(np.abs(phi) > 2.5)  # across +-pi, not the long way round through 0
    assert phi[0] > 0 and phi[-1] == pytest.approx(-2.75, abs=0.05)  # MPC is still on its way
    m = metrics_of(trace)
    assert all(v.min_zone_distance >= 0.5 for v in m.values())


# ---------------------------------------------------------------------- CLI
def test_simulate_command_writes_trace_and_plot(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    csv_path, png = tmp_path / "t.csv", tmp_path / "t.png"
    code = main(
        [
            "simulate",
            "--scenario",
            "fig5",
            "--controller",
            "pf",
            "--trace",
            str(csv_path),
            "--plot",
            str(png),
            "--hold",
            "1.0",
        ]
    )
    assert code == 0
    with csv_path.open() as f:
        rows = list(csv.reader(f))
    assert rows[0] == trace_header(4)
    assert rows[0][:10] == [
        "t",
        "target_phi",
        "target_theta",
        "target_rho",
        "phi",
        "theta",
        "rho",
        "vx",
        "vy",
        "wz",
    ]
    assert rows[0][10:15] == [
        "steer_cmd_1",
        "steer_rate_cmd_1",
        "drive_rate_cmd_1",
        "steer_meas_1",
        "drive_rate_meas_1",
    ]
    assert len(rows) == 1 + 4 * 50
    last = [float(x) for x in rows[-1]]
    assert last[0] == pytest.approx(3.98)
    assert last[1:3] == pytest.approx([0.0, -1.4])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "c->d" in capsys.readouterr().out


def test_simulate_command_reports_bad_config(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[controller]\nalpha = -1.0\n")
    assert main(["simulate", "--config", str(cfg)]) == 2
    out = capsys.readouterr().out
    assert "alpha" in out and "-1.0" in out and "bad.toml" in out


def test_bench_command_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "--json", "--samples", "20", "--horizons", "16"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert {x["controller"] for x in lines} == {"pf", "pf-classic", "mpc", "ppf"}
    for x in lines:
        assert x["horizon"] == 16 and x["iterations"] == 4
        assert 0 < x["median_us"] <= x["p99_us"]
