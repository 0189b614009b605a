"""The fixed-rate control loop: absolute deadlines, overrun counting, no lost exceptions."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from ppf_driver.service.timing import LoopTiming, TimingSummary

log = logging.getLogger(__name__)

#: One cycle: (now, dt) -> None, both in seconds of time.monotonic().
CycleFn = Callable[[float, float], None]


class FixedRateLoop:
    """Runs `cycle(now, dt)` every `period_s` on absolute deadlines (due += period).

    The loop sleeps to each deadline (never period-after-work, so jitter does not accumulate).
    When it wakes more than one full period late it counts the skipped deadlines as missed and
    re-anchors instead of bursting. An exception raised by `cycle` stops the loop, is passed to
    `on_error` (the service's fault stop) and is kept: `raise_if_failed()` re-raises it in the
    caller's thread, so it is never lost.
    """

    def __init__(
        self,
        period_s: float,
        cycle: CycleFn,
        *,
        name: str = "ppf-control-loop",
        on_error: Callable[[BaseException], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s: must be > 0, got {period_s!r}")
        self.period_s = float(period_s)
        self._cycle = cycle
        self._on_error = on_error
        self._clock = clock
        self._stop = threading.Event()
        self._stopping = False  # what the loop tests each cycle (Event.is_set is Python code)
        # Held while the loop runs; stop() releases it, which ends the loop's sleep at once.
        # (Lock.acquire with a timeout is one C call; Event.wait is a Condition in Python, a
        # quarter more CPU per sleep.)
        self._wake = threading.Lock()
        self._wake.acquire()
        self._wake_lock = threading.Lock()  # release once, whoever calls stop()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._error: BaseException | None = None
        self.timing = LoopTiming(self.period_s)

    # -------------------------------------------------------------- control
    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stopping = True
        self._stop.set()
        with self._wake_lock:
            if self._wake.locked():
                self._wake.release()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout_s)

    @property
    def running(self) -> bool:
        return self._thread.is_alive()

    @property
    def thread(self) -> threading.Thread:
        """The loop's thread (to tell whether a caller runs in it)."""
        return self._thread

    @property
    def error(self) -> BaseException | None:
        return self._error

    def raise_if_failed(self) -> None:
        if self._error is not None:
            raise RuntimeError(f"control loop failed: {self._error!r}") from self._error

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the loop ends (stop or error); True if it has ended."""
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def summary(self) -> TimingSummary:
        return self.timing.summary()

    # -------------------------------------------------------------- the thread
    def _run(self) -> None:
        period = self.period_s
        clock, wake = self._clock, self._wake.acquire
        due = clock()
        last = due - period
        try:
            while not self._stopping:
                now = clock()
                if now < due:
                    # Sleep to the absolute deadline; stop() releases the lock at once.
                    if wake(timeout=due - now) or self._stopping:
                        break
                    now = clock()
                late = now - due
                if late > period:
                    skipped = int(late // period)
                    self.timing.record_missed(skipped)
                    due += skipped * period
                    log.warning(
                        "control loop woke %.1f ms late: %d deadline(s) missed", late * 1e3, skipped
                    )
                self._cycle(now, now - last)  # (looked up each time: benchmarks wrap it)
                last = now
                due += period
                self.timing.record(now, clock(), due)
        except BaseException as err:
            self._error = err
            log.exception("control loop stopped by an exception")
            if self._on_error is not None:
                try:
                    self._on_error(err)
                except Exception:
                    log.exception("the loop's error handler failed too")
