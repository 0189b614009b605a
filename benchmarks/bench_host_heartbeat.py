"""The drives' own stop when the host dies, and the start-up against late-booting drives.

Per protocol: driver + emulated drives on a virtual bus (consumer time 300 ms, host node 127),
the host stops cycling; printed: how long after the host's last heartbeat each drive's
consumer fired (EMCY 0x8130 and the stop), and how many of the 8 did. Then a start-up with two
drives booting `--boot-delay` s late: how long the start-up waited.

    .venv/bin/python benchmarks/bench_host_heartbeat.py [--boot-delay 5]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from testkit.driver_rig import WATCHDOG_MS, close_rig, open_rig


def host_loss(protocol: str) -> str:
    r = open_rig(protocol)
    try:
        r.drv.start(timeout_s=20.0)
        r.step(n=5)
        time.sleep(WATCHDOG_MS / 1000.0 * 3)
        losses = [v[0] for v in r.sim.heartbeat_losses().values() if v]
        ms = [(x.detected - x.last_heartbeat) * 1000.0 for x in losses]
        return (
            f"{protocol}: consumer {WATCHDOG_MS} ms, host node {r.cfg.bus.host_node_id}: "
            f"{len(losses)}/8 drives stopped, {min(ms):.1f}-{max(ms):.1f} ms after the last "
            "host heartbeat"
        )
    finally:
        close_rig(r)


def late_boot(protocol: str, delay: float) -> str:
    r = open_rig(protocol, boot_delay={3: delay, 6: delay})
    try:
        t0 = time.monotonic()
        r.drv.start(timeout_s=delay + 20.0)
        took = time.monotonic() - t0
        return f"{protocol}: 2 drives booting {delay} s late: start-up done after {took:.2f} s"
    finally:
        close_rig(r)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--boot-delay", type=float, default=5.0)
    args = parser.parse_args()
    for protocol in ("cia402", "elmo"):
        print(host_loss(protocol))
        print(late_boot(protocol, args.boot_delay))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
