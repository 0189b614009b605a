"""The ICM controllers: parameters, zones across the seam, costates, convergence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ppf_driver.core import Undercarriage, singular_points
from ppf_driver.core.controllers import (
    ControllerKind,
    ControllerParams,
    HorizonController,
    MpcController,
    PpfController,
    ZoneField,
    forward_pass,
    make_controller,
    mpc_cost,
    mpc_gradient,
    ppf_direction,
)
from ppf_driver.core.controllers.horizon import prediction_matrix
from testkit.reference import (
    LoopPpfController,
    loop_forward_pass,
    loop_mpc_gradient,
    loop_ppf_direction,
)

UC = Undercarriage.care_o_bot_3()


def zones_for(params: ControllerParams) -> ZoneField:
    return ZoneField.for_undercarriage(UC, params)


# ---------------------------------------------------------------------- parameters
def test_params_round_trip_and_defaults_valid() -> None:
    prm = ControllerParams()
    table = prm.to_toml_table()
    assert isinstance(table["horizon"], int) and table["horizon"] == 32
    assert ControllerParams.from_toml_table(table) == prm
    changed = ControllerParams.from_toml_table({"alpha": 0.01, "horizon": 16})
    assert changed.alpha == 0.01 and changed.horizon == 16 and changed.k_p == prm.k_p


@pytest.mark.parametrize(
    ("table", "words"),
    [
        ({"alpha_typo": 1.0}, ["alpha_typo"]),
        ({"k_p": -1.0}, ["k_p", "-1.0"]),
        ({"horizon": 2.5}, ["horizon", "2.5"]),
        ({"iterations": 0}, ["iterations", "0"]),
        ({"eta": float("nan")}, ["eta", "nan"]),
        ({"v_max": "fast"}, ["v_max", "fast"]),
    ],
)
def test_params_errors_name_key_and_value(table: dict[str, object], words: list[str]) -> None:
    with pytest.raises(ValueError) as err:
        ControllerParams.from_toml_table(table, where="cfg.toml: controller")
    text = str(err.value)
    assert "cfg.toml: controller" in text
    for word in words:
        assert word in text


def test_zone_wider_than_half_circle_rejected() -> None:
    with pytest.raises(ValueError, match="a\\*r_0"):
        ZoneField(np.array([[0.0, 0.0]]), eta=1.0, r_0=1.0, a=3.2, b=0.5)


# ---------------------------------------------------------------------- zones
SEAM_ZONES = ZoneField(np.array([[3.0, 0.2], [-2.0, -0.5]]), eta=8.0, r_0=1.0, a=0.75, b=0.45)


def test_distance_wraps_across_the_seam() -> None:
    d = SEAM_ZONES.distances(np.array([[-3.1, 0.2], [3.1, 0.2]]))
    gap = 2 * math.pi - 6.1  # from -3.1 across the seam to 3.0
    assert d[0, 0] == pytest.approx(gap / 0.75)
    assert d[1, 0] == pytest.approx(0.1 / 0.75)
    assert SEAM_ZONES.potential(np.array([[-3.1, 0.2]]))[0] > 0.0


def test_zone_force_points_away_across_the_seam() -> None:
    # phi = -3.0 lies 0.28 rad past the zone at phi = 3.0 (across the seam): the repulsion
    # pushes on in that direction, towards -2.9 (increasing phi), not back through phi = 0.
    force = SEAM_ZONES.force(np.array([[-3.0, 0.2]]), np.array([-3.0, 0.2]), 16.0)
    assert force[0, 0] > 1.0
    assert abs(force[0, 1]) < 1e-9
    mirrored = SEAM_ZONES.force(np.array([[2.7, 0.2]]), np.array([2.7, 0.2]), 16.0)
    assert mirrored[0, 0] < -1.0  # the other side: also away from 3.0


@pytest.mark.parametrize("zones", [SEAM_ZONES, zones_for(ControllerParams())])
def test_zone_gradient_matches_finite_differences(zones: ZoneField) -> None:
    rng = np.random.default_rng(3)
    centres = zones.points[rng.integers(0, zones.points.shape[0], 40)]
    p = centres + rng.uniform(-0.6, 0.6, size=(40, 2))
    p[:5, 0] = rng.uniform(3.0, 3.3, 5)  # near and beyond the seam (unwrapped phi)
    grad = zones.gradient(p)
    eps = 1e-6
    for c in range(2):
        step = np.zeros(2)
        step[c] = eps
        fd = (zones.potential(p + step) - zones.potential(p - step)) / (2 * eps)
        np.testing.assert_allclose(grad[:, c], fd, rtol=1e-5, atol=1e-4)
    assert np.any(np.abs(grad) > 1.0)  # the sample does reach into zones


def test_zones_of_care_o_bot_3() -> None:
    zones = zones_for(ControllerParams())
    np.testing.assert_allclose(zones.points, singular_points(UC))
    assert np.all(zones.distances(zones.points).diagonal() == 0.0)


# ---------------------------------------------------------------------- model
def test_forward_pass_forms_agree() -> None:
    rng = np.random.default_rng(0)
    u = rng.normal(size=(20, 2))
    p0, v0 = np.array([0.3, -0.2]), np.array([1.0, 0.5])
    p, v = forward_pass(p0, v0, u, 0.02, 0.25)
    pl, vl = loop_forward_pass(p0, v0, u, 0.02, 0.25)
    np.testing.assert_allclose(p, pl, atol=1e-12)
    np.testing.assert_allclose(v, vl, atol=1e-12)
    pv = prediction_matrix(20, 0.02, 0.25) @ np.vstack([u, p0, v0])
    np.testing.assert_allclose(pv[:21], p, atol=1e-12)
    np.testing.assert_allclose(pv[21:], v, atol=1e-12)


# ---------------------------------------------------------------------- costates
@pytest.mark.parametrize(
    ("p0", "v0", "target"),
    [
        ((0.6, 0.5), (0.8, 0.9), (2.5, 1.2)),  # runs through the zone at (0.904, 0.785)
        ((2.9, 0.6), (4.0, -1.0), (-2.9, 0.6)),  # across the seam, above v_max at start
    ],
)
def test_mpc_costates_match_finite_differences(p0: tuple, v0: tuple, target: tuple) -> None:
    prm = ControllerParams(k_v_star=10.0, mpc_r=0.3, horizon=24)
    zones = zones_for(prm)
    rng = np.random.default_rng(7)
    u = rng.normal(scale=2.0, size=(24, 2))
    p0a, v0a, pc = np.array(p0), np.array(v0), np.array(target)
    p, v = forward_pass(p0a, v0a, u, prm.h, prm.m)
    assert np.min(zones.distances(p)) < 1.0  # zones are active on this trajectory
    grad = mpc_gradient(zones, prm, p, v, u, pc)
    fd = np.zeros_like(u)
    eps = 1e-6
    for k in range(u.shape[0]):
        for c in range(2):
            up, um = u.copy(), u.copy()
            up[k, c] += eps
            um[k, c] -= eps
            fd[k, c] = (
                mpc_cost(zones, prm, p0a, v0a, up, pc) - mpc_cost(zones, prm, p0a, v0a, um, pc)
            ) / (2 * eps)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * np.max(np.abs(fd)))
    np.testing.assert_allclose(grad, loop_mpc_gradient(zones, prm, p, v, u, pc), atol=1e-9)


def test_ppf_costates_follow_the_recurrence() -> None:
    prm = ControllerParams(r=0.5, horizon=16)
    zones = zones_for(prm)
    rng = np.random.default_rng(11)
    u = rng.normal(size=(16, 2))
    p, v = forward_pass(np.array([0.4, 0.5]), np.array([1.0, 0.0]), u, prm.h, prm.m)
    pc = np.array([2.0, 1.2])
    g = ppf_direction(zones, prm, p, v, u, pc)
    np.testing.assert_allclose(g, loop_ppf_direction(zones, prm, p, v, u, pc), atol=1e-12)
    # Direct: g[N-1] = r*u[N-1] + (h/m)*k_v*(v[N] - v_bar[N]).
    force = zones.force(p[-1:], pc, prm.k_p)[0]
    v_eq = force / prm.k_v
    v_bar = v_eq * min(1.0, prm.v_max / np.linalg.norm(v_eq))
    expect = prm.r * u[-1] + prm.h / prm.m * prm.k_v * (v[-1] - v_bar)
    np.testing.assert_allclose(g[-1], expect, atol=1e-12)


@pytest.mark.parametrize("r", [0.0, 0.7])
def test_fused_ppf_step_equals_readable_and_loop_forms(r: float) -> None:
    prm = ControllerParams(r=r, alpha=0.05)
    zones = zones_for(prm)
    fused, readable = PpfController(zones, prm), PpfController(zones, prm)
    loop = LoopPpfController(zones, prm)
    p, v, pc = np.array([2.9, 0.6]), np.array([0.3, -0.2]), np.array([-3.0, 1.23])
    for _ in range(5):
        a = fused.step(p, v, pc)
        b = HorizonController.step(readable, p, v, pc)
        force, predicted = loop.step(p, v, pc)
        np.testing.assert_allclose(a.force, b.force, atol=1e-10)
        np.testing.assert_allclose(a.force, force, atol=1e-10)
        np.testing.assert_allclose(a.predicted, predicted, atol=1e-10)
        p, v = p + prm.h * v, v + prm.h / prm.m * a.force


def test_receding_horizon_shifts_the_warm_start() -> None:
    prm = ControllerParams(horizon=8)
    ctl = MpcController(zones_for(prm), prm)
    p, v, pc = np.zeros(2), np.zeros(2), np.array([0.0, 0.5])
    ctl.step(p, v, pc)
    first = ctl.warm_start
    assert np.any(first != 0.0)
    np.testing.assert_array_equal(first[-1], first[-2])  # last element repeated
    ctl.reset()
    assert np.all(ctl.warm_start == 0.0)


# ---------------------------------------------------------------------- convergence
def run_model(
    kind: ControllerKind, start: tuple, target: tuple, seconds: float = 8.0
) -> np.ndarray:
    prm = ControllerParams()
    ctl = make_controller(kind, zones_for(prm), prm)
    p, v = np.array(start, dtype=float), np.zeros(2)
    pc = np.array(target, dtype=float)
    path = [p.copy()]
    for _ in range(round(seconds / prm.h)):
        step = ctl.step(p, v, pc)
        p, v = p + prm.h * v, v + prm.h / prm.m * step.force
        p[0] = (p[0] + math.pi) % (2 * math.pi) - math.pi
        path.append(p.copy())
    return np.array(path)


@pytest.mark.parametrize("kind", list(ControllerKind))
@pytest.mark.parametrize(
    ("start", "target"),
    [((0.0, 0.0), (0.0, 0.8)), ((0.0, 0.8), (3.0, 1.23)), ((0.2, -0.3), (-1.5, 0.0))],
)
def test_each_controller_converges(kind: ControllerKind, start: tuple, target: tuple) -> None:
    path = run_model(kind, start, target)
    end = path[-1]
    err = math.hypot(math.remainder(end[0] - target[0], 2 * math.pi), end[1] - target[1])
    assert err < 0.01, f"{kind}: ended at {end}, target {target}"
    assert np.linalg.norm(path[-1] - path[-2]) < 1e-3  # at rest


@pytest.mark.parametrize("kind", list(ControllerKind))
def test_each_controller_takes_the_short_way_across_the_seam(kind: ControllerKind) -> None:
    path = run_model(kind, (2.9, 0.0), (-2.9, 0.0), seconds=4.0)
    assert np.all(np.abs(path[:, 0]) > 2.5), "went the long way round through phi = 0"
    assert path[-1][0] == pytest.approx(-2.9, abs=0.01)


def test_defaults_file_matches_the_dataclass() -> None:
    import tomllib
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "config" / "controller_defaults.toml"
    table = tomllib.loads(path.read_text(encoding="utf-8"))["controller"]
    assert ControllerParams.from_toml_table(table) == ControllerParams()
    assert set(table) == set(ControllerParams().to_toml_table())
