"""CPU of the CAN path of the service per control cycle: the driver's loop-thread work and its
receive thread, the simulated drives in their own process (SocketPairBus).

The packaged Care-O-bot 3 configuration (supervision loosened, so that a starved simulator
cannot fault the chain mid-run), `hw.driver.UndercarriageDriver` driven at --rate as the
service drives it: per cycle `measurements(now)`, `cycle(steer, drive, now)` (a slow sweep
of set points) and `motor_states()`. Printed: the loop thread's CPU per call
(time.thread_time_ns), the receive thread's CPU per cycle (/proc/.../schedstat, ns) and the
frames per cycle. --baseline REF measures git revision REF too (`git archive`), in turns,
each in a fresh process, and prints the ratios this/REF. --numba: numba is imported first, as
in a service on the compiled controller backend (the driver then encodes its set points with
`hw.setpoint_kernel`; without it, in plain Python).

    .venv/bin/python benchmarks/bench_driver.py [--rate 50] [--seconds 8] [--baseline main]
        [--repeat 1] [--numba]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

LOOSE = {
    "pdo_max_missed": 1000,
    "steer_heartbeat_timeout_ms": 10000,
    "drive_heartbeat_timeout_ms": 10000,
    "host_heartbeat_timeout_ms": 10000,
}


def run_once(rate: float, seconds: float) -> dict[str, float]:
    import numpy as np

    from hw.driver import UndercarriageDriver
    from ppf_driver.service.config import DEFAULT_CONFIG, config_from_document
    from sim_backend.process import SimProcess

    doc = tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))
    doc["drives"].update(LOOSE)
    config = config_from_document(doc, "bench", DEFAULT_CONFIG.parent)
    sim = SimProcess(doc).start()
    drv = UndercarriageDriver(config.hw, bus=sim.bus)
    drv.start()
    rx = [t for t in threading.enumerate() if t.name == "ppf-can-rx" or "Notifier" in t.name]
    assert len(rx) == 1 and rx[0].native_id is not None, rx
    stat = Path(f"/proc/self/task/{rx[0].native_id}/schedstat")
    m = config.hw.num_wheels
    period = 1.0 / rate
    clock = time.thread_time_ns
    spent = {"measurements": 0, "cycle": 0, "motor_states": 0}
    n_warm = int(rate)
    n = int(rate * seconds)
    t_next = time.monotonic()
    for k in range(n_warm + n):
        if k == n_warm:
            for key in spent:
                spent[key] = 0
            rx0 = int(stat.read_text().split()[0])
            frames0 = drv.stats.rx_frames
        now = time.monotonic()
        phase = 0.2 * k / rate
        steer = np.full(m, 0.3 * np.sin(phase))
        drive = np.full(m, 2.0 * np.cos(phase))
        t0 = clock()
        drv.measurements(now)
        t1 = clock()
        drv.cycle(steer, drive, now)
        t2 = clock()
        drv.motor_states()
        t3 = clock()
        spent["measurements"] += t1 - t0
        spent["cycle"] += t2 - t1
        spent["motor_states"] += t3 - t2
        t_next += period
        time.sleep(max(0.0, t_next - time.monotonic()))
    rx1 = int(stat.read_text().split()[0])
    frames = drv.stats.rx_frames - frames0
    faults = len(drv.fault_log())
    drv.shutdown()
    sim.stop()
    out = {f"{key}_us": v / n / 1e3 for key, v in spent.items()}
    out["loop_us"] = sum(spent.values()) / n / 1e3
    out["rx_thread_us"] = (rx1 - rx0) / n / 1e3
    out["rx_frames_per_cycle"] = frames / n
    out["faults"] = faults
    out["load"] = os.getloadavg()[0]
    return out


def export_tree(ref: str) -> Path:
    import tempfile

    root = Path(__file__).resolve().parent.parent
    out = Path(tempfile.mkdtemp(prefix="bench-driver-base-"))
    archive = subprocess.run(
        ["git", "-C", str(root), "archive", ref], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    return out


def run_in(tree: Path, rate: float, seconds: float, numba: bool = False) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, __file__, "--child", "--rate", str(rate), "--seconds", str(seconds)]
    cmd += ["--numba"] if numba else []
    done = subprocess.run(cmd, env=env, cwd=tree, check=True, capture_output=True, text=True)
    return dict(json.loads(done.stdout.strip().splitlines()[-1]))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate", type=float, default=50.0)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--baseline", metavar="REF")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--numba", action="store_true", help="import numba first")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        import logging

        if args.numba:
            import numba  # as the compiled controller backend has: hw.setpoint_kernel runs

        logging.basicConfig(level=logging.ERROR)
        print(json.dumps(run_once(args.rate, args.seconds)))
        return 0
    here = Path(__file__).resolve().parent.parent
    trees = {"this": here}
    if args.baseline:
        trees = {args.baseline: export_tree(args.baseline), "this": here}
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in trees}
    for _ in range(args.repeat):
        for name, tree in trees.items():
            runs[name].append(run_in(tree, args.rate, args.seconds, args.numba))
    keys = ["measurements_us", "cycle_us", "motor_states_us", "loop_us", "rx_thread_us"]
    numba = ", numba loaded" if args.numba else ""
    print(f"CAN path of the service at {args.rate:g} Hz{numba}, CPU per cycle (us), median of runs")
    print(f"{'tree':>8} " + " ".join(f"{k[:-3]:>13}" for k in keys) + "  frames  faults  load")
    med: dict[str, dict[str, float]] = {}
    for name, rs in runs.items():
        med[name] = {k: sorted(r[k] for r in rs)[len(rs) // 2] for k in keys}
        for r in rs:
            print(
                f"{name:>8} "
                + " ".join(f"{r[k]:13.1f}" for k in keys)
                + f"  {r['rx_frames_per_cycle']:6.1f}  {r['faults']:6.0f}  {r['load']:.2f}"
            )
    if args.baseline:
        print(f"ratios this/{args.baseline} of the medians:")
        for k in keys:
            print(f"  {k[:-3]:<13} {med['this'][k] / med[args.baseline][k]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
