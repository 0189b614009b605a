"""slip_fit (normal equations) is the least-squares twist: the same as numpy's lstsq."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ppf_driver.core.slip import slip_fit
from ppf_driver.core.undercarriage import Undercarriage

UC = Undercarriage.care_o_bot_3()


def reference(steer: np.ndarray, steer_rate: np.ndarray, drive: np.ndarray) -> tuple:
    x, y = UC.steer_axes[:, 0], UC.steer_axes[:, 1]
    c, sn = np.cos(steer), np.sin(steer)
    a = np.concatenate(
        [
            np.stack([c, sn, -c * y + sn * x + UC.wheel_offset], -1),
            np.stack([-sn, c, sn * y + c * x], -1),
        ]
    )
    rolling = drive - UC.drive_coupling_factor * steer_rate
    b = np.concatenate([rolling * UC.wheel_radius, np.zeros(4)])
    twist = np.linalg.lstsq(a, b, rcond=None)[0]
    return twist, np.sqrt(np.mean((a @ twist - b) ** 2))


wheels = arrays(np.float64, 4, elements=st.floats(-20.0, 20.0))


@settings(max_examples=200, deadline=None)
@given(steer=wheels, steer_rate=wheels, drive=wheels)
def test_slip_fit_is_the_least_squares_fit(
    steer: np.ndarray, steer_rate: np.ndarray, drive: np.ndarray
) -> None:
    twist, rms = slip_fit(UC, steer, steer_rate, drive)
    ref_twist, ref_rms = reference(steer, steer_rate, drive)
    np.testing.assert_allclose(twist, ref_twist, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rms, ref_rms, rtol=0, atol=1e-12)
    # batched: each row as alone
    many, many_rms = slip_fit(UC, np.stack([steer, -steer]), steer_rate, drive)
    np.testing.assert_allclose(many[0], twist, rtol=0, atol=1e-12)
    np.testing.assert_allclose(many_rms[1], reference(-steer, steer_rate, drive)[1], atol=1e-12)
