"""Arbitration figures: two senders at 50 Hz on the running service, arbitration on and off.

The probes of testkit/reliability/arbitration_probe.py (the tests assert what must hold; this
prints what was measured), each on a fresh rig (service + simulated base on a python-can
virtual bus in this process, loopback Zenoh, one client per sender), once with the packaged
``[arbitration]`` and once with ``enabled = false`` (the latest command wins, as before).

    .venv/bin/python benchmarks/bench_arbitration.py [--json FILE] [--micro-only]

It also times `Arbiter.offer` (what arbitration adds to each command's Zenoh callback) and
`Arbiter.snapshot` (each ppf/status query) in this process.

Flips: changes of the sender whose command the filter held, from one ppf/state (50 Hz) to
the next, per second. Direction error: largest angle between the true (vx, vy) and the first
sender's direction while the base moves. Takeover / release: from the last put of the sender
that stops to the first cycle with the other sender's command in force.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ppf_driver.service.arbitration import Arbiter
from ppf_driver.service.codecs import CommandEncoding
from testkit.reliability import arbitration_probe as ap
from testkit.service_rig import start_rig


def _f(x: float, fmt: str = ".2f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)


def run(enabled: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, fn in (
        ("opposite", ap.probe_opposite),
        ("perpendicular", ap.probe_perpendicular),
        ("takeover", ap.probe_takeover),
        ("priority", ap.probe_priority),
    ):
        rig = start_rig(arbitration={"enabled": enabled})
        try:
            result = fn(rig)
        finally:
            rig.close()
        if isinstance(result, tuple):
            result = result[0]
        fields = {k: v for k, v in vars(result).items() if not k.startswith(("status", "state"))}
        out[name] = fields
        print(f"  {name:<14} {fields}", flush=True)
    return out


def micro(n: int = 20_000) -> dict[str, float]:
    """Arbiter.offer and .snapshot per call (us, p50 / p99): two senders, one rejected."""
    arb = Arbiter()
    offers: list[float] = []
    for k in range(n):
        src = "alpha" if k % 2 == 0 else "bravo"
        t0 = time.perf_counter()
        arb.offer(CommandEncoding.JSON, src, k * 0.01)
        offers.append(time.perf_counter() - t0)
    snaps: list[float] = []
    for k in range(n // 20):
        t0 = time.perf_counter()
        arb.snapshot(n * 0.01 + k * 1e-3)
        snaps.append(time.perf_counter() - t0)

    def pct(xs: list[float], q: float) -> float:
        return sorted(xs)[int(q * (len(xs) - 1))] * 1e6

    out = {
        "offer_p50_us": pct(offers, 0.5),
        "offer_p99_us": pct(offers, 0.99),
        "snapshot_p50_us": pct(snaps, 0.5),
        "snapshot_p99_us": pct(snaps, 0.99),
    }
    print(
        f"Arbiter.offer {out['offer_p50_us']:.1f} / {out['offer_p99_us']:.1f} us (p50 / p99), "
        f"Arbiter.snapshot {out['snapshot_p50_us']:.1f} / {out['snapshot_p99_us']:.1f} us",
        flush=True,
    )
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="write the raw figures here")
    parser.add_argument("--micro-only", action="store_true", help="only time the arbiter")
    args = parser.parse_args()
    figures: dict[str, Any] = {"micro": micro()}
    if args.micro_only:
        return 0
    for enabled in (False, True):
        label = "arbitration on" if enabled else "arbitration off (latest wins)"
        print(f"{label}, load {os.getloadavg()[0]:.1f}", flush=True)
        figures["on" if enabled else "off"] = run(enabled)
    print()
    print("| probe | without arbitration | with arbitration |")
    print("|---|---|---|")
    off, on = figures["off"], figures["on"]
    for key in ("opposite", "perpendicular"):
        print(
            f"| {key}: flips/s, vx min..max (m/s), |vy| max, direction error (deg), "
            f"odometry over the window "
            f"| {_f(off[key]['flips_per_s'], '.1f')}, {_f(off[key]['vx_min'])}.."
            f"{_f(off[key]['vx_max'])}, {_f(off[key]['vy_max_abs'], '.3f')}, "
            f"{_f(off[key]['direction_error_deg'], '.1f')}, odom ({_f(off[key]['odom_dx'])}, "
            f"{_f(off[key]['odom_dy'])}) m "
            f"| {_f(on[key]['flips_per_s'], '.1f')}, {_f(on[key]['vx_min'])}.."
            f"{_f(on[key]['vx_max'])}, {_f(on[key]['vy_max_abs'], '.3f')}, "
            f"{_f(on[key]['direction_error_deg'], '.1f')}, odom ({_f(on[key]['odom_dx'])}, "
            f"{_f(on[key]['odom_dy'])}) m |"
        )
    print(
        f"| takeover after the first sender stops (s) | {_f(off['takeover']['takeover_s'], '.3f')}"
        f" | {_f(on['takeover']['takeover_s'], '.3f')} |"
    )
    for k in ("override_s", "release_s", "held_teleop_error"):
        print(
            f"| priority: {k} | {_f(off['priority'][k], '.3f')} | {_f(on['priority'][k], '.3f')} |"
        )
    print(f"load {os.getloadavg()}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
