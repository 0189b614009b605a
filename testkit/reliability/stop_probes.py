"""The probes of issue 12 ("Stopping must win"), measured on a running rig (benchmark rows).

Each ``probe_*(rig) -> dict`` repeats what an uncooperative client did to the demo and returns
the figures: distance moved, loop cycles and missed deadlines, RSS, host heartbeat gaps. The
pass/fail checks of the same rules are tests/integration/test_service_estop.py.
"""

from __future__ import annotations

import itertools
import resource
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import zenoh

from ppf_driver.service.client import PpfClient
from ppf_driver.service.zenoh_config import loopback_config

if TYPE_CHECKING:
    from testkit.service_rig import Rig

CRUISE = (0.3, 0.0, 0.0)


def _rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


@contextmanager
def _every(period: float, fn: Callable[[], None]) -> Iterator[None]:
    halt = threading.Event()

    def run() -> None:
        while not halt.is_set():
            fn()
            halt.wait(period)

    t = threading.Thread(target=run, name="ppf-probe-sender", daemon=True)
    t.start()
    try:
        yield
    finally:
        halt.set()
        t.join(5.0)


def _truth_distance(rig: Rig, seconds: float) -> float:
    """Distance the simulated base moved in `seconds` (m, integrated ground truth)."""
    dist, last = 0.0, time.monotonic()
    end = last + seconds
    while (now := time.monotonic()) < end:
        dist += rig.true_speed() * (now - last)
        last = now
        time.sleep(0.01)
    return dist


def _rearm(rig: Rig) -> None:
    rig.wait_for(
        lambda: rig.service.filter.is_armed(rig.client.source),
        "re-armed",
        action=lambda: rig.send((0.0, 0.0, 0.0)),
    )


def probe_release_spam(rig: Rig, seconds: float = 10.0) -> dict[str, Any]:
    """A stop held at 5 Hz by one client, release spam at 100 Hz by another, cmd_vel at 20 Hz."""
    pendant = PpfClient(loopback_config(connect=[rig.port]), source="pendant")
    spam = PpfClient(loopback_config(connect=[rig.port]), source="spammer")
    try:
        rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise")
        with (
            _every(0.05, lambda: rig.send(CRUISE)),
            _every(0.2, lambda: pendant.estop(True)),
        ):
            rig.wait_for(rig.standing, "the stop")
            with (
                _every(0.01, lambda: spam.estop(False)),
                _every(0.01, lambda: pendant.estop(False)),
            ):
                moved = _truth_distance(rig, seconds)
        refused = rig.status()["estop"]["refused_releases"]
        time.sleep(0.6)
        rig.wait_for(
            lambda: not rig.service.filter.estop, "release", action=lambda: pendant.estop(False)
        )
        _rearm(rig)
        return {"seconds": seconds, "moved_m": moved, "refused": refused}
    finally:
        pendant.close()
        spam.close()


def probe_release_restart(rig: Rig, seconds: float = 3.0) -> dict[str, Any]:
    """A sender streams cruise through stop and release: distance moved after the release."""
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise")
    with _every(0.05, lambda: rig.send(CRUISE)):
        rig.client.estop(True)
        rig.wait_for(rig.standing, "the stop")
        time.sleep(0.6)
        rig.wait_for(
            lambda: not rig.service.filter.estop, "release", action=lambda: rig.client.estop(False)
        )
        moved = _truth_distance(rig, seconds)
    _rearm(rig)
    return {"seconds": seconds, "moved_m": moved}


def probe_reset_restart(rig: Rig, seconds: float = 3.0) -> dict[str, Any]:
    """A sender streams cruise through a fault and its reset: distance moved after the reset."""
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise")
    with _every(0.05, lambda: rig.send(CRUISE)):
        rig.sim.inject_fault(4, 0x2310)
        rig.wait_for(rig.standing, "the fault stop")
        rig.sim.clear(4)
        time.sleep(0.3)
        rig.client.reset()
        rig.wait_for(lambda: rig.service.driver.state.value == "operational", "the reset")
        moved = _truth_distance(rig, seconds)
    _rearm(rig)
    return {"seconds": seconds, "moved_m": moved, "reset": rig.status()["reset"]}


def probe_reset_moving(rig: Rig, speed: float = 0.9) -> dict[str, Any]:
    """A reset on a healthy base at `speed` m/s: the speed 0.5 s later."""
    fast = (speed, 0.0, 0.0)
    rig.drive_until(fast, rig.reaches(fast), "full speed")
    with _every(0.05, lambda: rig.send(fast)):
        rig.client.reset()
        time.sleep(0.5)
        after = rig.true_speed()
    rig.wait_standing()
    return {"before": speed, "after": after, "reset": rig.status()["reset"]}


def probe_reset_persisting_fault(rig: Rig) -> dict[str, Any]:
    """A reset while the fault persists: loop cycles, missed deadlines, host heartbeat gaps."""
    host = 0x700 + rig.config.hw.bus.host_node_id
    rig.sim.inject_fault(4, 0x2310)
    rig.wait_for(lambda: rig.service.driver.state.value == "fault", "the fault")
    rig.wait_standing()
    rig.frames()
    timing = rig.service.loop.timing
    c0, m0 = timing.cycles, timing.missed_deadlines
    t0 = time.monotonic()
    rig.client.reset()
    rig.wait_for(lambda: rig.service.resetting, "reset running")
    rig.wait_for(lambda: not rig.service.resetting, "reset over")
    took = time.monotonic() - t0
    frames = rig.frames()
    beats = [m.timestamp for m in frames if m.arbitration_id == host]
    gap = max((b - a for a, b in itertools.pairwise(beats)), default=float("nan"))
    timing = rig.service.loop.timing
    result = {
        "reset_s": took,
        "cycles": timing.cycles - c0,
        "expected_cycles": took / rig.config.service.period_s,
        "missed_deadlines": timing.missed_deadlines - m0,
        "max_host_heartbeat_gap_s": gap,
        "state": rig.status()["reset"]["state"],
    }
    rig.sim.clear(4)
    time.sleep(0.3)
    rig.wait_for(
        lambda: rig.service.driver.state.value == "operational",
        "recovered",
        action=rig.client.reset,
        poll=0.5,
    )
    _rearm(rig)
    return result


def probe_huge_reset(rig: Rig, megabytes: int = 48) -> dict[str, Any]:
    """A 48 MB JSON reset payload and a 100k-deep nesting: loop stall, RSS, log size."""
    payload = b'{"reset": true, "pad": "' + b"x" * (megabytes << 20) + b'"}'
    deep = b"[" * 100_000 + b"]" * 100_000
    timing = rig.service.loop.timing
    rss0 = _rss_mib()
    c0, m0 = timing.cycles, timing.missed_deadlines
    t0 = time.monotonic()
    block = zenoh.CongestionControl.BLOCK  # the default (DROP) may drop a 48 MB put
    rig.client._session.put("ppf/reset", payload, congestion_control=block)
    rig.client._session.put("ppf/reset", deep, congestion_control=block)
    rig.wait_for(lambda: rig.status()["zenoh"]["oversize"]["reset"] >= 2, "counted")
    took = time.monotonic() - t0
    del payload
    return {
        "megabytes": megabytes,
        "cycles": timing.cycles - c0,
        "missed_deadlines": timing.missed_deadlines - m0,
        "seconds": took,
        "rss_before_mib": rss0,
        "rss_after_mib": _rss_mib(),
        "rss_peak_mib": _peak_mib(),
        "running": rig.service.loop.running and rig.service.error is None,
    }


PROBES: dict[str, Callable[[Rig], dict[str, Any]]] = {
    "release spam while a stop is sent at 5 Hz (10 s)": probe_release_spam,
    "release with a sender still streaming (3 s after)": probe_release_restart,
    "reset with a sender still streaming (3 s after)": probe_reset_restart,
    "reset on a healthy base at 0.9 m/s": probe_reset_moving,
    "reset while the fault persists": probe_reset_persisting_fault,
    "48 MB reset payload + 100k-deep nesting": probe_huge_reset,
}
