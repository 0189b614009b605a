"""BaseController: the whole cycle from a target twist to wheel-module commands."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from ppf_driver.core import Undercarriage, twist_from_icm, wheel_states_from_twist
from ppf_driver.core.base_controller import BaseController, CycleCommand, icm_from_steer_angles
from ppf_driver.core.controllers import ControllerKind, ControllerParams, IcmStep, PpfController

UC = Undercarriage.care_o_bot_3()
DT = 0.02


def steer_for(phi: float, theta: float) -> np.ndarray:
    direction = twist_from_icm([1.0, phi, theta], UC.d_max)
    steer, _ = wheel_states_from_twist(UC, direction, np.zeros(4))
    return steer


def drive(ctl: BaseController, twist: tuple, seconds: float) -> list[CycleCommand]:
    """Closed loop with perfect steering: the measured angles are the last targets."""
    out = []
    for _ in range(round(seconds / DT)):
        meas = out[-1].steer_target if out else ctl._steer_target
        out.append(ctl.step(twist, meas, DT))
    return out


@pytest.fixture(params=list(ControllerKind), ids=lambda k: k.value)
def ctl(request: pytest.FixtureRequest) -> BaseController:
    c = BaseController(UC, ControllerParams(), request.param)
    c.reset(np.zeros(4))
    return c


def test_command_shapes(ctl: BaseController) -> None:
    cmd = ctl.step((0.3, 0.1, 0.2), np.zeros(4), DT)
    for name in ("target_icm", "icm", "icm_rate", "twist"):
        assert getattr(cmd, name).shape == (3,)
    for name in ("steer_target", "steer_rate_demand", "steer_rate_cmd", "rolling_cmd"):
        assert getattr(cmd, name).shape == (4,)
    n = 0 if ctl.kind in (ControllerKind.PF, ControllerKind.PF_CLASSIC) else ctl.params.horizon
    assert cmd.predicted.shape == (n, 2)
    assert np.all(np.abs(cmd.predicted[:, 0]) <= math.pi)
    np.testing.assert_allclose(
        cmd.drive_rate_cmd, cmd.rolling_cmd + UC.drive_coupling_factor * cmd.steer_rate_cmd
    )
    np.testing.assert_allclose(cmd.twist, twist_from_icm(cmd.icm, UC.d_max))


def test_reaches_the_target_twist(ctl: BaseController) -> None:
    target = (0.3, 0.2, 0.4)
    cmds = drive(ctl, target, 8.0)
    np.testing.assert_allclose(cmds[-1].twist, target, atol=2e-3)


@pytest.mark.parametrize("unlimited", [False, True], ids=["limited", "unlimited"])
def test_reversal_moves_no_wheel(ctl: BaseController, unlimited: bool) -> None:
    if unlimited:
        ctl = BaseController(UC, ControllerParams(), ctl.kind, unlimited=True)
        ctl.reset(np.zeros(4))
    # Within the limits the ramps of rho' during the reversal slow the ICM's last creep a
    # little (the wheels turn less, not more); without them the steering is identical.
    tol = 1e-12 if unlimited else 1e-3
    forward = drive(ctl, (0.3, 0.1, 0.3), 5.0)
    icm_before = forward[-1].icm.copy()
    assert icm_before[0] > 0.29
    ahead = copy.deepcopy(ctl)
    back = drive(ctl, (-0.3, -0.1, -0.3), 4.0)
    onward = drive(ahead, (0.3, 0.1, 0.3), 4.0)
    for cmd, same in zip(back, onward, strict=True):
        # The steering does exactly what it would have done had the command not reversed.
        np.testing.assert_allclose(cmd.steer_target, same.steer_target, atol=tol)
        np.testing.assert_allclose(cmd.steer_rate_demand, same.steer_rate_demand, atol=tol)
        assert np.max(np.abs(cmd.steer_target - forward[-1].steer_target)) < 0.01
    assert back[-1].icm[0] == pytest.approx(-icm_before[0], abs=2e-3)  # rho through zero
    np.testing.assert_allclose(back[-1].icm[1:], onward[-1].icm[1:], atol=tol)
    np.testing.assert_allclose(back[-1].icm[1:], icm_before[1:], atol=1e-3)
    np.testing.assert_allclose(back[-1].twist, (-0.3, -0.1, -0.3), atol=2e-3)
    assert np.all(back[-1].rolling_cmd * forward[-1].rolling_cmd < 0)  # drives reversed


def test_without_the_antipode_a_reversal_turns_the_wheels() -> None:
    ctl = BaseController(UC, ControllerParams(), ControllerKind.PPF)
    ctl.reset(np.zeros(4))
    meas = np.zeros(4)
    for _ in range(100):
        meas = ctl.step_icm((0.3, 0.0, 0.0), meas, DT, choose_antipode=False).steer_target
    start = meas.copy()
    swing = 0.0
    for _ in range(150):
        cmd = ctl.step_icm((0.3, math.pi, 0.0), meas, DT, choose_antipode=False)
        meas = cmd.steer_target
        swing = max(swing, float(np.max(np.abs(meas - start))))
    assert swing > 1.0  # the ICM travelled half the phi circle and the wheels with it


def test_stop_keeps_the_icm(ctl: BaseController) -> None:
    moving = drive(ctl, (0.3, 0.1, 0.3), 8.0)[-1]  # an ICM outside the zones, at rest
    stopped = drive(ctl, (0.0, 0.0, 0.0), 3.0)
    assert stopped[-1].icm[0] == pytest.approx(0.0, abs=1e-3)
    # (MPC's velocity penalty makes its last approach slow: it is still creeping at 8 s.)
    np.testing.assert_allclose(stopped[-1].icm[1:], moving.icm[1:], atol=1e-3)
    np.testing.assert_allclose(stopped[-1].steer_target, moving.steer_target, atol=1e-3)
    ctl.stop()
    assert ctl.icm_state[0] == 0.0 and np.all(ctl.icm_rate_state == 0.0)
    np.testing.assert_allclose(ctl.icm_state[1:], stopped[-1].icm[1:], atol=1e-12)


@pytest.mark.parametrize(("phi", "theta"), [(0.5, 0.3), (-2.8, -0.1), (1.9, 1.4), (0.0, 0.0)])
def test_reset_takes_the_icm_from_consistent_angles(phi: float, theta: float) -> None:
    ctl = BaseController(UC, ControllerParams())
    ctl.reset(steer_for(phi, theta) + np.array([0.0, math.pi, 0.0, 0.0]))  # one wheel flipped
    got = ctl.icm_state
    same = np.allclose(got[1:], (phi, theta), atol=1e-9)
    anti = np.allclose(got[1:], (math.remainder(phi + math.pi, 2 * math.pi), -theta), atol=1e-9)
    assert same or anti
    assert got[0] == 0.0
    cmd = ctl.step((0.0, 0.0, 0.0), steer_for(phi, theta), DT)
    np.testing.assert_allclose(cmd.steer_rate_demand, 0.0, atol=1e-12)


def test_reset_holds_the_icm_when_the_angles_disagree() -> None:
    ctl = BaseController(UC, ControllerParams())
    ctl.reset(steer_for(0.7, 0.2))
    assert icm_from_steer_angles(UC, np.array([0.0, 1.0, 0.0, -1.0])) is None
    ctl.reset(np.array([0.0, 1.0, 0.0, -1.0]))
    np.testing.assert_allclose(ctl.icm_state[1:], (0.7, 0.2), atol=1e-9)
    cmd = ctl.step((0.0, 0.0, 0.0), np.array([0.0, 1.0, 0.0, -1.0]), DT)
    np.testing.assert_allclose(cmd.steer_target, (0.0, 1.0, 0.0, -1.0))  # wheels held
    moving = drive(ctl, (0.3, 0.0, 0.0), 3.0)[-1]  # the first motion aligns them
    np.testing.assert_allclose(np.sin(moving.steer_target), 0.0, atol=1e-4)


def test_desaturation_scales_the_whole_motion_without_wind_up() -> None:
    ctl = BaseController(UC, ControllerParams())
    ctl.reset(np.zeros(4))
    cmds = drive(ctl, (3.0, 0.0, 0.0), 3.0)  # 3 m/s: far beyond the drive limit
    last = cmds[-1]
    assert last.desaturation < 1.0
    assert np.max(np.abs(last.rolling_cmd)) == pytest.approx(UC.max_drive_rate)
    assert ctl.icm_state[0] == pytest.approx(last.icm[0])  # fed back: the state is the command
    assert last.icm[0] == pytest.approx(UC.max_drive_rate * UC.wheel_radius, rel=1e-6)
    recover = drive(ctl, (0.3, 0.0, 0.0), 2.0)
    assert recover[-1].icm[0] == pytest.approx(0.3, abs=1e-3)
    # No wound-up rho to unwind: at most the step or two the rho law's own rate carries on.
    assert sum(c.desaturation < 1.0 for c in recover) <= 2


class _NanPpf(PpfController):
    """A PPF whose descent yields NaN every 7th step (what a broken step would do)."""

    calls = 0

    def step(self, p: np.ndarray, v: np.ndarray, p_cmd: np.ndarray) -> IcmStep:
        self.calls += 1
        out = super().step(p, v, p_cmd)
        if self.calls % 7 == 0:
            return IcmStep(np.full(2, np.nan), np.full_like(out.predicted, np.nan))
        return out


def test_diverging_descent_never_reaches_the_wheels() -> None:
    ctl = BaseController(UC, ControllerParams(), ControllerKind.PPF)
    ctl.controller = _NanPpf(ctl.zones, ctl.params)
    ctl.reset(np.zeros(4))
    cmds = drive(ctl, (0.0, 0.3, 0.5), 2.0)
    assert ctl.divergences > 0
    for cmd in cmds:
        for value in (cmd.icm, cmd.twist, cmd.steer_target, cmd.drive_rate_cmd, cmd.predicted):
            assert np.all(np.isfinite(value))


@pytest.mark.parametrize(
    ("args", "word"),
    [
        (((float("nan"), 0.0, 0.0), np.zeros(4), DT), "target_twist"),
        (((0.1, 0.0), np.zeros(4), DT), "target_twist"),
        (((0.1, 0.0, 0.0), np.zeros(3), DT), "steer_measured"),
        (((0.1, 0.0, 0.0), np.zeros(4), 0.0), "dt"),
    ],
)
def test_bad_input_is_named(args: tuple, word: str) -> None:
    ctl = BaseController(UC, ControllerParams())
    with pytest.raises(ValueError, match=word):
        ctl.step(*args)


def test_kind_must_be_the_enum() -> None:
    with pytest.raises(ValueError, match="kind"):
        BaseController(UC, ControllerParams(), "ppf")  # type: ignore[arg-type]
