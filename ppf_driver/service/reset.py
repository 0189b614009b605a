"""Fault reset requests (``{prefix}/reset``): the decision, pure, and the thread that recovers.

A request is refused (`reset_refusal`) while the base moves (`moving_speed`: measured, or
commanded), while a reset runs, and on an operational chain (nothing to reset: a healthy
moving base keeps its speed). An accepted one runs the drives' SDO recovery on a thread of its
own (``ppf-reset``, `ResetWorker`), so the control loop keeps its deadlines; the loop takes the
result when the thread has ended (`ResetWorker.finished`) and never loses its exception.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from hw.types import DriveChainState, WheelMeasurements
from ppf_driver.core import rolling_from_drive_rates, twist_from_wheel_states
from ppf_driver.service.codecs import ResetCommand

#: The base counts as moving above this speed (m/s, and rad/s * d_max) or motor rolling rate
#: (rad/s).
MOVING_SPEED = 0.01
MOVING_ROLLING = 0.05
#: Feedback older than this (s) says nothing about whether a motor still turns.
FEEDBACK_STALE_S = 0.25


class ResetState(Enum):
    """What became of the last fault reset request."""

    NONE = "none"
    RUNNING = "running"
    DONE = "done"
    FAILED = "failed"
    REFUSED = "refused"


@dataclass(frozen=True)
class ResetReport:
    """The last request's fate for ``ppf/status`` (t: the loop's clock, s)."""

    state: ResetState = ResetState.NONE
    source: str | None = None
    t: float | None = None
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "state": self.state.value,
            "source": self.source,
            "t": self.t,
            "detail": self.detail,
        }


def reset_refusal(chain: DriveChainState, moving: float | None, running: bool) -> str | None:
    """Why a reset request must be refused now, or None.

    moving: the base's speed (m/s) if it moves (`moving_speed`), else None.
    """
    if running:
        return "a reset is already running"
    if moving is not None:
        return f"the base moves ({moving:.3f} m/s): stop it first"
    if chain is DriveChainState.OPERATIONAL:
        return "nothing to reset: the drive chain is operational"
    if chain not in (DriveChainState.FAULT, DriveChainState.HALTED):
        return f"the drive chain is {chain.value}"
    return None


def _speed(twist: np.ndarray, d_max: float) -> float:
    return max(float(np.hypot(twist[0], twist[1])), abs(float(twist[2])) * d_max)


def moving_speed(uc: Any, meas: WheelMeasurements, commanded: np.ndarray) -> float | None:
    """The base's speed (m/s) if it moves or `commanded` (3,) moves it, else None.

    uc: the undercarriage. Motors whose feedback is older than FEEDBACK_STALE_S (a silent
    drive) do not count: their last rate is no news.
    """
    steer_rate = np.where(meas.steer_age < FEEDBACK_STALE_S, meas.steer_rate, 0.0)
    drive_rate = np.where(meas.drive_age < FEEDBACK_STALE_S, meas.drive_rate, 0.0)
    rolling = rolling_from_drive_rates(uc, drive_rate, steer_rate)
    twist = twist_from_wheel_states(uc, meas.steer_angle, rolling)
    speed = max(_speed(twist, uc.d_max), _speed(commanded, uc.d_max))
    if speed > MOVING_SPEED or float(np.max(np.abs(rolling))) > MOVING_ROLLING:
        return speed
    return None


class ResetWorker:
    """Runs `recover()` (the drives' SDO exchanges) on the ``ppf-reset`` thread, one at a time."""

    def __init__(self, recover: Callable[[], None]) -> None:
        self._recover = recover
        self._thread: threading.Thread | None = None
        self._result: tuple[ResetCommand, BaseException | None] | None = None

    @property
    def running(self) -> bool:
        """A reset was started and its result not taken yet (the drive chain is busy)."""
        return self._thread is not None

    def start(self, command: ResetCommand) -> None:
        if self._thread is not None:
            raise RuntimeError("ResetWorker.start: a reset is already running")
        self._thread = threading.Thread(
            target=self._run, args=(command,), name="ppf-reset", daemon=True
        )
        self._thread.start()

    def _run(self, command: ResetCommand) -> None:
        error: BaseException | None = None
        try:
            self._recover()
        except BaseException as err:  # handed to the loop by finished()
            error = err
        self._result = (command, error)

    def finished(self) -> tuple[ResetCommand, BaseException | None] | None:
        """Once the thread has ended: (request, the exception or None), once; else None."""
        thread, result = self._thread, self._result
        if thread is None or thread.is_alive() or result is None:
            return None
        self._thread = self._result = None
        return result
