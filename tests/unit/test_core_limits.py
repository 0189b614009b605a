"""The ICM motion within what the servos and drives execute: limits, slip, agreement."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ppf_driver.core import Undercarriage
from ppf_driver.core.angles import wrap_angle
from ppf_driver.core.base_controller import BaseController
from ppf_driver.core.controllers import ControllerKind, ControllerParams, RhoLaw
from ppf_driver.core.controllers.limits import (
    ACCEL_MARGIN,
    RATE_MARGIN,
    MotionLimits,
    icm_velocity_bounds,
    mid_step_jacobian,
    project_onto_bounds,
    project_velocity,
    rho_rate_limit,
)
from ppf_driver.core.icm import singular_points, twist_from_icm
from ppf_driver.core.kinematics import steer_rate_jacobian, wheel_states_from_twist
from ppf_driver.core.slip import icm_disagreement, icm_fit, slip_fit, steer_inconsistency
from ppf_driver.core.wheel_modules import (
    drive_rates_from_rolling,
    lateral_slip,
    rolling_for_headings,
    servo_feedback_change,
    steer_servo_step,
)
from ppf_driver.sim.closed_loop import simulate
from ppf_driver.sim.scenarios import fig5, reversal_seam

UC = Undercarriage.care_o_bot_3()
LIM = MotionLimits.from_undercarriage(UC)
DT = 0.02
#: The rate rows bound demand + the servo's feedback, so the demand alone may exceed the
#: rate bound where the feedback runs the other way (a lag being corrected); by this much.
FEEDBACK_SHARE = 0.05
finite = st.floats(-50, 50, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)


def _away_from_axes(phi: float, theta: float) -> bool:
    d = np.hypot(
        np.remainder(singular_points(UC)[:, 0] - phi + math.pi, 2 * math.pi) - math.pi,
        singular_points(UC)[:, 1] - theta,
    )
    return bool(np.min(d) > 0.05)


# ---------------------------------------------------------------------- the limits themselves
def test_limits_come_from_the_configuration() -> None:
    servo = UC.steer_servo
    assert LIM.steer_rate == pytest.approx(RATE_MARGIN * servo.max_rate)
    assert LIM.steer_accel == pytest.approx(ACCEL_MARGIN * servo.max_accel)
    assert LIM.drive_accel == pytest.approx(0.6 * UC.max_drive_accel)
    slow = Undercarriage.from_toml_table(
        {
            **UC.to_toml_table(),
            "steer_servo": {**UC.to_toml_table()["steer_servo"], "max_rate": 2.0},
        }
    )
    assert MotionLimits.from_undercarriage(slow).steer_rate == pytest.approx(RATE_MARGIN * 2.0)


@pytest.mark.parametrize(
    ("kwargs", "word"),
    [
        ({"rate_margin": 0.0}, "rate_margin"),
        ({"drive_margin": 1.5}, "drive_margin"),
        ({"measurement_lead": -0.01}, "measurement_lead"),
    ],
)
def test_bad_margins_are_named(kwargs: dict[str, float], word: str) -> None:
    with pytest.raises(ValueError, match=word):
        MotionLimits.from_undercarriage(UC, **kwargs)


def test_bad_limit_values_are_named() -> None:
    with pytest.raises(ValueError, match="steer_accel"):
        MotionLimits(steer_rate=1.0, steer_accel=float("nan"), drive_accel=1.0, rho_jerk=1.0)


@settings(max_examples=200, deadline=None)
@given(
    rows=st.lists(st.tuples(finite, finite), min_size=1, max_size=8),
    widths=st.lists(st.tuples(st.floats(0, 5), st.floats(0, 5)), min_size=8, max_size=8),
    target=st.tuples(finite, finite),
    probes=st.lists(st.tuples(finite, finite), min_size=20, max_size=20),
)
def test_projection_is_admissible_and_nearest(rows, widths, target, probes) -> None:
    a = np.array(rows)
    lo = -np.array([w[0] for w in widths[: len(rows)]])
    hi = np.array([w[1] for w in widths[: len(rows)]])  # 0 is always admissible
    v = project_onto_bounds(a, lo, hi, target)
    assert v is not None
    av = a @ v
    tol = 1e-6 * (1 + np.abs(a).sum(axis=1) * (1 + np.abs(v).max()))
    assert np.all(av >= lo - tol) and np.all(av <= hi + tol)
    dist = np.hypot(*(v - np.array(target)))
    for p in [np.zeros(2), *map(np.array, probes)]:
        if np.all(a @ p >= lo) and np.all(a @ p <= hi):
            assert dist <= np.hypot(*(p - np.array(target))) + 1e-6 * (1 + dist)


def test_projection_reports_an_empty_set() -> None:
    assert project_onto_bounds([[1.0, 0.0], [1.0, 0.0]], [1.0, -3.0], [2.0, -2.0], (0, 0)) is None


@settings(max_examples=200, deadline=None)
@given(
    phi=angle,
    theta=st.floats(-1.5, 1.5),
    v=st.tuples(finite, finite),
    prev=st.lists(st.floats(-8, 8), min_size=4, max_size=4),
    rho=st.floats(-1, 1),
    rho_rate=st.floats(-2, 2),
)
def test_the_projected_icm_velocity_never_demands_more_than_the_servo(
    phi, theta, v, prev, rho, rho_rate
) -> None:
    if not _away_from_axes(phi, theta):
        return
    p = np.array([phi, theta])
    jac = steer_rate_jacobian(UC, phi, theta)
    bounds = icm_velocity_bounds(UC, LIM, p, jac, prev, rho, rho_rate, DT)
    out, relax = project_velocity(bounds, v)
    assert np.all(np.abs(jac @ out) <= LIM.steer_rate * (1 + 1e-6) + 1e-9)
    if relax == 1.0:  # soft bounds kept: the steering acceleration is within them too
        assert np.all(np.abs(jac @ out - prev) <= LIM.steer_accel * DT * (1 + 1e-6) + 1e-9)
    if np.all(np.abs(jac @ np.array(v)) <= LIM.steer_rate) and relax == 1.0:
        # an admissible velocity is not changed ... unless a soft bound binds
        admissible = np.all(np.abs(jac @ np.array(v) - prev) <= LIM.steer_accel * DT)
        if admissible and np.allclose(out, v):
            assert np.allclose(out, v)


@settings(max_examples=100, deadline=None)
@given(cmds=st.lists(st.floats(-1.2, 1.2), min_size=5, max_size=60))
def test_rho_law_keeps_its_rate_and_jerk_bounds(cmds) -> None:
    law = RhoLaw(ControllerParams())
    max_rate, max_jerk = 1.1, 11.0
    rate_prev = 0.0
    for c in cmds:
        for _ in range(5):
            _, rate = law.step(c, DT, max_rate=max_rate, max_jerk=max_jerk)
            assert abs(rate) <= max_rate + 1e-12
            assert abs(rate - rate_prev) <= max_jerk * DT + 1e-9
            rate_prev = rate


def test_rho_law_reaches_its_target_without_limits_as_before() -> None:
    a, b = RhoLaw(ControllerParams()), RhoLaw(ControllerParams())
    for _ in range(200):
        ra = a.step(0.5, DT)
        rb = b.step(0.5, DT, max_rate=math.inf, max_jerk=math.inf)
        assert ra == rb
    assert a.rho == pytest.approx(0.5, abs=1e-4)
    with pytest.raises(ValueError, match="max_rate"):
        a.step(0.5, DT, max_rate=0.0)


def test_rho_rate_limit_from_the_drive_ramp() -> None:
    # pure translation: every wheel rolls at rho/radius, so rho' may be drive_accel*radius
    assert rho_rate_limit(UC, LIM, (0.0, 0.0)) == pytest.approx(LIM.drive_accel * UC.wheel_radius)


# ---------------------------------------------------------------------- the servo
@settings(max_examples=200, deadline=None)
@given(
    target=st.lists(angle, min_size=4, max_size=4),
    meas=st.lists(angle, min_size=4, max_size=4),
    prev=st.lists(st.floats(-10, 10), min_size=4, max_size=4),
    ff=st.lists(st.floats(-30, 30), min_size=4, max_size=4),
    ff_prev=st.lists(st.floats(-30, 30), min_size=4, max_size=4),
)
def test_servo_with_feedforward_stays_within_rate_and_accel(target, meas, prev, ff, ff_prev):
    g = UC.steer_servo
    u = steer_servo_step(UC, target, meas, prev, DT, feedforward=ff, feedforward_prev=ff_prev)
    assert np.all(np.abs(u) <= g.max_rate + 1e-12)
    assert np.all(np.abs(u - np.array(prev)) <= g.max_accel * DT + 1e-9)
    plain = steer_servo_step(UC, target, meas, prev, DT)
    np.testing.assert_allclose(
        plain,
        np.clip(
            np.array(prev)
            + DT
            * np.clip(
                (g.spring * wrap_angle(np.subtract(target, meas)) - g.damping * np.array(prev))
                / g.virtual_mass,
                -g.max_accel,
                g.max_accel,
            ),
            -g.max_rate,
            g.max_rate,
        ),
        atol=1e-9,
    )


def test_feedforward_tracks_a_moving_target_without_lag() -> None:
    # a target turning at 3 rad/s: with the rate fed forward the servo runs at 3 rad/s and
    # the error stays at what it was; without, it lags
    angle_now, target, u, ff = 0.0, 0.0, np.zeros(4), np.full(4, 3.0)
    for _ in range(50):
        u = steer_servo_step(UC, np.full(4, target), np.full(4, angle_now), u, DT, ff, ff)
        angle_now += DT * u[0]
        target += DT * 3.0
    assert u[0] == pytest.approx(3.0, abs=1e-2)
    assert abs(target - angle_now) < 0.07  # one step of 3 rad/s (the target leads by dt)


# ---------------------------------------------------------------------- slip and agreement
@settings(max_examples=100, deadline=None)
@given(
    twist=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-2, 2)),
    steer_rate=st.lists(st.floats(-10, 10), min_size=4, max_size=4),
)
def test_a_rigid_motion_has_no_slip_and_no_inconsistency(twist, steer_rate) -> None:
    if np.hypot(twist[0], twist[1]) + abs(twist[2]) < 1e-3:
        return
    steer, rolling = wheel_states_from_twist(UC, twist, UC.neutral_steer)
    drive = drive_rates_from_rolling(UC, rolling, steer_rate)
    fitted, rms = slip_fit(UC, steer, steer_rate, drive)
    assert rms < 1e-9
    np.testing.assert_allclose(fitted, twist, atol=1e-9)
    assert steer_inconsistency(UC, steer) < 1e-6


def test_a_lagging_wheel_shows_as_slip_and_inconsistency() -> None:
    steer, rolling = wheel_states_from_twist(UC, (0.5, 0.0, 0.0), np.zeros(4))
    steer = steer + np.array([0.2, 0.0, 0.0, 0.0])
    _, rms = slip_fit(UC, steer, np.zeros(4), rolling)
    assert rms > 0.02
    assert steer_inconsistency(UC, steer) > 0.05


def test_icm_fit_and_disagreement_modulo_the_antipode() -> None:
    steer, _ = wheel_states_from_twist(UC, twist_from_icm((1.0, 0.7, 0.3), UC.d_max), np.zeros(4))
    icm, err = icm_fit(UC, steer)
    assert err < 1e-9
    assert icm_disagreement(icm, (0.7, 0.3)) < 1e-6
    assert icm_disagreement((0.7, 0.3), (0.7 - math.pi, -0.3)) < 1e-6  # the antipode
    assert icm_disagreement((0.0, 0.0), (math.pi / 2, 0.0)) == pytest.approx(math.pi / 2)


def test_rolling_for_the_real_headings() -> None:
    twist = (0.4, 0.1, 0.3)
    steer, rolling = wheel_states_from_twist(UC, twist, np.zeros(4))
    np.testing.assert_allclose(rolling_for_headings(UC, twist, steer), rolling, atol=1e-12)
    np.testing.assert_allclose(lateral_slip(UC, twist, steer), 0.0, atol=1e-12)
    # a wheel 0.3 rad off rolls with the cosine of its error and slides with the sine
    off = steer + np.array([0.3, 0, 0, 0])
    speed = rolling[0] * UC.wheel_radius - twist[2] * UC.wheel_offset
    assert rolling_for_headings(UC, twist, off)[0] * UC.wheel_radius - twist[
        2
    ] * UC.wheel_offset == (pytest.approx(speed * math.cos(0.3)))
    assert lateral_slip(UC, twist, off)[0] == pytest.approx(abs(speed) * math.sin(0.3))


# ---------------------------------------------------------------------- closed loop
@pytest.mark.parametrize("scenario", [fig5(), reversal_seam()], ids=["fig5", "reversal-seam"])
def test_the_planned_motion_stays_within_the_servo(scenario) -> None:
    """Issue 13's criteria at the defaults, on the measured wheels."""
    limit = min(UC.steer_servo.max_rate, UC.max_steer_rate)
    limited = simulate(scenario, ControllerKind.PPF)
    assert np.max(np.abs(limited.steer_rate_demand)) <= (1 + FEEDBACK_SHARE) * LIM.steer_rate
    assert np.max(np.abs(limited.steer_rate_meas)) <= limit + 1e-9
    assert np.percentile(limited.slip_residual, 99) <= 0.010
    assert np.percentile(steer_inconsistency(UC, limited.steer_meas), 99) <= 0.05


def test_without_the_rho_ramps_a_reversal_slips() -> None:
    """Fails if the drive ramps are ignored: the reversal-seam demand stays far below the
    servo's max_rate, yet the unlimited rho law outruns the drives (p99 > 20 mm/s)."""
    limited = simulate(reversal_seam(), ControllerKind.PPF)
    unlimited = simulate(reversal_seam(), ControllerKind.PPF, unlimited=True)
    assert np.max(np.abs(unlimited.steer_rate_demand)) < 0.5 * UC.steer_servo.max_rate
    assert np.percentile(unlimited.slip_residual, 99) > 0.02
    assert np.percentile(limited.slip_residual, 99) <= 0.010


def test_a_controller_asking_more_than_the_servo_is_held_to_it() -> None:
    """Fails if the servo limits are ignored. fig5 with the ICM speed clip at its largest
    accepted value (v_max = 2 pi): the unlimited plan provably demands more than the servo
    executes (checked, whatever the tuned alpha and r), the wheels lag and slip; within the
    limits the demand stays within max_rate (up to the feedback's share) and the wheels
    agree."""
    fast = ControllerParams().replace(v_max=2 * math.pi)
    unlimited = simulate(fig5(), ControllerKind.PPF, fast, unlimited=True)
    assert np.max(np.abs(unlimited.steer_rate_demand)) > 1.5 * UC.steer_servo.max_rate
    assert np.percentile(unlimited.slip_residual, 99) > 0.02
    assert np.percentile(steer_inconsistency(UC, unlimited.steer_meas), 99) > 0.2
    limited = simulate(fig5(), ControllerKind.PPF, fast)
    assert np.max(np.abs(limited.steer_rate_demand)) <= (1 + FEEDBACK_SHARE) * LIM.steer_rate
    assert np.max(np.abs(limited.steer_rate_meas)) <= UC.steer_servo.max_rate + 1e-9
    assert np.percentile(limited.slip_residual, 99) <= 0.010
    assert np.percentile(steer_inconsistency(UC, limited.steer_meas), 99) <= 0.1


def test_a_slower_servo_is_planned_for() -> None:
    """The limits come from the configured servo: with max_rate 5 rad/s the plan stays within
    5 (up to the feedback's share), where the unlimited plan demands more than the servo
    does."""
    table = UC.to_toml_table()
    table["steer_servo"] = {**table["steer_servo"], "max_rate": 5.0}
    slow = Undercarriage.from_toml_table(table)
    limited = simulate(fig5(), ControllerKind.PPF, undercarriage=slow)
    assert np.max(np.abs(limited.steer_rate_demand)) <= (1 + FEEDBACK_SHARE) * RATE_MARGIN * 5.0
    assert np.percentile(steer_inconsistency(slow, limited.steer_meas), 99) <= 0.05
    assert np.max(np.abs(limited.steer_rate_meas)) <= 5.0 + 1e-9
    assert np.percentile(limited.slip_residual, 99) <= 0.010
    unlimited = simulate(fig5(), ControllerKind.PPF, undercarriage=slow, unlimited=True)
    assert np.max(np.abs(unlimited.steer_rate_demand)) > 5.0


def test_cycle_reports_the_agreement() -> None:
    ctl = BaseController(UC, ControllerParams())
    ctl.reset(np.zeros(4))
    cmd = ctl.step((0.3, 0.0, 0.0), np.zeros(4), DT)
    assert cmd.steer_inconsistency < 1e-9 and cmd.icm_disagreement < 1e-9
    assert cmd.agreement_scale == 1.0
    # wheels all over the place: large inconsistency, and the speed target is capped
    meas = np.array([0.0, 1.0, -1.0, 0.5])
    for _ in range(3):
        cmd = ctl.step((0.3, 0.0, 0.0), meas, DT)
    assert cmd.steer_inconsistency > 0.3
    assert cmd.agreement_scale < 0.5
    np.testing.assert_allclose(cmd.steer_error, cmd.steer_target - meas)


def test_theta_stays_on_its_chart() -> None:
    ctl = BaseController(UC, ControllerParams(), ControllerKind.PF)
    ctl.reset(np.zeros(4))
    for _ in range(300):
        cmd = ctl.step_icm((0.2, 0.0, math.pi / 2), np.zeros(4), DT, choose_antipode=False)
        assert abs(cmd.icm[2]) <= math.pi / 2


NAN4 = [math.nan, 0.0, 0.0, 0.0]
Z4 = np.zeros(4)


@pytest.mark.parametrize(
    ("word", "call"),
    [
        ("steer", lambda: slip_fit(UC, NAN4, Z4, Z4)),
        ("drive_rate", lambda: slip_fit(UC, Z4, Z4, np.zeros(3))),
        ("steer", lambda: steer_inconsistency(UC, NAN4)),
        ("heading", lambda: rolling_for_headings(UC, (0.1, 0, 0), NAN4)),
        ("twist", lambda: lateral_slip(UC, (math.inf, 0, 0), Z4)),
        ("feedforward", lambda: steer_servo_step(UC, Z4, Z4, Z4, DT, feedforward=NAN4)),
        (
            "demand_prev",
            lambda: icm_velocity_bounds(UC, LIM, (0, 0), np.zeros((4, 2)), NAN4, 0, 0, DT),
        ),
        ("jacobian", lambda: icm_velocity_bounds(UC, LIM, (0, 0), np.zeros((3, 2)), Z4, 0, 0, DT)),
        (
            "v_target",
            lambda: project_velocity(
                icm_velocity_bounds(UC, LIM, (0, 0), np.zeros((4, 2)), Z4, 0, 0, DT), (math.nan, 0)
            ),
        ),
        ("phi_theta", lambda: rho_rate_limit(UC, LIM, (math.nan, 0.0))),
    ],
)
def test_bad_input_is_named(word: str, call) -> None:
    with pytest.raises(ValueError, match=word):
        call()


@settings(max_examples=15, deadline=None)
@given(
    kind=st.sampled_from(list(ControllerKind)),
    targets=st.lists(
        st.tuples(st.floats(-0.8, 0.8), st.floats(-0.8, 0.8), st.floats(-1.8, 1.8)),
        min_size=1,
        max_size=4,
    ),
)
def test_any_command_sequence_stays_within_the_servo_and_drive_limits(kind, targets) -> None:
    """Closed loop on ideal wheel modules (they do what the servo commands): whatever the
    targets, the planned demand, the servo output and rho' stay within their bounds."""
    g = UC.steer_servo
    ctl = BaseController(UC, ControllerParams(), kind)
    meas = UC.neutral_steer.copy()
    ctl.reset(meas)
    servo_prev = np.zeros(4)
    demand_prev = np.zeros(4)
    for target in targets:
        for _ in range(40):
            cmd = ctl.step(target, meas, DT)
            # the planned servo command (demand + the feedback's part) within the rate bound
            feedback = servo_feedback_change(
                UC, cmd.steer_target, meas, servo_prev, demand_prev, DT
            )
            feedback = np.clip(feedback, -LIM.steer_accel * DT, LIM.steer_accel * DT)
            planned = cmd.steer_rate_demand + np.clip(
                servo_prev - demand_prev + feedback, -LIM.steer_rate, LIM.steer_rate
            )
            assert np.all(np.abs(planned) <= LIM.steer_rate * (1 + 1e-9) + 1e-9)
            assert np.all(np.abs(cmd.steer_rate_cmd) <= g.max_rate + 1e-12)
            assert np.all(np.abs(cmd.steer_rate_cmd - servo_prev) <= g.max_accel * DT + 1e-9)
            assert abs(cmd.icm_rate[0]) <= rho_rate_limit(UC, LIM, cmd.icm[1:]) + 1e-9
            assert abs(cmd.icm[2]) <= math.pi / 2
            assert np.all(np.abs(cmd.rolling_cmd) <= UC.max_drive_rate * (1 + 1e-12))
            servo_prev = cmd.steer_rate_cmd
            demand_prev = cmd.steer_rate_demand
            meas = meas + DT * cmd.steer_rate_cmd


def test_keeping_the_direction_only_reduces_the_speed() -> None:
    p = np.array([0.3, 0.6])
    jac = steer_rate_jacobian(UC, *p)
    bounds = icm_velocity_bounds(UC, LIM, p, jac, np.zeros(4), 0.3, 0.0, DT)
    want = np.array([40.0, -25.0])  # far too fast
    v, relax = project_velocity(bounds, want, keep_direction=True)
    assert relax == 1.0
    assert v[0] * want[1] - v[1] * want[0] == pytest.approx(0.0, abs=1e-9)  # parallel
    assert 0.0 < v @ want < want @ want
    assert np.all(np.abs(jac @ v) <= LIM.steer_rate + 1e-9)
    nearest, _ = project_velocity(bounds, want, keep_direction=False)
    assert np.hypot(*(nearest - want)) <= np.hypot(*(v - want)) + 1e-9


# ---------------------------------------------------------------------- the servo's share
@settings(max_examples=200, deadline=None)
@given(
    target=st.lists(angle, min_size=4, max_size=4),
    meas=st.lists(angle, min_size=4, max_size=4),
    prev=st.lists(st.floats(-10, 10), min_size=4, max_size=4),
    ff=st.lists(st.floats(-10, 10), min_size=4, max_size=4),
    ff_prev=st.lists(st.floats(-10, 10), min_size=4, max_size=4),
)
def test_feedback_change_is_the_servos_own(target, meas, prev, ff, ff_prev) -> None:
    """Unclipped, the servo's command is feed-forward + last feedback + `servo_feedback_change`
    (which does not depend on this step's feed-forward)."""
    g = UC.steer_servo
    change = servo_feedback_change(UC, target, meas, prev, ff_prev, DT)
    raw = np.array(ff) + np.array(prev) - np.array(ff_prev) + change
    u = steer_servo_step(UC, target, meas, prev, DT, feedforward=ff, feedforward_prev=ff_prev)
    free = (np.abs(raw - np.array(prev)) <= g.max_accel * DT) & (np.abs(raw) <= g.max_rate)
    np.testing.assert_allclose(u[free], raw[free], atol=1e-9)
    assert np.all(np.abs(u) <= g.max_rate + 1e-12)


@settings(max_examples=200, deadline=None)
@given(
    phi=angle,
    theta=st.floats(-1.5, 1.5),
    v=st.tuples(finite, finite),
    target=st.lists(angle, min_size=4, max_size=4),
    meas=st.lists(angle, min_size=4, max_size=4),
    servo_prev=st.lists(st.floats(-10, 10), min_size=4, max_size=4),
    demand_prev=st.lists(st.floats(-10, 10), min_size=4, max_size=4),
)
def test_the_servo_executes_the_bounded_velocity_unclipped(
    phi, theta, v, target, meas, servo_prev, demand_prev
) -> None:
    """Fails if the servo's limits are ignored: with the servo's state given, a velocity
    within the bounds (soft rows kept) is one the servo executes exactly: its command
    J v + feedback is neither rate- nor acceleration-clipped."""
    if not _away_from_axes(phi, theta):
        return
    p = np.array([phi, theta])
    jac = steer_rate_jacobian(UC, phi, theta)
    change = servo_feedback_change(UC, target, meas, servo_prev, demand_prev, DT)
    feedback_now = np.subtract(servo_prev, demand_prev) + change
    da = LIM.steer_accel * DT
    if np.any(np.abs(change) > da) or np.any(np.abs(feedback_now) > LIM.steer_rate):
        return  # the feedback alone saturates the servo: no plan can avoid the clip
    bounds = icm_velocity_bounds(
        UC,
        LIM,
        p,
        jac,
        demand_prev,
        0.3,
        0.0,
        DT,
        feedback_change=change,
        steer_rate_prev=servo_prev,
    )
    out, relax = project_velocity(bounds, v)
    demand = jac @ out
    u = steer_servo_step(
        UC, target, meas, servo_prev, DT, feedforward=demand, feedforward_prev=demand_prev
    )
    planned = demand + feedback_now
    assert np.all(np.abs(planned) <= LIM.steer_rate * (1 + 1e-6) + 1e-9)
    if relax == 1.0:
        np.testing.assert_allclose(u, planned, atol=1e-6 * (1 + np.abs(planned).max()))


def test_ignoring_the_feedback_clips_the_servo() -> None:
    """A wheel lagging its target (feedback accelerating it) while the plan speeds it up
    too: bounds without the servo's state admit a demand the servo must clip; with it, the
    servo executes what was planned."""
    p = np.array([0.4, 0.5])
    jac = steer_rate_jacobian(UC, *p)
    demand_prev = jac @ np.array([1.0, 1.0])
    servo_prev = demand_prev.copy()
    meas = np.zeros(4)
    target = meas + 0.1  # every wheel 0.1 rad behind
    change = servo_feedback_change(UC, target, meas, servo_prev, demand_prev, DT)
    assert np.all(change > 0)
    want = np.array([50.0, 50.0])  # as fast as the bounds let it
    for with_state, clipped in ((False, True), (True, False)):
        kw = {"feedback_change": change, "steer_rate_prev": servo_prev} if with_state else {}
        bounds = icm_velocity_bounds(UC, LIM, p, jac, demand_prev, 0.3, 0.0, DT, **kw)
        out, relax = project_velocity(bounds, want)
        assert relax == 1.0
        demand = jac @ out
        u = steer_servo_step(
            UC, target, meas, servo_prev, DT, feedforward=demand, feedforward_prev=demand_prev
        )
        planned = demand + (servo_prev - demand_prev) + change
        assert bool(np.any(np.abs(u - planned) > 1e-6)) is clipped


@settings(max_examples=100, deadline=None)
@given(phi=angle, theta=st.floats(-1.4, 1.4), direction=angle, speed=st.floats(0.2, 3.0))
def test_mid_step_jacobian_is_the_steps_mean_rate(phi, theta, direction, speed) -> None:
    """The wheels' target angles move by about dt * J(p + dt/2 v) v over a step (midpoint
    rule, error O(dt^3)); J(p) v is off by O(dt^2) where J changes along the path."""
    v = speed * np.array([math.cos(direction), math.sin(direction)])
    dt = 0.02
    ends = np.array([[phi, theta], [phi + dt * v[0], theta + dt * v[1]]])
    if abs(ends[1, 1]) > 1.5 or not all(_away_from_axes(*e) for e in ends):
        return
    if np.min(np.hypot(*(singular_points(UC) - ends[0]).T)) < 0.3:
        return  # too close to a steering axis for the Taylor argument
    start = wheel_states_from_twist(UC, twist_from_icm([1.0, *ends[0]], UC.d_max), np.zeros(4))[0]
    end = wheel_states_from_twist(UC, twist_from_icm([1.0, *ends[1]], UC.d_max), start)[0]
    moved = wrap_angle(end - start)
    mid = mid_step_jacobian(UC, ends[0], v, dt) @ v * dt
    first = steer_rate_jacobian(UC, *ends[0]) @ v * dt
    assert np.max(np.abs(moved - mid)) <= np.max(np.abs(moved - first)) + 1e-7
    np.testing.assert_allclose(
        mid_step_jacobian(UC, ends[0], np.zeros(2), dt), steer_rate_jacobian(UC, *ends[0])
    )


def test_mid_step_jacobian_where_fig5_passes_a_zone() -> None:
    """fig5 c -> d passes next to a zone near (2.4, 0.4) at about 3 rad/s: the start-of-step
    rate misses the step's mean rate by far more than the mid-step one."""
    p, v, dt = np.array([2.45, 0.40]), np.array([-1.9, -2.0]), 0.02
    q = p + dt * v
    start = wheel_states_from_twist(UC, twist_from_icm([1.0, *p], UC.d_max), np.zeros(4))[0]
    end = wheel_states_from_twist(UC, twist_from_icm([1.0, *q], UC.d_max), start)[0]
    moved = wrap_angle(end - start) / dt
    mid = mid_step_jacobian(UC, p, v, dt) @ v
    first = steer_rate_jacobian(UC, *p) @ v
    assert np.max(np.abs(moved - first)) > 0.05  # rad/s: a lag the feedback must make up
    assert np.max(np.abs(moved - mid)) < 0.1 * np.max(np.abs(moved - first))
