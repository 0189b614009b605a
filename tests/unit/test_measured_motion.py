"""MeasuredMotion (the service's one-fit odometry and slip) against the core functions."""

from __future__ import annotations

import numpy as np
import pytest

from ppf_driver.core import rolling_from_drive_rates, twist_from_wheel_states
from ppf_driver.core.slip import slip_fit
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.service.measured import MeasuredMotion


@pytest.mark.parametrize("seed", range(20))
def test_agrees_with_the_core_functions(seed: int) -> None:
    uc = Undercarriage.care_o_bot_3()
    rng = np.random.default_rng(seed)
    m = uc.num_wheels
    steer = rng.uniform(-4.0, 4.0, m)
    steer_rate = rng.uniform(-2.0, 2.0, m)
    drive_rate = rng.uniform(-10.0, 10.0, m)
    got = MeasuredMotion(uc).step(steer, steer_rate, drive_rate)
    rolling = rolling_from_drive_rates(uc, drive_rate, steer_rate)
    twist = twist_from_wheel_states(uc, steer, rolling)
    _, rms = slip_fit(uc, steer, steer_rate, drive_rate)
    np.testing.assert_allclose(got.rolling, rolling, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got.twist, twist, rtol=0, atol=1e-10)
    assert got.slip == pytest.approx(float(rms), abs=1e-10)
    assert got.slip > 1e-3  # random wheel states: no rigid motion explains them


def test_a_rigid_motion_has_no_slip() -> None:
    from ppf_driver.core import wheel_states_from_twist

    uc = Undercarriage.care_o_bot_3()
    twist = np.array([0.3, -0.1, 0.4])
    steer, rolling = wheel_states_from_twist(uc, twist, np.zeros(uc.num_wheels))
    got = MeasuredMotion(uc).step(steer, np.zeros(uc.num_wheels), rolling)
    np.testing.assert_allclose(got.twist, twist, atol=1e-12)
    assert got.slip < 1e-12
