"""The simulated undercarriage's own cost: CPU per control cycle and SYNC answer latency.

For each loop rate (default 50 and 200 Hz) it starts the simulator in its own process
(`sim_backend.process.SimProcess`, packaged Care-O-bot 3 config, joined by the socket-pair
bus of `hw.socket_bus`) and, in this process, the real `hw.driver.UndercarriageDriver` on the
other end: after its start-up (SDO configuration, NMT, power state machine) it runs
`cycle()` at the rate, so the simulator gets per cycle what the service sends it (8 RPDOs,
SYNC, the host heartbeat). Over the measured window it prints, for the simulator process:

* CPU per cycle (ns resolution, /proc/<pid>/schedstat) and per thread of it;
* SYNC -> last TPDO answer latency p50 / p99 / max (ms, as this process receives them: the
  send of the SYNC to the arrival of the last synchronous TPDO of that SYNC), and how many
  cycles' last answer came later than the drives' answer timeout (`pdo_answer_timeout_s`);
* the faults the driver logged (a starved simulator shows as "PDO timeout").

    .venv/bin/python benchmarks/bench_sim.py [--seconds 10] [--rates 50 200]
        [--baseline REF [--repeat 1]]

--baseline REF: before/after in one run, as bench_rates.py: the tree of git revision REF and
this working tree measured in turns, each in a fresh process with that tree first on its
PYTHONPATH. Figures depend on the machine's load (printed with each run); CPU times are
fairly robust to it, latencies are not.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

WARMUP = 2.0
_TPDO_FUNCTIONS = (0x180, 0x280, 0x380, 0x480)


def _schedstat_s(path: str) -> float:
    """CPU seconds of a task from its schedstat (first field: ns on the CPU)."""
    return int(Path(path).read_text().split()[0]) * 1e-9


def _sim_cpu(pid: int) -> tuple[float, dict[str, float]]:
    """(process CPU s, {thread name: CPU s}) of process `pid` (the simulator names its
    threads ppf-sim-rx and ppf-sim-clock; on the baseline they may all read "python")."""
    threads: dict[str, float] = {}
    for tid in sorted(int(t) for t in os.listdir(f"/proc/{pid}/task")):
        try:
            name = Path(f"/proc/{pid}/task/{tid}/comm").read_text().strip()
            cpu = _schedstat_s(f"/proc/{pid}/task/{tid}/schedstat")
        except OSError:
            continue
        if tid == pid:
            name = "main"
        threads[name] = threads.get(name, 0.0) + cpu
    return sum(threads.values()), threads


class _AnswerClock:
    """Wraps a bus's send/recv: the time of each SYNC sent and of each TPDO received."""

    def __init__(self, bus: Any) -> None:
        self.syncs: list[float] = []
        self.last_answer: list[float] = []  # per SYNC: the last TPDO's arrival (nan: none)
        self.recording = False
        send, recv = bus.send, bus.recv

        def timed_send(msg: Any, timeout: float | None = None) -> None:
            if msg.arbitration_id == 0x80 and self.recording:
                self.syncs.append(time.monotonic())
                self.last_answer.append(float("nan"))
            send(msg, timeout)

        def timed_recv(timeout: float | None = None) -> Any:
            msg = recv(timeout)
            if msg is not None and self.syncs and (msg.arbitration_id & 0x780) in _TPDO_FUNCTIONS:
                self.last_answer[-1] = time.monotonic()
            return msg

        bus.send, bus.recv = timed_send, timed_recv

    def latencies_ms(self) -> np.ndarray:
        lat = (np.array(self.last_answer) - np.array(self.syncs)) * 1e3
        return np.asarray(lat[:-1])  # the last SYNC's answers may not have come yet


def worker(rate: float, seconds: float) -> dict[str, Any]:
    """One run: the simulator process, the driver here at `rate` Hz for `seconds`."""
    from hw.config import hw_config_from_dict
    from hw.driver import UndercarriageDriver
    from ppf_driver.service.config import DEFAULT_CONFIG
    from sim_backend.process import SimProcess

    doc = tomllib.loads(DEFAULT_CONFIG.read_text())
    doc["service"]["rate_hz"] = rate
    hw = hw_config_from_dict(doc, "bench_sim")
    answer_timeout_s = hw.drives.pdo_answer_timeout_ms / 1000.0
    sim = SimProcess(doc).start()
    assert sim.bus is not None and sim.pid is not None
    clock = _AnswerClock(sim.bus)
    drv = UndercarriageDriver(hw, bus=sim.bus)
    drv.start()
    m = hw.num_wheels
    period = 1.0 / rate
    t0 = time.monotonic()
    next_t = t0
    cycles = 0
    cpu0: tuple[float, dict[str, float]] | None = None
    while True:
        now = time.monotonic()
        elapsed = now - t0
        if cpu0 is None and elapsed >= WARMUP:
            cpu0, cycles, w0 = _sim_cpu(sim.pid), 0, now
            clock.recording = True
        if elapsed >= WARMUP + seconds:
            break
        steer = np.full(m, 0.3 * np.sin(0.5 * elapsed))
        drive = np.full(m, 2.0)
        drv.cycle(steer, drive, now)
        cycles += 1
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))
    cpu1 = _sim_cpu(sim.pid)
    wall = time.monotonic() - w0
    clock.recording = False
    faults = [f"{f.cause.value}: {f.detail}" for f in drv.fault_log()]
    drv.shutdown()
    sim.stop()
    assert cpu0 is not None
    lat = clock.latencies_ms()
    answered = lat[np.isfinite(lat)]
    threads = {name: 1e3 * (cpu - cpu0[1].get(name, 0.0)) / cycles for name, cpu in cpu1[1].items()}
    return {
        "rate_hz": rate,
        "cycles": cycles,
        "wall_s": wall,
        "load": os.getloadavg()[0],
        "sim_cpu_ms_per_cycle": 1e3 * (cpu1[0] - cpu0[0]) / cycles,
        "sim_threads_ms_per_cycle": {k: v for k, v in threads.items() if v > 0.0005},
        "latency_p50_ms": float(np.percentile(answered, 50)) if answered.size else float("nan"),
        "latency_p99_ms": float(np.percentile(answered, 99)) if answered.size else float("nan"),
        "latency_max_ms": float(answered.max()) if answered.size else float("nan"),
        "late_answers": int(np.sum(answered > 1e3 * answer_timeout_s)),
        "unanswered": int(lat.size - answered.size),
        "faults": faults,
    }


def export_tree(ref: str) -> Path:
    """The tree of git revision `ref` of this repository, in a new temporary directory."""
    import tempfile

    root = Path(__file__).resolve().parent.parent
    out = Path(tempfile.mkdtemp(prefix="bench-sim-base-"))
    archive = subprocess.run(
        ["git", "-C", str(root), "archive", ref], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    return out


def run_in(tree: Path, rate: float, seconds: float) -> dict[str, Any]:
    """`worker` in a fresh process with `tree` first on its PYTHONPATH."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    argv = [sys.executable, str(Path(__file__).resolve()), "--worker", str(rate), str(seconds)]
    done = subprocess.run(argv, env=env, capture_output=True, text=True, cwd=tree)
    if done.returncode != 0:
        raise RuntimeError(f"{tree} at {rate:g} Hz failed:\n{done.stderr[-3000:]}")
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def describe(tree: str, r: dict[str, Any]) -> str:
    threads = ", ".join(f"{k} {v:.3f}" for k, v in sorted(r["sim_threads_ms_per_cycle"].items()))
    faults = f"; faults {len(r['faults'])}: {r['faults'][:3]}" if r["faults"] else ""
    return (
        f"{tree:>8s} {r['rate_hz']:>4g} Hz  sim CPU {r['sim_cpu_ms_per_cycle']:.3f} ms/cycle "
        f"({threads})\n"
        f"{'':>16s}SYNC->last TPDO p50 {r['latency_p50_ms']:.2f} p99 {r['latency_p99_ms']:.2f} "
        f"max {r['latency_max_ms']:.2f} ms, later than the answer timeout {r['late_answers']}"
        f"/{r['cycles']}, unanswered {r['unanswered']}; load {r['load']:.1f}{faults}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="measured s per rate")
    parser.add_argument("--rates", type=float, nargs="+", default=[50.0, 200.0])
    parser.add_argument("--baseline", metavar="REF", help="also measure git revision REF")
    parser.add_argument("--repeat", type=int, default=1, help="runs per tree and rate")
    parser.add_argument("--worker", nargs=2, type=float, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.worker[0], args.worker[1])))
        return 0
    here = Path(__file__).resolve().parent.parent
    trees = {"this": here}
    if args.baseline:
        trees = {args.baseline: export_tree(args.baseline), "this": here}
    runs: list[tuple[str, dict[str, Any]]] = []
    try:
        for rate in args.rates:
            for _ in range(args.repeat):
                for name, tree in trees.items():
                    r = run_in(tree, rate, args.seconds)
                    runs.append((name, r))
                    print(describe(name, r), flush=True)
    finally:
        if args.baseline:
            shutil.rmtree(trees[args.baseline], ignore_errors=True)
    if args.baseline:
        print(f"ratios this/{args.baseline} of the medians (below 1: this spends less):")
        for rate in args.rates:
            med = {
                name: float(
                    np.median(
                        [
                            r["sim_cpu_ms_per_cycle"]
                            for n, r in runs
                            if n == name and r["rate_hz"] == rate
                        ]
                    )
                )
                for name in trees
            }
            print(
                f"  {rate:>4g} Hz: sim CPU/cycle {med['this']:.3f} / {med[args.baseline]:.3f} ms"
                f" = {med['this'] / med[args.baseline]:.2f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
