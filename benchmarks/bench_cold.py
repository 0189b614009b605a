"""The cold-start tax: what the same small piece of work costs after the thread slept.

A control loop at 50 Hz sleeps 19 of every 20 ms; when it wakes, the caches, the TLB and the
branch predictors of its core have served other threads, processes and (on a shared virtual
machine) other guests. This script times a few kinds of work with `time.thread_time_ns`
(thread CPU, so waiting for a core does not count), once back to back and once after a sleep
of each gap, as the loop runs them:

* ``empty call``: a Python function that returns None;
* ``10 numpy ops``: a lock, two small array copies and eight 8-element numpy operations (what
  a driver's feedback decode used to be);
* ``floats``: the same arithmetic on Python floats in list comprehensions;
* ``numba``: one compiled call doing the same arithmetic in loops (numba, if installed);
* ``socket I/O``: what a cycle asks of the kernel on the socket-pair bus when the drives'
  answers wait in two datagrams: poll, recv, poll, recv, poll, then one send (the drain and
  the cycle's frames, hw/frame_io.py); the datagrams are sent before the sleep;
* ``PPF cycle``: the service's `ServiceCycle.step` on the default robot (the compiled PPF
  controller step, the measured motion, the odometry: one numba call), as the loop calls it.

The last two are the floor of a service cycle: work that no rewrite of the glue removes.

    .venv/bin/python benchmarks/bench_cold.py [--calls 300] [--gaps 0 0.2 1 5 20]

The figures are the mean over the calls, in microseconds, including the two clock reads
(``empty call`` is about their cost). The ratio cold/warm tells how far a tight
benchmark loop (timeit) understates what a cycle costs in the service: the cycle's CPU grows
with the number of distinct functions, numpy calls and objects it touches, and with each
thread wake-up per cycle (each wake pays the tax again).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import select
import socket
import threading
import time
from collections.abc import Callable

import numpy as np

_tt = time.thread_time_ns


def _work_items() -> dict[str, Callable[[], object]]:
    lock = threading.Lock()
    ints = np.arange(40, dtype=np.int64).reshape(5, 8)
    times = np.ones((2, 8))
    rows = ints.astype(np.float64).tolist()

    def empty_call() -> None:
        return None

    def numpy_ops() -> object:
        with lock:
            x, y = ints.copy(), times.copy()
        p = x[0] / 3.0 / 2.0
        q = x[1] / 3.0 / 2.0
        return p[:4] + 1.0, q[4:], y[0] - 1.0, bool((x[2] > 0).all())

    def floats() -> object:
        with lock:
            r0, r1, r2 = rows[0], rows[1], rows[2]
        p = [v / 3.0 / 2.0 for v in r0]
        q = [v / 3.0 / 2.0 for v in r1]
        return [v + 1.0 for v in p[:4]], q[4:], all(v > 0 for v in r2)

    items: dict[str, Callable[[], object]] = {
        "empty call": empty_call,
        "10 numpy ops": numpy_ops,
        "floats": floats,
    }
    try:
        import numba
    except ImportError:  # pragma: no cover - numba is a dependency of the compiled backend
        return items
    data = ints.astype(np.float64)
    out = np.zeros(24)

    @numba.njit(cache=False)
    def kernel(a: np.ndarray, o: np.ndarray) -> bool:
        ok = True
        for i in range(8):
            o[i] = a[0, i] / 3.0 / 2.0
            o[8 + i] = a[1, i] / 3.0 / 2.0
            o[16 + i] = math.sin(a[2, i])
            ok = ok and a[2, i] > 0
        return ok

    kernel(data, out)  # compile outside the timing
    items["numba"] = lambda: kernel(data, out)
    items["PPF cycle"] = _ppf_cycle()
    return items


def _ppf_cycle() -> Callable[[], object]:
    """ServiceCycle.step of a DriverService on the default robot (built, never started)."""
    import tomllib

    from hw.types import WheelMeasurements
    from ppf_driver.service.app import DriverService
    from ppf_driver.service.config import DEFAULT_CONFIG, config_from_document
    from ppf_driver.service.zenoh_config import loopback_config

    doc = tomllib.loads(DEFAULT_CONFIG.read_text())
    config = config_from_document(doc, "bench_cold", DEFAULT_CONFIG.parent)
    service = DriverService(config, bus="virtual:bench-cold", zenoh_config=loopback_config())
    cycle, m = service.service_cycle, service.undercarriage.num_wheels
    meas = WheelMeasurements(
        steer_angle=np.full(m, 0.1),
        steer_rate=np.zeros(m),
        drive_angle=np.zeros(m),
        drive_rate=np.full(m, 1.0),
        steer_age=np.zeros(m),
        drive_age=np.zeros(m),
        fresh=True,
        timestamp=0.0,
    )
    target, period = np.array([0.1, 0.0, 0.0]), config.service.period_s
    cycle.step(target, meas, period, period)  # compiled outside the timing
    return lambda: cycle.step(target, meas, period, period)


class _SocketIO:
    """The drain and the send of one cycle on a SOCK_SEQPACKET pair (hw/socket_bus.py's)."""

    def __init__(self, datagrams: int = 2) -> None:
        self._drives, self._host = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._poll = select.poll()
        self._poll.register(self._host, select.POLLIN)
        self._datagrams = datagrams
        self._frame = b"x" * 130  # about 8 frames of the socket-pair wire format

    def prepare(self) -> None:  # before the sleep: the drives answer
        for _ in range(self._datagrams):
            self._drives.send(self._frame)
        with contextlib.suppress(BlockingIOError):
            while True:
                self._drives.recv(4096, socket.MSG_DONTWAIT)  # last cycle's frames

    def __call__(self) -> None:
        poll, recv = self._poll.poll, self._host.recv
        if poll(0):
            for _ in range(64):
                recv(4096, socket.MSG_DONTWAIT)
                if not poll(0):
                    break
        self._host.send(self._frame)


def _cpu_ticks() -> list[int]:
    """/proc/stat's first line: user, nice, system, idle, iowait, irq, softirq, steal."""
    with open("/proc/stat") as f:
        return [int(x) for x in f.readline().split()[1:9]]


def _mean_us(fn: Callable[[], object], gap_s: float, calls: int) -> float:
    total = 0
    prepare = getattr(fn, "prepare", None)
    for _ in range(calls):
        if prepare is not None:
            prepare()
        if gap_s:
            time.sleep(gap_s)
        t0 = _tt()
        fn()
        total += _tt() - t0
    return total / calls / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--calls", type=int, default=300)
    parser.add_argument("--gaps", type=float, nargs="+", default=[0.0, 0.2, 1.0, 5.0, 20.0])
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    gaps = [g / 1e3 for g in args.gaps]
    items = _work_items()
    items["socket I/O"] = _SocketIO()
    ticks = _cpu_ticks()
    head = "".join(f"{'gap ' + format(g * 1e3, 'g') + ' ms':>13s}" for g in gaps)
    print(f"thread CPU per call (us, mean of {args.calls}), after a sleep of each gap")
    print(f"{'work':14s}{head}{'cold/warm':>11s}")
    for name, fn in items.items():
        row = [_mean_us(fn, g, args.calls) for g in gaps]
        ratio = row[-1] / row[0] if row[0] > 0 else float("nan")
        print(f"{name:14s}" + "".join(f"{v:13.1f}" for v in row) + f"{ratio:11.1f}")
    delta = [b - a for a, b in zip(ticks, _cpu_ticks(), strict=True)]
    steal = 100.0 * delta[7] / sum(delta) if sum(delta) > 0 else math.nan
    print(f"steal time during the run: {steal:.1f} % of the machine's CPU time (/proc/stat)")


if __name__ == "__main__":
    main()
