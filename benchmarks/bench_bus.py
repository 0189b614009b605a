"""Bus load and cycle cost of the CAN drive chain: driver + simulated undercarriage in one process.

On python-can's virtual bus (one process, real threads: the driver's notifier, the simulator's
receive and clock threads), the loop runs in real time (sleeping to absolute deadlines) at each
rate and measures:

* host cost per cycle: `measurements()` + `cycle()` (supervision, 8 RPDOs, SYNC, heartbeat);
* cycle exchange time: SYNC on the bus -> the 16th TPDO answer on the bus (spy timestamps);
* frames and bits per cycle on the bus by kind, frames/s, and the load of a 1 Mbit/s bus
  (bits without stuffing: 47 + 8*DLC per frame; worst-case stuffing in brackets);
* CPU of the whole process (host + simulator) as % of one core;
* detection of injected faults in real time: cycles from injection to FAULT;
* the drives' reaction to a silent host: time from the last host heartbeat to the quick stop.

    .venv/bin/python benchmarks/bench_bus.py [--rates 50 200] [--duration 5] [--json FILE]

Figures are machine dependent (2 shared cores here): compare ratios measured in one run.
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
from typing import Any

import can
import numpy as np

from hw.cia402_codec import frame_bits
from hw.config import DEFAULT_CONFIG_PATH, HOST_NODE_ID_DEFAULT, load_hw_config
from hw.driver import UndercarriageDriver
from hw.types import DriveChainState
from sim_backend.sim import SimUndercarriage

M = 4
BITRATE = 1_000_000


def kind_of(cob: int) -> str:
    if cob == 0x080:
        return "SYNC"
    if cob == 0x000:
        return "NMT"
    if 0x201 <= cob <= 0x27F:
        return "RPDO1"
    if 0x181 <= cob <= 0x1FF:
        return "TPDO1"
    if 0x281 <= cob <= 0x2FF:
        return "TPDO2"
    if cob == 0x700 + HOST_NODE_ID_DEFAULT:  # the shipped profiles' host node ID
        return "host heartbeat"
    if 0x701 <= cob <= 0x77F:
        return "drive heartbeats"
    if 0x081 <= cob <= 0x0FF:
        return "EMCY"
    if 0x581 <= cob <= 0x67F:
        return "SDO"
    return "other"


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if values else float("nan")


class Setup:
    def __init__(self, spy: bool = True, **drives: Any) -> None:
        channel = f"ppf-bench-{uuid.uuid4().hex[:8]}"
        data = tomllib.loads(DEFAULT_CONFIG_PATH.read_text())
        data["drives"].update(drives)
        self.cfg = load_hw_config(data).with_bus(f"virtual:{channel}")
        self.sim_bus = can.Bus(interface="virtual", channel=channel)
        self.spy = can.Bus(interface="virtual", channel=channel) if spy else None
        self.sim = SimUndercarriage(self.cfg, self.sim_bus).start()
        self.drv = UndercarriageDriver(self.cfg)
        t0 = time.perf_counter()
        self.drv.start()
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


def run_loop(s: Setup, rate: float, duration: float, on_cycle=None) -> dict[str, Any]:
    period = 1.0 / rate
    steer = np.zeros(M)
    drive = np.full(M, 2.0)
    costs: list[float] = []
    overruns = 0
    n = int(duration * rate)
    s.drain()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    due = time.monotonic()
    for k in range(n):
        due += period
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            overruns += 1
        t0 = time.perf_counter()
        s.drv.measurements()
        s.drv.cycle(steer, drive, time.monotonic())
        costs.append(time.perf_counter() - t0)
        if on_cycle is not None and on_cycle(k):
            break
    time.sleep(0.05)
    cpu = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    frames = s.drain()
    return {
        "costs": costs,
        "overruns": overruns,
        "cycles": len(costs),
        "frames": frames,
        "cpu": cpu,
    }


def exchange_times(frames: list[can.Message], answers: int) -> list[float]:
    out, sync_t, seen = [], None, 0
    for msg in frames:
        kind = kind_of(msg.arbitration_id)
        if kind == "SYNC":
            sync_t, seen = msg.timestamp, 0
        elif kind in ("TPDO1", "TPDO2") and sync_t is not None:
            seen += 1
            if seen == answers:
                out.append(msg.timestamp - sync_t)
                sync_t = None
    return out


def bench_rate(rate: float, duration: float) -> dict[str, Any]:
    # host cost and CPU without the spy (the virtual bus copies every frame for each reader)
    s = Setup(spy=False)
    try:
        cost = run_loop(s, rate, duration)
        cost_state, cost_faults = s.drv.state.value, [str(f) for f in s.drv.faults()]
    finally:
        s.close()
    s = Setup()
    try:
        r = run_loop(s, rate, duration)
        cycles = r["cycles"]
        counts = Counter(kind_of(m.arbitration_id) for m in r["frames"])
        bits = Counter()
        bits_worst = Counter()
        for m in r["frames"]:
            bits[kind_of(m.arbitration_id)] += frame_bits(m.dlc)
            bits_worst[kind_of(m.arbitration_id)] += frame_bits(m.dlc, worst_case_stuffing=True)
        total_frames = sum(counts.values())
        per_cycle_bits = sum(bits.values()) / cycles
        per_cycle_worst = sum(bits_worst.values()) / cycles
        ex = exchange_times(r["frames"], 16)
        return {
            "rate_hz": rate,
            "cycles": cycles,
            "start_s": s.start_s,
            "state": cost_state,
            "faults": cost_faults,
            "state_with_spy": s.drv.state.value,
            "overruns": cost["overruns"],
            "host_cost_us_median": statistics.median(cost["costs"]) * 1e6,
            "host_cost_us_p99": percentile(cost["costs"], 99) * 1e6,
            "host_cost_us_median_with_spy": statistics.median(r["costs"]) * 1e6,
            "exchange_ms_median": statistics.median(ex) * 1e3 if ex else float("nan"),
            "exchange_ms_p99": percentile(ex, 99) * 1e3,
            "frames_per_cycle": {k: v / cycles for k, v in sorted(counts.items())},
            "frames_per_cycle_total": total_frames / cycles,
            "frames_per_s": total_frames / cycles * rate,
            "bits_per_cycle": per_cycle_bits,
            "bits_per_cycle_worst": per_cycle_worst,
            "bus_load_pct": per_cycle_bits * rate / BITRATE * 100,
            "bus_load_pct_worst": per_cycle_worst * rate / BITRATE * 100,
            "cpu_pct_of_one_core": cost["cpu"] * 100,
            "sim_syncs": s.sim.syncs,
        }
    finally:
        s.close()


def bench_faults(rate: float) -> list[dict[str, Any]]:
    out = []
    for kind in ("silent", "fault", "drop", "delay", "bus-off"):
        s = Setup()
        try:
            run_loop(s, rate, 0.5)
            injected: dict[str, int] = {}

            def on_cycle(k: int, kind: str = kind, s: Setup = s, injected=injected) -> bool:
                if k == 5:
                    {
                        "silent": lambda: s.sim.inject_silent(4),
                        "fault": lambda: s.sim.inject_fault(4),
                        "drop": lambda: s.sim.inject_drop(4),
                        "delay": lambda: s.sim.inject_delay(4, 0.5),
                        "bus-off": lambda: s.sim.inject_bus_off(),
                    }[kind]()
                    injected["at"] = k
                if "at" in injected and s.drv.state is DriveChainState.FAULT:
                    injected["detected"] = k
                    return True
                return False

            run_loop(s, rate, 2.0, on_cycle)
            cycles = injected.get("detected", -1) - injected["at"]
            faults = s.drv.faults()
            s.sim.clear()
            time.sleep(0.6)
            t0 = time.perf_counter()
            recovered = True
            try:
                s.drv.reset_faults()
            except Exception:
                recovered = False
            out.append(
                {
                    "fault": kind,
                    "rate_hz": rate,
                    "cycles_to_fault": cycles,
                    "reported": "; ".join(
                        sorted({f"{f.cause.value} node {f.node}" for f in faults})
                    ),
                    "recovered": recovered and s.drv.state is DriveChainState.OPERATIONAL,
                    "reset_ms": (time.perf_counter() - t0) * 1e3,
                }
            )
        finally:
            s.close()
    return out


def bench_false_faults(rate: float, duration: float, max_missed: int) -> dict[str, Any]:
    """A fault-free run: how often does supervision call a fault anyway (reset, go on)?"""
    s = Setup(spy=False, pdo_max_missed=max_missed)
    causes: Counter[str] = Counter()
    count = 0

    def on_cycle(k: int) -> bool:
        nonlocal count
        if s.drv.state is DriveChainState.FAULT:
            count += 1
            causes.update({f.cause.value for f in s.drv.faults()})
            s.drv.reset_faults()
        return False

    try:
        r = run_loop(s, rate, duration, on_cycle)
    finally:
        s.close()
    return {
        "rate_hz": rate,
        "pdo_max_missed": max_missed,
        "seconds": duration,
        "spurious_faults": count,
        "causes": dict(causes),
        "overruns": r["overruns"],
    }


def bench_silent_host() -> dict[str, Any]:
    s = Setup()
    try:
        run_loop(s, 50, 1.0)
        t_last_cycle = time.monotonic()
        time.sleep(1.0)  # the host stops cycling (as if killed)
        losses = [x[0] for x in s.sim.heartbeat_losses().values() if x]
        after = [loss.detected - loss.last_heartbeat for loss in losses]
        stopped = np.abs(s.sim.ground_truth().motor_velocity).max()
        return {
            "drives_reacting": len(losses),
            "consumer_time_s": s.cfg.drives.host_heartbeat_timeout_ms / 1000,
            "reaction_after_last_heartbeat_ms_max": max(after) * 1e3 if after else float("nan"),
            "reaction_after_last_heartbeat_ms_min": min(after) * 1e3 if after else float("nan"),
            "max_motor_rate_1s_after_rad_s": float(stopped),
            "host_last_cycle_to_check_s": time.monotonic() - t_last_cycle,
        }
    finally:
        s.close()


def virtual_send_cost(n: int = 2000) -> float:
    """Seconds per `send` on the virtual bus with one other reader (it deep-copies the frame)."""
    channel = f"ppf-bench-{uuid.uuid4().hex[:8]}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    msg = can.Message(arbitration_id=0x201, data=bytes(6), is_extended_id=False)
    try:
        t0 = time.perf_counter()
        for _ in range(n):
            tx.send(msg)
        return (time.perf_counter() - t0) / n
    finally:
        tx.shutdown()
        rx.shutdown()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rates", type=float, nargs="+", default=[50.0, 200.0])
    parser.add_argument("--duration", type=float, default=5.0)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    results: dict[str, Any] = {"rates": [], "faults": [], "silent_host": None}
    results["loadavg_before"] = os.getloadavg()
    print(f"load average before: {results['loadavg_before'][0]:.2f} (2 cores)")
    for rate in args.rates:
        results["rates"].append(bench_rate(rate, args.duration))
    print(
        "| rate | cycles | host cost median / p99 (us) "
        "| exchange SYNC->16 TPDOs median / p99 (ms) | frames/cycle | frames/s "
        "| bits/cycle (worst stuffing) | load of 1 Mbit/s | CPU (1 core) | overruns "
        "| faults in the run |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results["rates"]:
        print(
            f"| {r['rate_hz']:.0f} Hz | {r['cycles']} | {r['host_cost_us_median']:.0f} / "
            f"{r['host_cost_us_p99']:.0f} | {r['exchange_ms_median']:.2f} / "
            f"{r['exchange_ms_p99']:.2f} "
            f"| {r['frames_per_cycle_total']:.1f} | {r['frames_per_s']:.0f} | "
            f"{r['bits_per_cycle']:.0f} ({r['bits_per_cycle_worst']:.0f}) | "
            f"{r['bus_load_pct']:.1f} % ({r['bus_load_pct_worst']:.1f} %) | "
            f"{r['cpu_pct_of_one_core']:.0f} % | {r['overruns']} | {len(r['faults'])} |"
        )
    print()
    for r in results["rates"]:
        kinds = ", ".join(f"{k} {v:.1f}" for k, v in r["frames_per_cycle"].items())
        print(
            f"{r['rate_hz']:.0f} Hz frames per cycle: {kinds}; start-up {r['start_s']:.2f} s; "
            f"host cost with the spy bus {r['host_cost_us_median_with_spy']:.0f} us; "
            f"state after the run {r['state']} / {r['state_with_spy']}; "
            f"faults: {sorted({x.split(':')[1].strip() for x in r['faults']}) or 'none'}"
        )
    print()
    for rate in args.rates:
        results["faults"] += bench_faults(rate)
    print(
        "| fault (node 4) | rate | cycles injection -> FAULT | reported "
        "| recovered by reset_faults | reset time (ms) |"
    )
    print("|---|---|---|---|---|---|")
    for f in results["faults"]:
        print(
            f"| {f['fault']} | {f['rate_hz']:.0f} Hz | {f['cycles_to_fault']} | {f['reported']} | "
            f"{'yes' if f['recovered'] else 'no'} | {f['reset_ms']:.0f} |"
        )
    print()
    print("| rate | pdo_max_missed | fault-free run (s) | spurious faults | causes | overruns |")
    print("|---|---|---|---|---|---|")
    results["false_faults"] = []
    for rate in args.rates:
        for max_missed in (1, 2):
            ff = bench_false_faults(rate, args.duration, max_missed)
            results["false_faults"].append(ff)
            print(
                f"| {rate:.0f} Hz | {max_missed} | {ff['seconds']:.0f} | {ff['spurious_faults']} "
                f"| {ff['causes'] or '-'} | {ff['overruns']} |"
            )
    print()
    sh = bench_silent_host()
    results["silent_host"] = sh
    print(
        f"silent host: {sh['drives_reacting']} of 8 drives quick-stopped "
        f"{sh['reaction_after_last_heartbeat_ms_min']:.0f}-"
        f"{sh['reaction_after_last_heartbeat_ms_max']:.0f} ms "
        f"after the last host heartbeat (consumer time {sh['consumer_time_s'] * 1e3:.0f} ms); "
        f"max motor rate 1 s later {sh['max_motor_rate_1s_after_rad_s']:.3f} rad/s"
    )
    results["virtual_send_us"] = virtual_send_cost() * 1e6
    print(
        f"one send on the virtual bus (one reader): {results['virtual_send_us']:.1f} us; "
        f"the host sends 10 frames per cycle"
    )
    results["loadavg_after"] = os.getloadavg()
    print(f"load average after: {results['loadavg_after'][0]:.2f}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(results, fh, indent=2, default=str)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
