"""Loop timing: absolute deadlines, overrun count and period jitter statistics (pure)."""

from __future__ import annotations

from array import array
from dataclasses import dataclass

import numpy as np


def quantiles(values: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    """Quantiles `qs` (0..1) of the 1-d array `values`, as np.percentile's default ("linear")
    method gives them, from one np.partition: a third of np.percentile's cost on the loop's
    4096-cycle window, which the service summarises every tenth cycle in the loop thread."""
    n = values.size
    if n == 0:
        raise ValueError("quantiles: no values")
    pos = [q * (n - 1) for q in qs]
    lo = [int(p) for p in pos]
    hi = [min(i + 1, n - 1) for i in lo]
    part = np.partition(values, sorted(set(lo + hi)))
    out = []
    for p, i, j in zip(pos, lo, hi, strict=True):
        a, b, t = float(part[i]), float(part[j]), p - i
        # numpy's lerp: exact at both ends (b - (b - a)(1 - t) from t = 0.5 on)
        out.append(a + (b - a) * t if t < 0.5 else b - (b - a) * (1.0 - t))
    return out


@dataclass(frozen=True)
class TimingSummary:
    """Period jitter = |actual period - nominal| (s); cycle = work time per cycle (s)."""

    cycles: int
    overruns: int
    missed_deadlines: int
    jitter_p50: float
    jitter_p99: float
    jitter_max: float
    cycle_p50: float
    cycle_p99: float
    cycle_max: float

    def to_dict(self) -> dict[str, float | int]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


class LoopTiming:
    """Keeps the last `window` periods and work times in ring buffers (no allocation per cycle;
    array.array: a store is one C call, a numpy item store costs several; the summary reads
    them as numpy arrays without a copy).

    A cycle whose work ends after its next deadline is an overrun; a wake-up later than one full
    period after its deadline is a missed deadline (the loop then re-anchors, skipping cycles
    instead of bursting to catch up).
    """

    def __init__(self, period_s: float, window: int = 4096) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s: must be > 0, got {period_s!r}")
        self.period_s = float(period_s)
        self._periods = array("d", bytes(8 * window))
        self._work = array("d", bytes(8 * window))
        self._window = window
        self._n = 0
        self._last_wake: float | None = None
        self.cycles = 0
        self.overruns = 0
        self.missed_deadlines = 0

    def record(self, wake: float, done: float, next_deadline: float) -> None:
        """Record one cycle: when it woke, when its work was done, and its next deadline."""
        last = self._last_wake
        if last is not None:
            i = self._n % self._window
            self._periods[i] = wake - last
            self._work[i] = done - wake
            self._n += 1
        self._last_wake = wake
        self.cycles += 1
        if done > next_deadline:
            self.overruns += 1

    def record_missed(self, count: int) -> None:
        self.missed_deadlines += count

    def summary(self) -> TimingSummary:
        n = min(self._n, self._window)
        if n == 0:
            return TimingSummary(self.cycles, self.overruns, self.missed_deadlines, *([0.0] * 6))
        jitter = np.abs(np.frombuffer(self._periods, count=n) - self.period_s)
        work = np.frombuffer(self._work, count=n).copy()  # (the loop goes on writing)
        j50, j99 = quantiles(jitter, (0.50, 0.99))
        w50, w99 = quantiles(work, (0.50, 0.99))
        return TimingSummary(
            cycles=self.cycles,
            overruns=self.overruns,
            missed_deadlines=self.missed_deadlines,
            jitter_p50=float(j50),
            jitter_p99=float(j99),
            jitter_max=float(jitter.max()),
            cycle_p50=float(w50),
            cycle_p99=float(w99),
            cycle_max=float(work.max()),
        )
