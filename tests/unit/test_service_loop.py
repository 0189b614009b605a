"""FixedRateLoop: cycles on deadlines, stop() ends a sleep at once, exceptions are kept."""

from __future__ import annotations

import threading

import pytest

from ppf_driver.service.loop import FixedRateLoop


def test_stop_ends_a_long_sleep_at_once() -> None:
    """A period of a minute: the first cycle runs at once, stop() wakes the sleep (the loop
    ends long before its next deadline), from another thread and from the loop itself."""
    ran = threading.Event()
    loop = FixedRateLoop(60.0, lambda _now, _dt: ran.set())
    loop.start()
    assert ran.wait(10.0)
    loop.stop(timeout_s=10.0)
    assert loop.wait(0.0)
    assert loop.timing.cycles == 1
    loop.stop()  # idempotent

    inner: list[FixedRateLoop] = []
    loop2 = FixedRateLoop(60.0, lambda _now, _dt: inner[0].stop())
    inner.append(loop2)
    loop2.start()
    assert loop2.wait(10.0)
    assert loop2.timing.cycles == 1
    assert loop2.error is None


def test_cycles_repeat_and_an_exception_is_kept() -> None:
    seen: list[float] = []
    errors: list[BaseException] = []

    def cycle(now: float, _dt: float) -> None:
        seen.append(now)
        if len(seen) == 5:
            raise RuntimeError("boom")

    loop = FixedRateLoop(0.005, cycle, on_error=errors.append)
    loop.start()
    assert loop.wait(10.0)
    assert len(seen) == 5 and seen == sorted(seen)
    assert isinstance(loop.error, RuntimeError) and errors == [loop.error]
    with pytest.raises(RuntimeError, match="boom"):
        loop.raise_if_failed()


def test_wake_counts_sets_once_and_wakes_another_thread() -> None:
    from ppf_driver.service.wake import Wake

    wake = Wake()
    assert not wake.wait(0.0)  # nothing set
    wake.set()
    wake.set()  # two sets before the wait count once
    assert wake.wait(0.0)
    assert not wake.wait(0.0)
    woke = threading.Event()

    def waiter() -> None:
        if wake.wait(10.0):
            woke.set()

    t = threading.Thread(target=waiter)
    t.start()
    wake.set()
    t.join(10.0)
    assert woke.is_set()
