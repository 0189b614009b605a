"""Bad arguments to the core (wrong shapes, NaN/inf, out of range) raise ValueError naming the
argument, instead of a numpy IndexError, a silent NaN or a broadcast surprise."""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from ppf_driver.core import (
    MotorScaling,
    SteerServoGains,
    Undercarriage,
    antipode,
    axis_velocities,
    desaturation_scale,
    drive_rates_from_rolling,
    icm_distance,
    icm_from_twist,
    nearer_antipode,
    required_steer_rate,
    rolling_from_drive_rates,
    steer_rate_jacobian,
    steer_rates_from_icm_rates,
    steer_servo_step,
    twist_from_icm,
    twist_from_wheel_states,
    wheel_states_from_twist,
)

U = Undercarriage.care_o_bot_3()
NAN = float("nan")
Z4 = np.zeros(4)
OK3 = [0.1, 0.2, 0.3]

CASES: list[tuple[str, Callable[[], Any]]] = [
    ("twist", lambda: icm_from_twist([1.0, 2.0], 0.3)),
    ("twist", lambda: icm_from_twist([1.0, NAN, 0.0], 0.3)),
    ("twist", lambda: icm_from_twist("fast", 0.3)),
    ("d_max", lambda: icm_from_twist(OK3, 0.0)),
    ("d_max", lambda: icm_from_twist(OK3, NAN)),
    ("icm", lambda: twist_from_icm(np.zeros((2, 4)), 0.3)),
    ("icm", lambda: twist_from_icm([1.0, math.inf, 0.0], 0.3)),
    ("d_max", lambda: twist_from_icm(OK3, -1.0)),
    ("icm", lambda: antipode([1.0, 2.0])),
    ("icm_target", lambda: nearer_antipode([NAN, 0.0, 0.0], [0.0, 0.0])),
    ("phi_theta_now", lambda: nearer_antipode(OK3, [0.0])),
    ("phi_theta_now", lambda: nearer_antipode(OK3, [0.0, NAN])),
    ("phi_theta_a", lambda: icm_distance([1.0, 2.0, 3.0], [0.0, 0.0])),
    ("phi_theta_b", lambda: icm_distance([1.0, 2.0], [NAN, 0.0])),
    ("twist", lambda: axis_velocities(U, [1.0, 2.0])),
    ("twist", lambda: axis_velocities(U, [1.0, 2.0, NAN])),
    ("twist", lambda: wheel_states_from_twist(U, [1.0, 2.0], Z4)),
    ("twist", lambda: wheel_states_from_twist(U, np.zeros((2, 3)), Z4)),
    ("twist", lambda: wheel_states_from_twist(U, [NAN, 0.0, 0.0], Z4)),
    ("steer_prev", lambda: wheel_states_from_twist(U, OK3, np.zeros(3))),
    ("steer_prev", lambda: wheel_states_from_twist(U, OK3, [0.0, 0.0, NAN, 0.0])),
    ("steer_measured", lambda: wheel_states_from_twist(U, OK3, Z4, np.zeros(5))),
    ("steer_measured", lambda: wheel_states_from_twist(U, OK3, Z4, [math.inf, 0, 0, 0])),
    ("measured_weight", lambda: wheel_states_from_twist(U, OK3, Z4, Z4, measured_weight=1.5)),
    ("measured_weight", lambda: wheel_states_from_twist(U, OK3, Z4, Z4, measured_weight=NAN)),
    ("steer", lambda: twist_from_wheel_states(U, np.zeros(3), Z4)),
    ("steer", lambda: twist_from_wheel_states(U, [NAN, 0, 0, 0], Z4)),
    ("rolling", lambda: twist_from_wheel_states(U, Z4, np.zeros((4, 1)))),
    ("phi", lambda: steer_rate_jacobian(U, NAN, 0.0)),
    ("theta", lambda: steer_rate_jacobian(U, 0.0, [0.0, math.inf])),
    ("phi, theta", lambda: steer_rate_jacobian(U, np.zeros(3), np.zeros(4))),
    ("phi_theta", lambda: steer_rates_from_icm_rates(U, [0.0, 0.0, 0.0], [1.0, 0.0])),
    ("phi_theta_rate", lambda: steer_rates_from_icm_rates(U, [0.0, 0.0], [NAN, 0.0])),
    ("icm_speed", lambda: required_steer_rate(U, 0.0, 0.0, NAN)),
    ("icm_speed", lambda: required_steer_rate(U, 0.0, 0.0, -1.0)),
    ("phi", lambda: required_steer_rate(U, NAN, 0.0, 1.0)),
    ("steer_target", lambda: steer_servo_step(U, np.zeros(3), Z4, Z4, 0.02)),
    ("steer_angle", lambda: steer_servo_step(U, Z4, [NAN, 0, 0, 0], Z4, 0.02)),
    ("steer_rate_prev", lambda: steer_servo_step(U, Z4, Z4, np.zeros(2), 0.02)),
    ("dt", lambda: steer_servo_step(U, Z4, Z4, Z4, 0.0)),
    ("dt", lambda: steer_servo_step(U, Z4, Z4, Z4, NAN)),
    ("rolling", lambda: drive_rates_from_rolling(U, np.zeros(3), Z4)),
    ("steer_rate", lambda: drive_rates_from_rolling(U, Z4, [NAN, 0, 0, 0])),
    ("drive_rate", lambda: rolling_from_drive_rates(U, [math.inf, 0, 0, 0], Z4)),
    ("steer_rate", lambda: rolling_from_drive_rates(U, Z4, np.zeros(5))),
    ("rolling", lambda: desaturation_scale(U, [NAN, 0, 0, 0])),
    ("rolling", lambda: desaturation_scale(U, np.zeros(3))),
    ("steer", lambda: MotorScaling.care_o_bot_3().motor_from_wheel(np.zeros(3), Z4)),
    ("drive", lambda: MotorScaling.care_o_bot_3().motor_from_wheel(Z4, [NAN, 0, 0, 0])),
    ("steer_motor", lambda: MotorScaling.care_o_bot_3().wheel_from_motor(np.zeros(2), Z4)),
    ("drive_motor", lambda: MotorScaling.care_o_bot_3().wheel_from_motor(Z4, np.zeros(2))),
    ("steer_sign", lambda: MotorScaling(np.array([1.0, 2.0, 1.0, 1.0]), Z4 + 1, Z4 + 1, Z4 + 1)),
    ("drive_gear", lambda: MotorScaling(Z4 + 1, Z4 + 1, Z4 + 1, np.ones(3))),
    ("spring", lambda: SteerServoGains(spring=-1.0)),
    ("max_accel", lambda: SteerServoGains(max_accel=NAN)),
]


def _make_base(**changes: Any) -> Undercarriage:
    kwargs: dict[str, Any] = {
        "steer_axes": U.steer_axes,
        "wheel_radius": U.wheel_radius,
        "wheel_offset": U.wheel_offset,
        "steer_drive_coupling": U.steer_drive_coupling,
        "neutral_steer": U.neutral_steer,
        "max_steer_rate": U.max_steer_rate,
        "max_drive_rate": U.max_drive_rate,
        "d_max": U.d_max,
    }
    kwargs.update(changes)
    return Undercarriage(**kwargs)


CASES += [
    ("steer_axes", lambda: _make_base(steer_axes=np.zeros((4, 3)))),
    ("steer_axes", lambda: _make_base(steer_axes=[[0.1, NAN], [0.2, 0.3]], neutral_steer=[0, 0])),
    ("steer_axes", lambda: _make_base(steer_axes=[[0.1, 0.2]], neutral_steer=[0.0])),
    ("steer_axes", lambda: _make_base(steer_axes=[[0.0, 0.0], [0.2, 0.3]], neutral_steer=[0, 0])),
    ("neutral_steer", lambda: _make_base(neutral_steer=np.zeros(3))),
    ("wheel_radius", lambda: _make_base(wheel_radius=NAN)),
    ("wheel_radius", lambda: _make_base(wheel_radius=0.0)),
    ("d_max", lambda: _make_base(d_max=-0.3)),
    ("max_drive_rate", lambda: _make_base(max_drive_rate=math.inf)),
    ("wheel_offset", lambda: _make_base(wheel_offset=NAN)),
    ("steer_drive_coupling", lambda: _make_base(steer_drive_coupling="half")),
]


@pytest.mark.parametrize(
    ("name", "call"), CASES, ids=[f"{i}-{n}" for i, (n, _) in enumerate(CASES)]
)
def test_bad_argument_raises_value_error_naming_it(name: str, call: Callable[[], Any]) -> None:
    with pytest.raises(ValueError) as info:
        call()
    message = str(info.value)
    # "name: ...", "where: name ...", or the config validators' "table.name = value: ..."
    assert (
        re.match(rf"(.*: )?{re.escape(name)}\b", message)
        or re.search(rf"\b{re.escape(name)}:", message)
        or re.search(rf"\b{re.escape(name)} = ", message)
    ), message


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_all_finite_fast_path_is_exact() -> None:
    """The one-sum check: NaN / inf anywhere is caught, and finite values whose sum
    overflows (or cancels to a NaN through inf - inf) are still finite."""
    import numpy as np

    from ppf_driver.core.validation import all_finite, as_finite_array

    assert all_finite(np.zeros(0))
    assert all_finite(np.array([1.0, -2.0, 3.0]))
    assert all_finite(np.array([1e308, 1e308, -1e308]))  # the sum overflows: still finite
    assert all_finite(np.array([1.7e308, 1.7e308, -1.7e308, -1.7e308]))
    for bad in (np.nan, np.inf, -np.inf):
        for i in range(4):
            arr = np.ones(4)
            arr[i] = bad
            assert not all_finite(arr)
            assert not all_finite(arr.reshape(2, 2))
    assert not all_finite(np.array([np.inf, -np.inf]))  # the sum is NaN either way
    with pytest.raises(ValueError, match="x: must be finite"):
        as_finite_array(np.array([1e308, np.nan, 1e308]), "x", (3,))
    assert as_finite_array(np.array([1e308, 1e308]), "x", (2,)).shape == (2,)
