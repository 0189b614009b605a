"""The simulated undercarriage as its own process, with a coarse clock and a control channel.

    python -m tests.vcan.sim_process --bus socketcan:vcan0 [--config F] [--tick-s S]
                                     [--physics-dt-s S]

The same `sim_backend.sim.SimUndercarriage` that ``ppf-driver sim`` runs, for the vcan test
that injects a fault at a moment of its choosing (``ppf-driver sim --fault`` schedules faults
at fixed times after start, which an emulated start-up of unknown length cannot use). It takes
the clock period and the physics step as options (under TCG one tick costs ~10 ms instead of
~45 us) and reads commands on stdin, one per line:

    inject SPEC     inject a fault now (``sim_backend.faults`` syntax, e.g. ``silent:3``)
    clear [NODE]    clear injected faults (all, or of one node)
    status          print one ``status`` line (drive states, SYNC count)

It prints ``ready`` once the drives are powered on and ``ok <command>`` after each command.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.vcan.sim_process")
    parser.add_argument("--bus", required=True, metavar="IFACE:CHANNEL")
    parser.add_argument("--config", default=None)
    parser.add_argument("--tick-s", type=float, default=0.002, help="clock thread period (s)")
    parser.add_argument("--physics-dt-s", type=float, default=0.002, help="physics step (s)")
    args = parser.parse_args(argv)

    from hw.bus import open_bus
    from hw.config import DEFAULT_CONFIG_PATH, load_hw_config
    from sim_backend.faults import parse_fault_spec
    from sim_backend.sim import SimUndercarriage

    cfg = load_hw_config(args.config or DEFAULT_CONFIG_PATH).with_bus(args.bus)
    sim = SimUndercarriage(
        cfg,
        open_bus(cfg.bus),
        own_bus=True,
        tick_s=args.tick_s,
        physics_dt=args.physics_dt_s,
        ground_truth=False,  # nobody asks it for the base's pose
    )
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    sim.start()
    print(f"ready {len(sim.drives)} drives on {cfg.bus.spec}", flush=True)

    def commands() -> None:
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            try:
                if words[0] == "inject" and len(words) == 2:
                    sim.inject(parse_fault_spec(words[1]))
                elif words[0] == "clear":
                    sim.clear(int(words[1]) if len(words) > 1 else None)
                elif words[0] == "status":
                    states = " ".join(
                        f"{n}:{s.name.lower()}" for n, s in sim.drive_states().items()
                    )
                    print(f"status syncs={sim.syncs} {states}", flush=True)
                else:
                    print(f"error unknown command {line.strip()!r}", flush=True)
                    continue
            except ValueError as err:
                print(f"error {err}", flush=True)
                continue
            print(f"ok {line.strip()}", flush=True)
        stop.set()  # stdin closed: the test is gone

    threading.Thread(target=commands, name="sim-commands", daemon=True).start()
    try:
        while not stop.wait(0.2):
            sim.check()
    finally:
        sim.stop()
    print(f"stopped after {sim.syncs} SYNCs", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
