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
        [--loose] [--subscribe] [--fifo PRIO] [--probe PRIO] [--pin-sim CPU]
        [--baseline REF [--repeat 2]] [--json benchmarks/results/rates.json]

The simulator process's own CPU per cycle (/proc/<pid>/stat) is printed beside the service's
("sim/cycle"): it does not count in the service's figures, but it shares the two cores.

--fifo PRIO: run the service and the simulator process under SCHED_FIFO at PRIO, as the systemd
unit runs the service (`CPUSchedulingPolicy=fifo`, `CPUSchedulingPriority=50`; the simulator
stands in for drives that answer in real time). The command publisher (a remote client) stays
SCHED_OTHER. Needs CAP_SYS_NICE (root here). Without it every process is SCHED_OTHER, as a
development machine runs `ppf-driver demo`.

--probe PRIO: over the same window, one empty loop per CPU (bench_host_stalls.py: the
service's own FixedRateLoop with nothing to do, pinned, under SCHED_FIFO PRIO, 99 above the
service's 50) at the same rate; the table gets its missed deadlines ("host miss", the worst
CPU's) and its longest period error ("host max"), the JSON every probe's figures and stalls,
and, when the window faulted, what the probes were going through at the first fault ("the
host probes were stalled then"). What an empty loop misses, the host took.

--pin-sim CPU: the simulator process on that CPU alone and the service process on the others
(the command publisher anywhere): the simulated drives do not wait for the service's threads
or the service for theirs, as real drives, which have CPUs of their own.

--subscribe: the publisher process also subscribes to ppf/state and ppf/odom (as the
dashboard does), so the telemetry of every cycle is built and sent; without it nobody reads
them and the service builds neither.

--baseline REF: before/after in one run. The tree of git revision REF (`git archive`, into a
temporary directory) and this working tree are measured in turns (REF, this, REF, this, ...
--repeat times per rate), each run in a fresh process whose PYTHONPATH puts that tree first;
the table gets a "tree" column and the ratios this/REF of the medians per rate.

Figures depend on the machine and its load (2 cores shared with other jobs here): the load
average is printed with each run, and the steal time over its window ("steal", /proc/stat:
the share of CPU time the hypervisor gave to other guests while this one's virtual CPUs
wanted to run). Steal takes a virtual CPU away for several milliseconds at a time, longer
than a 200 Hz period and than the drives' 4 ms answer timeout, and the guest that runs next
on the core evicts the service's caches: with steal above a few percent, late wake-ups, missed
deadlines, higher CPU per cycle and (the simulator being on the same virtual CPUs) missed
drive answers are the host's, not the service's. The drive supervision is the packaged
configuration's, unchanged, so a fault here is a real one for the driver (a starved
simulator process missing two answers); --loose loosens it so that the whole window runs in
operation.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import shutil
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_host_stalls

RESULTS = Path(__file__).resolve().parent / "results" / "rates.json"
CMD_RATE = 20.0
WARMUP = 3.0


def publisher_main(port: int, seconds: float, subscribe: bool = False) -> None:
    """Child process: a 20 Hz twist stream (a slow circle) on ppf/cmd_vel for `seconds`;
    subscribe: also read ppf/state and ppf/odom (counting the samples, decoding none)."""
    from ppf_driver.service.client import PpfClient
    from ppf_driver.service.zenoh_config import loopback_config

    client = PpfClient(loopback_config(connect=[port]), source="bench-rates")
    if subscribe:  # as a dashboard: the messages are decoded here, in this process
        client.subscribe_state(lambda _m: None)
        client.subscribe_odom(lambda _m: None)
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


def _process_cpu(pid: int | None) -> float:
    """CPU seconds (user + system) of another process, from /proc."""
    if pid is None:
        return math.nan
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _set_fifo(priority: int) -> None:
    """This process (and what it starts from now on) under SCHED_FIFO at `priority`."""
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


#: the CPUs this script may use, read before --pin-sim narrows them
EVERY_CPU = sorted(os.sched_getaffinity(0))


def _as_other() -> None:
    """preexec_fn of the command publisher (a remote client): neither SCHED_FIFO nor the
    service's CPUs inherited."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    os.sched_setaffinity(0, EVERY_CPU)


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


def run_once(
    rate: float,
    seconds: float,
    loose: bool = False,
    subscribe: bool = False,
    fifo: int | None = None,
    probe: int | None = None,
    pin_sim: int | None = None,
) -> dict[str, Any]:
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
    if fifo is not None:
        _set_fifo(fifo)  # before any thread or child: the simulator and every thread inherit it
    every_cpu = list(EVERY_CPU)
    if pin_sim is not None:  # the simulator inherits {pin_sim}; then this process the rest
        os.sched_setaffinity(0, {pin_sim})
    try:
        sim = SimProcess(doc).start()
    finally:
        if pin_sim is not None:
            os.sched_setaffinity(0, set(every_cpu) - {pin_sim} or set(every_cpu))
    port = _free_port()
    service = DriverService(config, bus=sim.bus, zenoh_config=loopback_config(listen_port=port))
    pub = None
    probes: list[subprocess.Popen[str]] = []
    host: list[dict[str, Any]] = []
    try:
        service.start()
        pub = subprocess.Popen(
            [sys.executable, __file__, "--publisher", str(port), str(seconds + WARMUP + 2)]
            + (["--subscribe"] if subscribe else []),
            preexec_fn=_as_other if fifo is not None or pin_sim is not None else None,
        )
        if probe is not None:  # started (and their imports done) during the warm-up
            probes = bench_host_stalls.start_probes(rate, seconds, EVERY_CPU, probe)
        time.sleep(WARMUP)
        if probe is not None:
            bench_host_stalls.go(probes)
        period = config.service.period_s
        service.loop.timing = LoopTiming(period, window=int(rate * (seconds + 5)) + 100)
        tid = service.loop._thread.native_id
        load = os.getloadavg()
        steal0 = _cpu_ticks()
        sim0 = _process_cpu(sim.pid)
        cpu0, loop0, wall0 = time.process_time(), _thread_cpu(tid), time.monotonic()
        time.sleep(seconds)
        cpu, loop_cpu = time.process_time() - cpu0, _thread_cpu(tid) - loop0
        sim_cpu = _process_cpu(sim.pid) - sim0
        wall = time.monotonic() - wall0
        steal = bench_host_stalls.steal_pct(steal0, _cpu_ticks())
        timing = service.loop.summary()
        log = service.driver.fault_log()
        faults = [str(f) for f in log]
        first_fault = min((f.time for f in log), default=math.nan) - wall0
        if probe is not None:
            host = bench_host_stalls.collect(probes, 30.0)
            probes = []
    finally:
        for child in probes:  # left by a failure: never left running
            child.kill()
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
        "steal_pct": round(steal, 1),
        "cycles": timing.cycles,
        "cpu_ms_per_cycle": 1e3 * cpu / cycles,
        "loop_thread_cpu_ms_per_cycle": 1e3 * loop_cpu / cycles,
        "sim_cpu_ms_per_cycle": 1e3 * sim_cpu / cycles,
        "scheduling": f"SCHED_FIFO {fifo}" if fifo is not None else "SCHED_OTHER",
        "simulator_cpus": [pin_sim] if pin_sim is not None else every_cpu,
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
        "readers": "ppf/state + ppf/odom" if subscribe else "none",
        "code": str(Path(sys.modules[DriverService.__module__].__file__ or "?").parent.parent),
    } | (_host_figures(host, wall0 + first_fault) if host else {})


def _host_figures(host: list[dict[str, Any]], fault_at: float) -> dict[str, Any]:
    """The probes' results, their summary, and the stalls of their CPUs at the first fault."""
    at_fault = bench_host_stalls.stalls_at(host, fault_at) if math.isfinite(fault_at) else {}
    return {"host": host, **bench_host_stalls.summary(host), "host_stalls_at_fault": at_fault}


def _cpu_ticks() -> list[int]:
    """The machine's CPU time by state, in ticks (/proc/stat's first line: user, nice,
    system, idle, iowait, irq, softirq, steal, ...)."""
    with open("/proc/stat") as f:
        return [int(x) for x in f.readline().split()[1:]]


def table(runs: list[dict[str, Any]]) -> str:
    trees = any("tree" in r for r in runs)
    probed = any("host" in r for r in runs)
    head = (
        (f"{'tree':>10} " if trees else "")
        + f"{'rate':>6} {'cycles':>7} {'CPU/cycle':>10} {'loop thr':>9} {'core %':>7} "
        f"{'sim/cyc':>9} {'jit p50':>8} {'jit p99':>8} {'jit max':>8} {'overrun':>8} {'missed':>7} "
        f"{'faults':>7} {'load':>5} {'steal':>6}"
        + (f" {'host miss':>9} {'host max':>9}" if probed else "")
    )
    lines = [head, "-" * len(head)]
    for r in runs:
        lines.append(
            (f"{r.get('tree', ''):>10} " if trees else "")
            + f"{r['rate_hz']:>4g}Hz {r['cycles']:>7} {r['cpu_ms_per_cycle']:>7.3f} ms "
            f"{r['loop_thread_cpu_ms_per_cycle']:>6.3f} ms {r['cpu_share_pct']:>6.1f}% "
            f"{r.get('sim_cpu_ms_per_cycle', math.nan):>6.3f} ms "
            f"{r['jitter_p50_ms']:>5.3f} ms {r['jitter_p99_ms']:>5.3f} ms "
            f"{r['jitter_max_ms']:>5.2f} ms {r['overruns']:>8} {r['missed_deadlines']:>7} "
            f"{r['fault_count']:>7} {r['load'][0]:>5.2f} {r.get('steal_pct', math.nan):>5.1f}%"
            + (
                f" {r.get('probe_missed_max', '-'):>9} "
                f"{r.get('probe_jitter_max_ms', math.nan):>6.2f} ms"
                if probed
                else ""
            )
        )
    return "\n".join(lines)


def export_tree(ref: str) -> Path:
    """The tree of git revision `ref` of this repository, in a new temporary directory."""
    import tempfile

    root = Path(__file__).resolve().parent.parent
    out = Path(tempfile.mkdtemp(prefix="bench-rates-base-"))
    archive = subprocess.run(
        ["git", "-C", str(root), "archive", ref], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    return out


def run_in(
    tree: Path,
    rate: float,
    seconds: float,
    *,
    loose: bool = False,
    subscribe: bool = False,
    fifo: int | None = None,
    probe: int | None = None,
    pin_sim: int | None = None,
) -> dict:
    """run_once in a fresh process with `tree` first on its PYTHONPATH (the same options)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    argv = [sys.executable, __file__, "--worker", str(rate), str(seconds)]
    argv += (["--loose"] if loose else []) + (["--subscribe"] if subscribe else [])
    argv += ["--fifo", str(fifo)] if fifo is not None else []
    argv += ["--probe", str(probe)] if probe is not None else []
    argv += ["--pin-sim", str(pin_sim)] if pin_sim is not None else []
    for attempt in (1, 2):  # once more after a failed start (a starved simulator, say)
        done = subprocess.run(argv, env=env, capture_output=True, text=True, cwd=tree)
        if done.returncode == 0:
            result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
            return result
        print(f"run {attempt} failed:\n{done.stderr[-2000:]}", file=sys.stderr, flush=True)
    raise RuntimeError(f"{tree} at {rate:g} Hz failed twice")


def ratios(runs: list[dict[str, Any]], base: str, new: str) -> str:
    lines = [f"ratios {new}/{base} of the medians (below 1: {new} spends less):"]
    for rate in sorted({r["rate_hz"] for r in runs}):
        med = {}
        for tree in (base, new):
            rs = [r for r in runs if r["rate_hz"] == rate and r["tree"] == tree]
            med[tree] = {
                k: float(np.median([r[k] for r in rs]))
                for k in ("cpu_ms_per_cycle", "loop_thread_cpu_ms_per_cycle", "jitter_p99_ms")
            }
        new_loop, base_loop = (
            med[new]["loop_thread_cpu_ms_per_cycle"],
            med[base]["loop_thread_cpu_ms_per_cycle"],
        )
        lines.append(
            f"  {rate:>4g} Hz: process CPU/cycle {med[new]['cpu_ms_per_cycle']:.3f} / "
            f"{med[base]['cpu_ms_per_cycle']:.3f} ms = "
            f"{med[new]['cpu_ms_per_cycle'] / med[base]['cpu_ms_per_cycle']:.2f}; loop thread "
            f"{new_loop:.3f} / {base_loop:.3f} ms = {new_loop / base_loop:.2f}"
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="measured s per rate")
    parser.add_argument("--rates", type=float, nargs="+", default=[50.0, 200.0, 500.0])
    parser.add_argument(
        "--loose", action="store_true", help="loose drive supervision (no fault from a stall)"
    )
    parser.add_argument(
        "--subscribe", action="store_true", help="read ppf/state and ppf/odom (as a dashboard)"
    )
    parser.add_argument(
        "--fifo",
        type=int,
        metavar="PRIO",
        help="service and simulator under SCHED_FIFO PRIO (as the systemd unit: 50)",
    )
    parser.add_argument(
        "--probe",
        type=int,
        metavar="PRIO",
        help="beside the service, an empty loop per CPU under SCHED_FIFO PRIO "
        "(bench_host_stalls.py): what the host let any loop do in the same window",
    )
    parser.add_argument(
        "--pin-sim",
        type=int,
        metavar="CPU",
        help="the simulator process on CPU alone, the service on the others (drives that do "
        "not share the service's CPUs, as real ones)",
    )
    parser.add_argument("--baseline", metavar="REF", help="also measure git revision REF")
    parser.add_argument("--repeat", type=int, default=2, help="runs per tree and rate")
    parser.add_argument("--json", type=Path, default=RESULTS)
    parser.add_argument("--publisher", nargs=2, metavar=("PORT", "S"), help=argparse.SUPPRESS)
    parser.add_argument("--worker", nargs=2, metavar=("RATE", "S"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.publisher:
        publisher_main(int(args.publisher[0]), float(args.publisher[1]), args.subscribe)
        return 0
    logging.basicConfig(level=logging.ERROR)
    # the options of every run, in this process (run_once) or in a worker (run_in)
    options: dict[str, Any] = {
        "loose": args.loose,
        "subscribe": args.subscribe,
        "fifo": args.fifo,
        "probe": args.probe,
        "pin_sim": args.pin_sim,
    }
    if args.worker:
        r = run_once(float(args.worker[0]), float(args.worker[1]), **options)
        print(json.dumps(r))
        return 0
    runs = []
    if args.baseline:
        trees = {args.baseline: export_tree(args.baseline), "this": Path(__file__).parent.parent}
        for rate in args.rates:
            for i in range(args.repeat):
                for name, tree in trees.items():
                    print(
                        f"running {name} at {rate:g} Hz, {args.seconds:g} s ({i + 1}) ...",
                        file=sys.stderr,
                        flush=True,
                    )
                    r = run_in(tree.resolve(), rate, args.seconds, **options)
                    runs.append(r | {"tree": name})
    else:
        for rate in args.rates:
            print(f"running {rate:g} Hz, {args.seconds:g} s ...", file=sys.stderr, flush=True)
            runs.append(run_once(rate, args.seconds, **options))
    print(table(runs))
    if args.baseline:
        print(ratios(runs, args.baseline, "this"))
        shutil.rmtree(trees[args.baseline], ignore_errors=True)
    for r in runs:
        if r["faults"]:
            print(
                f"{r['rate_hz']:g} Hz: FAULT {r['first_fault_s']:.1f} s into the window "
                f"(the rest ran faulted, holding zero speed): {r['faults'][:2]}"
            )
            if "host" in r:
                at = r["host_stalls_at_fault"]
                print(
                    "  the host probes were stalled then: "
                    + (", ".join(f"CPU {c} for {ms:.1f} ms" for c, ms in at.items()) or "none")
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
