"""Benchmark of the ROS 2 side of the Zenoh edge: CDR encoding of the outputs, screening and
decoding of rmw cmd_vel samples, and the loop-side hand-off (ZenohIO.publish_ros).

One real Zenoh session on loopback (peer, multicast scouting off, tcp/127.0.0.1:<free port>).
Figures are machine dependent (compare ratios measured in one run).

    .venv/bin/python benchmarks/bench_ros.py [--n 5000]
"""

from __future__ import annotations

import argparse
import socket
import statistics
import time
from collections.abc import Callable

from ppf_driver.service.codecs import twist_to_cdr
from ppf_driver.service.ros_graph import RosSettings
from ppf_driver.service.ros_io import RosEdge
from ppf_driver.service.ros_messages import (
    Attachment,
    OdometrySample,
    RosType,
    joint_state_to_cdr,
    odometry_to_cdr,
    tf_to_cdr,
    twist_stamped_to_cdr,
)
from ppf_driver.service.zenoh_config import loopback_config
from ppf_driver.service.zenoh_io import ZenohIO

SAMPLE = OdometrySample(
    stamp_ns=time.time_ns(),
    x=1.0,
    y=2.0,
    yaw=0.3,
    vx=0.2,
    vy=0.0,
    wz=0.1,
    distance=3.0,
    turned=1.0,
    steer_position=(0.1,) * 4,
    steer_velocity=(0.0,) * 4,
    wheel_position=(1.0,) * 4,
    wheel_velocity=(2.0,) * 4,
)
NAMES = RosSettings().joints(4)


def timed(fn: Callable[[], object], n: int) -> tuple[float, float, float]:
    """p50, p99, mean in µs of n calls."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        out.append((time.perf_counter_ns() - t0) / 1e3)
    out.sort()
    return out[len(out) // 2], out[int(len(out) * 0.99)], statistics.fmean(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=5000)
    n = parser.parse_args().n
    edge = RosEdge(RosSettings(), cmd_vel_topic="cmd_vel", domain=0)
    twist = twist_to_cdr(0.2, 0.0, 0.1)
    stamped = twist_stamped_to_cdr(0.2, 0.0, 0.1, time.time_ns())
    twist_key = f"0/cmd_vel/{RosType.TWIST.dds_name}/{RosType.TWIST.type_hash}"
    stamped_key = f"0/cmd_vel/{RosType.TWIST_STAMPED.dds_name}/{RosType.TWIST_STAMPED.type_hash}"
    seq = iter(range(1, 10**9))
    gid = bytes(16)
    rows = [
        ("encode", "Odometry (CDR)", lambda: odometry_to_cdr(SAMPLE, "odom", "base_link")),
        ("encode", "TFMessage (CDR)", lambda: tf_to_cdr(SAMPLE, "odom", "base_link")),
        ("encode", "JointState (CDR, 8 joints)", lambda: joint_state_to_cdr(SAMPLE, NAMES)),
        ("encode", "attachment", lambda: Attachment(1, 2, gid).encode()),
        (
            "screen + decode",
            "rmw Twist",
            lambda: edge.command_from_rmw(twist_key, twist, Attachment(next(seq), 1, gid).encode()),
        ),
        (
            "screen + decode",
            "rmw TwistStamped",
            lambda: edge.command_from_rmw(
                stamped_key, stamped, Attachment(next(seq), 1, gid).encode()
            ),
        ),
        (
            "screen",
            "rmw Twist on domain 42 (rejected)",
            lambda: edge.command_from_rmw("42" + twist_key[1:], twist, None),
        ),
    ]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with ZenohIO(loopback_config(listen_port=port)) as io:
        rows.append(("loop side", "ZenohIO.publish_ros (hand-off)", lambda: io.publish_ros(SAMPLE)))
        print(f"n = {n}; times in µs")
        print(f"| {'group':<16} | {'what':<36} | {'p50':>6} | {'p99':>6} | {'mean':>6} |")
        print(f"|{'-' * 18}|{'-' * 38}|{'-' * 8}|{'-' * 8}|{'-' * 8}|")
        for group, what, fn in rows:
            p50, p99, mean = timed(fn, n)
            print(f"| {group:<16} | {what:<36} | {p50:6.1f} | {p99:6.1f} | {mean:6.1f} |")


if __name__ == "__main__":
    main()
