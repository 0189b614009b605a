"""Reliability figures: the fault table (time to a safe stop, together?, recovery) and load.

Service + simulated undercarriage on a python-can virtual bus in this process, a loopback
Zenoh client, the rows of testkit/reliability/ (the tests assert what must hold; this
prints the times). Supervision as packaged (pdo_max_missed = 1, 300 ms drive heartbeat
timeout, 250 ms host heartbeat consumer in the drives) unless --rig-supervision.

Time to safe stop: from the injection to every one of the eight motor shafts below 0.05 rad/s
(and staying there), polled from the simulator's ground truth (so an upper bound). Spread:
last minus first motor stop. Detected: injection to the drive chain leaving OPERATIONAL.
Recovery: first ``ppf/reset`` (or restart) to every motor turning again under the command.

    .venv/bin/python benchmarks/bench_reliability.py [--rows all|faults|load|stop] [--json FILE]

``--rows stop``: the probes of issue 12 (testkit/reliability/stop_probes.py).

2 shared cores: os.getloadavg() is printed with every figure.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hw.types import DriveChainState
from testkit import wait
from testkit.reliability import drive, stops
from testkit.reliability import faults as fr
from testkit.reliability import load as lr
from testkit.service_rig import Rig, start_rig


def _ms(x: float) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x * 1e3:.0f}"


def _ready(rig: Rig) -> None:
    """A spurious fault under load (packaged tolerances) is reset before the next row."""
    if rig.service.driver.state is not DriveChainState.OPERATIONAL:
        faults = [str(f) for f in rig.service.driver.faults()][:3]
        print(f"  (spurious fault before the row, reset: {faults})", flush=True)
        drive.reset_and_drive(rig)


def _rig(drives: dict[str, Any]) -> Rig:
    return start_rig(drives=drives)


def fault_rows(drives: dict[str, Any]) -> list[stops.FaultRow]:
    rows: list[stops.FaultRow] = []

    def run(rig: Rig, fn: Callable[[], stops.FaultRow], name: str) -> None:
        try:
            _ready(rig)
            row = fn()
        except AssertionError as err:  # e.g. spurious faults under load with tight tolerances
            print(f"  {name}: FAILED: {err}", flush=True)
            rows.append(
                stops.FaultRow(name, math.nan, math.nan, math.nan, f"failed: {err}", "", math.nan)
            )
            return
        rows.append(row)
        print(
            f"  {row.fault}: detected {_ms(row.detected_s)} ms, all stopped "
            f"{_ms(row.safe_stop_s)} ms, spread {_ms(row.spread_s)} ms, recovery "
            f"{_ms(row.recovery_s)} ms, load {row.load}",
            flush=True,
        )

    rig = _rig(drives)
    try:
        for index in range(len(rig.config.hw.drives.motors)):
            run(rig, partial(fr.row_drive_dropout, rig, index), f"drive {index} drops out")
        run(rig, partial(fr.row_emcy, rig, 4, 0x2310), "EMCY")
        run(rig, partial(fr.row_late_answers, rig, 6), "late answers")
        run(rig, partial(fr.row_bus_off, rig), "bus-off")
        for stale in (False, True):
            try:
                _ready(rig)
            except AssertionError as err:
                print(f"  duplicates: FAILED to get ready: {err}", flush=True)
                continue
            out = fr.row_duplicates(rig, 3.0, stale=stale)
            what = "stale copies of" if stale else "duplicated"
            rows.append(
                stops.FaultRow(
                    fault=f"{what} TPDOs and heartbeats ({out['copies']} extra frames in 3 s)",
                    detected_s=math.nan,
                    safe_stop_s=math.nan,
                    spread_s=math.nan,
                    together=f"no stop needed: {len(out['new_faults'])} faults, base followed "
                    f"{out['turning_fraction'] * 100:.0f}% of polls",
                    recovery="none needed",
                    recovery_s=math.nan,
                    load=out["load"],
                )
            )
            print(f"  {rows[-1].fault}: {rows[-1].together}", flush=True)
    finally:
        rig.close()

    rig = _rig(drives)
    try:
        run(rig, partial(fr.row_frozen_service, rig), "frozen service")
    finally:
        rig.close()

    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "notify.sock")
        notify = fr.NotifyListener(path)
        notify.start()
        os.environ.update(NOTIFY_SOCKET=path, WATCHDOG_USEC="2000000")
        try:
            rig = _rig(drives)
            try:
                wait.wait_for(lambda: len(notify.pings()) >= 2, "watchdog pings")
                run(rig, partial(fr.row_stalled_loop, rig, notify), "stalled loop")
                extra = rows[-1].extra
                if "pings_before" in extra:
                    extra["pings"] = (extra["pings_before"], extra["pings_during"])
            finally:
                rig.close()
        finally:
            del os.environ["NOTIFY_SOCKET"], os.environ["WATCHDOG_USEC"]
            notify.stop()
    return rows


def load_rows(drives: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    rig = _rig(drives)
    try:
        _ready(rig)
        floods = []
        for _ in range(2):
            f = lr.row_flood(rig, 10_000.0, 3.0)
            seen = f.pop("requested_seen")
            f["last_requested"] = seen[-1] if seen else None
            floods.append(f)
            print(f"  flood: {f}", flush=True)
        out["flood"] = floods
        _ready(rig)
        out["subscribers"] = lr.row_subscribers(rig, 20, 3.0)
        print(f"  subscribers: {out['subscribers']}", flush=True)
        _ready(rig)
        out["peers"] = lr.row_peers(rig, 20, 5)
        print(f"  peers: {out['peers']}", flush=True)
        _ready(rig)
        drive.fresh_timing(rig)
        with drive.commanding(rig, (0.3, 0.1, 0.3)):
            time.sleep(4.0)
            s = rig.service.loop.summary()
        out["idle"] = {
            "jitter_p50_ms": s.jitter_p50 * 1e3,
            "jitter_p99_ms": s.jitter_p99 * 1e3,
            "jitter_max_ms": s.jitter_max * 1e3,
            "missed_deadlines": s.missed_deadlines,
            "cycles": s.cycles,
            "load": drive.loadavg(),
        }
        print(f"  driving, no extra load: {out['idle']}", flush=True)
        out["cpu"] = lr.row_cpu_load(rig, 4.0)
        print(f"  busy process on each core: {out['cpu']}", flush=True)
    finally:
        rig.close()
    return out


def print_tables(rows: list[stops.FaultRow], load: dict[str, Any]) -> None:
    if rows:
        print(
            "\n| fault | detected (ms) | all 8 motors stopped (ms) | spread (ms) "
            "| stopped together | recovery | recovery (ms) | load (1/5/15 min) |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for r in rows:
            print(
                f"| {r.fault} | {_ms(r.detected_s)} | {_ms(r.safe_stop_s)} | {_ms(r.spread_s)} | "
                f"{r.together} | {r.recovery} | {_ms(r.recovery_s)} | "
                f"{r.load[0]:.2f} / {r.load[1]:.2f} / {r.load[2]:.2f} |"
            )
    if load:
        print("\n| load | loop cycles | missed deadlines | jitter p99 / max (ms) | other | load |")
        print("|---|---|---|---|---|---|")
        for k, f in enumerate(load.get("flood", []), 1):
            print(
                f"| cmd_vel flood #{k}: {f['sent']} msgs at {f['achieved_rate']:.0f}/s from "
                f"another process | {f['cycles']} | {f['missed_deadlines']} | "
                f"{f['jitter_p99_ms']:.1f} / "
                f"{f['jitter_max_ms']:.1f} | received {f['received']}, replaced (dropped) "
                f"{f['twist_replaced']}; filter holds {f['last_requested']} = last sent "
                f"{list(f['last'])}; RSS {f['rss_before_mib']:.0f} -> peak {f['rss_peak_mib']:.0f}"
                f" -> {f['rss_after_mib']:.0f} MiB | {f['load'][0]:.2f} |"
            )
        if "subscribers" in load:
            s = load["subscribers"]
            print(
                f"| {s['sessions']} telemetry subscribers | {s['cycles']} | "
                f"{s['missed_deadlines']} | {s['jitter_p99_ms']:.1f} / {s['jitter_max_ms']:.1f} | "
                f"ppf/state per session "
                f"min {s['state_rate_min_hz']:.1f} Hz, median {s['state_rate_median_hz']:.1f} Hz "
                f"(published {s['published_hz']:.0f} Hz) | {s['load'][0]:.2f} |"
            )
        if "peers" in load:
            p = load["peers"]
            print(
                f"| {p['sessions']} sessions opened and closed in {p['seconds']:.1f} s | "
                f"{p['cycles']} | {p['missed_deadlines']} | {p['jitter_p99_ms']:.1f} / "
                f"{p['jitter_max_ms']:.1f} | liveliness lost {len(p['liveliness_lost'])} times, "
                f"command states {sorted(p['command_states'])}, faults {len(p['new_faults'])} "
                f"| {p['load'][0]:.2f} |"
            )
        for key, name in (("idle", "driving, no extra load"), ("cpu", "busy process on each core")):
            if key in load:
                c = load[key]
                extra = (
                    f"follows: {c['follows']}, twist error {c['twist_error']:.3f} m/s"
                    if key == "cpu"
                    else f"jitter p50 {c['jitter_p50_ms']:.1f} ms"
                )
                print(
                    f"| {name} | {c['cycles']} | {c['missed_deadlines']} | "
                    f"{c['jitter_p99_ms']:.1f} / {c['jitter_max_ms']:.1f} | {extra} | "
                    f"{c['load'][0]:.2f} |"
                )


def stop_rows(drives: dict[str, Any]) -> dict[str, Any]:
    from testkit.reliability.stop_probes import PROBES

    out: dict[str, Any] = {}
    rig = _rig(drives)
    try:
        for name, probe in PROBES.items():
            try:
                _ready(rig)
                out[name] = probe(rig) | {"load": drive.loadavg()}
            except AssertionError as err:
                out[name] = {"failed": str(err)}
            print(f"  {name}: {out[name]}", flush=True)
    finally:
        rig.close()
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rows", choices=["all", "faults", "load", "stop"], default="all")
    parser.add_argument("--rig-supervision", action="store_true", help="the test rig's tolerances")
    parser.add_argument("--json", type=Path, help="write the raw figures here")
    parser.add_argument(
        "--switch-interval", type=float, default=0.0005, help="sys.setswitchinterval (s)"
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    # The service's state directory (the latched e-stop): a fresh one, never the user's.
    os.environ["STATE_DIRECTORY"] = tempfile.mkdtemp(prefix="ppf-bench-state-")
    # The simulator shares this process's GIL with the loop: with the default 5 ms switch
    # interval a thread waits longer for the GIL than the packaged 4 ms TPDO answer timeout.
    sys.setswitchinterval(args.switch_interval)
    drives = {} if args.rig_supervision else drive.PACKAGED_DRIVES
    print(
        f"load average at start: {drive.loadavg()}, supervision: {drives or 'rig'}, "
        f"GIL switch interval {sys.getswitchinterval() * 1e3:g} ms",
        flush=True,
    )
    rows = fault_rows(drives) if args.rows in ("all", "faults") else []
    load = load_rows(drives) if args.rows in ("all", "load") else {}
    stop = stop_rows(drives) if args.rows in ("all", "stop") else {}
    print_tables(rows, load)
    if args.json:
        data = {
            "faults": [
                {k: v for k, v in r.__dict__.items() if k != "extra"}
                | {"pings": r.extra.get("pings")}
                for r in rows
            ],
            "load": load,
            "stop": stop,
        }
        args.json.write_text(json.dumps(data, indent=1, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
