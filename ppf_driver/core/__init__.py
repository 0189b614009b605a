"""The pure control core: numpy and the standard library only (no CAN, Zenoh or viser).

Arrays in, arrays out; time and dt are passed in; no clock and no I/O.
"""

from ppf_driver.core.angles import wrap_angle
from ppf_driver.core.icm import (
    antipode,
    icm_distance,
    icm_from_twist,
    nearer_antipode,
    singular_points,
    twist_from_icm,
)
from ppf_driver.core.kinematics import (
    axis_velocities,
    required_steer_rate,
    steer_rate_jacobian,
    steer_rates_from_icm_rates,
    twist_from_wheel_states,
    wheel_states_from_twist,
)
from ppf_driver.core.motors import MotorScaling
from ppf_driver.core.undercarriage import SteerServoGains, Undercarriage
from ppf_driver.core.wheel_modules import (
    desaturation_scale,
    drive_rates_from_rolling,
    rolling_from_drive_rates,
    steer_servo_step,
)

__all__ = [
    "MotorScaling",
    "SteerServoGains",
    "Undercarriage",
    "antipode",
    "axis_velocities",
    "desaturation_scale",
    "drive_rates_from_rolling",
    "icm_distance",
    "icm_from_twist",
    "nearer_antipode",
    "required_steer_rate",
    "rolling_from_drive_rates",
    "singular_points",
    "steer_rate_jacobian",
    "steer_rates_from_icm_rates",
    "steer_servo_step",
    "twist_from_icm",
    "twist_from_wheel_states",
    "wheel_states_from_twist",
    "wrap_angle",
]

# The controllers and the control chain (docs/controllers.md).
from ppf_driver.core.base_controller import (
    BaseController,
    CycleCommand,
    icm_from_steer_angles,
)
from ppf_driver.core.controllers import ControllerKind, ControllerParams

__all__ += [
    "BaseController",
    "ControllerKind",
    "ControllerParams",
    "CycleCommand",
    "icm_from_steer_angles",
]
