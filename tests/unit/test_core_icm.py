"""The spherical twist (ICM representation, paper eq. 2), its antipode and nearer_antipode."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from ppf_driver.core import (
    Undercarriage,
    antipode,
    icm_distance,
    icm_from_twist,
    nearer_antipode,
    twist_from_icm,
    wheel_states_from_twist,
    wrap_angle,
)

D_MAX = 0.299
COB3 = Undercarriage.care_o_bot_3()

speeds = st.floats(-2.0, 2.0, allow_nan=False)
twists = st.tuples(speeds, speeds, st.floats(-3.0, 3.0, allow_nan=False)).map(np.array)
d_maxes = st.floats(0.05, 2.0)
rhos = st.floats(1e-3, 5.0)
phis = st.floats(-math.pi, math.pi).filter(lambda p: p > -math.pi)
thetas = st.floats(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3)
signs = st.sampled_from([1.0, -1.0])


def _same_angle(a: float, b: float, tol: float = 1e-9) -> bool:
    return abs(float(wrap_angle(a - b))) < tol


@settings(deadline=None)
@given(twists, d_maxes)
def test_twist_icm_twist_round_trip_is_exact(twist: np.ndarray, d_max: float) -> None:
    """twist -> icm -> twist returns the twist (for any twist, zero included)."""
    icm = icm_from_twist(twist, d_max)
    np.testing.assert_allclose(twist_from_icm(icm, d_max), twist, rtol=1e-12, atol=1e-12)


@settings(deadline=None)
@given(rhos, phis, thetas, d_maxes)
def test_icm_twist_icm_round_trip_for_positive_rho(
    rho: float, phi: float, theta: float, d_max: float
) -> None:
    """icm -> twist -> icm returns (rho, phi, theta) for rho > 0 away from the poles."""
    back = icm_from_twist(twist_from_icm([rho, phi, theta], d_max), d_max)
    assert back[0] == pytest.approx(rho, rel=1e-12)
    assert _same_angle(back[1], phi, 1e-9)
    assert back[2] == pytest.approx(theta, abs=1e-12)


@settings(deadline=None)
@given(rhos, phis, thetas, d_maxes)
def test_negative_rho_comes_back_as_its_antipode(
    rho: float, phi: float, theta: float, d_max: float
) -> None:
    """(-rho, phi, theta) is the twist of (rho, phi + pi, -theta): icm_from_twist shows that."""
    back = icm_from_twist(twist_from_icm([-rho, phi, theta], d_max), d_max)
    assert back[0] == pytest.approx(rho, rel=1e-12)
    assert _same_angle(back[1], phi + math.pi)
    assert back[2] == pytest.approx(-theta, abs=1e-12)


@settings(deadline=None)
@given(twists, d_maxes)
@example(np.array([5e-324, 5e-324, 5e-324]), 1.0)  # subnormals: CI found a double rounding
def test_icm_ranges(twist: np.ndarray, d_max: float) -> None:
    """rho >= 0, phi in (-pi, pi], theta in [-pi/2, pi/2]; rho is the normed twist length."""
    rho, phi, theta = icm_from_twist(twist, d_max)
    assert rho >= 0.0
    assert -math.pi < phi <= math.pi
    assert -math.pi / 2 <= theta <= math.pi / 2
    vx, vy, wz = twist
    assert rho == pytest.approx(math.hypot(vx, vy, wz * d_max), rel=1e-12, abs=0)


def test_icm_of_known_twists() -> None:
    """Hand-computed values of paper eq. 2, including the phi = pi seam and pure rotations."""
    np.testing.assert_allclose(
        icm_from_twist([1.0, 1.0, 0.0], D_MAX), [math.sqrt(2), math.pi / 4, 0.0], atol=1e-15
    )
    rho, phi, theta = icm_from_twist([0.3, -0.4, 1.0], D_MAX)
    assert rho == pytest.approx(math.sqrt(0.25 + D_MAX**2))
    assert phi == pytest.approx(math.atan2(-0.4, 0.3))
    assert theta == pytest.approx(math.atan(D_MAX / 0.5))
    # Backwards: phi is +pi, never -pi, also for a negative zero vy.
    assert icm_from_twist([-1.0, 0.0, 0.0], D_MAX)[1] == math.pi
    assert icm_from_twist([-1.0, -0.0, 0.0], D_MAX)[1] == math.pi
    # Pure rotation: theta at the poles.
    assert icm_from_twist([0.0, 0.0, 2.0], D_MAX)[2] == pytest.approx(math.pi / 2)
    assert icm_from_twist([0.0, 0.0, -2.0], D_MAX)[2] == pytest.approx(-math.pi / 2)
    np.testing.assert_array_equal(icm_from_twist([0.0, 0.0, 0.0], D_MAX), [0.0, 0.0, 0.0])


def test_icm_functions_broadcast_over_leading_axes() -> None:
    rng = np.random.default_rng(3)
    batch = rng.uniform(-1, 1, size=(5, 7, 3))
    icm = icm_from_twist(batch, D_MAX)
    assert icm.shape == (5, 7, 3)
    np.testing.assert_allclose(icm[2, 4], icm_from_twist(batch[2, 4], D_MAX))
    np.testing.assert_allclose(twist_from_icm(icm, D_MAX), batch, atol=1e-12)


@settings(deadline=None)
@given(rhos, signs, phis, st.floats(-math.pi / 2, math.pi / 2), d_maxes)
def test_antipode_is_the_same_twist(
    rho: float, sign: float, phi: float, theta: float, d_max: float
) -> None:
    icm = np.array([sign * rho, phi, theta])
    other = antipode(icm)
    assert other[0] == -icm[0]
    assert _same_angle(other[1], phi + math.pi)
    assert other[2] == -theta
    assert -math.pi < other[1] <= math.pi
    np.testing.assert_allclose(
        twist_from_icm(other, d_max), twist_from_icm(icm, d_max), rtol=1e-12, atol=1e-12
    )
    back = antipode(other)
    assert back[0] == icm[0] and back[2] == icm[2] and _same_angle(back[1], phi)


@settings(deadline=None)
@given(rhos, signs, phis, thetas, phis, thetas)
def test_nearer_antipode_picks_the_nearer_representation_of_the_same_twist(
    rho: float, sign: float, phi: float, theta: float, phi_now: float, theta_now: float
) -> None:
    target = np.array([sign * rho, phi, theta])
    now = np.array([phi_now, theta_now])
    chosen = nearer_antipode(target, now)
    np.testing.assert_allclose(
        twist_from_icm(chosen, D_MAX), twist_from_icm(target, D_MAX), rtol=1e-12, atol=1e-12
    )
    d_chosen = float(icm_distance(chosen[1:], now))
    d_target = float(icm_distance(target[1:], now))
    d_other = float(icm_distance(antipode(target)[1:], now))
    assert d_chosen == pytest.approx(min(d_target, d_other), abs=1e-12)


def test_reversal_keeps_the_icm_and_moves_no_wheel() -> None:
    """Reversing the commanded direction flips the sign of rho, not (phi, theta): the wheels
    keep their angles and only the rolling reverses."""
    now = np.array([0.3, 0.2])
    twist = twist_from_icm([0.8, *now], D_MAX)
    reversed_target = icm_from_twist(-twist, D_MAX)  # rho >= 0, at the antipode of `now`
    assert icm_distance(reversed_target[1:], now) > 3.0
    chosen = nearer_antipode(reversed_target, now)
    np.testing.assert_allclose(chosen, [-0.8, 0.3, 0.2], atol=1e-12)
    steer, rolling = wheel_states_from_twist(COB3, twist, COB3.neutral_steer)
    steer_rev, rolling_rev = wheel_states_from_twist(COB3, twist_from_icm(chosen, D_MAX), steer)
    np.testing.assert_allclose(steer_rev, steer, atol=1e-12)
    np.testing.assert_allclose(rolling_rev, -rolling, atol=1e-12)


def test_nearer_antipode_measures_phi_across_the_seam() -> None:
    """phi = 3.1 and phi = -3.1 are 0.083 rad apart, not 6.2."""
    chosen = nearer_antipode([1.0, -3.1, 0.1], [3.1, 0.1])
    np.testing.assert_allclose(chosen, [1.0, -3.1, 0.1])
    chosen = nearer_antipode([1.0, -3.1, 0.1], [0.0, -0.1])
    np.testing.assert_allclose(chosen, [-1.0, float(wrap_angle(-3.1 + math.pi)), -0.1])


@pytest.mark.parametrize("target", [[0.0, 1.0, 0.5], [0.0, 0.0, 0.0], [-0.0, -2.0, -1.0]])
def test_nearer_antipode_holds_the_icm_at_rho_zero(target: list[float]) -> None:
    """A stop remembers the ICM: at rho = 0 (phi, theta) stay where they are now."""
    chosen = nearer_antipode(target, [0.3, -0.2])
    np.testing.assert_array_equal(chosen, [0.0, 0.3, -0.2])


def test_nearer_antipode_broadcasts() -> None:
    targets = np.array([[1.0, 0.0, 0.0], [1.0, math.pi, 0.0], [0.0, 1.0, 1.0]])
    chosen = nearer_antipode(targets, [0.1, 0.0])
    np.testing.assert_allclose(chosen, [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.1, 0.0]])


def test_icm_distance_wraps_phi_only() -> None:
    assert icm_distance([3.0, 0.0], [-3.0, 0.0]) == pytest.approx(2 * math.pi - 6.0)
    assert icm_distance([0.0, 1.0], [0.0, -1.0]) == pytest.approx(2.0)
    assert icm_distance([1.0, 0.5], [0.0, 0.0]) == pytest.approx(math.hypot(1.0, 0.5))


@settings(deadline=None)
@given(st.floats(-1e6, 1e6))
def test_wrap_angle_range(phi: float) -> None:
    for a in (phi, phi + 7 * math.pi, phi - 20 * math.pi, math.pi, -math.pi):
        w = float(wrap_angle(a))
        assert -math.pi < w <= math.pi
        assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9)
        assert math.isclose(math.sin(w), math.sin(a), abs_tol=1e-9)
    assert float(wrap_angle(-math.pi)) == math.pi


@pytest.mark.parametrize("scale", [1e-170, 1e-300, 1e150])
def test_tiny_and_huge_twists_keep_their_length(scale: float) -> None:
    """rho of a tiny non-zero twist is not 0 (that would read as a stop) and of a huge one not
    inf: no underflow or overflow in the squares."""
    twist = np.array([3.0, -4.0, 0.0]) * scale
    rho, phi, theta = icm_from_twist(twist, D_MAX)
    assert rho == pytest.approx(5.0 * scale, rel=1e-12)
    assert phi == pytest.approx(math.atan2(-4.0, 3.0)) and theta == 0.0
    np.testing.assert_allclose(twist_from_icm([rho, phi, theta], D_MAX), twist, rtol=1e-12)


def test_one_icm_fast_path_agrees_with_numpy_path() -> None:
    """The (3,)-array fast path of icm_from_twist, twist_from_icm and nearer_antipode gives
    what the broadcasting numpy path gives (to 1e-12; phi compared modulo 2 pi)."""
    import numpy as np

    from ppf_driver.core.icm import icm_from_twist, nearer_antipode, twist_from_icm

    rng = np.random.default_rng(7)
    d = 0.45

    def close(a: np.ndarray, b: np.ndarray, angle: tuple[int, ...] = ()) -> None:
        diff = a - b
        for i in angle:
            diff[i] = (diff[i] + np.pi) % (2 * np.pi) - np.pi
        assert np.max(np.abs(diff)) < 1e-12, (a, b)

    samples = list(rng.normal(scale=0.5, size=(400, 3)))
    samples += [np.zeros(3), np.array([0.0, 0.0, 0.3]), np.array([-0.2, 0.0, 0.0])]
    samples += [np.array([-1.0, -1e-17, 0.0]), np.array([1e-300, 0.0, 0.0])]
    for t in samples:
        fast = icm_from_twist(t, d)
        slow = icm_from_twist(t[None, :], d)[0]
        assert fast.dtype == np.float64 and fast.shape == (3,)
        close(fast, slow, (1,))
        close(twist_from_icm(fast, d), twist_from_icm(fast[None, :], d)[0])
        for now in [rng.uniform(-np.pi, np.pi, 2), np.zeros(2), np.array([np.pi, 0.0])]:
            for target in (fast, np.array([0.0, fast[1], fast[2]])):
                close(nearer_antipode(target, now), nearer_antipode(target[None, :], now)[0], (1,))
    # bad input still raises on the fast path's fallback
    with pytest.raises(ValueError, match="twist: must be finite"):
        icm_from_twist(np.array([np.nan, 0.0, 0.0]), d)
    with pytest.raises(ValueError, match="d_max"):
        icm_from_twist(np.zeros(3), 0.0)
