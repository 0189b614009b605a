"""A daemon thread that loops until stopped and reports its error when stopped."""

from __future__ import annotations

import threading


class Worker(threading.Thread):
    """Runs `work()` once on a daemon thread; `work` loops until `halted` is set (its
    `wait(s)` returns True then). stop() sets it, joins, and raises AssertionError with what
    `work` raised, if anything."""

    def __init__(self, name: str) -> None:
        super().__init__(name=name, daemon=True)
        self.halted = threading.Event()
        self.error: BaseException | None = None

    def work(self) -> None:
        raise NotImplementedError

    def run(self) -> None:
        try:
            self.work()
        except BaseException as err:  # reported by stop()
            self.error = err

    def stop(self) -> None:
        self.halted.set()
        self.join(5.0)
        if self.error is not None:
            raise AssertionError(f"{self.name} failed: {self.error!r}") from self.error
