"""Cycles on absolute monotonic deadlines, for loops a protocol runs itself (Elmo homing).

The service's `FixedRateLoop` (ppf_driver/service/loop.py) paces the control loop this way:
each deadline is the previous one plus the period (never "period after the work"), so the
work's duration and a late wake-up do not stretch the cycle; a wake-up more than a period
late re-anchors instead of bursting to catch up.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class Deadlines:
    """`wait()` sleeps to the next deadline; the first is one period after construction."""

    def __init__(
        self,
        period_s: float,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s: must be > 0, got {period_s!r}")
        self.period_s = float(period_s)
        self._clock = clock
        self._sleep = sleep
        self.due = clock() + self.period_s
        #: Deadlines passed without a wait (woken more than a period late).
        self.missed = 0

    def wait(self) -> float:
        """Sleep until the current deadline (not at all when it has passed), move it on one
        period (re-anchored to now when more than a period late); returns the clock time."""
        now = self._clock()
        if now < self.due:
            self._sleep(self.due - now)
            now = self._clock()
        late = now - self.due
        if late > self.period_s:
            skipped = int(late // self.period_s)
            self.missed += skipped
            self.due += skipped * self.period_s
        self.due += self.period_s
        return now
