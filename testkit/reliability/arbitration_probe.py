"""Arbitration probes: two senders at once on a running service; what did the base do?

Shared by tests/reliability/test_arbitration.py (which asserts) and
benchmarks/bench_arbitration.py (which prints the figures, with arbitration on and off).
Each sender is a PpfClient of its own (its own Zenoh session) in a thread of its own,
putting at 50 Hz, each put at a random point of its 20 ms period (seeded): two senders that
know nothing of each other, nor of the service's loop. (Two senders locked in phase with the
loop give one of them every cycle, and which one is luck; with random phases and without
arbitration every cycle is a coin toss, as measured in issue 12: 22-29 flips a second.)
The judge is the simulator's ground truth (sampled every 10 ms), the service's ppf/odom, its
ppf/state (whose command the filter held in each cycle) and ppf/status (counts per source).
"""

from __future__ import annotations

import itertools
import math
import random
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ppf_driver.service.client import Encoding, PpfClient
from ppf_driver.service.zenoh_config import loopback_config
from testkit.service_rig import DEADLINE, Rig
from testkit.worker import Worker

RATE_HZ = 50.0


class Sender(Worker):
    """Puts `twist` at `rate_hz` from a client of its own until stop(); `last_put` is the
    monotonic time of its last put."""

    def __init__(
        self,
        rig: Rig,
        name: str,
        twist: tuple[float, float, float],
        encoding: Encoding = "json",
        rate_hz: float = RATE_HZ,
        seed: int | None = None,
    ) -> None:
        super().__init__(f"ppf-sender-{name}")
        self.client = PpfClient(loopback_config(connect=[rig.port]), source=name)
        self.twist, self.encoding, self.period = twist, encoding, 1.0 / rate_hz
        self._random = random.Random(name if seed is None else seed)
        self.sent = 0
        self.first_put = math.nan
        self.last_put = math.nan

    def work(self) -> None:
        """Until stop() (the client stays open until close())."""
        due = time.monotonic()
        while not self.halted.is_set():
            at = due + self._random.uniform(0.0, self.period)
            if self.halted.wait(max(0.0, at - time.monotonic())):
                break
            self.client.send_twist(*self.twist, encoding=self.encoding)
            self.last_put = time.monotonic()
            if self.sent == 0:
                self.first_put = self.last_put
            self.sent += 1
            due += self.period

    def close(self) -> None:
        if self.is_alive():
            self.stop()
        self.client.close()


class Recorder(Worker):
    """Samples the true twist every 10 ms; collects (t, command source) from ppf/state."""

    def __init__(self, rig: Rig) -> None:
        super().__init__("ppf-arb-recorder")
        self.rig = rig
        self.lock = threading.Lock()
        self.truth: list[tuple[float, np.ndarray]] = []
        self.sources: list[tuple[float, str | None]] = []
        rig.client.subscribe_state(self._on_state)

    def _on_state(self, message: dict[str, Any]) -> None:
        t = message.get("t")
        if isinstance(t, float | int):
            with self.lock:
                self.sources.append((float(t), (message.get("command") or {}).get("source")))

    def work(self) -> None:
        while not self.halted.wait(0.01):
            with self.lock:
                self.truth.append((time.monotonic(), self.rig.truth().twist.copy()))

    def window(self, t0: float, t1: float) -> tuple[np.ndarray, list[str | None]]:
        """True twists (N, 3) and the held command sources between t0 and t1 (monotonic s)."""
        with self.lock:
            tw = [v for t, v in self.truth if t0 <= t <= t1]
            src = [s for t, s in self.sources if t0 <= t <= t1]
        return (np.array(tw) if tw else np.zeros((0, 3))), src

    def first_source_after(self, t0: float, source: str) -> float:
        """Service time of the first ppf/state after t0 whose held command is `source`."""
        with self.lock:
            return next((t for t, s in self.sources if t > t0 and s == source), math.nan)


def flips(sources: list[str | None]) -> int:
    """How often the held command's source changed from one ppf/state to the next."""
    return sum(1 for a, b in itertools.pairwise(sources) if a != b)


def direction_error_deg(twists: np.ndarray, want: tuple[float, float, float]) -> float:
    """Largest angle (deg) between the true (vx, vy) and `want`'s, where it moves > 5 cm/s."""
    moving = twists[np.hypot(twists[:, 0], twists[:, 1]) > 0.05] if len(twists) else twists
    if len(moving) == 0:
        return math.nan
    ang = np.arctan2(moving[:, 1], moving[:, 0]) - math.atan2(want[1], want[0])
    return float(np.max(np.abs(np.degrees(np.remainder(ang + math.pi, 2 * math.pi) - math.pi))))


def eventually(predicate: Any, deadline: float = DEADLINE) -> bool:
    end = time.monotonic() + deadline
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return False


@dataclass
class Probe:
    """What one probe measured (NaN where it did not happen)."""

    name: str
    seconds: float = 0.0
    flips_per_s: float = math.nan
    direction_error_deg: float = math.nan
    vx_min: float = math.nan
    vx_max: float = math.nan
    vy_max_abs: float = math.nan
    takeover_s: float = math.nan  # the first sender's last put to the second's first cycle
    odom_dx: float = math.nan  # m travelled in x and y over the window (service's ppf/odom)
    odom_dy: float = math.nan
    odom_dt: float = math.nan  # s between those two ppf/odom messages (their own stamps)
    status: dict[str, Any] = field(default_factory=dict)
    state: dict[str, Any] = field(default_factory=dict)  # the last ppf/state of the window

    def counts(self, input_name: str, source: str) -> dict[str, Any]:
        """ppf/status arbitration counters of one source ({} if absent)."""
        inputs = (self.status.get("arbitration") or {}).get("inputs") or {}
        counts: dict[str, Any] = ((inputs.get(input_name) or {}).get("sources") or {}).get(
            source, {}
        )
        return counts


def _two_senders(
    rig: Rig,
    name: str,
    first: tuple[float, float, float],
    second: tuple[float, float, float],
    seconds: float,
) -> Probe:
    rec = Recorder(rig)
    rec.start()
    a = Sender(rig, "alpha", first)
    b = Sender(rig, "bravo", second)
    try:
        a.start()
        eventually(rig.reaches(first))
        b.start()
        eventually(lambda: b.sent > 0)
        time.sleep(0.2)
        t0, odom0 = time.monotonic(), rig.telemetry.last_odom()
        time.sleep(seconds)
        t1, odom1 = time.monotonic(), rig.telemetry.last_odom()
        twists, sources = rec.window(t0, t1)
        probe = Probe(name, seconds=t1 - t0)
        probe.flips_per_s = flips(sources) / (t1 - t0)
        probe.direction_error_deg = direction_error_deg(twists, first)
        probe.vx_min, probe.vx_max = float(np.min(twists[:, 0])), float(np.max(twists[:, 0]))
        probe.vy_max_abs = float(np.max(np.abs(twists[:, 1])))
        if odom0 is not None and odom1 is not None:
            probe.odom_dx, probe.odom_dy = odom1.x - odom0.x, odom1.y - odom0.y
            probe.odom_dt = odom1.t - odom0.t
        probe.status = rig.status()
        probe.state = rig.telemetry.last_state() or {}
        return probe
    finally:
        a.close()
        b.close()
        rec.stop()


def probe_opposite(rig: Rig, seconds: float = 2.0) -> Probe:
    """alpha drives +x at 0.3 m/s; then bravo sends -x at 50 Hz as well."""
    return _two_senders(rig, "opposite", (0.3, 0.0, 0.0), (-0.3, 0.0, 0.0), seconds)


def probe_perpendicular(rig: Rig, seconds: float = 2.0) -> Probe:
    """alpha drives +x at 0.3 m/s; then bravo sends +y at 50 Hz as well."""
    return _two_senders(rig, "perpendicular", (0.3, 0.0, 0.0), (0.0, 0.3, 0.0), seconds)


def probe_takeover(rig: Rig) -> tuple[Probe, bool]:
    """alpha holds, bravo is rejected; alpha stops: when does bravo drive? (probe, reached)."""
    first, second = (0.25, 0.0, 0.0), (0.0, 0.25, 0.0)
    rec = Recorder(rig)
    rec.start()
    a = Sender(rig, "alpha", first)
    b = Sender(rig, "bravo", second)
    try:
        a.start()
        eventually(rig.reaches(first))
        b.start()
        time.sleep(1.0)
        a.stop()
        stopped = a.last_put
        reached = eventually(rig.reaches(second))
        probe = Probe(
            "takeover", takeover_s=rec.first_source_after(stopped - 1.0, "bravo") - stopped
        )
        probe.status = rig.status()
        return probe, reached
    finally:
        a.close()
        b.close()
        rec.stop()


@dataclass
class PriorityProbe:
    """Lower input (rmw_zenoh, one GID) driving; a teleop source overrides it, then releases."""

    override_s: float = math.nan  # teleop's first put to its first cycle in force
    release_s: float = math.nan  # teleop's last put to rmw's first cycle in force again
    reached_teleop: bool = False
    held_teleop_error: float = math.nan  # m/s, worst deviation from teleop's command, 1 s
    reached_rmw_again: bool = False
    gid: str = ""
    status_during: dict[str, Any] = field(default_factory=dict)
    status_after: dict[str, Any] = field(default_factory=dict)


def probe_priority(rig: Rig) -> PriorityProbe:
    low, high = (0.25, 0.0, 0.0), (0.0, 0.25, 0.0)
    out = PriorityProbe()
    rec = Recorder(rig)
    rec.start()
    nav = Sender(rig, "nav", low, encoding="cdr-rmw")
    teleop = Sender(rig, "dashboard-teleop", high)
    out.gid = nav.client.rmw_gid.hex()
    try:
        nav.start()
        eventually(rig.reaches(low))
        teleop.start()
        out.reached_teleop = eventually(rig.reaches(high), deadline=5.0)
        worst = 0.0
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            worst = max(worst, rig.speed(rig.truth().twist - np.array(high)))
            time.sleep(0.01)
        out.held_teleop_error = worst
        out.status_during = rig.status()
        out.override_s = rec.first_source_after(teleop.first_put - 1.0, "dashboard-teleop")
        out.override_s -= teleop.first_put
        teleop.stop()
        out.reached_rmw_again = eventually(rig.reaches(low), deadline=5.0)
        out.release_s = rec.first_source_after(teleop.last_put, "cdr-rmw") - teleop.last_put
        out.status_after = rig.status()
        return out
    finally:
        nav.close()
        teleop.close()
        rec.stop()
