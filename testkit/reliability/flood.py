"""A cmd_vel flood from its own process: ``python -m testkit.reliability.flood --port P``.

Puts JSON twists on ``{prefix}/cmd_vel`` at --rate Hz (absolute deadlines, in bursts when the
process falls behind) for --seconds, then holds the last value at 20 Hz for --hold seconds
(so it is the command in force, not a stale one). vx rises with every message, so a message
that overtook a newer one would show. Prints one JSON line: messages sent, achieved rate, the
last twist, os.getloadavg(). Loopback only: multicast scouting off, tcp/127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import os
import time

from ppf_driver.service.codecs import twist_to_json
from ppf_driver.service.zenoh_config import loopback_config

LAST = (0.25, 0.0, 0.1)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--prefix", default="ppf")
    parser.add_argument("--rate", type=float, default=10_000.0)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--hold", type=float, default=1.0)
    args = parser.parse_args()
    import zenoh

    session = zenoh.open(loopback_config(connect=[args.port]))
    try:
        pub = session.declare_publisher(f"{args.prefix}/cmd_vel")
        time.sleep(0.5)  # routes to the service's subscriber
        n = max(1, round(args.rate * args.seconds))
        period = 1.0 / args.rate
        t0 = time.perf_counter()
        for k in range(n):
            due = t0 + k * period
            while time.perf_counter() < due:
                pass
            pub.put(twist_to_json(LAST[0] * (k + 1) / n, 0.0, LAST[2] * (k + 1) / n))
        took = time.perf_counter() - t0
        end = time.monotonic() + args.hold
        while time.monotonic() < end:
            pub.put(twist_to_json(*LAST))
            time.sleep(0.05)
    finally:
        session.close()
    print(
        json.dumps(
            {"sent": n, "seconds": took, "rate": n / took, "last": LAST, "load": os.getloadavg()}
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
