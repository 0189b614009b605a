"""Polling waits of the rigs. Deadlines only bound a failing wait; nothing here times a test."""

from __future__ import annotations

import time
from collections.abc import Callable

#: Reached only when a wait fails (s).
DEADLINE = 20.0


def wait_for(
    predicate: Callable[[], bool],
    what: str,
    action: Callable[[], None] | None = None,
    *,
    deadline: float = DEADLINE,
    poll: float = 0.02,
) -> float:
    """Poll `predicate` (calling `action` before each poll) until true; returns
    time.monotonic() then. AssertionError naming `what` after `deadline` s."""
    end = time.monotonic() + deadline
    while True:
        if action is not None:
            action()
        if predicate():
            return time.monotonic()
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {deadline} s waiting for {what}")
        time.sleep(poll)


def eventually(predicate: Callable[[], bool], deadline: float = 10.0) -> bool:
    """`predicate()` became true within `deadline` s (polled), for checks that report."""
    end = time.monotonic() + deadline
    while not predicate():
        if time.monotonic() > end:
            return False
        time.sleep(0.02)
    return True
