"""What the host lets any loop do: the service's own fixed-rate loop with nothing to do.

A control loop can meet its deadlines only while its CPU is there. On a virtual machine the
hypervisor takes a virtual CPU away now and then (steal time) and nothing of the guest runs
on it meanwhile, whatever its priority. This script measures that floor with the service's
own `FixedRateLoop` and an empty cycle, one process pinned to each CPU (SCHED_FIFO 99 by
default, above the service's 50, so that nothing of this guest delays it): its missed
deadlines, overruns and jitter are the host's, and its CPU per wake is what a wake-up alone
costs (the timer, two context switches, the loop's own bookkeeping).

    .venv/bin/python benchmarks/bench_host_stalls.py [--seconds 60] [--rates 50 200 500]
        [--cpus 0 1] [--priority 99] [--json benchmarks/results/host_stalls.json]

Per rate, the probes of all CPUs run at the same time; the table has one row per CPU with
its steal time over the window (its /proc/stat line), and the stalls (wakes at least two
periods apart, timestamps on CLOCK_MONOTONIC) that the probes of every CPU saw within 2 ms
of each other: pauses of the whole virtual machine. `bench_rates.py --probe PRIO` runs the
same probes beside the service, so that a window's missed deadlines can be laid beside what
an empty loop missed in the same seconds.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results" / "host_stalls.json"
#: a stall: two wakes at least this many periods apart
STALL_PERIODS = 2.0
#: stalls of different CPUs this close (s) are one pause of the whole machine
TOGETHER_S = 0.002
MAX_STALLS = 10_000


def _cpu_line(cpu: int) -> list[int]:
    """The ticks of one CPU's /proc/stat line (user, nice, system, idle, ..., steal at 7)."""
    prefix = f"cpu{cpu} "
    with open("/proc/stat") as f:
        for line in f:
            if line.startswith(prefix):
                return [int(x) for x in line.split()[1:9]]
    raise ValueError(f"no CPU {cpu} in /proc/stat")


def steal_pct(before: list[int], after: list[int]) -> float:
    """Steal time between two readings of a /proc/stat line (the machine's or one CPU's), in %
    of all CPU time: the share of time the hypervisor ran something else while this guest's
    virtual CPUs wanted to run (only time not counted by the guest's guest and guest_nice
    columns, which user includes)."""
    delta = [a - b for a, b in zip(after[:8], before[:8], strict=True)]
    total = sum(delta)
    return 100.0 * delta[7] / total if total > 0 else math.nan


def probe(
    rate: float, seconds: float, cpu: int, priority: int | None, wait_for_go: bool = False
) -> dict[str, Any]:
    """Run the empty loop on `cpu` for `seconds` (this process: pinned, and under
    SCHED_FIFO `priority` unless None); its figures as a dict. wait_for_go: start the window
    when a line arrives on stdin (`go`), not at once."""
    # (here, not at the top: bench_rates imports this module in a worker whose PYTHONPATH
    # puts the tree under test first, and the probe is the loop of that tree)
    from ppf_driver.service.loop import FixedRateLoop
    from ppf_driver.service.timing import LoopTiming

    os.sched_setaffinity(0, {cpu})
    scheduling = "SCHED_OTHER"
    if priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            scheduling = f"SCHED_FIFO {priority}"
        except PermissionError:
            scheduling = "SCHED_OTHER (no CAP_SYS_NICE for SCHED_FIFO)"
    period = 1.0 / rate
    stalls: list[tuple[float, float]] = []
    wakes = [0]

    def cycle(now: float, dt: float) -> None:
        wakes[0] += 1
        if dt >= STALL_PERIODS * period and len(stalls) < MAX_STALLS:
            stalls.append((now, dt))

    loop = FixedRateLoop(period, cycle, name=f"host-probe-cpu{cpu}")
    loop.timing = LoopTiming(period, window=int(rate * (seconds + 2)) + 100)
    if wait_for_go:  # set up and imported: the window starts when the parent says so
        sys.stdin.readline()
    ticks0, cpu0, wall0 = _cpu_line(cpu), time.process_time(), time.monotonic()
    loop.start()
    time.sleep(seconds)
    loop.stop()
    loop.raise_if_failed()
    used, wall = time.process_time() - cpu0, time.monotonic() - wall0
    timing = loop.summary()
    n = max(wakes[0], 1)
    return {
        "rate_hz": rate,
        "cpu": cpu,
        "scheduling": scheduling,
        "seconds": round(wall, 2),
        "window_start": round(wall0, 4),
        "cycles": wakes[0],
        "missed_deadlines": timing.missed_deadlines,
        "overruns": timing.overruns,
        "jitter_p50_ms": 1e3 * timing.jitter_p50,
        "jitter_p99_ms": 1e3 * timing.jitter_p99,
        "jitter_max_ms": 1e3 * timing.jitter_max,
        "cpu_us_per_wake": 1e6 * used / n,
        "steal_pct": round(steal_pct(ticks0, _cpu_line(cpu)), 1),
        "stalls": [[round(t, 4), round(1e3 * d, 2)] for t, d in stalls],
    }


def start_probes(
    rate: float, seconds: float, cpus: list[int], priority: int | None
) -> list[subprocess.Popen[str]]:
    """One probe process per CPU, started now and set up (its Python started, its loop
    built) but waiting: `go` starts their windows, `collect` reads their results."""
    argv = [sys.executable, str(Path(__file__).resolve()), "--child"]
    prio = ["--priority", str(priority)] if priority is not None else ["--other"]
    return [
        subprocess.Popen(
            [*argv, str(rate), str(seconds), str(cpu), *prio],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        for cpu in cpus
    ]


def go(children: list[subprocess.Popen[str]]) -> None:
    """Start the windows of probes from `start_probes`."""
    for child in children:
        assert child.stdin is not None
        child.stdin.write("go\n")
        child.stdin.flush()


def collect(children: list[subprocess.Popen[str]], timeout_s: float) -> list[dict[str, Any]]:
    out = []
    for child in children:
        stdout, _ = child.communicate(timeout=timeout_s)
        if child.returncode != 0:
            raise RuntimeError(f"a host probe failed (exit {child.returncode})")
        out.append(json.loads(stdout.strip().splitlines()[-1]))
    return out


def machine_pauses(probes: list[dict[str, Any]]) -> list[tuple[float, float]]:
    """Stalls that every probe saw within TOGETHER_S: (time, shortest of them in ms)."""
    if len(probes) < 2:
        return []
    first, *others = probes
    together = []
    for t, ms in first["stalls"]:
        near = [
            min((abs(t - u), m) for u, m in p["stalls"]) if p["stalls"] else (math.inf, 0.0)
            for p in others
        ]
        if all(gap <= TOGETHER_S for gap, _ in near):
            together.append((t, min([ms] + [m for _, m in near])))
    return together


def stalls_at(probes: list[dict[str, Any]], t: float, margin_s: float = 0.005) -> dict[str, float]:
    """Per CPU, the probe's stall (ms) that was going on at time `t` (CLOCK_MONOTONIC, within
    margin_s): a stall is stamped when it ends, so it covers [end - length, end]."""
    found = {}
    for p in probes:
        for end, ms in p["stalls"]:
            if end - ms / 1e3 - margin_s <= t <= end + margin_s:
                found[str(p["cpu"])] = ms
    return found


def summary(probes: list[dict[str, Any]]) -> dict[str, Any]:
    """The figures bench_rates lays beside the service's: the worst CPU's."""
    pauses = machine_pauses(probes)
    return {
        "probe_missed_max": max(p["missed_deadlines"] for p in probes),
        "probe_jitter_max_ms": max(p["jitter_max_ms"] for p in probes),
        "probe_stalls_max": max(len(p["stalls"]) for p in probes),
        "machine_pauses": len(pauses),
        "machine_pause_max_ms": max((ms for _, ms in pauses), default=0.0),
    }


def table(probes: list[dict[str, Any]]) -> str:
    """One row per probe, columns apart by two spaces (run_all.py reads it as a table)."""
    names = ("rate", "cpu", "wakes", "missed", "overrun", "jit p50", "jit p99", "jit max")
    names += ("stalls", "CPU/wake", "steal")
    rows = [
        (
            f"{p['rate_hz']:g}Hz",
            str(p["cpu"]),
            str(p["cycles"]),
            str(p["missed_deadlines"]),
            str(p["overruns"]),
            f"{p['jitter_p50_ms']:.3f} ms",
            f"{p['jitter_p99_ms']:.3f} ms",
            f"{p['jitter_max_ms']:.2f} ms",
            str(len(p["stalls"])),
            f"{p['cpu_us_per_wake']:.1f} us",
            f"{p['steal_pct']:.1f}%",
        )
        for p in probes
    ]
    widths = [max(len(c) for c in col) for col in zip(names, *rows, strict=True)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(names, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="measured s per rate")
    parser.add_argument("--rates", type=float, nargs="+", default=[50.0, 200.0, 500.0])
    parser.add_argument(
        "--cpus", type=int, nargs="+", default=sorted(os.sched_getaffinity(0)), help="CPUs"
    )
    parser.add_argument("--priority", type=int, default=99, help="SCHED_FIFO priority")
    parser.add_argument("--other", action="store_true", help="SCHED_OTHER, not SCHED_FIFO")
    parser.add_argument("--json", type=Path, default=RESULTS)
    parser.add_argument("--child", nargs=3, metavar=("RATE", "S", "CPU"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    priority = None if args.other else args.priority
    if args.child:
        # the loop's own "woke late" warnings: counted in the result, not printed one by one
        logging.basicConfig(level=logging.ERROR)
        rate, seconds, cpu = float(args.child[0]), float(args.child[1]), int(args.child[2])
        print(json.dumps(probe(rate, seconds, cpu, priority, wait_for_go=True)))
        return 0
    results = []
    for rate in args.rates:
        print(f"probing {rate:g} Hz on CPUs {args.cpus}, {args.seconds:g} s ...", flush=True)
        children = start_probes(rate, args.seconds, args.cpus, priority)
        time.sleep(2.0)  # their start-up (imports) outside the window
        go(children)
        probes = collect(children, args.seconds + 30)
        results.append({"rate_hz": rate, "probes": probes, **summary(probes)})
    print()
    print(table([p for r in results for p in r["probes"]]))
    for r in results:
        print(
            f"{r['rate_hz']:>4g} Hz: {r['machine_pauses']} pauses of every CPU at once "
            f"(longest {r['machine_pause_max_ms']:.1f} ms)"
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=1) + "\n")
    print(f"\nwritten to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
