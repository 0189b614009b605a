"""benchmarks/bench_host_stalls.py: the empty-loop probe that tells the host's missed
deadlines from the service's. It must see a stall it is given (a SIGSTOP of its process),
count it as the service's loop would, and never report more wakes than deadlines."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCH))
import bench_host_stalls  # noqa: E402

CPU = min(os.sched_getaffinity(0))


def _run_probe(rate: float, seconds: float, stop_for_s: float = 0.0) -> dict:
    (child,) = bench_host_stalls.start_probes(rate, seconds, [CPU], None)  # SCHED_OTHER
    try:
        time.sleep(1.0)  # its imports
        bench_host_stalls.go([child])
        if stop_for_s:
            time.sleep(0.5)
            os.kill(child.pid, signal.SIGSTOP)
            time.sleep(stop_for_s)
            os.kill(child.pid, signal.SIGCONT)
        (result,) = bench_host_stalls.collect([child], seconds + 30)
    finally:
        if child.poll() is None:
            child.kill()
    return result


def test_the_probe_reports_its_window_and_never_more_wakes_than_deadlines() -> None:
    r = _run_probe(50.0, 1.5)
    assert r["cpu"] == CPU and r["rate_hz"] == 50.0
    assert r["scheduling"] == "SCHED_OTHER"
    # one wake per deadline at most (the first at once, then one per 20 ms)
    assert 0 < r["cycles"] <= int(50.0 * r["seconds"]) + 2
    assert r["missed_deadlines"] >= 0 and r["cpu_us_per_wake"] > 0
    assert 0.0 <= r["steal_pct"] <= 100.0
    json.dumps(r)  # what bench_rates stores


def test_a_stopped_probe_counts_the_deadlines_it_slept_through() -> None:
    r = _run_probe(50.0, 2.0, stop_for_s=0.3)
    # 0.3 s stopped at 20 ms a period: at least 13 deadlines passed while it could not run
    assert r["missed_deadlines"] >= 13
    assert r["jitter_max_ms"] >= 250.0
    longest = max(ms for _, ms in r["stalls"])
    assert longest >= 280.0


def test_machine_pauses_are_stalls_every_cpu_saw_at_once() -> None:
    cpu0 = {"stalls": [[10.000, 12.0], [20.000, 8.0], [30.0, 9.0]]}
    cpu1 = {"stalls": [[10.001, 11.0], [20.010, 8.0]]}
    pauses = bench_host_stalls.machine_pauses([cpu0, cpu1])
    assert pauses == [(10.0, 11.0)]  # 20.000/20.010 are 10 ms apart: two CPUs, two stalls
    assert bench_host_stalls.machine_pauses([cpu0]) == []  # one CPU: nothing to compare
    summary = bench_host_stalls.summary(
        [
            cpu0 | {"missed_deadlines": 3, "jitter_max_ms": 12.0},
            cpu1 | {"missed_deadlines": 2, "jitter_max_ms": 11.0},
        ]
    )
    assert summary["probe_missed_max"] == 3 and summary["machine_pauses"] == 1
    assert summary["machine_pause_max_ms"] == 11.0


@pytest.mark.parametrize("argv", [["--child", "50", "1"], ["--rates"]])
def test_bad_arguments_are_refused_with_a_usage_line(argv: list[str]) -> None:
    done = subprocess.run(
        [sys.executable, str(BENCH / "bench_host_stalls.py"), *argv],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2 and "usage:" in done.stderr
