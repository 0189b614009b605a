"""Control-loop jitter with 0 and with N dashboard clients connected, in one run.

The loop: the kinematic stand-in of the service (`testkit.synthetic.KinematicService`): a
50 Hz `FixedRateLoop` (absolute deadlines) running the real command filter and PPF controller
and publishing ppf/state + ppf/odom every cycle through the real `ZenohIO`. The dashboard runs
IN THE SAME PROCESS (as in `ppf-driver demo`, the worst case: it shares the GIL with the loop).
An outside client sends cmd_vel at 10 Hz so the scene moves. Clients (in a child process):

    --clients ws        viser websocket clients that decode every window as a browser does
    --clients chromium  headless Chromium pages (Playwright, /usr/bin/chromium, software GL)

Phases alternate 0, N, 0, N, ... clients (--rounds); jitter = |period - 20 ms| of every cycle,
pooled per setting. Prints p50 / p99 / max side by side and the ratio N / 0.

    .venv/bin/python benchmarks/bench_dashboard.py --clients ws --phase 20 --rounds 2
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dashboard.app import DashboardApp
from dashboard.config import DashboardConfig
from dashboard.process import DashboardProcess
from ppf_driver.service.client import PpfClient
from ppf_driver.service.zenoh_config import loopback_config, loopback_settings
from testkit.net import free_port
from testkit.synthetic import KinematicService

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-gl=swiftshader",
    "--enable-unsafe-swiftshader",
]


def ws_clients(url: str, n: int, ready: mp.Event, stop: mp.Event) -> None:  # type: ignore[valid-type]
    from testkit.wsclient import ViserWsClient

    clients = [ViserWsClient(url, decode=True) for _ in range(n)]
    ready.set()  # type: ignore[attr-defined]
    stop.wait()  # type: ignore[attr-defined]
    for c in clients:
        c.close()


def chromium_clients(url: str, n: int, ready: mp.Event, stop: mp.Event) -> None:  # type: ignore[valid-type]
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            tempfile.mkdtemp(prefix="bench-chromium-"),
            executable_path="/usr/bin/chromium",
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": 1280, "height": 800},
        )
        pages = [ctx.new_page() for _ in range(n)]
        for page in pages:
            page.goto(url)
            page.get_by_text("ICM (instantaneous").first.wait_for(timeout=120_000)
        ready.set()  # type: ignore[attr-defined]
        stop.wait()  # type: ignore[attr-defined]
        ctx.close()


def jitter_of(service: KinematicService) -> np.ndarray:
    t = service.loop.timing
    n = min(t._n, len(t._periods))
    return np.abs(np.frombuffer(t._periods, count=n) - t.period_s)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--clients", choices=["ws", "chromium"], default="ws")
    ap.add_argument("-n", type=int, default=3, help="clients in the loaded phases")
    ap.add_argument("--phase", type=float, default=20.0, help="seconds per phase")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--update-hz", type=float, default=15.0)
    ap.add_argument(
        "--nice",
        type=int,
        default=-10,
        help="niceness of the loop thread (the systemd unit's Nice=-10; 0: unchanged)",
    )
    ap.add_argument(
        "--rt",
        type=int,
        default=0,
        help="SCHED_FIFO priority of the loop thread (0: off; the unit's optional fifo/50)",
    )
    ap.add_argument(
        "--dashboard-process",
        action="store_true",
        help="run the dashboard in its own process (as `ppf-driver dashboard` beside `run`)",
    )
    args = ap.parse_args()

    from ppf_driver.service.timing import LoopTiming

    zport = free_port()
    service = KinematicService(loopback_config(listen_port=zport)).start()
    loop_thread = next(t for t in threading.enumerate() if t.name == "ppf-kinematic-service")
    assert loop_thread.native_id is not None
    if args.nice:
        os.setpriority(os.PRIO_PROCESS, loop_thread.native_id, args.nice)  # this thread only
    if args.rt:
        os.sched_setscheduler(loop_thread.native_id, os.SCHED_FIFO, os.sched_param(args.rt))
    load_before = os.getloadavg()[0]
    ctx = mp.get_context("spawn")
    dash_proc: DashboardProcess | None = None
    app: DashboardApp | None = None
    if args.dashboard_process:
        dash_proc = DashboardProcess(
            DashboardConfig(port=free_port(), update_hz=args.update_hz),
            loopback_settings(connect=[zport]),
        ).start()
        url = dash_proc.url
    else:
        app = DashboardApp(
            DashboardConfig(port=free_port(), update_hz=args.update_hz),
            loopback_config(connect=[zport]),
        ).start()
        url = app.url
    driver = PpfClient(loopback_config(connect=[zport]), source="bench")
    done = threading.Event()

    def drive() -> None:
        k = 0
        while not done.is_set():
            wz = 0.4 if (k // 40) % 2 == 0 else -0.4  # change direction every 4 s
            driver.send_twist(0.25, 0.1, wz)
            k += 1
            time.sleep(0.1)

    threading.Thread(target=drive, daemon=True).start()
    time.sleep(3.0)
    target = ws_clients if args.clients == "ws" else chromium_clients
    pooled: dict[int, list[np.ndarray]] = {0: [], args.n: []}
    bytes_per_phase: list[str] = []
    try:
        for _ in range(args.rounds):
            for n in (0, args.n):
                proc = None
                stop = ctx.Event()
                if n:
                    ready = ctx.Event()
                    proc = ctx.Process(target=target, args=(url, n, ready, stop), daemon=True)
                    proc.start()
                    if not ready.wait(300):
                        raise RuntimeError("clients did not connect")
                    time.sleep(2.0)  # past the initial scene replay
                service.loop.timing = LoopTiming(service.period)
                frames0 = app.frames_drawn if app else 0
                time.sleep(args.phase)
                pooled[n].append(jitter_of(service))
                bytes_per_phase.append(
                    f"{n} clients: {(app.frames_drawn if app else 0) - frames0} frames drawn"
                )
                if proc is not None:
                    stop.set()
                    proc.join(60)
                    time.sleep(2.0)
        if app is not None:
            app.check()
    finally:
        done.set()
        driver.close()
        if app is not None:
            app.stop()
        if dash_proc is not None:
            dash_proc.stop()
        service.stop()

    rows = {}
    for n, parts in pooled.items():
        j = np.concatenate(parts) * 1e3
        rows[n] = (j.size, np.percentile(j, 50), np.percentile(j, 99), j.max())
    print(
        f"\nbench_dashboard: 50 Hz loop; dashboard ({args.update_hz:g} Hz) in "
        f"{'its own process' if args.dashboard_process else 'the loop process'}, "
        f"{args.clients} clients, {args.rounds} x {args.phase:g} s per setting, "
        f"loop thread nice {args.nice}"
        + (f", SCHED_FIFO {args.rt}" if args.rt else "")
        + f"; load average {load_before:.1f} -> {os.getloadavg()[0]:.1f}"
    )
    print(f"{'clients':>8} {'cycles':>7} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8}")
    for n, (cnt, p50, p99, mx) in rows.items():
        print(f"{n:>8} {cnt:>7} {p50:>8.3f} {p99:>8.3f} {mx:>8.3f}")
    a, b = rows[0], rows[args.n]
    print(
        f"{'ratio':>8} {'':>7} {b[1] / a[1]:>8.2f} {b[2] / a[2]:>8.2f} {b[3] / a[3]:>8.2f}"
        f"   ({args.n} clients / 0 clients)"
    )
    if app is not None:
        print("; ".join(bytes_per_phase))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
