"""A wake-up signal between threads that costs one C call on each side (threading.Event is a
Condition in Python: set() and wait() run a dozen Python lines each, with cold caches at
every cycle of the control loop)."""

from __future__ import annotations

import threading


class Wake:
    """A binary semaphore: `set()` wakes the waiter (several sets before it wakes count
    once), `wait()` blocks until a set since the last wait returned. One waiter thread."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._lock.acquire()  # held: wait() blocks until set() releases it

    def set(self) -> None:
        try:  # noqa: SIM105 (contextlib.suppress: a Python context manager, slower)
            self._lock.release()
        except RuntimeError:  # released already: a wake is pending
            pass

    def wait(self, timeout: float | None = None) -> bool:
        """True once woken (the signal is consumed), False after `timeout` s."""
        return self._lock.acquire(timeout=-1 if timeout is None else timeout)
