"""The service rig of the integration and reliability tests and the benchmarks: the real
service, the simulator, a Zenoh client (tests/integration/conftest.py makes fixtures of it).

`start_rig(protocol)` gives a running DriverService on a python-can `virtual` channel of its
own (PROTOCOLS: the packaged CiA 402 config, and config/care-o-bot-3-elmo.toml as shipped with
the emulated Harmonicas starting 0.1 rad past their homing switches, so that homing takes a
second instead of a steering turn), the SimUndercarriage answering on the same channel in this
process (with its ground truth), a spy bus on the channel that records every frame, and a
PpfClient on a loopback Zenoh session (multicast scouting off, tcp/127.0.0.1:<free port>) that
already sees the service's liveliness token. Keyword arguments override config sections, e.g.
``start_rig(service={"rate_hz": 100.0})``.

Deadlines (DEADLINE) only bound a failing test; the only timing bounds asserted are the ones
issue 5 states (stale timeout + ramp, e-stop within 0.5 s), with the margin stated where used.
"""

from __future__ import annotations

import copy
import math
import tempfile
import threading
import time
import tomllib
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import can
import numpy as np

from ppf_driver.service.app import DriverService
from ppf_driver.service.client import Encoding, PpfClient
from ppf_driver.service.codecs import OdomMessage
from ppf_driver.service.config import DEFAULT_CONFIG, DriverConfig, config_from_document
from ppf_driver.service.zenoh_config import loopback_config
from sim_backend.physics import GroundTruth
from sim_backend.sim import SimUndercarriage, homing_start_steer
from testkit.configs import ELMO_CONFIG
from testkit.net import free_port
from testkit.wait import DEADLINE, wait_for

Protocol = Literal["cia402", "elmo"]
PROTOCOLS: tuple[Protocol, ...] = ("cia402", "elmo")
CONFIG_OF: dict[Protocol, Path] = {"cia402": DEFAULT_CONFIG, "elmo": ELMO_CONFIG}

SEND_PERIOD = 0.05  # s between repeated commands (20 Hz, well inside the 0.5 s stale timeout)
STILL_SPEED = 0.01  # m/s (and rad/s * d_max): the base counts as standing below this

#: Supervision tolerances of the test rig. The simulator runs in the test process, so its
#: answers share the GIL and two shared cores with the loop: under load one TPDO answer comes
#: a cycle late now and then (measured: ~3 spurious PDO-timeout faults in 40 s at load 3 with
#: the packaged pdo_max_missed = 1), and a process stalled for 100-200 ms (seen at load 5)
#: misses the 250/300 ms heartbeats; with this suite, a benchmark and a VM running at once
#: (load 5-7) even 10 missed SYNCs (200 ms) happened. Real faults are still found: an EMCY at
#: once, a silent drive within these timeouts (1-2 s).
RIG_DRIVES = {
    "pdo_max_missed": 50,
    "steer_heartbeat_timeout_ms": 2000,
    "drive_heartbeat_timeout_ms": 2000,
    "host_heartbeat_timeout_ms": 2000,
}


def base_speed(twist: np.ndarray, d_max: float) -> float:
    """One speed figure for a twist (m/s): max of |(vx, vy)| and |wz| * d_max."""
    return max(math.hypot(float(twist[0]), float(twist[1])), abs(float(twist[2])) * d_max)


@dataclass
class Telemetry:
    """What the client received on ppf/odom and ppf/state (Zenoh threads append)."""

    odom: list[OdomMessage] = field(default_factory=list)
    state: dict[str, Any] | None = None
    states_seen: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_odom(self, message: OdomMessage) -> None:
        with self.lock:
            self.odom.append(message)

    def on_state(self, message: dict[str, Any]) -> None:
        with self.lock:
            self.state = message
            self.states_seen += 1

    def last_odom(self) -> OdomMessage | None:
        with self.lock:
            return self.odom[-1] if self.odom else None

    def last_state(self) -> dict[str, Any] | None:
        with self.lock:
            return self.state

    def path_length(self) -> float:
        """Length of the odometry path so far (m), from the received poses."""
        with self.lock:
            xy = np.array([(o.x, o.y) for o in self.odom])
        if len(xy) < 2:
            return 0.0
        return float(np.sum(np.hypot(*np.diff(xy, axis=0).T)))

    def turned(self) -> float:
        """Total |rotation| so far (rad), from the received yaws."""
        with self.lock:
            yaw = np.array([o.yaw for o in self.odom])
        if len(yaw) < 2:
            return 0.0
        return float(np.sum(np.abs(np.remainder(np.diff(yaw) + math.pi, 2 * math.pi) - math.pi)))


@dataclass
class Rig:
    """A running service + simulator + client on one virtual channel and one Zenoh port."""

    config: DriverConfig
    service: DriverService
    sim: SimUndercarriage
    client: PpfClient
    spy: can.BusABC
    telemetry: Telemetry
    channel: str
    port: int
    protocol: Protocol = "cia402"

    wait_for = staticmethod(wait_for)

    @property
    def d_max(self) -> float:
        return float(self.config.hw.undercarriage.d_max)

    def speed(self, twist: Any) -> float:
        """base_speed of a (3,) twist with this base's d_max."""
        return base_speed(np.asarray(twist, dtype=np.float64), self.d_max)

    def truth(self) -> GroundTruth:
        return self.sim.ground_truth()

    def true_speed(self) -> float:
        return base_speed(self.truth().twist, self.d_max)

    def standing(self) -> bool:
        """The simulated base does not move, and no motor turns (motor shafts < 0.05 rad/s)."""
        gt = self.truth()
        return (
            base_speed(gt.twist, self.d_max) < STILL_SPEED
            and float(np.max(np.abs(gt.motor_velocity))) < 0.05
        )

    def send(self, twist: tuple[float, float, float], encoding: Encoding = "json") -> None:
        self.client.send_twist(*twist, encoding=encoding)

    def drive(
        self, twist: tuple[float, float, float], seconds: float, encoding: Encoding = "json"
    ) -> float:
        """Send `twist` every SEND_PERIOD for `seconds`; returns the time of the last put."""
        end = time.monotonic() + seconds
        last = time.monotonic()
        while True:
            self.send(twist, encoding)
            last = time.monotonic()
            if last >= end:
                return last
            time.sleep(SEND_PERIOD)

    def drive_until(
        self,
        twist: tuple[float, float, float],
        predicate: Callable[[], bool],
        what: str,
        encoding: Encoding = "json",
    ) -> None:
        """Keep sending `twist` until `predicate` holds (bounded by DEADLINE)."""
        try:
            wait_for(predicate, what, action=lambda: self.send(twist, encoding), poll=SEND_PERIOD)
        except AssertionError as err:
            faults = [str(f) for f in self.service.driver.fault_log()]
            raise AssertionError(f"{err}; drive faults so far: {faults}") from None

    def reaches(self, twist: tuple[float, float, float], rel: float = 0.02) -> Callable[[], bool]:
        """Predicate: the true twist is within rel * |twist| (+ 5 mm/s) of `twist`."""
        want = np.asarray(twist, dtype=np.float64)
        tol = rel * base_speed(want, self.d_max) + 0.005

        def check() -> bool:
            gt = self.truth().twist
            return base_speed(gt - want, self.d_max) < tol

        return check

    def wait_standing(self, what: str = "the base to stand still") -> None:
        wait_for(self.standing, what)

    def status(self) -> dict[str, Any]:
        return self.client.get_status(timeout=5.0)

    def counters(self) -> dict[str, int]:
        counters: dict[str, int] = self.status()["commands"]
        return counters

    def state_where(self, predicate: Callable[[dict[str, Any]], bool], what: str) -> dict[str, Any]:
        """Wait for a ppf/state message satisfying `predicate`; returns it."""
        found: list[dict[str, Any]] = []

        def check() -> bool:
            s = self.telemetry.last_state()
            if s is not None and predicate(s):
                found.append(s)
                return True
            return False

        wait_for(check, what)
        return found[0]

    def frames(self) -> list[can.Message]:
        """Every frame the spy bus has received since the last call."""
        out = []
        while (msg := self.spy.recv(timeout=0)) is not None:
            out.append(msg)
        return out

    def close(self) -> None:
        errors: list[BaseException] = []
        for fn in (self.client.close, self.service.stop, self.sim.stop, self.spy.shutdown):
            try:
                fn()
            except BaseException as err:  # finish the teardown, then report the first error
                errors.append(err)
        if errors:
            raise errors[0]


def service_config(
    channel: str, protocol: Protocol = "cia402", **overrides: dict[str, Any]
) -> DriverConfig:
    """The shipped config of `protocol` on virtual:`channel`, with per-section overrides."""
    path = CONFIG_OF[protocol]
    doc = tomllib.loads(path.read_text(encoding="utf-8"))
    doc = copy.deepcopy(doc)
    doc["bus"]["channel"] = f"virtual:{channel}"
    doc["drives"].update(RIG_DRIVES)
    # Each rig keeps its latched e-stop in a directory of its own unless a test shares one.
    doc.setdefault("service", {})["state_dir"] = tempfile.mkdtemp(prefix="ppf-state-")
    for section, values in overrides.items():
        doc.setdefault(section, {}).update(values)
    return config_from_document(doc, str(path), path.parent)


def start_rig(protocol: Protocol = "cia402", **overrides: dict[str, Any]) -> Rig:
    """Sim, service and client up; the client already sees the service's liveliness token."""
    channel = f"ppf-svc-{uuid.uuid4().hex[:12]}"
    config = service_config(channel, protocol, **overrides)
    spy = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    initial_steer = None
    if protocol == "elmo":
        initial_steer = homing_start_steer(config.hw)  # homes in about a second
    sim = SimUndercarriage(
        config.hw,
        can.Bus(interface="virtual", channel=channel),
        own_bus=True,
        initial_steer=initial_steer,
    ).start()
    port = free_port()
    service = DriverService(config, zenoh_config=loopback_config(listen_port=port))
    try:
        service.start()
    except BaseException:
        sim.stop()
        spy.shutdown()
        raise
    client = PpfClient(loopback_config(connect=[port]), source="pytest")
    telemetry = Telemetry()
    rig = Rig(config, service, sim, client, spy, telemetry, channel, port, protocol)
    try:
        client.subscribe_odom(telemetry.on_odom)
        client.subscribe_state(telemetry.on_state)
        assert client.wait_alive(DEADLINE), "the client never saw the service's token"
        wait_for(lambda: telemetry.last_odom() is not None, "the first ppf/odom message")
        wait_for(lambda: telemetry.last_state() is not None, "the first ppf/state message")
        # Elmo: the steers finish the P-controller move to zero after homing.
        wait_for(rig.standing, "the base to stand still after the start-up")
    except BaseException:
        rig.close()
        raise
    return rig
