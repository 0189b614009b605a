"""Bus load per cycle of both drive protocols side by side: CiA 402 and Elmo Harmonica.

Driver + simulated undercarriage in one process on python-can's virtual bus (real threads),
the loop in real time at each rate with the wheels driving (2 rad/s), for each protocol:

* frames and bits per cycle on the bus by kind (bits without stuffing: 47 + 8*DLC; worst-case
  stuffing in brackets) and the load of a 1 Mbit/s bus;
* host cost per cycle (`measurements()` + `cycle()`), median and p99;
* exchange time: SYNC on the bus -> the last TPDO1 answer (spy timestamps);
* faults seen in the run (with the profile's supervision as shipped);
* Elmo only: the homing time from the cob3-3 neutral steering angles (one search + P-control).

    .venv/bin/python benchmarks/bench_bus_elmo.py [--rates 50 100] [--duration 5] [--json FILE]

Figures are machine dependent (2 shared cores here, other work running): the frame and bit
counts per cycle are exact, times are indicative.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import tomllib
import uuid
from collections import Counter
from pathlib import Path
from typing import Any

import can
import numpy as np

from hw.cia402_codec import frame_bits
from hw.config import DEFAULT_CONFIG_PATH, HOST_NODE_ID_DEFAULT, load_hw_config
from hw.driver import UndercarriageDriver
from sim_backend.sim import SimUndercarriage

M = 4
BITRATE = 1_000_000
ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"cia402": DEFAULT_CONFIG_PATH, "elmo": ROOT / "config" / "care-o-bot-3-elmo.toml"}


def kind_of(cob: int) -> str:
    if cob == 0x080:
        return "SYNC"
    if cob == 0x700 + HOST_NODE_ID_DEFAULT:  # the shipped profiles' host node ID
        return "host heartbeat"
    if 0x701 <= cob <= 0x77F:
        return "drive heartbeats"
    if 0x181 <= cob <= 0x1FF:
        return "TPDO1 position+velocity"
    if 0x201 <= cob <= 0x27F:
        return "RPDO1 controlword+velocity"
    if 0x281 <= cob <= 0x2FF:
        return "TPDO2 (statusword | interpreter reply)"
    if 0x301 <= cob <= 0x37F:
        return "RPDO2 interpreter command"
    if 0x081 <= cob <= 0x0FF:
        return "EMCY"
    if 0x581 <= cob <= 0x67F:
        return "SDO"
    if cob == 0x000:
        return "NMT"
    return "other"


class Setup:
    def __init__(self, protocol: str, spy: bool = True, homing: bool = False) -> None:
        channel = f"ppf-bench-{uuid.uuid4().hex[:8]}"
        data = tomllib.loads(CONFIGS[protocol].read_text())
        if protocol == "elmo":
            data["drives"]["homing"] = homing
        self.cfg = load_hw_config(data).with_bus(f"virtual:{channel}")
        self.sim_bus = can.Bus(interface="virtual", channel=channel)
        self.spy = can.Bus(interface="virtual", channel=channel) if spy else None
        init = None if homing else np.zeros(M)
        self.sim = SimUndercarriage(self.cfg, self.sim_bus, initial_steer=init).start()
        self.drv = UndercarriageDriver(self.cfg)
        t0 = time.perf_counter()
        self.drv.start(timeout_s=30.0)
        self.start_s = time.perf_counter() - t0

    def drain(self) -> list[can.Message]:
        out: list[can.Message] = []
        while self.spy is not None and (msg := self.spy.recv(timeout=0)) is not None:
            out.append(msg)
        return out

    def close(self) -> None:
        self.drv.shutdown()
        self.sim.stop()
        self.sim_bus.shutdown()
        if self.spy is not None:
            self.spy.shutdown()


def run_loop(s: Setup, rate: float, duration: float) -> dict[str, Any]:
    period = 1.0 / rate
    costs: list[float] = []
    overruns = 0
    s.drain()
    due = time.monotonic()
    for _ in range(int(duration * rate)):
        due += period
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            overruns += 1
        t0 = time.perf_counter()
        s.drv.measurements()
        s.drv.cycle(np.zeros(M), np.full(M, 2.0), time.monotonic())
        costs.append(time.perf_counter() - t0)
    time.sleep(0.05)
    return {"costs": costs, "overruns": overruns, "frames": s.drain()}


def exchange_times(frames: list[can.Message], answers: int) -> list[float]:
    out, sync_t, seen = [], None, 0
    for msg in frames:
        if msg.arbitration_id == 0x080:
            sync_t, seen = msg.timestamp, 0
        elif 0x181 <= msg.arbitration_id <= 0x1FF and sync_t is not None:
            seen += 1
            if seen == answers:
                out.append(msg.timestamp - sync_t)
                sync_t = None
    return out


def bench(protocol: str, rate: float, duration: float) -> dict[str, Any]:
    s = Setup(protocol)
    try:
        r = run_loop(s, rate, duration)
        cycles = len(r["costs"])
        counts: Counter[str] = Counter()
        bits: Counter[str] = Counter()
        worst: Counter[str] = Counter()
        for m in r["frames"]:
            k = kind_of(m.arbitration_id)
            counts[k] += 1
            bits[k] += frame_bits(m.dlc)
            worst[k] += frame_bits(m.dlc, worst_case_stuffing=True)
        per_bits = sum(bits.values()) / cycles
        per_worst = sum(worst.values()) / cycles
        ex = exchange_times(r["frames"], 2 * M)
        return {
            "protocol": protocol,
            "rate_hz": rate,
            "cycles": cycles,
            "frames_per_cycle": {k: counts[k] / cycles for k in sorted(counts)},
            "bits_per_cycle_by_kind": {k: bits[k] / cycles for k in sorted(bits)},
            "frames_per_cycle_total": sum(counts.values()) / cycles,
            "frames_per_s": sum(counts.values()) / cycles * rate,
            "bits_per_cycle": per_bits,
            "bits_per_cycle_worst": per_worst,
            "bus_load_pct": per_bits * rate / BITRATE * 100,
            "bus_load_pct_worst": per_worst * rate / BITRATE * 100,
            "host_cost_us_median": statistics.median(r["costs"]) * 1e6,
            "host_cost_us_p99": float(np.percentile(r["costs"], 99)) * 1e6,
            "exchange_ms_median": statistics.median(ex) * 1e3 if ex else float("nan"),
            "overruns": r["overruns"],
            "faults": sorted({f"{f.cause.value} node {f.node}" for f in s.drv.fault_log()}),
        }
    finally:
        s.close()


def bench_homing() -> dict[str, Any]:
    s = Setup("elmo", spy=False, homing=True)
    try:
        proto = s.drv._protocol
        return {"start_s": s.start_s, "homing_s": getattr(proto, "homing_s", float("nan"))}
    finally:
        s.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rates", type=float, nargs="+", default=[50.0, 100.0])
    parser.add_argument("--duration", type=float, default=5.0)
    parser.add_argument("--json", default=None)
    parser.add_argument("--no-homing", action="store_true", help="skip the homing timing")
    args = parser.parse_args()
    load = os.getloadavg()[0]
    print(f"load average before: {load:.2f} (2 cores)")
    rows = [bench(p, rate, args.duration) for rate in args.rates for p in ("cia402", "elmo")]
    print(
        "| protocol | rate | frames/cycle | bits/cycle (worst stuffing) | load of 1 Mbit/s "
        "| frames/s | host cost median / p99 (us) | SYNC -> 8th TPDO1 (ms) | faults |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['protocol']} | {r['rate_hz']:.0f} Hz | {r['frames_per_cycle_total']:.1f} "
            f"| {r['bits_per_cycle']:.0f} ({r['bits_per_cycle_worst']:.0f}) "
            f"| {r['bus_load_pct']:.1f} % ({r['bus_load_pct_worst']:.1f} %) "
            f"| {r['frames_per_s']:.0f} "
            f"| {r['host_cost_us_median']:.0f} / {r['host_cost_us_p99']:.0f} "
            f"| {r['exchange_ms_median']:.2f} | {'; '.join(r['faults']) or 'none'} |"
        )
    print()
    kinds = sorted({k for r in rows for k in r["frames_per_cycle"]})
    first = {p: next(r for r in rows if r["protocol"] == p) for p in ("cia402", "elmo")}
    print(f"| frames (bits) per cycle at {first['cia402']['rate_hz']:.0f} Hz | cia402 | elmo |")
    print("|---|---|---|")
    for k in kinds:
        cells = [
            f"{first[p]['frames_per_cycle'].get(k, 0):.2f} "
            f"({first[p]['bits_per_cycle_by_kind'].get(k, 0):.0f})"
            for p in ("cia402", "elmo")
        ]
        print(f"| {k} | {cells[0]} | {cells[1]} |")
    result: dict[str, Any] = {"loadavg_before": load, "rows": rows}
    if not args.no_homing:
        result["homing"] = bench_homing()
        h = result["homing"]
        print(
            f"\nelmo start-up with homing from the neutral angles: {h['start_s']:.2f} s "
            f"(homing {h['homing_s']:.2f} s)"
        )
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
