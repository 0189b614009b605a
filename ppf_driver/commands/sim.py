"""`ppf-driver sim`: the simulated undercarriage alone on a CAN bus, until SIGINT/SIGTERM.

ppf-driver sim --bus socketcan:vcan0 [--config FILE] [--fault silent:3@5+2 ...]
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from types import FrameType

HELP = "the simulated undercarriage (eight emulated CiA 402 drives) alone on a CAN bus"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--bus", required=True, metavar="IFACE:CHANNEL", help="e.g. socketcan:vcan0, virtual:ppf"
    )
    parser.add_argument("--config", default=None, help="TOML configuration (default: Care-O-bot 3)")
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="schedule a fault: KIND[:NODE[=VALUE]][@AT][+DURATION], KIND one of silent, "
        "fault, drop, delay, bus-off; e.g. silent:3@5+2 (repeatable)",
    )
    parser.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    parser.add_argument(
        "--tick",
        type=float,
        default=0.005,
        help="simulator clock period while a drive needs ticks (event TPDOs, quick stop) (s)",
    )
    parser.add_argument("--physics-dt", type=float, default=0.002, help="physics step (s)")
    parser.add_argument("--status-every", type=float, default=0.0, help="print status every S s")


def run(args: argparse.Namespace) -> int:
    from hw.bus import open_bus
    from hw.config import DEFAULT_CONFIG_PATH, load_hw_config
    from ppf_driver.errors import PpfError
    from sim_backend.faults import parse_fault_spec
    from sim_backend.sim import SimUndercarriage

    try:
        specs = [parse_fault_spec(text) for text in args.fault]
        cfg = load_hw_config(args.config or DEFAULT_CONFIG_PATH).with_bus(args.bus)
        bus = open_bus(cfg.bus)
    except (PpfError, ValueError) as err:
        print(f"ppf-driver sim: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    sim = SimUndercarriage(
        cfg,
        bus,
        own_bus=True,
        tick_s=args.tick,
        physics_dt=args.physics_dt,
        ground_truth=args.status_every > 0,  # the base's pose only where it is printed
    )
    for spec in specs:
        sim.schedule(spec)
    sim.start()
    nodes = [mc.node_id for mc in cfg.drives.motors]
    print(f"ppf-driver sim: {len(nodes)} drives (nodes {nodes}) on {cfg.bus.spec}", flush=True)
    t_end = None if args.duration is None else time.monotonic() + args.duration
    next_status = time.monotonic()
    try:
        while not stop.wait(0.1):
            sim.check()
            now = time.monotonic()
            if t_end is not None and now >= t_end:
                break
            if args.status_every > 0 and now >= next_status:
                next_status = now + args.status_every
                gt = sim.ground_truth()
                states = " ".join(f"{n}:{s.name.lower()}" for n, s in sim.drive_states().items())
                print(
                    f"t={gt.t:.1f} pose=({gt.pose[0]:.3f}, {gt.pose[1]:.3f}, {gt.pose[2]:.3f}) "
                    f"syncs={sim.syncs} max_slip={gt.slip.max():.4f} {states}",
                    flush=True,
                )
    finally:
        sim.stop()
    print(f"ppf-driver sim: stopped after {sim.syncs} SYNCs", flush=True)
    return 0
