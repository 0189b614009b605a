"""The compiled backend (ppf_driver.core.compiled) computes what the numpy functions do, to
1e-10, on random states and on the edge cases (the ICM on or next to a steering axis, theta
at +-pi/2, phi across the seam, rho 0, a wheel held). A change to the numpy math that is not
made in its compiled twin fails here."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

pytest.importorskip("numba")

from ppf_driver.core import base_controller, compiled
from ppf_driver.core.angles import wrap_angle
from ppf_driver.core.base_controller import BaseController, CycleCommand
from ppf_driver.core.controllers import (
    ControllerBackend,
    ControllerKind,
    ControllerParams,
    PpfController,
    ZoneField,
)
from ppf_driver.core.controllers.limits import (
    MotionLimits,
    VelocityBounds,
    curvature_speed_cap,
    icm_velocity_bounds,
    mid_step_jacobian,
    project_velocity,
    rho_rate_limit,
)
from ppf_driver.core.icm import singular_points
from ppf_driver.core.kinematics import steer_rate_jacobian, wheel_states_from_twist
from ppf_driver.core.slip import icm_disagreement, icm_fit, slip_fit
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.core.wheel_modules import (
    desaturation_scale,
    drive_rates_from_rolling,
    lateral_slip,
    rolling_for_headings,
    servo_feedback_change,
    steer_servo_step,
)
from ppf_driver.service.measured import MeasuredMotion, ServiceCycle
from ppf_driver.service.telemetry import AgreementMonitor, OdometryIntegrator, Pose2D

UC = Undercarriage.care_o_bot_3()
M = UC.num_wheels
TOL = 1e-10
SINGULAR = singular_points(UC)
PARAMS = ControllerParams(h=0.005)
ZONES = ZoneField.for_undercarriage(UC, PARAMS)
LIMITS = MotionLimits.from_undercarriage(UC, measurement_lead=0.01)
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    compiled.warm_up(UC, PARAMS)


def close(a: Any, b: Any, what: str, slack: float = 0.0) -> None:
    """|a - b| <= (1e-10 + slack) * max(1, |a|) elementwise (inf only where both are inf)."""
    x = np.asarray(a, dtype=np.float64)
    y = np.asarray(b, dtype=np.float64)
    assert x.shape == y.shape, what
    inf = np.isinf(x) | np.isinf(y)
    assert np.array_equal(x[inf], y[inf]), f"{what}: {x} vs {y}"
    err = np.abs(x[~inf] - y[~inf])
    scale = np.maximum(1.0, np.abs(x[~inf]))
    assert np.all(err <= (TOL + slack) * scale), (
        f"{what}: largest difference {err.max():.3g} (slack {slack:.3g}): {x} vs {y}"
    )


class _Conditioning:
    """How far the reference's ICM velocity projection moves when the rows of its bounds move
    by 1e-15 relative (a few random draws), the largest since the last `take`.

    The projection is the one step of the cycle whose answer can be ill-conditioned: a corner
    of two nearly parallel bound lines moves by eps / sin(angle between them). There, two
    correct implementations that round differently disagree by about that much, whatever
    their quality (in a case hypothesis found, the reference's own answer moved by 2.4e-8
    under such noise and the two paths differed by 6e-10). The rates that follow from the
    projected velocity are compared with PROJECTION_SLACK times it added to the tolerance;
    it is 0 to rounding where the projection is well-conditioned, so elsewhere the test stays
    at 1e-10."""

    def __init__(self) -> None:
        self.worst = 0.0

    def take(self) -> float:
        worst, self.worst = self.worst, 0.0
        return worst


CONDITIONING = _Conditioning()
PROJECTION_SLACK = 100.0
#: the command's fields computed from the projected ICM velocity
PROJECTED = frozenset({"icm_rate", "steer_rate_demand", "steer_rate_cmd", "drive_rate_cmd"})
_PROJECT = base_controller.project_velocity


def _measured_projection(bounds: Any, v_target: Any, **kwargs: Any) -> Any:
    out = _PROJECT(bounds, v_target, **kwargs)
    rng = np.random.default_rng(0)
    for _ in range(4):
        rows = bounds.a * (1.0 + 1e-15 * rng.standard_normal(bounds.a.shape))
        moved = _PROJECT(dataclasses.replace(bounds, a=rows), v_target, **kwargs)[0]
        CONDITIONING.worst = max(CONDITIONING.worst, float(np.max(np.abs(moved - out[0]))))
    return out


@pytest.fixture(scope="module", autouse=True)
def _projection_conditioning() -> Any:
    """The reference controller's project_velocity measured as it runs (`_Conditioning`)."""
    patch = pytest.MonkeyPatch()
    patch.setattr(base_controller, "project_velocity", _measured_projection)
    yield
    patch.undo()


angle = st.floats(-math.pi, math.pi)
theta_st = st.one_of(
    st.floats(-math.pi / 2, math.pi / 2), st.sampled_from([-math.pi / 2, math.pi / 2, 0.0])
)
rate = st.floats(-2 * math.pi, 2 * math.pi)


@st.composite
def icm_point(draw: st.DrawFn) -> tuple[float, float]:
    """(phi, theta) anywhere, on a singular point, next to one, at theta = +-pi/2, or on
    the phi seam."""
    kind = draw(st.sampled_from(["any", "singular", "near", "pole", "seam"]))
    if kind == "any":
        return draw(angle), draw(theta_st)
    if kind == "pole":
        return draw(angle), draw(st.sampled_from([-math.pi / 2, math.pi / 2]))
    if kind == "seam":
        return draw(st.sampled_from([-math.pi, math.pi])), draw(theta_st)
    j = draw(st.integers(0, SINGULAR.shape[0] - 1))
    phi, theta = (float(x) for x in SINGULAR[j])
    if kind == "near":
        phi += draw(st.floats(-1e-3, 1e-3))
        theta += draw(st.floats(-1e-3, 1e-3))
    return phi, theta


def vec(draw: st.DrawFn, elements: st.SearchStrategy[float], n: int) -> np.ndarray:
    return np.array(draw(st.lists(elements, min_size=n, max_size=n)), dtype=np.float64)


# ----------------------------------------------------------------------------- PPF step
@SETTINGS
@given(st.data())
def test_ppf_step_agrees(data: st.DataObject) -> None:
    p = np.array(data.draw(icm_point()))
    v = vec(data.draw, rate, 2)
    p_cmd = np.array(data.draw(icm_point()))
    warm = data.draw(st.sampled_from(["zero", "random"]))
    u0 = (
        np.zeros((PARAMS.horizon, 2))
        if warm == "zero"
        else np.array(data.draw(st.lists(vec_pair(), min_size=PARAMS.horizon, max_size=32)))
    )
    ref = PpfController(ZONES, PARAMS)
    com = compiled.CompiledPpfController(ZONES, PARAMS)
    for ctl in (ref, com):
        ctl._u = u0.copy()
    for _ in range(3):  # the warm start carries over
        a = ref.step(p, v, p_cmd)
        b = com.step(p, v, p_cmd)
        assert a.state is b.state
        close(a.force, b.force, "force")
        close(a.predicted, b.predicted, "predicted")
        close(ref._u, com._u, "warm start")
        assert ref.monitor.counters() == com.monitor.counters()
        v = v + PARAMS.h / PARAMS.m * a.force
        p = p + PARAMS.h * v


def vec_pair() -> st.SearchStrategy[list[float]]:
    return st.lists(st.floats(-50.0, 50.0), min_size=2, max_size=2)


# ----------------------------------------------------------------------------- limits
@SETTINGS
@given(st.data())
def test_limits_agree(data: st.DataObject) -> None:
    p = np.array(data.draw(icm_point()))
    v = vec(data.draw, rate, 2)
    demand_prev = vec(data.draw, st.floats(-12.0, 12.0), M)
    # the servo's state: no feedback (the bounds without it), or feedback changes and last
    # commands inside and beyond the clips (+-steer_accel*dt, +-steer_rate)
    if data.draw(st.booleans()):
        feedback, u_prev = np.zeros(M), demand_prev.copy()
    else:
        feedback = vec(data.draw, st.floats(-200.0, 200.0), M)
        u_prev = vec(data.draw, st.floats(-15.0, 15.0), M)
    rho = data.draw(st.one_of(st.just(0.0), st.floats(-1.2, 1.2)))
    rho_rate = data.draw(st.one_of(st.just(0.0), st.floats(-3.0, 3.0)))
    dt = data.draw(st.sampled_from([0.002, 0.005, 0.02, 0.04]))
    lim = compiled.CompiledLimits(UC, LIMITS)
    close(steer_rate_jacobian(UC, p[0], p[1]), lim.jacobian(float(p[0]), float(p[1])), "jacobian")
    jac = mid_step_jacobian(UC, p, v, dt)
    close(jac, lim.mid_step_jacobian(float(p[0]), float(p[1]), v, dt), "mid-step jacobian")
    close(rho_rate_limit(UC, LIMITS, p), lim.rho_rate_limit(float(p[0]), float(p[1])), "rho'")
    # On a steering axis to the last bits (|J| ~ 1e15, finite) the rounding of J v is as large
    # as the bounds themselves: which candidate passes is rounding noise in either backend.
    # Within 1e-3 rad of an axis (|J| up to ~1e4) and exactly on it (J inf) they agree.
    finite = np.isfinite(jac)
    assume(not np.any(np.abs(jac[finite]) > 1e8))
    bounds = icm_velocity_bounds(
        UC,
        LIMITS,
        p,
        jac,
        demand_prev,
        rho,
        rho_rate,
        dt,
        feedback_change=feedback,
        steer_rate_prev=u_prev,
    )
    speed = float(np.hypot(v[0], v[1]))
    cap = curvature_speed_cap(UC, LIMITS, p, v)
    want = v * (cap / speed) if speed > cap else v
    ref, _ = project_velocity(bounds, want)
    got = lim.velocity(
        float(p[0]), float(p[1]), jac, demand_prev, feedback, u_prev, rho, rho_rate, dt, v
    )
    close(ref, got, "limited velocity")


@SETTINGS
@given(st.data())
def test_mid_step_jacobian_agrees(data: st.DataObject) -> None:
    """Including a mid-step point beyond theta = +-pi/2 (clamped) and onto an axis."""
    p = np.array(data.draw(icm_point()))
    v = vec(data.draw, st.floats(-400.0, 400.0), 2)
    dt = data.draw(st.sampled_from([0.002, 0.005, 0.02, 0.04]))
    lim = compiled.CompiledLimits(UC, LIMITS)
    close(
        mid_step_jacobian(UC, p, v, dt),
        lim.mid_step_jacobian(float(p[0]), float(p[1]), v, dt),
        "mid-step jacobian",
    )


def test_mid_step_jacobian_on_an_axis() -> None:
    """The ICM held on a steering axis (v = 0): the same huge rows (|J| ~ 1e15) in both."""
    lim = compiled.CompiledLimits(UC, LIMITS)
    for point in SINGULAR:
        ref = mid_step_jacobian(UC, point, np.zeros(2), 0.01)
        got = lim.mid_step_jacobian(float(point[0]), float(point[1]), np.zeros(2), 0.01)
        assert np.max(np.abs(ref)) > 1e12
        close(ref, got, "mid-step jacobian on an axis")


# ----------------------------------------------------------------------------- wheels
@SETTINGS
@given(st.data())
def test_wheel_block_agrees(data: st.DataObject) -> None:
    phi, theta = data.draw(icm_point())
    direction = np.array(
        [math.cos(theta) * math.cos(phi), math.cos(theta) * math.sin(phi), math.sin(theta)]
    ) / np.array([1.0, 1.0, UC.d_max])
    if data.draw(st.booleans()):
        direction = np.zeros(3)  # a stop: every wheel keeps its angle
    steer_prev = vec(data.draw, st.floats(-8.0, 8.0), M)
    meas = steer_prev + vec(data.draw, st.floats(-1.0, 1.0), M)
    now = meas + vec(data.draw, st.floats(-0.05, 0.05), M)
    u_prev = vec(data.draw, st.floats(-10.0, 10.0), M)
    ff = vec(data.draw, st.floats(-12.0, 12.0), M)
    ff_prev = vec(data.draw, st.floats(-12.0, 12.0), M)
    mid = vec(data.draw, st.floats(-1.2, 1.2), 3)
    dt = data.draw(st.sampled_from([0.002, 0.005, 0.02]))
    hold = data.draw(st.booleans())
    wheels = compiled.CompiledWheels(UC)
    target, unit = wheels.targets(direction, steer_prev, meas, hold)
    if hold:
        ref_target, ref_unit = meas.copy(), np.zeros(M)
    else:
        ref_target, ref_unit = wheel_states_from_twist(UC, direction, steer_prev, meas)
    close(ref_target, target, "steer target")
    close(ref_unit, unit, "unit rolling")
    close(
        servo_feedback_change(UC, ref_target, now, u_prev, ff_prev, dt),
        wheels.feedback_change(target, now, u_prev, ff_prev, dt),
        "feedback change",
    )
    servo, rolling, error, side = wheels.step(
        direction, target, meas, now, u_prev, ff, ff_prev, dt, mid
    )
    ref_servo = steer_servo_step(UC, ref_target, now, u_prev, dt, ff, ff_prev)
    close(ref_servo, servo, "servo")
    heading = now + 0.5 * dt * ref_servo
    close(float(np.max(lateral_slip(UC, direction, heading))), side, "side slip")
    close(rolling_for_headings(UC, mid, heading), rolling, "rolling")
    close(wrap_angle(ref_target - meas), error, "steer error")
    close(
        desaturation_scale(UC, 20 * rolling),
        compiled.desaturation_k(20 * rolling, 12.267),
        "desaturation",
    )
    close(
        drive_rates_from_rolling(UC, rolling, servo),
        compiled.drive_rates_k(rolling, servo, UC.drive_coupling_factor),
        "drive rates",
    )


@SETTINGS
@given(st.data())
def test_agreement_monitor_agrees(data: st.DataObject) -> None:
    kind = data.draw(st.sampled_from(["random", "one icm", "parallel"]))
    if kind == "random":
        steer = vec(data.draw, st.floats(-8.0, 8.0), M)
    else:
        phi, theta = data.draw(icm_point())
        if kind == "parallel":
            theta = 0.0
        twist = np.array(
            [math.cos(theta) * math.cos(phi), math.cos(theta) * math.sin(phi), math.sin(theta)]
        ) / np.array([1.0, 1.0, UC.d_max])
        steer, _ = wheel_states_from_twist(UC, twist, UC.neutral_steer)
        steer = steer + vec(data.draw, st.floats(-1e-3, 1e-3), M)
    wheels = compiled.CompiledWheels(UC)
    ref_icm, ref_err = icm_fit(UC, steer)
    got_icm, got_err = wheels.icm_fit(steer)
    close(ref_icm, got_icm, "measured icm")
    close(ref_err, got_err, "inconsistency")
    a = np.array(data.draw(icm_point()))
    close(
        icm_disagreement(a, ref_icm),
        compiled.icm_disagreement_k(float(a[0]), float(a[1]), *(float(x) for x in ref_icm)),
        "disagreement",
    )


@SETTINGS
@given(st.data())
def test_slip_residual_agrees(data: st.DataObject) -> None:
    steer = vec(data.draw, st.floats(-8.0, 8.0), M)
    steer_rate = vec(data.draw, st.floats(-10.0, 10.0), M)
    if data.draw(st.booleans()):  # wheels that agree: a residual of (nearly) zero
        phi, theta = data.draw(icm_point())
        twist = np.array(
            [math.cos(theta) * math.cos(phi), math.cos(theta) * math.sin(phi), math.sin(theta)]
        ) / np.array([1.0, 1.0, UC.d_max])
        steer, rolling = wheel_states_from_twist(UC, twist, UC.neutral_steer)
        drive = drive_rates_from_rolling(UC, rolling, steer_rate)
    else:
        drive = vec(data.draw, st.floats(-12.0, 12.0), M)
    ref = float(slip_fit(UC, steer, steer_rate, drive)[1])
    for ctl in both(ControllerKind.PPF, False):
        close(ref, ctl.slip_residual(steer, steer_rate, drive), "slip residual")


# ----------------------------------------------------------------------------- whole cycle
def both(kind: ControllerKind, unlimited: bool) -> tuple[BaseController, BaseController]:
    make = [
        BaseController(UC, PARAMS.replace(backend=b), kind, LIMITS, unlimited=unlimited)
        for b in ("numpy", "compiled")
    ]
    assert make[0].backend is ControllerBackend.NUMPY
    assert make[1].backend is ControllerBackend.COMPILED
    return make[0], make[1]


def same_command(a: Any, b: Any) -> None:
    """Every field of two commands within 1e-10 (the projected rates: plus the slack of the
    reference's projections since the last comparison, `_Conditioning`)."""
    slack = PROJECTION_SLACK * CONDITIONING.take()
    for name in CycleCommand.__dataclass_fields__:
        x, y = (
            (c[name] for c in (a, b))
            if isinstance(a, dict)
            else (getattr(a, name), getattr(b, name))
        )
        if isinstance(x, bool):
            assert x == y, name
        else:
            close(x, y, name, slack if name in PROJECTED else 0.0)


twist_st = st.one_of(
    st.just((0.0, 0.0, 0.0)),  # rho 0
    st.tuples(st.floats(-1.1, 1.1), st.floats(-1.1, 1.1), st.floats(-1.8, 1.8)),
    st.tuples(st.just(0.0), st.just(0.0), st.floats(-1.8, 1.8)),  # theta +-pi/2
)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    sections=st.lists(st.tuples(twist_st, st.integers(1, 40)), min_size=1, max_size=6),
    start=st.lists(st.floats(-4.0, 4.0), min_size=M, max_size=M),
    kind=st.sampled_from([ControllerKind.PPF, ControllerKind.PF]),
    unlimited=st.booleans(),
)
def test_base_controller_cycles_agree(
    sections: list[tuple[tuple[float, float, float], int]],
    start: list[float],
    kind: ControllerKind,
    unlimited: bool,
) -> None:
    ref, com = both(kind, unlimited)
    meas = np.array(start)
    for ctl in (ref, com):
        ctl.reset(meas)
    dt = PARAMS.h
    for twist, steps in sections:
        for _ in range(steps):
            a = ref.step(np.array(twist), meas, dt)
            b = com.step(np.array(twist), meas, dt)
            same_command(a, b)
            meas = meas + dt * a.steer_rate_cmd


@pytest.mark.parametrize("j", range(SINGULAR.shape[0]))
def test_step_icm_onto_a_steering_axis_agrees(j: int) -> None:
    """Targets exactly on each singular point, taken as given (no antipode choice)."""
    ref, com = both(ControllerKind.PPF, False)
    meas = UC.neutral_steer.copy()
    for ctl in (ref, com):
        ctl.reset(meas)
    target = np.array([0.5, *SINGULAR[j]])
    for _ in range(60):
        a = ref.step_icm(target, meas, PARAMS.h, choose_antipode=False)
        b = com.step_icm(target, meas, PARAMS.h, choose_antipode=False)
        same_command(a, b)
        meas = meas + PARAMS.h * a.steer_rate_cmd


def test_the_comparison_can_fail() -> None:
    """The tolerance check itself rejects a difference above 1e-10."""
    with pytest.raises(AssertionError):
        close(np.array([1.0, 2.0]), np.array([1.0, 2.0 + 1e-8]), "x")


def test_a_well_conditioned_projection_gives_no_slack() -> None:
    """Bound lines at right angles: the projection's answer does not move under 1e-15 noise
    of the rows beyond rounding, so the projected rates keep the 1e-10 tolerance."""
    bounds = VelocityBounds(
        np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([-0.1, -0.1]), np.array([0.1, 0.1]), 2
    )
    CONDITIONING.take()
    v, _ = _measured_projection(bounds, np.array([0.5, 0.3]))
    assert np.allclose(v, [0.1, 0.1])
    assert PROJECTION_SLACK * CONDITIONING.take() < 1e-12


def test_the_reference_controller_is_measured() -> None:
    """The module's reference controllers run the measured projection (else the slack would
    be 0 everywhere and the ill-conditioned cases would fail)."""
    assert base_controller.project_velocity is _measured_projection


# ----------------------------------------------------------------------------- the fused cycle
@pytest.mark.parametrize(
    ("twist", "steer", "dt", "word"),
    [
        ((float("nan"), 0.0, 0.0), np.zeros(M), PARAMS.h, "target_twist"),
        ((0.0, float("inf"), 0.0), np.zeros(M), PARAMS.h, "target_twist"),
        ((1.5e308, 1.5e308, 0.0), np.zeros(M), PARAMS.h, "target_icm"),  # rho overflows
        ((0.3, 0.0, 0.1), np.array([0.0, np.nan, 0.0, 0.0]), PARAMS.h, "steer_measured"),
        ((0.3, 0.0, 0.1), np.zeros(M), 0.0, "dt"),
        ((0.3, 0.0, 0.1), np.zeros(M), float("nan"), "dt"),
    ],
)
def test_refused_input_changes_nothing(
    twist: tuple[float, float, float], steer: np.ndarray, dt: float, word: str
) -> None:
    """The compiled cycle refuses what the numpy one refuses, with the same error, and its
    state is as if the call had not been made."""
    ref, com = both(ControllerKind.PPF, False)
    untouched = BaseController(UC, PARAMS.replace(backend="compiled"), ControllerKind.PPF, LIMITS)
    meas = np.zeros(M)
    for ctl in (ref, com, untouched):
        ctl.reset(meas)
        ctl.step(np.array([0.3, 0.1, 0.2]), meas, PARAMS.h)
    for ctl in (ref, com):
        with pytest.raises(ValueError, match=word):
            ctl.step(np.array(twist), steer, dt)
    same_command(
        untouched.step(np.array([0.3, 0.1, 0.2]), meas, PARAMS.h),
        com.step(np.array([0.3, 0.1, 0.2]), meas, PARAMS.h),
    )
    assert com.controller.monitor.counters() == untouched.controller.monitor.counters()


def test_a_kept_command_is_not_overwritten() -> None:
    """Each compiled cycle's arrays are its own (telemetry keeps a command for later)."""
    _, com = both(ControllerKind.PPF, False)
    meas = np.zeros(M)
    com.reset(meas)
    first = com.step(np.array([0.3, 0.1, 0.2]), meas, PARAMS.h)
    kept = {name: np.array(getattr(first, name)) for name in first.__dataclass_fields__}
    for _ in range(5):
        com.step(np.array([-0.2, 0.3, -0.4]), meas, PARAMS.h)
    for name, value in kept.items():
        assert np.array_equal(np.asarray(getattr(first, name)), value), name


def test_lists_and_tuples_take_the_checked_path() -> None:
    """Inputs that are not float64 arrays are checked and converted, with the same result."""
    ref, com = both(ControllerKind.PPF, False)
    for ctl in (ref, com):
        ctl.reset(np.zeros(M))
    for _ in range(3):
        same_command(
            ref.step((0.3, 0.1, 0.2), [0.0] * M, PARAMS.h),
            com.step([0.3, 0.1, 0.2], (0, 0, 0, 0), np.float64(PARAMS.h)),
        )


def test_a_huge_finite_twist_is_followed_within_the_limits() -> None:
    """A finite twist far beyond the drives (rho 1.4e308): both backends accept it and
    command the same finite, capped motion."""
    ref, com = both(ControllerKind.PPF, False)
    meas = np.zeros(M)
    for ctl in (ref, com):
        ctl.reset(meas)
    for _ in range(20):
        a = ref.step(np.array([1e308, 1e308, 0.0]), meas, PARAMS.h)
        b = com.step(np.array([1e308, 1e308, 0.0]), meas, PARAMS.h)
        same_command(a, b)
        assert np.all(np.isfinite(b.drive_rate_cmd)) and np.all(np.isfinite(b.steer_rate_cmd))
        meas = meas + PARAMS.h * a.steer_rate_cmd


# ----------------------------------------------------------------------------- service cycle
def service_pair(unlimited: bool = False) -> tuple[ServiceCycle, ServiceCycle]:
    """A ServiceCycle on each backend (numpy: the reference path; compiled: one kernel)."""
    out = []
    for ctl in both(ControllerKind.PPF, unlimited):
        out.append(
            ServiceCycle(ctl, MeasuredMotion(UC), OdometryIntegrator(), AgreementMonitor(UC, 7))
        )
    assert out[0]._kernel is None and out[1]._kernel is not None
    return out[0], out[1]


def wheel_meas(steer: np.ndarray, steer_rate: np.ndarray, drive_rate: np.ndarray) -> Any:
    """The driver's WheelMeasurements of these wheel states (fresh, no age)."""
    from hw.types import WheelMeasurements

    z = np.zeros(M)
    return WheelMeasurements(steer, steer_rate, z, drive_rate, z, z, True, 0.0)


def same_service_cycle(a: tuple[Any, Any, Any], b: tuple[Any, Any, Any]) -> None:
    same_command(a[0], b[0])
    close(a[1].rolling, b[1].rolling, "rolling")
    close(a[1].twist, b[1].twist, "measured twist")
    close(a[1].slip, b[1].slip, "slip")
    close([a[2].x, a[2].y, a[2].yaw], [b[2].x, b[2].y, b[2].yaw], "pose")


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@example(  # the final public step projects onto nearly parallel bound lines (see _Conditioning)
    sections=[((0.0, 0.0, 1.0), 10)], start=[0.0, 1.0, 2.0, 0.0], noise=0.0, unlimited=False, seed=0
)
@given(
    sections=st.lists(st.tuples(twist_st, st.integers(1, 30)), min_size=1, max_size=5),
    start=st.lists(st.floats(-4.0, 4.0), min_size=M, max_size=M),
    noise=st.floats(0.0, 0.5),
    unlimited=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_service_cycles_agree(
    sections: list[tuple[tuple[float, float, float], int]],
    start: list[float],
    noise: float,
    unlimited: bool,
    seed: int,
) -> None:
    """The compiled service cycle (controller, measured motion, odometry, agreement window
    in one kernel call) against the numpy reference, cycle after cycle: the wheels follow
    the commands with measurement noise, so the measured motion is not the commanded one."""
    ref, com = service_pair(unlimited)
    rng = np.random.default_rng(seed)
    steer = np.array(start)
    for sc in (ref, com):
        sc.controller.reset(steer)
    steer_rate = np.zeros(M)
    drive_rate = np.zeros(M)
    dt = PARAMS.h
    for twist, steps in sections:
        for _ in range(steps):
            meas = wheel_meas(steer, steer_rate, drive_rate)
            a = ref.step(np.array(twist), meas, dt, 1.3 * dt)
            b = com.step(np.array(twist), meas, dt, 1.3 * dt)
            same_service_cycle(a, b)
            steer = steer + dt * a[0].steer_rate_cmd + noise * 0.01 * rng.standard_normal(M)
            steer_rate = a[0].steer_rate_cmd + noise * rng.standard_normal(M)
            drive_rate = a[0].drive_rate_cmd + noise * rng.standard_normal(M)
    close(ref.odometry.state, com.odometry.state, "odometry state")
    close(ref.agreement.window, com.agreement.window, "agreement window")
    assert np.array_equal(ref.agreement.head, com.agreement.head)
    assert ref.agreement.summary() == pytest.approx(com.agreement.summary(), abs=1e-10)
    assert ref.agreement.section().keys() == com.agreement.section().keys()
    for key, value in ref.agreement.section().items():
        close(value, com.agreement.section()[key], key)
    # the public step continues from the state the service cycle left (rho law included)
    for sc in (ref, com):
        assert sc.controller.rho_law.rho == pytest.approx(a[0].icm[0], abs=1e-10)
    same_command(
        ref.controller.step(np.array([0.2, 0.1, 0.3]), steer, dt),
        com.controller.step(np.array([0.2, 0.1, 0.3]), steer, dt),
    )


@SETTINGS
@given(st.data())
def test_measured_motion_agrees(data: st.DataObject) -> None:
    steer = vec(data.draw, st.floats(-8.0, 8.0), M)
    steer_rate = vec(data.draw, st.floats(-10.0, 10.0), M)
    drive_rate = vec(data.draw, st.floats(-12.0, 12.0), M)
    ref = MeasuredMotion(UC).step(steer, steer_rate, drive_rate)
    cycle = compiled.CompiledCycle(UC, PARAMS, LIMITS, 0.03)
    out = np.full(M + 6, np.nan)
    assert compiled.measured_motion_k(
        cycle.axes, cycle.consts, steer, steer_rate, drive_rate, out, 2
    )
    close(ref.rolling, out[2 : 2 + M], "rolling")
    close(ref.twist, out[2 + M : 5 + M], "twist")
    close(ref.slip, out[5 + M], "slip")


def test_a_singular_fit_is_left_to_the_reference() -> None:
    """All axes at the origin, no offset: no rotation can be told from the wheels."""
    c = compiled.CompiledCycle(UC, PARAMS, LIMITS, 0.03).consts.copy()
    c[1] = 0.0  # _C_OFFSET
    out = np.zeros(M + 4)
    z = np.zeros(M)
    assert not compiled.measured_motion_k(np.zeros((M, 2)), c, z, z, z, out, 0)


@SETTINGS
@given(
    vx=st.floats(-2.0, 2.0),
    vy=st.floats(-2.0, 2.0),
    wz=st.one_of(st.floats(-3.0, 3.0), st.floats(-1e-5, 1e-5), st.just(0.0)),
    dt=st.floats(0.0, 0.1),
    yaw=st.one_of(st.floats(-math.pi, math.pi), st.sampled_from([math.pi, -math.pi + 1e-9])),
)
def test_odometry_agrees(vx: float, vy: float, wz: float, dt: float, yaw: float) -> None:
    ref = OdometryIntegrator(Pose2D(0.4, -1.0, yaw))
    state = ref.state.copy()
    pose = ref.step(np.array([vx, vy, wz]), dt)
    assert compiled.odometry_k(state, vx, vy, wz, dt)
    close([pose.x, pose.y, pose.yaw, ref.distance, ref.turned], state, "odometry")
    assert not compiled.odometry_k(state, math.nan, vy, wz, dt)
    assert not compiled.odometry_k(state, vx, vy, wz, -1.0)


def test_a_non_finite_measurement_fails_as_before_and_changes_no_odometry() -> None:
    """A NaN measured rate (the driver never gives one): the odometry refuses the twist
    with the ValueError of OdometryIntegrator.step on either backend, its pose unchanged."""
    for sc in service_pair():
        sc.controller.reset(np.zeros(M))
        before = sc.odometry.state.copy()
        bad = wheel_meas(np.zeros(M), np.zeros(M), np.array([0.0, np.nan, 0.0, 0.0]))
        with pytest.raises(ValueError, match="twist must be finite"):
            sc.step(np.array([0.3, 0.0, 0.1]), bad, PARAMS.h, PARAMS.h)
        assert np.array_equal(sc.odometry.state, before)


def test_a_refused_target_changes_nothing_in_the_service_cycle() -> None:
    ref, com = service_pair()
    meas = wheel_meas(np.zeros(M), np.zeros(M), np.zeros(M))
    for sc in (ref, com):
        sc.controller.reset(np.zeros(M))
        sc.step(np.array([0.3, 0.1, 0.2]), meas, PARAMS.h, PARAMS.h)
        state = (sc.controller._state.copy(), sc.odometry.state.copy(), sc.agreement.head.copy())
        with pytest.raises(ValueError, match="target_twist"):
            sc.step(np.array([np.nan, 0.0, 0.0]), meas, PARAMS.h, PARAMS.h)
        after = (sc.controller._state, sc.odometry.state, sc.agreement.head)
        for x, y in zip(state, after, strict=True):
            assert np.array_equal(x, y)


def test_a_kept_service_cycle_is_not_overwritten() -> None:
    """The command, motion and pose of a compiled service cycle stay as they were."""
    _, com = service_pair()
    com.controller.reset(np.zeros(M))
    first = com.step(np.array([0.3, 0.1, 0.2]), wheel_meas(*(np.full(M, 0.1),) * 3), 0.01, 0.01)
    kept = [np.array(getattr(first[0], n)) for n in first[0].__dataclass_fields__]
    motion = (first[1].rolling.copy(), first[1].twist.copy(), first[1].slip)
    pose = (first[2].x, first[2].y, first[2].yaw)
    for _ in range(4):
        com.step(np.array([-0.2, 0.3, -0.4]), wheel_meas(*(np.full(M, 0.3),) * 3), 0.01, 0.01)
    for n, value in zip(first[0].__dataclass_fields__, kept, strict=True):
        assert np.array_equal(np.asarray(getattr(first[0], n)), value), n
    assert np.array_equal(first[1].rolling, motion[0]) and first[1].slip == motion[2]
    assert np.array_equal(first[1].twist, motion[1])
    assert (first[2].x, first[2].y, first[2].yaw) == pose
    assert first[2] == Pose2D(*pose) and Pose2D(*pose) == first[2]  # a Pose2D like any
    same_command(dataclasses.asdict(first[0]), dataclasses.asdict(first[0].command()))
