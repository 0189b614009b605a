"""Profile of one control cycle of the running DriverService: where its CPU goes, by stage.

It starts the simulated undercarriage in its own process (sim_backend.process, joined by a
socket-pair CAN bus; --virtual: in this process on a python-can virtual bus) and the
DriverService (packaged Care-O-bot 3 config, telemetry every cycle, loopback Zenoh), feeds a
20 Hz command stream (a slow circle, so the ICM and the wheels really move) from a Zenoh
client in this process, and times every stage of the loop thread's cycle with
time.thread_time_ns: CPU of the loop thread only (neither the simulator's, the CAN receive
thread's nor Zenoh's threads count, nor time the thread spends preempted on the shared cores).

The stages are the service's own objects and functions, wrapped on the instance (or in the
module namespace that calls them), so the cycle code runs unchanged. Each stage's time is
exclusive: a stage nested in another (the PPF step inside the controller) is subtracted from
its parent. "cycle glue" is what the cycle spends outside every wrapped stage. The timer
itself costs about 2 x 0.3 us per wrapped call; the "timer overhead" line estimates it.

On the socket pair (the default) the loop reads the bus itself in "measurements" (the TPDO /
heartbeat decode, hw/frame_io.py's drain); with --virtual the CAN receive thread (ppf-can-rx)
does, a separate thread of the service process, not in the table; the whole process's CPU
per cycle is printed below it.

    .venv/bin/python benchmarks/bench_cycle.py [--rate 200] [--seconds 10] [--cprofile 25]
        [--virtual] [--subscribe]

--subscribe: a reader of ppf/state and ppf/odom (in this process, as a dashboard would be in
its own), so that the cycle builds its telemetry; without one it builds none.

--cprofile N: also run cProfile inside the loop thread and print its top N functions
(by own time), to find the hot spots behind a stage.
"""

from __future__ import annotations

import argparse
import cProfile
import functools
import io
import logging
import math
import os
import pstats
import socket
import sys
import threading
import time
import tomllib
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

#: As in bench_service.py: a starved process must not fault the chain mid-run.
BENCH_SUPERVISION = {
    "pdo_max_missed": 1000,
    "steer_heartbeat_timeout_ms": 10000,
    "drive_heartbeat_timeout_ms": 10000,
    "host_heartbeat_timeout_ms": 10000,
}
WARMUP = 2.0


class StageTimer:
    """Exclusive CPU time (thread_time_ns) per named stage, per cycle, in the loop thread."""

    def __init__(self) -> None:
        self.clock = time.thread_time_ns
        self.stack: list[list[int]] = []  # [start, child time]
        self.current: dict[str, int] = {}
        self.cycles: list[dict[str, int]] = []
        self.calls = 0
        self.active = False

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if not self.active or threading.current_thread().name != "ppf-control-loop":
                return fn(*args, **kwargs)
            clock = self.clock
            frame = [clock(), 0]
            self.stack.append(frame)
            try:
                return fn(*args, **kwargs)
            finally:
                end = clock()
                self.stack.pop()
                total = end - frame[0]
                own = total - frame[1]
                self.current[name] = self.current.get(name, 0) + own
                if self.stack:
                    self.stack[-1][1] += total
                self.calls += 1

        return timed

    def end_cycle(self) -> None:
        if self.current:
            self.cycles.append(self.current)
        self.current = {}


def patch_attr(timer: StageTimer, obj: Any, attr: str, name: str) -> None:
    setattr(obj, attr, timer.wrap(name, getattr(obj, attr)))


def instrument(service: Any, timer: StageTimer) -> None:
    """Wrap every stage of `service`'s cycle (instances and the modules' call sites)."""
    import ppf_driver.core.base_controller as bc
    import ppf_driver.service.app as app

    # the whole cycle (the loop holds the bound method it was built with)
    loop_cycle = service.loop._cycle

    def whole(now: float, dt: float) -> None:
        timer.wrap("cycle glue", loop_cycle)(now, dt)
        timer.end_cycle()

    service.loop._cycle = whole
    z = service.zenoh
    patch_attr(timer, z, "check", "zenoh inputs")
    patch_attr(timer, z, "feed", "zenoh inputs")
    patch_attr(timer, service.filter, "step", "command filter")
    d = service.driver
    patch_attr(timer, d, "measurements", "measurements (bus read, feedback decode)")
    patch_attr(timer, d, "cycle", "driver: set point scaling")
    patch_attr(timer, d, "_supervise", "driver: supervision")
    p = d._protocol
    patch_attr(timer, p, "write_setpoints", "CAN: RPDO encode + send")
    patch_attr(timer, p, "sync", "CAN: SYNC + heartbeat send")
    # SocketPairBus / SocketCAN: the cycle's frames from one buffer (hw.frame_io.CycleSender),
    # its set points written by the kernel (numba loaded) or in plain Python; patched on the
    # class and module, since the sender is built by start()
    from hw import frame_io

    patch_attr(timer, frame_io.CycleSender, "send", "CAN: cycle's frames to the socket")
    patch_attr(timer, frame_io.CycleSender, "_encode_arrays", "CAN: set points into the frames")
    if "numba" in sys.modules:
        import hw.setpoint_kernel as kernel

        patch_attr(timer, kernel, "encode_setpoints", "CAN: set points into the frames")
    c = service.controller
    patch_attr(timer, c, "step", "controller: glue + checks")
    patch_attr(timer, c.controller, "step", "controller: PPF step")
    patch_attr(timer, c.rho_law, "step", "controller: rho law")
    if getattr(c, "_cycle", None) is not None:  # the compiled cycle: one kernel call
        import ppf_driver.core.compiled as compiled

        patch_attr(timer, compiled, "service_cycle_k", "controller: compiled cycle kernel")
        patch_attr(timer, compiled, "cycle_tail_k", "controller: compiled cycle kernel")
    for fn, stage in [
        ("wheel_states_from_twist", "kinematics"),
        ("steer_rates_from_icm_rates", "kinematics"),
        ("twist_from_icm", "kinematics"),
        ("icm_from_twist", "kinematics"),
        ("nearer_antipode", "kinematics"),
        ("drive_rates_from_rolling", "kinematics"),
        ("desaturation_scale", "kinematics"),
        ("steer_servo_step", "servo"),
        ("steer_rate_jacobian", "kinematics"),
        ("rolling_for_headings", "kinematics"),
        ("lateral_slip", "kinematics"),
        ("icm_velocity_bounds", "limits"),
        ("curvature_speed_cap", "limits"),
        ("project_velocity", "limits"),
        ("rho_rate_limit", "limits"),
        ("icm_fit", "controller: ICM agreement"),
        ("icm_disagreement", "controller: ICM agreement"),
    ]:
        if hasattr(bc, fn):
            patch_attr(timer, bc, fn, f"{stage}: {fn}")
    for fn in ("rolling_from_drive_rates", "twist_from_wheel_states"):
        if hasattr(app, fn) and fn in app.DriverService._cycle.__code__.co_names:
            patch_attr(timer, app, fn, f"odometry: {fn}")
    sc = getattr(service, "service_cycle", None)
    if sc is not None:  # controller, measured motion, odometry, agreement: one call
        patch_attr(timer, sc, "step", "service cycle: glue")
        if getattr(sc, "_kernel", None) is not None:  # the compiled backend: one kernel
            patch_attr(timer, sc, "_kernel", "service cycle: compiled kernel")
    if hasattr(service, "measured"):  # one fit: rolling, twist and slip (service.measured)
        patch_attr(timer, service.measured, "step", "odometry + slip: measured motion")
    if hasattr(app, "decide_target"):
        patch_attr(timer, app, "decide_target", "cycle: target decision")
    patch_attr(timer, service.odometry, "step", "odometry: integration")
    if hasattr(service, "agreement"):  # the wheel-agreement monitor (issue 13)
        patch_attr(timer, service.agreement, "update", "supervision: wheel agreement")
    for fn in ("state_message", "odom_message"):
        if hasattr(app, fn):
            patch_attr(timer, app, fn, "telemetry: shaping")
    if hasattr(service, "_state_message"):  # the typed message (shaped off the loop thread)
        patch_attr(timer, service, "_state_message", "telemetry: shaping")
    patch_attr(timer, z, "publish_state", "telemetry: publish (hand-off)")
    patch_attr(timer, z, "publish_odom", "telemetry: publish (hand-off)")
    patch_attr(timer, d, "motor_status", "telemetry: drive status")
    patch_attr(timer, service, "_timing", "telemetry: loop timing")
    patch_attr(timer, service, "_drive_faults", "telemetry: drive status")
    patch_attr(timer, service.filter, "counters", "telemetry: shaping")
    patch_attr(timer, service, "_refresh_status", "status snapshot")
    patch_attr(timer, service.notifier, "watchdog", "status snapshot")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def timer_overhead(n: int = 20000) -> float:
    """CPU ns one wrapped call costs beyond the call itself (measured on a no-op)."""
    t = StageTimer()
    t.active = True
    threading.current_thread().name, old = "ppf-control-loop", threading.current_thread().name
    try:
        noop = t.wrap("x", lambda: None)
        plain: Callable[[], None] = lambda: None  # noqa: E731
        t0 = time.thread_time_ns()
        for _ in range(n):
            plain()
        t1 = time.thread_time_ns()
        for _ in range(n):
            noop()
        t2 = time.thread_time_ns()
    finally:
        threading.current_thread().name = old
    return ((t2 - t1) - (t1 - t0)) / n


def run(
    rate: float, seconds: float, top: int, virtual: bool, subscribe: bool = False
) -> dict[str, Any]:
    from ppf_driver.service.app import DriverService
    from ppf_driver.service.client import PpfClient
    from ppf_driver.service.config import DEFAULT_CONFIG, config_from_document
    from ppf_driver.service.zenoh_config import loopback_config
    from sim_backend.process import SimProcess
    from sim_backend.sim import SimUndercarriage

    channel = f"bench-cycle-{uuid.uuid4().hex[:8]}"
    doc = tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))
    doc["bus"]["channel"] = f"virtual:{channel}"
    doc["drives"].update(BENCH_SUPERVISION)
    doc["service"]["rate_hz"] = float(rate)
    config = config_from_document(doc, "bench", DEFAULT_CONFIG.parent)
    sim: Any
    if virtual:
        sim = SimUndercarriage(
            config.hw, can.Bus(interface="virtual", channel=channel), own_bus=True
        ).start()
        bus = None
    else:
        sim = SimProcess(doc).start()
        bus = sim.bus
    port = _free_port()
    service = DriverService(config, bus=bus, zenoh_config=loopback_config(listen_port=port))
    timer = StageTimer()
    instrument(service, timer)
    profiler = cProfile.Profile() if top else None
    if profiler is not None:
        inner = service.loop._cycle

        def profiled(now: float, dt: float) -> None:
            if timer.active:
                profiler.enable()
                try:
                    inner(now, dt)
                finally:
                    profiler.disable()
            else:
                inner(now, dt)

        service.loop._cycle = profiled
    service.start()
    client = PpfClient(loopback_config(connect=[port]), source="bench-cycle")
    if subscribe:  # a reader, as the dashboard: the service builds and sends the telemetry
        client.subscribe_state(lambda _m: None)
        client.subscribe_odom(lambda _m: None)
    stop = threading.Event()

    def commands() -> None:
        t0 = time.monotonic()
        while not stop.wait(0.05):
            t = time.monotonic() - t0
            client.send_twist(0.3 * math.cos(0.5 * t), 0.3 * math.sin(0.5 * t), 0.2)

    sender = threading.Thread(target=commands, name="bench-commands", daemon=True)
    sender.start()
    try:
        time.sleep(WARMUP)
        timer.cycles.clear()
        timer.active = True
        cpu0, wall0 = time.process_time(), time.monotonic()
        cycles0 = service.loop.timing.cycles
        time.sleep(seconds)
        timer.active = False
        wall = time.monotonic() - wall0
        cpu = time.process_time() - cpu0
        cycles = service.loop.timing.cycles - cycles0
        faults = [str(f) for f in service.driver.fault_log()]
    finally:
        stop.set()
        sender.join(2)
        client.close()
        service.request_stop()
        service.stop()
        sim.stop()
    stages: dict[str, np.ndarray] = {}
    names = sorted({k for c in timer.cycles for k in c})
    for name in names:
        stages[name] = np.array([c.get(name, 0) for c in timer.cycles], dtype=np.float64) / 1e3
    total = np.sum([v for v in stages.values()], axis=0) if stages else np.zeros(1)
    hot = ""
    if profiler is not None:
        buf = io.StringIO()
        pstats.Stats(profiler, stream=buf).sort_stats("tottime").print_stats(top)
        hot = buf.getvalue()
    return {
        "rate_hz": rate,
        "sim": "in process, virtual bus" if virtual else "own process, socket-pair bus",
        "readers": "ppf/state + ppf/odom (in this process)" if subscribe else "none",
        "cycles": len(timer.cycles),
        "stages_us": {
            k: {
                "mean": float(v.mean()),
                "p50": float(np.percentile(v, 50)),
                "p99": float(np.percentile(v, 99)),
            }
            for k, v in stages.items()
        },
        "cycle_us": {
            "mean": float(total.mean()),
            "p50": float(np.percentile(total, 50)),
            "p99": float(np.percentile(total, 99)),
        },
        "wrapped_calls_per_cycle": timer.calls / max(len(timer.cycles), 1),
        "timer_overhead_ns": timer_overhead(),
        "process_cpu_ms_per_cycle": 1e3 * cpu / max(cycles, 1),
        "wall_s": wall,
        "load": os.getloadavg(),
        "faults": faults[:5],
        "cprofile": hot,
    }


def report(r: dict[str, Any]) -> str:
    lines = [
        f"one control cycle at {r['rate_hz']:g} Hz: {r['cycles']} cycles, "
        f"load {r['load'][0]:.2f}, loop-thread CPU (thread_time), exclusive per stage, "
        f"telemetry readers: {r['readers']}",
        "",
        f"{'stage':<34} {'mean us':>8} {'p50 us':>8} {'p99 us':>8} {'share':>6}",
    ]
    total = r["cycle_us"]["mean"]
    for name, s in sorted(r["stages_us"].items(), key=lambda kv: -kv[1]["mean"]):
        lines.append(
            f"{name:<34} {s['mean']:8.1f} {s['p50']:8.1f} {s['p99']:8.1f} "
            f"{100 * s['mean'] / total:5.1f}%"
        )
    c = r["cycle_us"]
    lines.append(
        f"{'whole cycle (loop thread)':<34} {c['mean']:8.1f} {c['p50']:8.1f} {c['p99']:8.1f}"
    )
    overhead = r["wrapped_calls_per_cycle"] * r["timer_overhead_ns"] / 1e3
    lines.append(
        f"{'  of which timer overhead (est.)':<34} {overhead:8.1f}"
        f"   ({r['wrapped_calls_per_cycle']:.0f} timed calls x {r['timer_overhead_ns']:.0f} ns)"
    )
    lines.append("")
    lines.append(
        f"process CPU per cycle (simulator {r['sim']}): {r['process_cpu_ms_per_cycle']:.3f} ms"
    )
    if r["faults"]:
        lines.append(f"faults: {r['faults']}")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate", type=float, default=200.0, help="loop rate (Hz)")
    parser.add_argument("--seconds", type=float, default=10.0, help="measured seconds")
    parser.add_argument(
        "--virtual",
        action="store_true",
        help="simulator in this process on a python-can virtual bus (default: its own process)",
    )
    parser.add_argument("--cprofile", type=int, default=0, metavar="N", help="top N functions")
    parser.add_argument(
        "--subscribe", action="store_true", help="read ppf/state and ppf/odom (as a dashboard)"
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    r = run(args.rate, args.seconds, args.cprofile, args.virtual, args.subscribe)
    print(report(r))
    if r["cprofile"]:
        print("\ncProfile of the loop thread (own time):\n" + r["cprofile"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
