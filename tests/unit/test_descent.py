"""The descent's rules (issue 14): tested ranges, the stall/divergence monitor and its
fallback, the classic PF, MPC's line search and over-speed penalty, h following the rate."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from ppf_driver.cli import main
from ppf_driver.core import Undercarriage
from ppf_driver.core.controllers import (
    ClassicPfController,
    ControllerKind,
    ControllerParams,
    DescentMonitor,
    DescentState,
    MpcController,
    PfController,
    PpfController,
    ZoneField,
    forward_pass,
    mpc_cost,
    mpc_gradient,
)
from ppf_driver.core.controllers.descent import (
    DIVERGENCE_SPEED_FACTOR,
    STALL_SECONDS,
    mpc_preconditioner,
)
from ppf_driver.errors import ConfigError
from ppf_driver.service.config import DEFAULT_CONFIG, config_from_document

UC = Undercarriage.care_o_bot_3()
PRM = ControllerParams()
ZONES = ZoneField.for_undercarriage(UC, PRM)


# ---------------------------------------------------------------------- tested ranges
@pytest.mark.parametrize(
    ("changes", "words"),
    [
        ({"horizon": 0}, ["horizon = 0", "[4, 128]"]),
        ({"horizon": 3}, ["horizon = 3"]),
        ({"horizon": 129}, ["horizon = 129"]),
        ({"iterations": 65}, ["iterations = 65", "[1, 64]"]),
        ({"iterations": 0}, ["iterations = 0"]),
        ({"alpha": -0.5}, ["alpha", "-0.5"]),
        ({"alpha": 0.0}, ["alpha", "0.0"]),
        ({"alpha": 1.5}, ["alpha = 1.5", "(0, 1]"]),
        ({"mpc_alpha": 2.0}, ["mpc_alpha = 2.0"]),
        ({"h": 0.1}, ["h = 0.1", "[0.002, 0.04]"]),
        ({"h": 0.001}, ["h = 0.001"]),
        ({"r": 11.0}, ["r = 11.0"]),
        ({"k_v_star": 1e4}, ["k_v_star = 10000.0"]),
        ({"v_max": 7.0}, ["v_max = 7.0"]),
    ],
)
def test_untested_settings_are_refused_naming_key_and_value(
    changes: dict[str, float], words: list[str]
) -> None:
    with pytest.raises(ValueError) as err:
        ControllerParams.from_toml_table(changes)
    text = str(err.value)
    assert text.startswith("controller.")
    for w in words:
        assert w in text, text


@pytest.mark.parametrize(
    "changes",
    [{"horizon": 4}, {"horizon": 128}, {"iterations": 64}, {"alpha": 1.0}, {"h": 0.002}],
)
def test_range_corners_are_accepted(changes: dict[str, float]) -> None:
    assert ControllerParams.from_toml_table(changes).to_toml_table()[next(iter(changes))] == (
        next(iter(changes.values()))
    )


# ---------------------------------------------------------------------- monitor
def test_monitor_counts_a_stall_once_per_episode() -> None:
    mon = DescentMonitor(math.pi, 0.02)
    stall_steps = mon.stall_steps
    assert stall_steps == 5  # 0.1 s at 50 Hz
    assert DescentMonitor(math.pi, 0.002).stall_steps == 50  # the same time at 500 Hz
    still = {"diverged": False, "speed": 0.0, "speed_next": 0.0, "field_speed": 1.0}
    states = [mon.judge(**still, distance=0.5) for _ in range(stall_steps + 3)]
    assert states[stall_steps - 2] is DescentState.OK
    assert states[stall_steps - 1] is DescentState.STALLED
    assert mon.stalls == 1  # one episode, however long
    assert mon.judge(**{**still, "speed": 1.0}, distance=0.5) is DescentState.OK
    for _ in range(stall_steps):
        mon.judge(**still, distance=0.5)
    assert mon.stalls == 2
    # At rest at the target, or where the field is at equilibrium: no stall.
    calm = DescentMonitor(math.pi, 0.02)
    for _ in range(3 * stall_steps):
        assert calm.judge(**still, distance=0.01) is DescentState.OK
        assert calm.judge(**{**still, "field_speed": 0.0}, distance=0.5) is DescentState.OK
    assert calm.stalls == 0


def test_monitor_detects_divergence_by_magnitude_while_finite() -> None:
    mon = DescentMonitor(math.pi, 0.02)
    fast = np.array([[DIVERGENCE_SPEED_FACTOR * math.pi * 1.01, 0.0]])
    assert mon.diverged(np.zeros(2), fast)
    assert not mon.diverged(np.zeros(2), 0.99 * fast)
    assert mon.diverged(np.array([np.nan, 0.0]), np.zeros((1, 2)))


@pytest.mark.parametrize("cls", [PpfController, MpcController])
def test_runaway_plan_falls_back_to_the_pf_law(cls: type[PpfController]) -> None:
    ctl = cls(ZONES, PRM)
    ctl._u[:] = 1e6  # a warm start far outside the model's range
    p, v, pc = np.array([0.0, 0.2]), np.array([0.5, 0.0]), np.array([0.0, 0.8])
    out = ctl.step(p, v, pc)
    assert out.state is DescentState.DIVERGED
    assert ctl.monitor.divergences == 1
    pf = PfController(ZONES, PRM).step(p, v, pc)
    np.testing.assert_allclose(out.force, pf.force)  # the bounded PF law
    assert np.all(ctl.warm_start == 0.0)  # fresh descent next step
    again = ctl.step(p, v, pc)
    assert again.state is DescentState.OK and ctl.monitor.divergences == 1


def test_stalled_descent_is_counted_and_gets_moving(monkeypatch: pytest.MonkeyPatch) -> None:
    """MPC with a 4-step horizon (0.08 s): its velocity penalty outweighs the attraction and
    its optimum barely moves from rest towards a target 0.3 rad away. The monitor calls it a
    stall after STALL_SECONDS (5 steps), counts it, and the PF fallback gets the ICM moving."""
    import ppf_driver.core.controllers.descent as descent

    prm = PRM.replace(horizon=4, mpc_r=3.0)
    pc = np.array([0.0, 0.3])

    def run() -> tuple[MpcController, list[DescentState], np.ndarray]:
        ctl = MpcController(ZONES, prm)
        p, v, states = np.zeros(2), np.zeros(2), []
        for _ in range(40):
            out = ctl.step(p, v, pc)
            states.append(out.state)
            p, v = p + prm.h * v, v + prm.h / prm.m * out.force
        return ctl, states, p

    ctl, states, p = run()
    assert states.index(DescentState.STALLED) == round(STALL_SECONDS / prm.h) - 1
    assert ctl.monitor.stalls >= 1
    monkeypatch.setattr(descent, "STALL_SECONDS", 1e9)  # the same run without the monitor
    plain, plain_states, p_plain = run()
    assert plain.monitor.stalls == 0 and DescentState.STALLED not in plain_states
    assert p[1] > p_plain[1] + 0.05  # the fallback made progress the stalled descent did not


# ---------------------------------------------------------------------- baselines
def test_classic_pf_clips_only_the_attraction() -> None:
    # Next to a singular point the repulsion alone asks for far more than v_max.
    near = np.array(ZONES.points[0]) + np.array([0.0, 0.1])
    pc = near + np.array([0.0, 0.01])
    v = np.zeros(2)
    classic = ClassicPfController(ZONES, PRM).step(near, v, pc).force / PRM.k_v
    ours = PfController(ZONES, PRM).step(near, v, pc).force / PRM.k_v
    assert np.hypot(*ours) <= PRM.v_max + 1e-9
    assert np.hypot(*classic) > 3 * PRM.v_max
    # Away from the zones they are the same law.
    far, target = np.array([0.0, 0.0]), np.array([0.0, 0.3])
    np.testing.assert_allclose(
        ClassicPfController(ZONES, PRM).step(far, v, target).force,
        PfController(ZONES, PRM).step(far, v, target).force,
    )


def test_mpc_line_search_lowers_the_cost_every_iteration() -> None:
    prm = PRM.replace(k_v_star=100.0, mpc_r=0.3)
    ctl = MpcController(ZONES, prm)
    p, v, pc = np.array([0.0, 0.8]), np.zeros(2), np.array([3.0, 1.23])
    # The cost after each accepted step, from the controller's own descent:
    u = np.zeros((prm.horizon, 2))
    prev = mpc_cost(ZONES, prm, p, v, u, pc)
    pre = mpc_preconditioner(prm.horizon, prm.k_p, prm.k_v, prm.mpc_r, ctl._pu, ctl._vu)
    for _ in range(5):
        pp, vv = forward_pass(p, v, u, prm.h, prm.m)
        d = pre @ mpc_gradient(ZONES, prm, pp, vv, u, pc)
        t = 1.0
        while mpc_cost(ZONES, prm, p, v, u - t * d, pc) > prev and t > 1e-4:
            t *= 0.5
        u = u - t * d
        cost = mpc_cost(ZONES, prm, p, v, u, pc)
        assert cost <= prev
        prev = cost
    # The controller's own step (same descent with its Armijo rule) ends no higher.
    out = ctl.step(p, v, pc)
    assert out.state is DescentState.OK
    mine = np.vstack([out.force[None, :], ctl.warm_start[:-1]])
    assert mpc_cost(ZONES, prm, p, v, mine, pc) <= mpc_cost(
        ZONES, prm, p, v, np.zeros_like(mine), pc
    )


def test_mpc_over_speed_penalty_slows_the_plan() -> None:
    p, v, pc = np.array([0.0, 0.0]), np.zeros(2), np.array([2.5, 0.0])

    def peak_speed(k_v_star: float) -> float:
        prm = PRM.replace(k_v_star=k_v_star, mpc_r=0.01, k_v=0.5, iterations=16)
        ctl = MpcController(ZONES, prm)
        q, w, top = p.copy(), v.copy(), 0.0
        for _ in range(50):
            out = ctl.step(q, w, pc)
            q, w = q + prm.h * w, w + prm.h / prm.m * out.force
            top = max(top, float(np.hypot(*w)))
        return top

    free, penalised = peak_speed(0.0), peak_speed(1000.0)
    assert penalised < free
    assert penalised < 1.3 * PRM.v_max


# ---------------------------------------------------------------------- rate and service
def _doc() -> dict:
    return tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))


def test_prediction_step_follows_the_service_rate() -> None:
    doc = _doc()
    doc["service"] = {**doc.get("service", {}), "rate_hz": 100.0}
    assert config_from_document(doc).controller.h == pytest.approx(0.01)
    doc["controller"] = {**doc.get("controller", {}), "h": 0.02}
    with pytest.raises(ConfigError, match=r"controller.h = 0.02 differs.*0.01 s"):
        config_from_document(doc)
    doc["controller"]["h"] = 0.01
    assert config_from_document(doc).controller.h == pytest.approx(0.01)
    doc = _doc()
    doc["service"] = {**doc.get("service", {}), "rate_hz": 600.0}
    with pytest.raises(ConfigError, match=r"service.rate_hz = 600.*h = 0.00166"):
        config_from_document(doc)


@pytest.mark.parametrize("rate", [2.0, 10.0])
def test_below_the_tested_rates_h_is_held_at_the_longest_tested_step(
    rate: float, caplog: pytest.LogCaptureFixture
) -> None:
    """The vcan tests run the service at 1-5 Hz under CPU emulation: it must start there."""
    doc = _doc()
    doc["service"] = {**doc.get("service", {}), "rate_hz": rate}
    k = 50.0 / rate  # time-scaled gains, as the vcan rig uses, keep the servo stable
    servo = dict(doc["undercarriage"]["steer_servo"])
    servo.update(virtual_mass=servo["virtual_mass"] * k**2, damping=servo["damping"] * k)
    doc["undercarriage"] = {**doc["undercarriage"], "steer_servo": servo}
    doc["controller"] = {
        **doc.get("controller", {}),
        "rho_mass": 0.2 * k**2,
        "rho_damping": 4.0 * k,
        "m": 0.25 * k**2,
        "k_v": 4.0 * k,
    }
    with caplog.at_level("WARNING"):
        config = config_from_document(doc)
    assert config.controller.h == pytest.approx(0.04)
    assert f"service.rate_hz = {rate:g} is below the tested loop rates" in caplog.text
    doc["controller"] = {**doc.get("controller", {}), "h": 0.02}  # explicit: must match
    with pytest.raises(ConfigError, match=r"controller.h = 0.02 differs"):
        config_from_document(doc)


@pytest.mark.parametrize("kind", ["mpc", "pf-classic"])
def test_service_refuses_study_baselines(kind: str) -> None:
    doc = _doc()
    doc["service"] = {**doc.get("service", {}), "controller": kind}
    with pytest.raises(ConfigError, match=rf"service.controller = '{kind}': a study baseline"):
        config_from_document(doc)


def test_simulate_rate_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    trace = tmp_path / "t.csv"
    assert main(["simulate", "--rate", "100", "--hold", "1", "--trace", str(trace)]) == 0
    rows = trace.read_text().splitlines()
    assert len(rows) == 1 + 4 * 100  # 1 s holds at 100 Hz
    assert float(rows[2].split(",")[0]) == pytest.approx(0.01)
    capsys.readouterr()
    assert main(["simulate", "--rate", "1000"]) == 2
    assert "--rate" in capsys.readouterr().out
    cfg = tmp_path / "h.toml"
    cfg.write_text("[controller]\nh = 0.01\n")
    assert main(["simulate", "--config", str(cfg)]) == 2
    assert "controller.h = 0.01" in capsys.readouterr().out
    assert main(["simulate", "--config", str(cfg), "--rate", "100", "--hold", "1"]) == 0


def test_simulate_runs_the_classic_pf(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--controller", "pf-classic", "--hold", "1"]) == 0
    assert "fig5 / pf-classic" in capsys.readouterr().out
    assert ControllerKind("pf-classic") is ControllerKind.PF_CLASSIC


def test_trust_rule_keeps_the_plan_from_speeding_up(monkeypatch: pytest.MonkeyPatch) -> None:
    """A fast start (8 rad/s, above the trust bound 2*v_max) with a long horizon: the full
    nominal step would plan faster still; the line search by magnitude halves it."""
    import ppf_driver.core.controllers.ppf as ppf_module
    from ppf_driver.core.controllers.descent import TRUST_SPEED_FACTOR

    prm = ControllerParams(horizon=128, r=0.0, alpha=1.0)
    zones = ZoneField.for_undercarriage(UC, prm)
    p, v = np.array([2.40069737, 0.34052888]), np.array([-7.66036032, 2.31567745])
    pc = np.array([1.73080637, 0.15976894])

    def plan(trust_factor: float) -> tuple[DescentState, float]:
        monkeypatch.setattr(ppf_module, "TRUST_SPEED_FACTOR", trust_factor)
        ctl = PpfController(zones, prm)
        res = ctl.step(p, v, pc)  # from a zero warm start: the plan before the step is v
        u = np.vstack([res.force[None, :], ctl.warm_start[:-1]])  # the plan's inputs
        return res.state, float(np.max(np.hypot(*forward_pass(p, v, u, prm.h, prm.m)[1].T)))

    start = float(np.hypot(*v))
    state, _ = plan(math.inf)  # no trust bound
    assert state is DescentState.DIVERGED  # the full step plans beyond 4*v_max
    state, peak = plan(TRUST_SPEED_FACTOR)
    assert state is DescentState.OK
    assert peak <= max(start, TRUST_SPEED_FACTOR * prm.v_max) + 1e-9


@pytest.mark.parametrize("horizon", [4, 32, 128])
def test_one_full_step_solves_the_nominal_model(horizon: int) -> None:
    """No zones (eta 0), no clip (a near target): the direction is linear in u and P is its
    Jacobian, so one iteration with alpha = 1 lands on its zero, at any horizon."""
    from ppf_driver.core.controllers import ppf_direction

    prm = ControllerParams(horizon=horizon, iterations=1, alpha=1.0, eta=0.0, r=0.2)
    zones = ZoneField.for_undercarriage(UC, prm)
    ctl = PpfController(zones, prm)
    p, v, pc = np.array([0.1, 0.2]), np.array([0.3, -0.1]), np.array([0.15, 0.25])
    out = ctl.step(p, v, pc)
    u = np.vstack([out.force[None, :], ctl.warm_start[:-1]])
    pp, vv = forward_pass(p, v, u, prm.h, prm.m)
    g = ppf_direction(zones, prm, pp, vv, u, pc)
    assert np.max(np.abs(g)) < 1e-9 * max(1.0, float(np.max(np.abs(u))))
    # while the plain step of the old descent is far from it after one iteration
    u0 = np.zeros((horizon, 2))
    p0, v0 = forward_pass(p, v, u0, prm.h, prm.m)
    g0 = ppf_direction(zones, prm, p0, v0, u0, pc)
    u1 = u0 - 0.06 * g0
    p1, v1 = forward_pass(p, v, u1, prm.h, prm.m)
    assert np.max(np.abs(ppf_direction(zones, prm, p1, v1, u1, pc))) > 1e-3
