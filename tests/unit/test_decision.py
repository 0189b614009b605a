"""decide_target: the target decision of one cycle (pure), over its whole rule table."""

from __future__ import annotations

import numpy as np
import pytest

from hw.types import DriveChainState
from ppf_driver.service.command_filter import CommandState
from ppf_driver.service.decision import ControllerAction, SetPoints, decide_target

TWIST = np.array([0.3, 0.1, 0.2])


@pytest.mark.parametrize("held", [False, True])
@pytest.mark.parametrize("stop", [False, True])
def test_operational_chain_runs_the_controller(held: bool, stop: bool) -> None:
    d = decide_target(
        TWIST,
        CommandState.ACTIVE,
        DriveChainState.OPERATIONAL,
        resetting=False,
        stop_requested=stop,
        held=held,
    )
    assert d.setpoints is SetPoints.COMMAND and d.operational
    assert d.action is (ControllerAction.RESUME if held else ControllerAction.RUN)
    assert d.target.tolist() == ([0.0] * 3 if stop else TWIST.tolist())
    assert not d.limit_speed


@pytest.mark.parametrize(
    "chain", [s for s in DriveChainState if s is not DriveChainState.OPERATIONAL]
)
@pytest.mark.parametrize("held", [False, True])
def test_a_chain_out_of_operation_holds_at_zero_with_quick_stop(
    chain: DriveChainState, held: bool
) -> None:
    d = decide_target(
        TWIST, CommandState.ACTIVE, chain, resetting=False, stop_requested=False, held=held
    )
    assert d.target.tolist() == [0.0] * 3
    assert d.action is (ControllerAction.HELD if held else ControllerAction.HOLD)
    assert d.setpoints is SetPoints.QUICK_STOP and not d.operational


@pytest.mark.parametrize("chain", list(DriveChainState))
def test_a_running_reset_holds_and_sends_nothing(chain: DriveChainState) -> None:
    d = decide_target(
        TWIST, CommandState.ACTIVE, chain, resetting=True, stop_requested=False, held=True
    )
    assert d.setpoints is SetPoints.NONE
    assert d.action is ControllerAction.HELD
    assert d.target.tolist() == [0.0] * 3


@pytest.mark.parametrize("state", list(CommandState))
def test_the_speed_is_limited_in_the_stopping_states_only(state: CommandState) -> None:
    d = decide_target(
        TWIST, state, DriveChainState.OPERATIONAL, resetting=False, stop_requested=False, held=False
    )
    assert d.limit_speed is (state in (CommandState.ESTOP, CommandState.STALE))


def test_the_zero_target_cannot_be_written() -> None:
    d = decide_target(
        TWIST,
        CommandState.ACTIVE,
        DriveChainState.FAULT,
        resetting=False,
        stop_requested=False,
        held=False,
    )
    with pytest.raises(ValueError):
        d.target[0] = 1.0
