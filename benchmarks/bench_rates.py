"""CPU per control cycle, jitter and missed deadlines of the service, simulator apart.

For each loop rate (default 50, 200 and 500 Hz, one after the other in one run) it starts
the simulated undercarriage in its own process (`sim_backend.process.SimProcess`, joined by
a Unix socket-pair CAN bus, `hw.socket_bus`), the DriverService in this process on the other
end (packaged Care-O-bot 3 config, telemetry every cycle, loopback Zenoh), and a command
publisher in a third process (JSON twists on ppf/cmd_vel at 20 Hz, a slow circle). Over the
measured window it reports, for this process only (the service; this script's main thread
only sleeps):

* CPU per cycle: process CPU time (time.process_time, every thread: loop, CAN receive,
  Zenoh) / cycles, and the loop thread alone (/proc/self/task/<tid>/stat, 10 ms ticks);
* period jitter |period - nominal| p50 / p99 / max, overruns and missed deadlines (the
  loop's own LoopTiming over the whole window); drive faults.

    .venv/bin/python benchmarks/bench_rates.py [--seconds 20] [--rates 50 200 500]
        [--loose] [--json benchmarks/results/rates.json]

Figures depend on the machine and its load (2 cores shared with other jobs here): the load
average is printed with each run. The drive supervision is the packaged configuration's,
unchanged, so a fault here is a real one (a starved simulator process missing two answers);
--loose loosens it so that the whole window runs in operation.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results" / "rates.json"
CMD_RATE = 20.0
WARMUP = 3.0


def publisher_main(port: int, seconds: float) -> None:
    """Child process: a 20 Hz twist stream (a slow circle) on ppf/cmd_vel for `seconds`."""
    from ppf_driver.service.client import PpfClient
    from ppf_driver.service.zenoh_config import loopback_config

    client = PpfClient(loopback_config(connect=[port]), source="bench-rates")
    t0 = time.monotonic()
    due = t0
    try:
        while (t := time.monotonic() - t0) < seconds:
            client.send_twist(0.3 * math.cos(0.4 * t), 0.3 * math.sin(0.4 * t), 0.15)
            due += 1.0 / CMD_RATE
            time.sleep(max(0.0, due - time.monotonic()))
    finally:
        client.close()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _thread_cpu(native_id: int | None) -> float:
    """CPU seconds (user + system) of one thread of this process, from /proc."""
    if native_id is None:
        return math.nan
    fields = Path(f"/proc/self/task/{native_id}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


#: --loose: as bench_service.py's, so that a starved simulator process does not put the chain
#: into FAULT (where the cycle stops commanding motion) and the whole window is measured
#: in operation; the timing is measured as is.
LOOSE_SUPERVISION = {
    "pdo_max_missed": 1000,
    "steer_heartbeat_timeout_ms": 10000,
    "drive_heartbeat_timeout_ms": 10000,
    "host_heartbeat_timeout_ms": 10000,
}


def run_once(rate: float, seconds: float, loose: bool = False) -> dict[str, Any]:
    from ppf_driver.service.app import DriverService
    from ppf_driver.service.config import DEFAULT_CONFIG, config_from_document
    from ppf_driver.service.timing import LoopTiming
    from ppf_driver.service.zenoh_config import loopback_config
    from sim_backend.process import SimProcess

    doc = tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))
    doc["service"]["rate_hz"] = float(rate)
    if loose:
        doc["drives"].update(LOOSE_SUPERVISION)
    config = config_from_document(doc, "bench", DEFAULT_CONFIG.parent)
    sim = SimProcess(doc).start()
    port = _free_port()
    service = DriverService(config, bus=sim.bus, zenoh_config=loopback_config(listen_port=port))
    pub = None
    try:
        service.start()
        pub = subprocess.Popen(
            [sys.executable, __file__, "--publisher", str(port), str(seconds + WARMUP + 2)]
        )
        time.sleep(WARMUP)
        period = config.service.period_s
        service.loop.timing = LoopTiming(period, window=int(rate * (seconds + 5)) + 100)
        tid = service.loop._thread.native_id
        load = os.getloadavg()
        cpu0, loop0, wall0 = time.process_time(), _thread_cpu(tid), time.monotonic()
        time.sleep(seconds)
        cpu, loop_cpu = time.process_time() - cpu0, _thread_cpu(tid) - loop0
        wall = time.monotonic() - wall0
        timing = service.loop.summary()
        log = service.driver.fault_log()
        faults = [str(f) for f in log]
        first_fault = min((f.time for f in log), default=math.nan) - wall0
    finally:
        if pub is not None and pub.poll() is None:
            pub.wait(10)
        service.request_stop()
        try:
            service.stop()
        finally:
            sim.stop()
    cycles = max(timing.cycles, 1)
    return {
        "rate_hz": rate,
        "seconds": round(wall, 2),
        "load": [round(x, 2) for x in load],
        "cycles": timing.cycles,
        "cpu_ms_per_cycle": 1e3 * cpu / cycles,
        "loop_thread_cpu_ms_per_cycle": 1e3 * loop_cpu / cycles,
        "cpu_share_pct": 100.0 * cpu / wall,
        "jitter_p50_ms": 1e3 * timing.jitter_p50,
        "jitter_p99_ms": 1e3 * timing.jitter_p99,
        "jitter_max_ms": 1e3 * timing.jitter_max,
        "overruns": timing.overruns,
        "missed_deadlines": timing.missed_deadlines,
        "faults": faults[:5],
        "fault_count": len(faults),
        "first_fault_s": first_fault,
        "supervision": "loose" if loose else "packaged",
    }


def table(runs: list[dict[str, Any]]) -> str:
    head = (
        f"{'rate':>6} {'cycles':>7} {'CPU/cycle':>10} {'loop thr':>9} {'core %':>7} "
        f"{'jit p50':>8} {'jit p99':>8} {'jit max':>8} {'overrun':>8} {'missed':>7} "
        f"{'faults':>7} {'load':>5}"
    )
    lines = [head, "-" * len(head)]
    for r in runs:
        lines.append(
            f"{r['rate_hz']:>4g}Hz {r['cycles']:>7} {r['cpu_ms_per_cycle']:>7.3f} ms "
            f"{r['loop_thread_cpu_ms_per_cycle']:>6.3f} ms {r['cpu_share_pct']:>6.1f}% "
            f"{r['jitter_p50_ms']:>5.3f} ms {r['jitter_p99_ms']:>5.3f} ms "
            f"{r['jitter_max_ms']:>5.2f} ms {r['overruns']:>8} {r['missed_deadlines']:>7} "
            f"{r['fault_count']:>7} {r['load'][0]:>5.2f}"
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measured s per rate")
    parser.add_argument("--rates", type=float, nargs="+", default=[50.0, 200.0, 500.0])
    parser.add_argument(
        "--loose", action="store_true", help="loose drive supervision (no fault from a stall)"
    )
    parser.add_argument("--json", type=Path, default=RESULTS)
    parser.add_argument("--publisher", nargs=2, metavar=("PORT", "S"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publisher:
        publisher_main(int(args.publisher[0]), float(args.publisher[1]))
        return 0
    logging.basicConfig(level=logging.ERROR)
    runs = []
    for rate in args.rates:
        print(f"running {rate:g} Hz, {args.seconds:g} s ...", file=sys.stderr, flush=True)
        runs.append(run_once(rate, args.seconds, args.loose))
    print(table(runs))
    for r in runs:
        if r["faults"]:
            print(
                f"{r['rate_hz']:g} Hz: FAULT {r['first_fault_s']:.1f} s into the window "
                f"(the rest ran faulted, holding zero speed): {r['faults'][:2]}"
            )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(
        json.dumps({"benchmark": "bench_rates", "argv": sys.argv[1:], "runs": runs}, indent=2)
        + "\n"
    )
    print(f"\nwritten to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
