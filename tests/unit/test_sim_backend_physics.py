"""Physics of the simulated undercarriage (pure, time passed in) and fault specs."""

from __future__ import annotations

import numpy as np
import pytest

from ppf_driver.core import MotorScaling, Undercarriage, drive_rates_from_rolling
from ppf_driver.errors import PpfError
from sim_backend.faults import FaultKind, parse_fault_spec
from sim_backend.physics import UndercarriagePhysics, slip_from_wheel_states

UC = Undercarriage.care_o_bot_3()
SC = MotorScaling.care_o_bot_3()


def physics(steer0=(0.0, 0.0, 0.0, 0.0), accel=1e6, **kw) -> UndercarriagePhysics:
    return UndercarriagePhysics(
        UC,
        SC,
        max_velocity=np.full(8, 400.0),
        max_accel=np.full(8, accel),
        initial_steer=np.array(steer0),
        t0=0.0,
        dt=0.001,
        **kw,
    )


def motor_targets(steer_rate, drive_rate) -> np.ndarray:
    s, d = SC.motor_from_wheel(steer_rate, drive_rate)
    return np.concatenate([s, d])


def run(p: UndercarriagePhysics, t_end: float, target: np.ndarray, ramp: float = 1e9) -> None:
    t = p.t
    while t < t_end - 1e-9:
        t = min(t_end, t + 0.005)
        p.advance(t, target, np.full(8, ramp))


def test_straight_drive_integrates_the_pose_without_slip():
    p = physics()
    rolling = 2.0  # rad/s -> 0.15 m/s
    run(p, 2.0, motor_targets(np.zeros(4), np.full(4, rolling)))
    gt = p.ground_truth()
    assert gt.twist == pytest.approx([0.15, 0.0, 0.0], abs=1e-9)
    assert gt.pose[0] == pytest.approx(0.3, abs=0.002)  # velocity loop lag: a few mm
    assert abs(gt.pose[1]) < 1e-9 and gt.slip.max() < 1e-9


def test_signs_and_gears_go_through_motor_scaling():
    p = physics()
    run(p, 0.5, motor_targets(np.zeros(4), np.full(4, 1.0)))
    assert p.vel[4:] == pytest.approx([30.0, -30.0, 30.0, -30.0])  # drive gear 30, signs


def test_acceleration_ramp_limits_the_velocity():
    p = physics()
    target = motor_targets(np.zeros(4), np.full(4, 10.0))  # 300 rad/s at the motor
    run(p, 0.1, target, ramp=1000.0)  # 1000 rad/s^2: 100 rad/s after 0.1 s
    assert np.abs(p.vel[4:]) == pytest.approx(np.full(4, 100.0), abs=6.0)
    assert np.all(np.abs(p.vel[4:]) <= 100.0 + 1e-9)


def test_steering_with_the_drive_motor_still_rolls_the_wheel_by_the_coupling():
    p = physics()
    run(p, 1.0, motor_targets(np.full(4, 1.0), np.zeros(4)))
    gt = p.ground_truth()
    assert gt.steer == pytest.approx(np.full(4, 1.0), abs=0.02)
    assert gt.rolling == pytest.approx(np.full(4, -UC.drive_coupling_factor * 1.0), abs=1e-6)


def test_compensated_steering_does_not_roll():
    p = physics()
    steer_rate = np.full(4, 1.0)
    drive = drive_rates_from_rolling(UC, np.zeros(4), steer_rate)
    run(p, 1.0, motor_targets(steer_rate, drive))
    assert p.ground_truth().rolling == pytest.approx(np.zeros(4), abs=1e-9)


def test_wheels_that_disagree_show_slip():
    p = physics()
    run(p, 0.5, motor_targets(np.zeros(4), np.array([2.0, 2.0, 2.0, -2.0])))
    gt = p.ground_truth()
    assert gt.slip.max() > 0.05
    agree = physics()
    run(agree, 0.5, motor_targets(np.zeros(4), np.full(4, 2.0)))
    assert agree.ground_truth().slip.max() < 1e-9


def test_rotation_in_place_from_the_icm_at_the_centre():
    steer = np.arctan2(UC.steer_axes[:, 0], -UC.steer_axes[:, 1])  # tangential
    p = physics(steer0=steer)
    wz = 0.5
    speed = wz * np.hypot(UC.steer_axes[:, 0], UC.steer_axes[:, 1])
    rolling = (speed + wz * UC.wheel_offset) / UC.wheel_radius
    run(p, 1.0, motor_targets(np.zeros(4), rolling))
    gt = p.ground_truth()
    assert gt.twist == pytest.approx([0.0, 0.0, wz], abs=1e-9)
    assert gt.slip.max() < 1e-9
    assert slip_from_wheel_states(UC, gt.steer, gt.rolling, gt.twist) == pytest.approx(gt.slip)


def test_measurements_are_delayed():
    p = physics(delay=0.010)
    run(p, 0.2, motor_targets(np.zeros(4), np.full(4, 5.0)), ramp=1000.0)
    pos_now, vel_now = p.pos.copy(), p.vel.copy()
    pos_d, vel_d = p.delayed(p.t)
    assert np.all(np.abs(vel_d[4:]) < np.abs(vel_now[4:]))  # still accelerating
    # 10 ms ago at ~100-150 rad/s: ~1-1.5 rad less
    assert np.abs(pos_now[4:] - pos_d[4:]) == pytest.approx(np.abs(vel_now[4:]) * 0.010, rel=0.1)


def test_fault_specs():
    s = parse_fault_spec("silent:3@5+2")
    assert (s.kind, s.node, s.at, s.duration) == (FaultKind.SILENT, 3, 5.0, 2.0)
    assert parse_fault_spec("fault:2=0x4310").value == 0x4310
    assert parse_fault_spec("fault:2").value == 0x2310
    assert parse_fault_spec("delay:4=0.5").value == 0.5
    assert parse_fault_spec("bus-off@1").node is None
    for bad, why in [
        ("melt:3", "unknown kind"),
        ("silent", "takes a node"),
        ("bus-off:3", "no node"),
        ("silent:x", "expected KIND"),
    ]:
        with pytest.raises(ValueError, match=why):
            parse_fault_spec(bad)


def _numpy_reference_step(
    p: UndercarriagePhysics, state: dict[str, np.ndarray], target: np.ndarray, ramp: np.ndarray
) -> None:
    """One motor step in the element-wise numpy form (what the float loops must reproduce)."""
    dt = p.dt
    goal = np.clip(target, -p.max_velocity, p.max_velocity)
    state["demand"] += np.clip(goal - state["demand"], -ramp * dt, ramp * dt)
    dv = (state["demand"] - state["vel"]) * min(1.0, dt / p.tau)
    state["vel"] += np.clip(dv, -p.max_accel * dt, p.max_accel * dt)
    state["pos"] += state["vel"] * dt


def test_motor_steps_are_the_numpy_form_bit_for_bit_also_at_rest_and_at_constant_rate():
    p = physics(accel=3000.0, steer0=(0.1, -0.2, 0.3, 0.0), delay=0.004)
    ref = {"pos": p.pos, "vel": p.vel, "demand": p.demand}
    rng = np.random.default_rng(7)
    t, k_ref = 0.0, 0
    for k in range(400):
        t += rng.uniform(0.0003, 0.03)
        if k % 9 == 0:  # a new command now and then: in between, rates converge or rest
            target = rng.uniform(-300.0, 300.0, 8) * (k % 18 == 0)
            ramp = rng.uniform(50.0, 20000.0, 8)
        p.advance(t, target, ramp)
        steps = round((p.t - 0.0) / p.dt) - k_ref
        for _ in range(steps):
            _numpy_reference_step(p, ref, target, ramp)
        k_ref += steps
        assert np.array_equal(p.pos, ref["pos"]) and np.array_equal(p.vel, ref["vel"])
        assert np.array_equal(p.demand, ref["demand"])
    assert np.any(p.vel != 0.0)


def test_delayed_reports_the_newest_step_not_after_the_delay_and_the_oldest_before():
    p = physics(delay=0.003)  # dt 1 ms: 3 steps back
    target = motor_targets(np.zeros(4), np.full(4, 5.0))
    p.advance(0.010, target, np.full(8, 1000.0))
    pos_then = p.pos
    p.advance(0.013, target, np.full(8, 1000.0))
    pos_d, _ = p.delayed(0.013)
    assert np.array_equal(pos_d, pos_then)
    assert np.array_equal(p.delayed(-5.0)[0], p.delayed(0.0)[0])  # the oldest kept step


def test_without_base_tracking_the_ground_truth_is_refused():
    p = physics(track_base=False)
    run(p, 0.1, motor_targets(np.zeros(4), np.full(4, 1.0)))
    assert p.vel[4:] == pytest.approx([30.0, -30.0, 30.0, -30.0], rel=0.01)
    with pytest.raises(PpfError, match="track_base"):
        p.ground_truth()
