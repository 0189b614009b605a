"""The load rows: Zenoh peers coming and going, a busy process on every core, a cmd_vel flood
from another process, many telemetry subscribers. Each returns its figures as a dict."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from functools import partial
from typing import TYPE_CHECKING, Any

import numpy as np

from ppf_driver.service.client import PpfClient
from ppf_driver.service.zenoh_config import loopback_config
from testkit.configs import REPO
from testkit.reliability.drive import (
    all_motors_turning,
    chain,
    commanding,
    fault_count,
    faults_since,
    fresh_timing,
    loop_figures,
    wait_all_turning,
)
from testkit.wait import eventually, wait_for

if TYPE_CHECKING:
    from testkit.service_rig import Rig


def _peer(rig: Rig, source: str) -> PpfClient:
    return PpfClient(loopback_config(connect=[rig.port]), source=source)


def row_peers(rig: Rig, rounds: int = 20, per_round: int = 5) -> dict[str, Any]:
    """Zenoh sessions come and go (each subscribes to telemetry and queries ppf/status) while
    the base follows the sweep: the loop keeps running, the liveliness never drops, no fault."""
    seen_alive: list[bool] = []
    rig.client.watch_alive(seen_alive.append)
    fresh_timing(rig)
    faults_before = fault_count(rig)
    states: set[str] = set()
    rig.client.subscribe_state(lambda s: states.add(s["command"]["state"]))
    received = 0
    t0 = time.monotonic()
    with commanding(rig):
        wait_all_turning(rig)
        for _ in range(rounds):
            peers = [_peer(rig, "peer") for _ in range(per_round)]
            got: list[int] = [0]

            def count(_msg: object, got: list[int] = got) -> None:
                got[0] += 1

            for p in peers:
                p.subscribe_state(count)
            peers[0].get_status(timeout=5.0)
            time.sleep(0.1)
            for p in peers:
                p.close()
            received += got[0]
        turning = eventually(lambda: all_motors_turning(rig))
    return {
        "sessions": rounds * per_round,
        "seconds": time.monotonic() - t0,
        "telemetry_received_by_peers": received,
        "liveliness_lost": [a for a in seen_alive if not a],
        "command_states": states,
        "new_faults": faults_since(rig, faults_before),
        "still_turning": turning,
        **loop_figures(rig),
    }


@contextmanager
def busy_cores() -> Iterator[list[Any]]:
    """One busy-looping process pinned to each core (``os.sched_setaffinity``)."""
    procs = []
    for core in sorted(os.sched_getaffinity(0)):
        code = f"import os\nos.sched_setaffinity(0, {{{core}}})\nwhile True:\n    pass\n"
        procs.append(subprocess.Popen([sys.executable, "-c", code]))
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
            p.wait(5.0)


def row_cpu_load(rig: Rig, seconds: float = 4.0) -> dict[str, Any]:
    """A busy process on each core while driving: the base still follows the command."""
    twist = (0.3, 0.1, 0.3)
    fresh_timing(rig)
    faults_before = fault_count(rig)
    with busy_cores() as procs, commanding(rig, twist):
        follows = True
        try:
            wait_for(rig.reaches(twist, rel=0.05), "the commanded twist under load")
        except AssertionError:
            follows = False
        time.sleep(seconds)
        err = rig.speed(rig.truth().twist - np.asarray(twist))
        alive = all(p.poll() is None for p in procs)
        figures = loop_figures(rig)  # under the load
    return {
        "follows": follows,
        "twist_error": err,
        "busy_procs_alive": alive,
        "state": chain(rig),
        "new_faults": faults_since(rig, faults_before),
        **figures,
    }


def rss_mib() -> float:
    """Resident set size of this process (MiB), from /proc/self/status."""
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return math.nan


def _flood_process(rig: Rig, rate: float, seconds: float) -> subprocess.Popen[str]:
    args = ["--port", str(rig.port), "--prefix", rig.config.zenoh.prefix]
    args += ["--rate", str(rate), "--seconds", str(seconds), "--hold", "1.5"]
    return subprocess.Popen(
        [sys.executable, "-m", "testkit.reliability.flood", *args],
        stdout=subprocess.PIPE,
        text=True,
        cwd=REPO,
    )


def row_flood(rig: Rig, rate: float = 10_000.0, seconds: float = 3.0) -> dict[str, Any]:
    """cmd_vel at `rate` Hz from another process while the service runs: loop deadlines,
    what the filter holds afterwards (the newest command), memory before and after."""
    fresh_timing(rig)
    received0 = rig.service.zenoh.stats()["received"]["json"]
    rss0 = rss_mib()
    peak = rss0
    requested: list[list[float]] = []
    proc = _flood_process(rig, rate, seconds)
    while proc.poll() is None:
        peak = max(peak, rss_mib())
        s = rig.telemetry.last_state()
        if s is not None:
            requested.append(s["command"]["requested"])
        time.sleep(0.02)
    out, _ = proc.communicate(timeout=30)
    if proc.returncode != 0:
        raise AssertionError(f"the flood process failed ({proc.returncode}): {out}")
    sent = json.loads(out.strip().splitlines()[-1])
    stats = rig.service.zenoh.stats()
    return {
        "sent": sent["sent"],
        "achieved_rate": sent["rate"],
        "last": tuple(sent["last"]),
        "received": stats["received"]["json"] - received0,
        "twist_replaced": stats["twist_replaced"],
        "requested_seen": requested,
        "state": chain(rig),
        **loop_figures(rig),
        "rss_before_mib": rss0,
        "rss_peak_mib": peak,
        "rss_after_mib": rss_mib(),
        "sender_load": tuple(sent["load"]),
    }


def _count(slot: list[int], index: int, _message: object) -> None:
    slot[index] += 1


def _subscribed(rig: Rig, counts: list[list[int]]) -> list[PpfClient]:
    """One session per entry of `counts`, counting the [state, odom] messages it gets."""
    clients = []
    try:
        for k in range(len(counts)):
            cl = _peer(rig, f"sub{k}")
            cl.subscribe_state(partial(_count, counts[k], 0))
            cl.subscribe_odom(partial(_count, counts[k], 1))
            clients.append(cl)
    except BaseException:
        for cl in clients:
            cl.close()
        raise
    return clients


def row_subscribers(rig: Rig, sessions: int = 20, seconds: float = 3.0) -> dict[str, Any]:
    """`sessions` Zenoh sessions subscribed to ppf/state and ppf/odom while the base follows a
    command: every one gets telemetry, the loop keeps its deadlines."""
    twist = (0.2, 0.0, 0.2)
    counts = [[0, 0] for _ in range(sessions)]
    clients = _subscribed(rig, counts)
    try:
        with commanding(rig, twist):
            wait_for(lambda: all(c[0] > 0 and c[1] > 0 for c in counts), "telemetry to all")
            fresh_timing(rig)
            before = [list(c) for c in counts]
            time.sleep(seconds)
            after = [list(c) for c in counts]
            follows = eventually(rig.reaches(twist, rel=0.05))
    finally:
        for cl in clients:
            cl.close()
    rate = rig.config.service.rate_hz / rig.config.service.telemetry_divisor
    per_s = [(a[0] - b[0]) / seconds for a, b in zip(after, before, strict=True)]
    return {
        "sessions": sessions,
        "state_rate_min_hz": min(per_s),
        "state_rate_median_hz": float(np.median(per_s)),
        "published_hz": rate,
        "every_session_got_both": all(c[0] > 0 and c[1] > 0 for c in after),
        "follows": follows,
        "state": chain(rig),
        **loop_figures(rig),
    }
