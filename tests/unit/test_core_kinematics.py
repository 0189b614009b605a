"""Inverse kinematics (twist -> steering angles, rolling rates) and odometry (the inverse).

Convention under test (kinematics.py, care-o-bot-3.md): the contact point of wheel i is
axis_i + offset*(sin s, -cos s); for a fixed steering angle s it moves at
v_axis + wz*offset*(cos s, sin s), which must point along the heading (no side slip), and the
rolling rate is its signed speed along the heading divided by the wheel radius.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ppf_driver.core import (
    Undercarriage,
    axis_velocities,
    twist_from_wheel_states,
    wheel_states_from_twist,
    wrap_angle,
)

COB3 = Undercarriage.care_o_bot_3()


@st.composite
def bases(draw: st.DrawFn) -> Undercarriage:
    """Random bases with 3, 4 or 6 modules, axes spread around the centre."""
    m = draw(st.sampled_from([3, 4, 6]))
    jitter = draw(st.lists(st.floats(-0.3, 0.3), min_size=m, max_size=m))
    radii = draw(st.lists(st.floats(0.15, 0.6), min_size=m, max_size=m))
    angles = 2 * math.pi * np.arange(m) / m + np.array(jitter)
    axes = np.stack([np.cos(angles), np.sin(angles)], -1) * np.array(radii)[:, None]
    return Undercarriage(
        steer_axes=axes,
        wheel_radius=draw(st.floats(0.03, 0.15)),
        wheel_offset=draw(st.floats(-0.03, 0.05)),
        steer_drive_coupling=draw(st.floats(-1.0, 1.0)),
        neutral_steer=np.zeros(m),
        max_steer_rate=20.0,
        max_drive_rate=15.0,
        d_max=draw(st.floats(0.1, 1.0)),
    )


any_base = st.one_of(st.just(COB3), bases())
twists = st.tuples(st.floats(-1.5, 1.5), st.floats(-1.5, 1.5), st.floats(-2.0, 2.0)).map(np.array)
angles = st.floats(-4 * math.pi, 4 * math.pi)


@st.composite
def base_twist_prev(draw: st.DrawFn) -> tuple[Undercarriage, np.ndarray, np.ndarray]:
    base = draw(any_base)
    twist = draw(twists)
    prev = np.array(draw(st.lists(angles, min_size=base.num_wheels, max_size=base.num_wheels)))
    return base, twist, prev


def _contact_velocity(base: Undercarriage, twist: np.ndarray, steer: np.ndarray) -> np.ndarray:
    """Rigid-body velocity (m/s) at each wheel's contact point, (M, 2), computed from scratch."""
    vx, vy, wz = twist
    heading_right = np.stack([np.sin(steer), -np.cos(steer)], -1)
    contact = base.steer_axes + base.wheel_offset * heading_right
    return np.stack([vx - wz * contact[:, 1], vy + wz * contact[:, 0]], -1)


@settings(deadline=None)
@given(base_twist_prev())
def test_no_slip_contact_point_moves_along_the_heading(
    case: tuple[Undercarriage, np.ndarray, np.ndarray],
) -> None:
    base, twist, prev = case
    steer, rolling = wheel_states_from_twist(base, twist, prev)
    heading = np.stack([np.cos(steer), np.sin(steer)], -1)
    normal = np.stack([-np.sin(steer), np.cos(steer)], -1)
    v_contact = _contact_velocity(base, twist, steer)
    side = np.sum(v_contact * normal, axis=-1)
    along = np.sum(v_contact * heading, axis=-1)
    np.testing.assert_allclose(side, 0.0, atol=1e-9)
    np.testing.assert_allclose(rolling * base.wheel_radius, along, atol=1e-9)
    # The offset adds exactly wz*offset along the heading to the axis velocity.
    v_axis = axis_velocities(base, twist)
    np.testing.assert_allclose(
        v_contact, v_axis + twist[2] * base.wheel_offset * heading, atol=1e-12
    )
    # Each angle is exactly along (or against) the velocity of its steering axis.
    moving = np.hypot(v_axis[:, 0], v_axis[:, 1]) > 1e-6
    cross = v_axis[:, 0] * heading[:, 1] - v_axis[:, 1] * heading[:, 0]
    np.testing.assert_allclose(cross[moving], 0.0, atol=1e-9)


def test_rolling_rate_sign_and_size_for_known_twists() -> None:
    r, off = COB3.wheel_radius, COB3.wheel_offset
    steer, rolling = wheel_states_from_twist(COB3, [0.5, 0.0, 0.0], np.zeros(4))
    np.testing.assert_allclose(steer, 0.0, atol=1e-15)
    np.testing.assert_allclose(rolling, 0.5 / r)
    steer, rolling = wheel_states_from_twist(COB3, [0.5, 0.0, 0.0], COB3.neutral_steer)
    np.testing.assert_allclose(steer, [math.pi, math.pi, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(rolling, [-0.5 / r, -0.5 / r, 0.5 / r, 0.5 / r])
    # Sideways left: heading +pi/2 from 0, rolling forward.
    steer, rolling = wheel_states_from_twist(COB3, [0.0, 0.3, 0.0], np.zeros(4))
    np.testing.assert_allclose(steer, math.pi / 2)
    np.testing.assert_allclose(rolling, 0.3 / r)
    # Turning on the spot, counter-clockwise: every axis moves tangentially at wz*r_i; the
    # offset (to the right of the heading, i.e. outwards) adds wz*offset.
    wz = 1.2
    x, y = COB3.steer_axes.T
    tangential = np.arctan2(x, -y)
    steer, rolling = wheel_states_from_twist(COB3, [0.0, 0.0, wz], tangential + 0.3)
    np.testing.assert_allclose(wrap_angle(steer - tangential), 0.0, atol=1e-12)
    np.testing.assert_allclose(rolling, (wz * np.hypot(x, y) + wz * off) / r)


@settings(deadline=None)
@given(base_twist_prev())
def test_odometry_inverts_inverse_kinematics(
    case: tuple[Undercarriage, np.ndarray, np.ndarray],
) -> None:
    base, twist, prev = case
    steer, rolling = wheel_states_from_twist(base, twist, prev)
    np.testing.assert_allclose(
        twist_from_wheel_states(base, steer, rolling), twist, rtol=1e-9, atol=1e-9
    )


@settings(deadline=None)
@given(base_twist_prev(), st.floats(-0.2, 0.2))
def test_odometry_is_the_least_squares_fit(
    case: tuple[Undercarriage, np.ndarray, np.ndarray], error: float
) -> None:
    """With one wheel's rolling disturbed, the residual of the fit is orthogonal to every twist
    direction (normal equations): all wheels count, none is trusted alone."""
    base, twist, prev = case
    steer, rolling = wheel_states_from_twist(base, twist, prev)
    rolling = rolling.copy()
    rolling[0] += error
    fit = twist_from_wheel_states(base, steer, rolling)

    def residual(tw: np.ndarray) -> np.ndarray:
        v = _contact_velocity(base, tw, steer)
        heading = np.stack([np.cos(steer), np.sin(steer)], -1)
        normal = np.stack([-np.sin(steer), np.cos(steer)], -1)
        along = np.sum(v * heading, -1) - rolling * base.wheel_radius
        return np.concatenate([along, np.sum(v * normal, -1)])

    r0 = residual(fit)
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        direction = residual(fit + e) - r0  # the model is linear in the twist
        assert abs(float(direction @ r0)) < 1e-9


def test_zero_twist_keeps_angles_and_stops_wheels() -> None:
    prev = np.array([0.3, -7.0, 12.5, math.pi])
    steer, rolling = wheel_states_from_twist(COB3, [0.0, 0.0, 0.0], prev)
    np.testing.assert_array_equal(steer, prev)
    np.testing.assert_array_equal(rolling, 0.0)


@settings(deadline=None)
@given(base_twist_prev())
def test_angles_are_unwrapped_next_to_steer_prev(
    case: tuple[Undercarriage, np.ndarray, np.ndarray],
) -> None:
    """No 2*pi jumps: every angle is within pi of its previous value (multi-turn prev too)."""
    base, twist, prev = case
    steer, _ = wheel_states_from_twist(base, twist, prev)
    assert np.all(np.abs(steer - prev) <= math.pi + 1e-12)


def test_unwrapping_far_from_zero() -> None:
    prev = np.full(4, 20 * math.pi + 0.1)
    steer, rolling = wheel_states_from_twist(COB3, [math.cos(0.2), math.sin(0.2), 0.0], prev)
    np.testing.assert_allclose(steer, 20 * math.pi + 0.2, atol=1e-12)
    assert np.all(rolling > 0)


def _translation(direction: float, speed: float = 0.4) -> np.ndarray:
    return np.array([speed * math.cos(direction), speed * math.sin(direction), 0.0])


def test_flip_taken_when_the_direction_turns_beyond_90_degrees() -> None:
    """Driving at 170 degrees from wheels at 0: turn by -10 degrees and roll backwards."""
    steer, rolling = wheel_states_from_twist(COB3, _translation(math.radians(170)), np.zeros(4))
    np.testing.assert_allclose(steer, math.radians(-10), atol=1e-12)
    np.testing.assert_allclose(rolling, -0.4 / COB3.wheel_radius)


@settings(deadline=None)
@given(twists.filter(lambda t: np.hypot(t[0], t[1]) > 0.05 or abs(t[2]) > 0.05))
def test_reversed_solution_has_reversed_rolling(twist: np.ndarray) -> None:
    """The two solutions differ by pi in angle; the axis speed term of the rolling changes sign,
    the offset term wz*offset/radius does not (it does not depend on the heading)."""
    fwd_s, fwd_r = wheel_states_from_twist(COB3, twist, np.zeros(4))
    rev_s, rev_r = wheel_states_from_twist(COB3, twist, fwd_s + math.pi)
    moving = np.hypot(*axis_velocities(COB3, twist).T) > 1e-6
    assume(np.any(moving))
    np.testing.assert_allclose(wrap_angle(rev_s - fwd_s - math.pi)[moving], 0.0, atol=1e-9)
    offset_term = twist[2] * COB3.wheel_offset / COB3.wheel_radius
    np.testing.assert_allclose(
        (rev_r - offset_term)[moving], -(fwd_r - offset_term)[moving], atol=1e-9
    )


def _run_wobble(
    directions: list[float], measured: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    prev = np.zeros(4)
    steers, rollings = [], []
    for a in directions:
        steer, rolling = wheel_states_from_twist(COB3, _translation(a), prev, measured)
        steers.append(steer)
        rollings.append(rolling)
        prev = steer
    return np.array(steers), np.array(rollings)


WOBBLE = [math.radians(90 + d) for d in (1.0, -1.0, 0.5, -0.5, 2.0, -2.0, 0.1, -0.1, 1.5)]


def test_hysteresis_no_toggling_when_the_direction_wobbles_around_90_degrees() -> None:
    """Wheels at 0, commanded direction wobbling around 90 degrees: after the first choice the
    wheels follow the wobble by small steps and the rolling direction never flips. (A choice
    against a fixed reference instead of the previous angles would toggle by 180 each step.)"""
    steers, rollings = _run_wobble(WOBBLE, None)
    assert np.all(np.abs(np.diff(steers, axis=0)) < math.radians(5))
    signs = np.sign(rollings)
    assert np.all(signs == signs[0])


def test_hysteresis_with_measured_angles_lagging_behind() -> None:
    """The Care-O-bot rule: 0.6*|error to measured| + 0.4*|error to last target|. The modules
    have not moved yet (measured stays 0), so the last target is what stops the toggling."""
    steers, rollings = _run_wobble(WOBBLE, np.zeros(4))
    assert np.all(np.abs(np.diff(steers, axis=0)) < math.radians(5))
    signs = np.sign(rollings)
    assert np.all(signs == signs[0])


def test_measured_angles_weigh_in_the_choice() -> None:
    """Last target 0, wheels measured at pi, direction 80 degrees: forward (80) costs
    0.6*100 + 0.4*80 = 92, reverse (-100) costs 0.6*80 + 0.4*100 = 88, so reverse wins; without
    the measurement forward wins (80 < 100)."""
    twist = _translation(math.radians(80))
    steer, rolling = wheel_states_from_twist(COB3, twist, np.zeros(4), np.full(4, math.pi))
    np.testing.assert_allclose(steer, math.radians(-100), atol=1e-12)
    assert np.all(rolling < 0)
    steer, rolling = wheel_states_from_twist(COB3, twist, np.zeros(4))
    np.testing.assert_allclose(steer, math.radians(80), atol=1e-12)
    assert np.all(rolling > 0)
    # measured_weight = 0 ignores the measurement.
    steer, _ = wheel_states_from_twist(
        COB3, twist, np.zeros(4), np.full(4, math.pi), measured_weight=0.0
    )
    np.testing.assert_allclose(steer, math.radians(80), atol=1e-12)


@settings(deadline=None)
@given(twists, st.floats(0.1, 3.0))
def test_rolling_is_linear_in_the_twist_for_a_fixed_solution(
    twist: np.ndarray, scale: float
) -> None:
    # Linear away from AXIS_AT_REST_SPEED (1e-9 m/s): an axis the scaling moves across it
    # (e.g. wz = 4e-9 rad/s halved, found by hypothesis) switches to keeping its angle.
    speeds = np.hypot(*axis_velocities(COB3, twist).T)
    assume(np.all((speeds == 0.0) | (speeds * min(scale, 1.0) > 1e-6)))
    steer, rolling = wheel_states_from_twist(COB3, twist, np.zeros(4))
    steer2, rolling2 = wheel_states_from_twist(COB3, scale * twist, steer)
    moving = np.hypot(*axis_velocities(COB3, twist).T) > 1e-6
    np.testing.assert_allclose(steer2[moving], steer[moving], atol=1e-9)
    np.testing.assert_allclose(rolling2, scale * rolling, rtol=1e-9, atol=1e-9)


def test_axis_velocities_broadcast() -> None:
    batch = np.random.default_rng(1).uniform(-1, 1, size=(6, 3))
    v = axis_velocities(COB3, batch)
    assert v.shape == (6, 4, 2)
    x, y = COB3.steer_axes.T
    vx, vy, wz = batch[2]
    np.testing.assert_allclose(v[2], np.stack([vx - wz * y, vy + wz * x], -1))


def test_odometry_normal_equations_agree_with_lstsq() -> None:
    """twist_from_wheel_states solves the normal equations; the SVD least squares of the same
    8x3 system gives the same twist to 1e-10 for any steering angles and rolling rates."""
    rng = np.random.default_rng(3)
    uc = COB3
    x, y = uc.steer_axes[:, 0], uc.steer_axes[:, 1]
    for _ in range(500):
        steer = rng.uniform(-2 * np.pi, 2 * np.pi, uc.num_wheels)
        rolling = rng.normal(scale=5.0, size=uc.num_wheels)
        c, s = np.cos(steer), np.sin(steer)
        a = np.concatenate(
            [
                np.stack([c, s, -c * y + s * x + uc.wheel_offset], -1),
                np.stack([-s, c, s * y + c * x], -1),
            ]
        )
        b = np.concatenate([rolling * uc.wheel_radius, np.zeros(uc.num_wheels)])
        want, *_ = np.linalg.lstsq(a, b, rcond=None)
        got = twist_from_wheel_states(uc, steer, rolling)
        assert np.max(np.abs(got - want)) < 1e-10
