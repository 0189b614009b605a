"""hw.pacing.Deadlines: absolute deadlines on an injected clock (no real time passes)."""

from __future__ import annotations

import pytest

from hw.pacing import Deadlines


class FakeTime:
    def __init__(self) -> None:
        self.now = 100.0
        self.slept: list[float] = []

    def clock(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.now += s


def test_work_does_not_stretch_the_period() -> None:
    t = FakeTime()
    d = Deadlines(0.01, t.clock, t.sleep)
    wakes = []
    for _ in range(5):
        t.now += 0.004  # the cycle's work
        wakes.append(d.wait())
    assert wakes == pytest.approx([100.01, 100.02, 100.03, 100.04, 100.05])
    assert t.slept == pytest.approx([0.006] * 5)  # a relative sleep would have slept 0.01
    assert d.missed == 0


def test_a_late_wake_re_anchors_instead_of_bursting() -> None:
    t = FakeTime()
    d = Deadlines(0.01, t.clock, t.sleep)
    t.now += 0.035  # stalled past three deadlines
    assert d.wait() == pytest.approx(100.035)
    assert d.missed == 2
    assert t.slept == []
    d.wait()
    assert t.slept == pytest.approx([0.005])  # the next deadline is on the old grid: 100.04


def test_period_must_be_positive() -> None:
    with pytest.raises(ValueError, match="period_s"):
        Deadlines(0.0)
