"""The target decision of one control cycle (pure): what the controller aims at, and what goes
to the drives.

Inputs: the command filter's output (its twist and state), the drive chain's state, whether a
fault reset runs (its thread then holds the drive chain), whether a graceful stop was asked,
and whether the controller is held for a fault since an earlier cycle. `decide_target` is
the rule table of docs/service.md ("Safety"), in one place:

| chain operational, no reset | stop asked | target | controller | set points |
|---|---|---|---|---|
| yes | no | the filter's twist | RUN (RESUME if it was held) | the controller's |
| yes | yes | zero | RUN (RESUME if it was held) | the controller's |
| no (fault, halted, a reset) | any | zero | HOLD (once), then HELD | quick stop; none in a reset |

and, in the stopping command states (e-stop, stale), the controller's speed is bounded by
the filter's ramped twist (`limit_speed`), so that the stop follows the filter's ramp.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import numpy as np

from hw.types import DriveChainState
from ppf_driver.core.validation import FloatArray
from ppf_driver.named_tuples import new_named_tuple
from ppf_driver.service.command_filter import CommandState

#: Command states that stop the base: there the controller's speed (rho) may not exceed the
#: filter's ramped target, so the stop follows the filter's ramp (e-stop: estop decelerations)
#: instead of the slow exponential tail of the rho law (measured: 0.3 m/s still at 0.046 m/s
#: 0.5 s after an e-stop without this).
STOPPING_STATES = frozenset({CommandState.ESTOP, CommandState.STALE})

ZERO_TWIST: FloatArray = np.zeros(3)
ZERO_TWIST.setflags(write=False)


class ControllerAction(enum.Enum):
    """What happens to the controller before its step this cycle."""

    RUN = "run"  # step on the target
    RESUME = "resume"  # back from a hold: reset to the measured angles, then step
    HOLD = "hold"  # the chain just left operation: stop (hold the ICM at zero speed), then step
    HELD = "held"  # still held: step on the zero target


class SetPoints(enum.Enum):
    """What the driver sends this cycle."""

    COMMAND = "command"  # the controller's steer and drive rates
    QUICK_STOP = "quick_stop"  # zero rates (outside operation the driver sends quick stop)
    NONE = "none"  # nothing: a fault reset's thread holds the drive chain


class TargetDecision(NamedTuple):
    """target (3,) twist (m/s, m/s, rad/s) for the controller; `limit_speed`: bound the
    controller's rho by the filter's twist (a stopping command state). A named tuple: built
    every cycle, in one C call (new_named_tuple)."""

    target: FloatArray
    action: ControllerAction
    setpoints: SetPoints
    limit_speed: bool

    @property
    def operational(self) -> bool:
        """Set points from the controller go out (the chain runs, no reset holds it)."""
        return self.setpoints is SetPoints.COMMAND


def decide_target(
    twist: FloatArray,
    command_state: CommandState,
    chain: DriveChainState,
    *,
    resetting: bool,
    stop_requested: bool,
    held: bool,
) -> TargetDecision:
    """The decision of one cycle (see the module's table). twist: the filter's output (3,);
    held: the controller is held for a fault since an earlier cycle."""
    operational = chain is DriveChainState.OPERATIONAL and not resetting
    # identity tests: the same as `in STOPPING_STATES`, without Enum.__hash__ (Python code)
    limit = command_state is CommandState.ESTOP or command_state is CommandState.STALE
    if operational:
        return new_named_tuple(
            TargetDecision,
            (
                ZERO_TWIST if stop_requested else twist,
                ControllerAction.RESUME if held else ControllerAction.RUN,
                SetPoints.COMMAND,
                limit,
            ),
        )
    return new_named_tuple(
        TargetDecision,
        (
            ZERO_TWIST,
            ControllerAction.HELD if held else ControllerAction.HOLD,
            SetPoints.NONE if resetting else SetPoints.QUICK_STOP,
            limit,
        ),
    )


__all__ = [
    "STOPPING_STATES",
    "ZERO_TWIST",
    "ControllerAction",
    "SetPoints",
    "TargetDecision",
    "decide_target",
]
