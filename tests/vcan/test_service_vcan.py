"""The service and the simulated undercarriage as separate processes on a real SocketCAN vcan0.

    simulated undercarriage process  <-- vcan0 -->  ppf-driver run --bus socketcan:vcan0
                                           ^                        ^ Zenoh, tcp/127.0.0.1
                           independent observer (this test)  ---- PpfClient (this test)

An observer with its own socketcan bus records every frame (and writes a candump-style
``.log`` into ``vm_out_dir``) and checks, from the wire alone: one SYNC per cycle at the
configured period, set points to all eight drives every cycle, TPDO answers from all eight, a
Zenoh command changing the set points, a SIGKILLed service making the drives quick-stop on
their own heartbeat consumer, a dead drive putting the service into its fault stop (and the
``{prefix}/reset`` command bringing it back). Each check prints a ``[vcan] CHECK`` line with
what it measured.

Run on a Linux machine with vcan0 up (``sudo modprobe vcan; sudo ip link add dev vcan0 type
vcan; sudo ip link set up vcan0``): ``.venv/bin/python -m pytest -m vcan tests/vcan``; on a
kernel without CAN inside the VM: ``python -m tests.vm.run -- env PPF_REQUIRE_VCAN=1
.venv/bin/python -m pytest -q -p no:cacheprovider -m vcan tests/vcan``.

Under the VM's software emulation (TCG) Python and numpy run ~20-250x slower: one PPF
controller step takes 17-40 ms on the numpy backend instead of ~0.5 ms (about 3.5 ms on the
compiled one, which the guest compiles once per VM run into its tmpfs, see tests/vm/harness.py;
the service's whole cycle took 15 ms (CiA 402) and 24 ms (Elmo) at the median there at 10 Hz,
after the cuts of issue 18: 69 and 128 ms before),
one physics tick of the simulator ~10 ms instead of ~45 us, and the host's load comes on top.
There the loop runs at the fastest of 10, 5, 4, 2.5, 2, 1.25, 1 Hz whose period is at least
2.5 numpy controller steps as timed in the test process at start (PPF_VCAN_RATE_HZ overrides), the
simulator on a 100 ms clock (20 ms physics steps), the service's supervision times are relaxed
and its steering servo, rho law and ICM law time-scaled to the slow period (see
`_service_overrides`); on a real machine the packaged defaults and 50 Hz apply.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from tests.vcan import rig
from tests.vcan.rig import EMULATED, BusObserver, Frame, Proc

pytestmark = [pytest.mark.vcan, pytest.mark.timeout(1200)]

#: Loop rates tried under emulation, fastest first (Hz). 10 Hz where the numpy step is at most
#: 40 ms (the CI's emulation: 17-40 ms), slower on a machine slower or busier than that.
EMULATED_RATES = (10.0, 5.0, 4.0, 2.5, 2.0, 1.25, 1.0)
#: The period must be at least this many numpy controller steps: the service's whole cycle
#: costs about one step under emulation (15-24 ms p50 against a 17-40 ms step), its p99 about
#: two (38-52 ms at 10 Hz); the rest of the period is the simulator's and the host's.
STEPS_PER_PERIOD = 2.5


#: The controller backend the service runs (resolved like the service resolves `auto`).
CALIBRATION_BACKEND = "not calibrated"


def _controller_step_s(steps: int = 12) -> float:
    """Median time of one PPF controller step on the numpy backend in this process (s): the
    gauge of the machine's speed now. numpy's, whatever backend the service runs: numpy
    call overhead and Python, as most of the service's cycle (drive supervision, CAN,
    telemetry), while the compiled step is too short to time well under emulation."""
    import numpy as np

    from ppf_driver.core.backend import resolve_backend
    from ppf_driver.core.base_controller import BaseController
    from ppf_driver.core.controllers import ControllerBackend
    from ppf_driver.service.config import load_config

    global CALIBRATION_BACKEND
    cfg = load_config(None)
    CALIBRATION_BACKEND = resolve_backend(cfg.controller.backend).value
    uc = cfg.hw.undercarriage
    params = cfg.controller.replace(backend=ControllerBackend.NUMPY)
    ctl = BaseController(uc, params, cfg.service.controller)
    steer = np.array(uc.neutral_steer)
    ctl.reset(steer)
    times = []
    for k in range(steps):
        t = time.perf_counter()
        ctl.step(np.array([0.2, 0.05 * (k % 3), 0.1]), steer, 0.02)
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def _choose_rate() -> tuple[float, float | None]:
    """(loop rate Hz, measured controller step s or None). 50 Hz on a real machine; under
    emulation the fastest of EMULATED_RATES whose period is >= STEPS_PER_PERIOD controller
    steps. PPF_VCAN_RATE_HZ overrides (the step is still timed, for the record)."""
    if not EMULATED:
        return (float(os.environ.get("PPF_VCAN_RATE_HZ") or 50.0)), None
    step = _controller_step_s()
    if os.environ.get("PPF_VCAN_RATE_HZ"):
        return float(os.environ["PPF_VCAN_RATE_HZ"]), step
    for rate in EMULATED_RATES:
        if 1.0 / rate >= STEPS_PER_PERIOD * step:
            return rate, step
    return EMULATED_RATES[-1], step


RATE_HZ, CALIBRATION_STEP_S = _choose_rate()
PERIOD_S = 1.0 / RATE_HZ
#: Median SYNC period must be within this fraction of the configured one (under emulation the
#: service's own cycle takes 15-25 ms at the median, up to ~50 ms p99, and the host's load
#: comes on top).
PERIOD_TOLERANCE = 0.25 if EMULATED else 0.10
#: Start-up allowances (imports alone take ~15 s under emulation).
SIM_START_S = 120.0
SERVICE_START_S = 180.0
STEER_NODES = (1, 3, 5, 7)
DRIVE_NODES = (2, 4, 6, 8)
NODES = STEER_NODES + DRIVE_NODES
#: The drives' host heartbeat consumer time in the test configuration (ms).
HOST_HEARTBEAT_TIMEOUT_MS = max(3000, round(4000 * PERIOD_S)) if EMULATED else 250
#: The host heartbeat: 0x700 + [bus] host_node_id (127 in the shipped profiles).
HOST_HEARTBEAT = 0x77F
#: Velocity command of the tests (m/s, pure vx: every wheel rolls at vx / r).
VX = 0.2
#: Below this |velocity| (counts/s) a drive counts as stopped (sim_backend STANDSTILL_COUNTS).
STANDSTILL = 50


def _service_overrides() -> dict[str, dict[str, object]]:
    """Configuration of the test: the packaged one, relaxed for emulation.

    Under emulation also time-scaled: the steering servo, the rho law and the ICM law are
    second-order laws integrated once per cycle (u += dt * (k*e - c*u) / m), stable only
    above ~17 Hz with the packaged gains (`ppf_driver.core.stability`, which the service
    checks at start; below, the steering runs into a +-max_rate limit cycle and the ICM
    rings). With s = period / 20 ms, mass * s^2 and damping * s make one slow cycle do
    exactly what one 50 Hz cycle does (the base just responds s times slower).
    """
    from ppf_driver.service.config import load_config

    drives: dict[str, object] = {"host_heartbeat_timeout_ms": HOST_HEARTBEAT_TIMEOUT_MS}
    service: dict[str, object] = {"start_timeout_s": 150.0}
    out: dict[str, dict[str, object]] = {"drives": drives, "service": service}
    if EMULATED:
        drives |= {
            "sdo_timeout_s": 2.0,
            "state_timeout_s": 3.0,
            "steer_heartbeat_timeout_ms": max(4000, round(5000 * PERIOD_S)),
            "drive_heartbeat_timeout_ms": max(4000, round(5000 * PERIOD_S)),
            "pdo_max_missed": 3,
            # below the period: only the previous SYNC's answers are judged, once this old
            "pdo_answer_timeout_s": round(750.0 * PERIOD_S) / 1000.0,
        }
        service |= {"telemetry_divisor": 2}
        scale = max(1.0, PERIOD_S / 0.02)
        if scale > 1.0:
            packaged = load_config(None)
            servo = packaged.hw.undercarriage.steer_servo
            ctl = packaged.controller
            out["undercarriage.steer_servo"] = {
                "virtual_mass": servo.virtual_mass * scale**2,
                "damping": servo.damping * scale,
            }
            out["controller"] = {
                "rho_mass": ctl.rho_mass * scale**2,
                "rho_damping": ctl.rho_damping * scale,
                # the ICM law too (explicit Euler: unstable once period * k_v / m > 1)
                "m": ctl.m * scale**2,
                "k_v": ctl.k_v * scale,
            }
    return out


def _child_env() -> dict[str, str]:
    env = {"PYTHONUNBUFFERED": "1"}
    if EMULATED:
        # QEMU's TCG emulates AVX2 slower than SSE: numpy's SSE kernels are ~1.4x faster there.
        env["NPY_DISABLE_CPU_FEATURES"] = "X86_V3"
    return env


# ------------------------------------------------------------------------------ reporting
@pytest.fixture
def say(capsys: pytest.CaptureFixture[str]) -> Iterator[Any]:
    """Print a line to the terminal even under pytest -q (the CI log shows every check)."""

    def _say(text: str) -> None:
        with capsys.disabled():
            sys.stdout.write(f"\n[vcan] {text}")
            sys.stdout.flush()

    yield _say
    with capsys.disabled():
        sys.stdout.write("\n")


# ------------------------------------------------------------------------------ the rig
@dataclass
class Rig:
    """The processes and the observer of one test."""

    out: Path
    name: str
    observer: BusObserver
    config: Path
    zenoh_config: Path
    zenoh_port: int
    sim: Proc | None = None
    service: Proc | None = None
    client: Any = None
    states: list[dict[str, Any]] = field(default_factory=list)
    _sims: int = 0

    def start_sim(self, *, control: bool = False, timeout_s: float = SIM_START_S) -> Proc:
        """Start the simulated undercarriage; return once all eight drives booted.

        control=False: ``ppf-driver sim --bus socketcan:vcan0``; control=True: the same
        simulator with commands on stdin (`tests.vcan.sim_process`, fault injection now).
        """
        self._sims += 1
        since = time.time()
        bus = f"socketcan:{self.observer.channel}"
        if control:
            argv = [sys.executable, "-m", "tests.vcan.sim_process", "--bus", bus]
            clock = ["--tick-s", "0.1", "--physics-dt-s", "0.02"]
            ready = r"^ready "
        else:
            argv = [*rig.ppf_driver_command(), "sim", "--bus", bus]
            clock = ["--tick", "0.1", "--physics-dt", "0.02"]
            ready = r"^ppf-driver sim: 8 drives"
        argv += ["--config", str(self.config)]
        if EMULATED:
            argv += clock
        sim = Proc(
            f"sim{self._sims}",
            argv,
            self.out / f"{self.name}.sim{self._sims}.txt",
            env=_child_env(),
            stdin=control,
        )
        self.sim = sim
        if sim.wait_line(ready, timeout_s) is None:
            pytest.fail(f"the simulator did not start within {timeout_s} s:\n{sim.tail()}")

        def booted(frames: list[Frame]) -> bool:
            seen = {rig.node_of(f.can_id, 0x700) for f in frames if f.data[:1] == b"\x00"}
            return set(NODES) <= seen

        assert self.observer.wait_until(booted, 10.0, since), "no boot-up message of all drives"
        return sim

    def start_service(self, timeout_s: float = SERVICE_START_S) -> Proc:
        """Start ``ppf-driver run``; return once it is alive on Zenoh and sends SYNCs."""
        from ppf_driver.service.client import PpfClient
        from ppf_driver.service.zenoh_config import loopback_config

        since = time.time()
        argv = [
            *rig.ppf_driver_command(),
            "run",
            "--config",
            str(self.config),
            "--bus",
            f"socketcan:{self.observer.channel}",
            "--zenoh-config",
            str(self.zenoh_config),
            "--rate",
            f"{RATE_HZ:g}",
        ]
        self.service = svc = Proc(
            "service", argv, self.out / f"{self.name}.service.txt", env=_child_env()
        )
        if self.client is None:
            self.client = PpfClient(loopback_config(connect=[self.zenoh_port]), source="vcan-test")
            self.client.subscribe_state(self.states.append)
        line = svc.wait_line(r"service running|start-up failed", timeout_s)
        if line is None or "failed" in line:
            pytest.fail(f"the service did not start within {timeout_s} s:\n{svc.tail()}")
        if not self.client.wait_alive(60.0):
            pytest.fail(f"no liveliness token of the service on Zenoh:\n{svc.tail()}")
        ok = self.observer.wait_until(lambda fr: len(rig.sync_times(fr)) >= 5, 60.0, since)
        assert ok, f"the service sends no SYNC:\n{svc.tail()}"
        return svc

    def latest_state(self) -> dict[str, Any] | None:
        return self.states[-1] if self.states else None

    def diagnostics(self) -> str:
        parts = [p.tail() for p in (self.sim, self.service) if p is not None]
        return "\n".join(parts)


@pytest.fixture
def make_rig(
    request: pytest.FixtureRequest, vcan_channel: str, vm_out_dir: Path, tmp_path: Path
) -> Iterator[Rig]:
    name = request.node.name
    port = rig.free_port()
    r = Rig(
        out=vm_out_dir,
        name=name,
        observer=BusObserver(
            vcan_channel, vm_out_dir / f"{name}.candump.log", 0.2 if EMULATED else 0.05
        ),
        config=rig.write_service_config(tmp_path / "ppf.toml", _service_overrides()),
        zenoh_config=rig.write_zenoh_config(tmp_path / "zenoh.json5", port),
        zenoh_port=port,
    )
    try:
        yield r
    finally:
        if r.client is not None:
            r.client.close()
        for p in (r.service, r.sim):
            if p is not None:
                p.stop()
        r.observer.close()


class Teleop:
    """Sends the same twist at 10 Hz from a thread (the command filter's stale timeout is 0.5 s)."""

    def __init__(self, client: Any, twist: tuple[float, float, float]):
        self._client, self.twist = client, twist
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="teleop", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            self._client.send_twist(*self.twist)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


def _expected_drive_counts(config: Path, vx: float) -> dict[int, float]:
    """|target velocity| (counts/s) of each drive motor for a pure vx twist at steady state."""
    from hw.config import MotorKind, load_hw_config

    hw = load_hw_config(config)
    gear = hw.motors.drive_gear
    rolling = abs(vx) / hw.undercarriage.wheel_radius  # rad/s, every wheel
    return {
        mc.node_id: rolling * float(gear[mc.wheel]) * mc.counts_per_rad
        for mc in hw.drives.motors
        if mc.kind is MotorKind.DRIVE
    }


def _check_log(observer: BusObserver, say: Any) -> None:
    """The candump log of the run parses back with can.LogReader, frame for frame."""
    import can

    written = observer.stop_log()
    seen = observer.frames()
    back = list(can.LogReader(str(observer.log_path)))
    assert written > 0
    assert len(back) == written, f"{observer.log_path}: {len(back)} frames read, {written} written"
    for f, m in zip(seen[:written], back, strict=True):
        assert (m.arbitration_id, bytes(m.data)) == (f.can_id, f.data)
        assert m.channel == observer.channel
    say(
        f"CHECK candump log: {written} frames in {observer.log_path.name}, read back with "
        "can.LogReader (ids and data match)"
    )


def _wait_drive_chain(r: Rig, want: str, timeout_s: float) -> dict[str, Any] | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        st = r.latest_state()
        if st is not None and st.get("drive_chain") == want:
            return st
        time.sleep(0.1)
    return None


def _settled_on(split: Any, expected: dict[int, float]) -> Any:
    """Predicate on frames: the last 3 cycles (split by `split`, rig.cycles or
    rig.interpreter_cycles) carry drive set points within 10 % of `expected` (|counts/s|)."""

    def settled(fr: list[Frame]) -> bool:
        last = split(fr)[-3:]
        return len(last) == 3 and all(
            abs(abs(cy.setpoints.get(n, [(0, 0)])[-1][1]) - e) <= 0.1 * e
            for cy in last
            for n, e in expected.items()
        )

    return settled


def _every_drive_sent_emcy_8130(fr: list[Frame]) -> bool:
    """Predicate on frames: EMCY 0x8130 (host heartbeat lost) from each of the eight drives."""
    codes = rig.emcy_codes(fr, NODES)
    return all(0x8130 in codes[n] for n in NODES)


def _kill_service(r: Rig) -> float:
    """SIGKILL the service process (no clean-up of any kind); returns when (time.time())."""
    t_kill = time.time()
    assert r.service is not None
    r.service.kill(signal.SIGKILL)
    r.service.popen.wait(30)
    return t_kill


def _wait_for_every_emcy_8130(r: Rig, since: float) -> bool:
    """Wait (consumer time + 30 s at most) for EMCY 0x8130 from all eight drives."""
    timeout = 30.0 + HOST_HEARTBEAT_TIMEOUT_MS / 1e3
    return r.observer.wait_until(_every_drive_sent_emcy_8130, timeout, since)


ELMO_CONFIG = Path(__file__).resolve().parents[2] / "config" / "care-o-bot-3-elmo.toml"
#: The Elmo test's homing switches sit this far (rad) before the simulator's start angles (the
#: neutral ones) in the search direction: the homing turns 0.5 s unarmed (about 0.5 rad), arms,
#: finds them soon after, then turns back to encoder 0 (the neutral heading).
ELMO_SWITCH_BEFORE_START = 0.8


def _elmo_overrides() -> dict[str, dict[str, object]]:
    """The shipped Elmo profile with the test's relaxations, its homing offsets moved so that
    the switches are just ahead of where `ppf-driver sim` starts the steers."""
    import numpy as np

    from hw.config import load_hw_config

    hw = load_hw_config(ELMO_CONFIG)
    assert hw.drives.elmo is not None
    m = hw.num_wheels
    start = np.asarray(hw.undercarriage.neutral_steer, dtype=np.float64)
    switch = start + np.sign(hw.drives.elmo.homing_rate) * ELMO_SWITCH_BEFORE_START
    # the reference's convention: heading = neutral + encoder angle (the sim places it so)
    motor, _ = hw.motors.motor_from_wheel(switch - start, np.zeros(m))
    cpr = np.array([mc.counts_per_rad for mc in hw.drives.motors[:m]])
    out = _service_overrides()
    out["drives"] = dict(out["drives"]) | {
        "homing_offsets": [round(float(v)) for v in motor * cpr],
        "homing_timeout_s": 120.0 if EMULATED else 15.0,
    }
    return out


# ------------------------------------------------------------------------------ phases
def _check_idle_cycles(r: Rig, say: Any, n_cycles: int) -> None:
    """CiA 402, idle: one SYNC per period, one RPDO1 (controlword 0x000F, standstill) to each
    of the eight drives per cycle, TPDO1 + TPDO2 answers from all eight to every SYNC."""
    since = time.time()
    ok = r.observer.wait_until(lambda fr: len(rig.sync_times(fr)) > n_cycles, 300.0, since)
    assert ok, f"fewer than {n_cycles} SYNCs observed:\n{r.diagnostics()}"
    frames = r.observer.frames(since)
    _check_sync_period(r, say, frames, "")
    cyc = rig.cycles(frames)
    assert len(cyc) >= n_cycles
    bad = [
        (k, {n: len(v) for n, v in cy.setpoints.items()})
        for k, cy in enumerate(cyc)
        if sorted(cy.setpoints) != sorted(NODES) or any(len(v) != 1 for v in cy.setpoints.values())
    ]
    assert not bad, f"cycles without exactly one set point per drive: {bad[:5]}"
    enabled = all(v[0][0] == 0x000F for cy in cyc for v in cy.setpoints.values())
    assert enabled, "a set point without controlword enable operation (0x000F)"
    still = max(abs(v[0][1]) for cy in cyc for n, v in cy.setpoints.items() if n in DRIVE_NODES)
    say(
        f"CHECK set points: {len(cyc)} cycles, each with exactly one RPDO1 to each of the 8 "
        f"drives (controlword 0x000F), idle drive set points max |v| = {still} counts/s"
    )
    assert still <= STANDSTILL, f"idle, yet a drive set point of {still} counts/s"
    ans = rig.answers(frames, NODES)
    missing = ans.missing()
    lat = sorted(ans.latency) or [float("nan")]
    say(
        f"CHECK answers: {ans.syncs} SYNCs answered with TPDO1 + TPDO2 by all 8 drives; "
        f"{ans.complete_before_next_sync} complete before the next SYNC, last answer "
        f"median {lat[len(lat) // 2] * 1e3:.1f} ms, max {lat[-1] * 1e3:.1f} ms after the SYNC"
    )
    assert not missing, f"SYNCs without a TPDO answer, per node: {missing}"
    assert r.latest_state() is not None, "no ppf/state telemetry received over Zenoh"
    assert r.latest_state()["drive_chain"] == "operational"  # type: ignore[index]


def _check_sync_period(r: Rig, say: Any, frames: list[Frame], label: str) -> None:
    """The median SYNC period is the configured one (within PERIOD_TOLERANCE)."""
    stats = rig.period_stats(rig.sync_times(frames))
    say(f"CHECK {label}SYNC period: {stats.describe(PERIOD_S)}")
    loop = (r.latest_state() or {}).get("loop", {})
    say(
        f"      service loop: cycle time p50 {loop.get('cycle_p50', float('nan')) * 1e3:.1f} ms, "
        f"p99 {loop.get('cycle_p99', float('nan')) * 1e3:.1f} ms, overruns "
        f"{loop.get('overruns')}/{loop.get('cycles')} cycles; load average {os.getloadavg()}"
    )
    assert abs(stats.median - PERIOD_S) <= PERIOD_TOLERANCE * PERIOD_S, (
        f"median SYNC period {stats.median * 1e3:.2f} ms, configured {PERIOD_S * 1e3:.2f} ms "
        f"(+-{PERIOD_TOLERANCE:.0%}); the service's loop: {loop}; load {os.getloadavg()}"
    )


def _check_command_settles(r: Rig, say: Any, split: Any, label: str) -> float:
    """With the Teleop running: the set points of the four drive motors settle within 10 % of
    the pure-vx wheel speed. Returns when the command started (time.time())."""
    expected = _expected_drive_counts(r.config, VX)
    since = time.time()
    ok = r.observer.wait_until(_settled_on(split, expected), 150.0 if EMULATED else 30.0, since)
    frames = r.observer.frames(since)
    cyc = split(frames)
    last = cyc[-1].setpoints if cyc else {}
    got = {n: last.get(n, [(0, 0)])[-1][1] for n in DRIVE_NODES}
    t_settle = cyc[-3].sync_t - since if ok else float("nan")
    say(
        f"CHECK {label}Zenoh command vx={VX} m/s: drive set points {got} counts/s, expected "
        f"|v| {', '.join(f'{e:.0f}' for e in expected.values())} (+-10 %), "
        f"settled {t_settle:.2f} s after the first command"
    )
    assert ok, f"set points did not follow the command: {got} vs {expected}"
    return since


def _check_drives_follow(r: Rig, say: Any, since: float) -> None:
    """The drives' own TPDO1 velocities and the measured twist on ppf/state follow VX."""
    expected = _expected_drive_counts(r.config, VX)
    n_sync = len(rig.sync_times(r.observer.frames()))
    r.observer.wait_until(lambda fr: len(rig.sync_times(fr)) >= n_sync + 5, 60.0)
    tp1, _ = rig.latest_tpdos(r.observer.frames(since), NODES)
    moving = {n: tp1[n][1] for n in DRIVE_NODES}
    assert all(abs(v) > 0.5 * expected[n] for n, v in moving.items()), moving
    st = r.latest_state()
    assert st is not None
    vx_meas = st["twist"]["measured"][0]
    say(
        f"CHECK drives follow: TPDO1 velocities {moving} counts/s; ppf/state measured "
        f"vx = {vx_meas:.3f} m/s"
    )
    assert abs(vx_meas - VX) <= 0.25 * VX, f"measured vx {vx_meas} for a command of {VX}"


def _check_heartbeat_loss_timing(r: Rig, say: Any, t_kill: float) -> None:
    """EMCY 0x8130 from all eight drives, no earlier than the consumer time after the killed
    service's last heartbeat, and no SYNC from anyone after it."""
    ok = _wait_for_every_emcy_8130(r, t_kill)
    after = r.observer.frames(t_kill)
    host_hb = [f.t for f in r.observer.frames() if f.can_id == HOST_HEARTBEAT and not f.own]
    last_hb = host_hb[-1]  # the killed service's last heartbeat (it came before the kill)
    emcy_t = {
        rig.node_of(f.can_id, 0x80): f.t - last_hb
        for f in reversed(after)
        if rig.node_of(f.can_id, 0x80) in NODES and f.data[:2] == b"\x30\x81"
    }
    say(
        f"CHECK killed service: EMCY 0x8130 (heartbeat consumer timeout) from "
        f"{len(emcy_t)}/8 drives, {min(emcy_t.values(), default=0) * 1e3:.0f}-"
        f"{max(emcy_t.values(), default=0) * 1e3:.0f} ms after the last host heartbeat "
        f"(consumer time {HOST_HEARTBEAT_TIMEOUT_MS} ms)"
    )
    assert ok, f"not every drive reported the host heartbeat loss:\n{r.diagnostics()}"
    assert all(t >= HOST_HEARTBEAT_TIMEOUT_MS / 1e3 * 0.9 for t in emcy_t.values()), emcy_t
    assert not any(f.can_id == 0x080 and not f.data for f in after if f.t > last_hb + 0.5)


def _check_quick_stopped(r: Rig, say: Any) -> None:
    """The observer stands in for a master and sends SYNCs to read the drives' TPDOs: every
    drive at standstill in QUICK_STOP_ACTIVE or SWITCH_ON_DISABLED."""
    probe = time.time()

    def stopped(fr: list[Frame]) -> bool:
        tp1, st = rig.latest_tpdos(fr, NODES)
        return (
            len(tp1) == len(st) == len(NODES)
            and all(abs(v) < STANDSTILL for _, v in tp1.values())
            and all(s.name in ("QUICK_STOP_ACTIVE", "SWITCH_ON_DISABLED") for s in st.values())
        )

    ok = r.observer.wait_until(stopped, 60.0, probe, every=lambda: r.observer.send(0x080))
    tp1, final = rig.latest_tpdos(r.observer.frames(probe), NODES)
    say(
        "CHECK quick stop: TPDO1 velocity "
        + ", ".join(f"{n}:{v}" for n, (_, v) in sorted(tp1.items()))
        + " counts/s; states "
        + ", ".join(f"{n}:{s.value}" for n, s in sorted(final.items()))
    )
    assert ok, "the drives did not quick-stop after the service was killed"


def _check_elmo_idle_cycles(r: Rig, say: Any, n_cycles: int) -> None:
    """Elmo, idle: one SYNC per period, one JV + BG to each of the eight drives per cycle,
    a TPDO1 from each drive to every SYNC."""
    since = time.time()
    ok = r.observer.wait_until(lambda fr: len(rig.sync_times(fr)) > n_cycles, 300.0, since)
    assert ok, f"fewer than {n_cycles} SYNCs observed:\n{r.diagnostics()}"
    frames = r.observer.frames(since)
    _check_sync_period(r, say, frames, "elmo ")
    cyc = rig.interpreter_cycles(frames)
    assert len(cyc) >= n_cycles
    bad = [
        (k, cy.setpoints)
        for k, cy in enumerate(cyc)
        if sorted(cy.setpoints) != sorted(NODES)
        or any(v_list != [(1, v_list[0][1])] for v_list in cy.setpoints.values())
    ]
    assert not bad, f"cycles without exactly one JV + BG per drive: {bad[:3]}"
    ans = rig.answers(frames, NODES)
    short = {n: k for n, k in ans.tpdo1.items() if abs(k - ans.syncs) > 1}
    say(
        f"CHECK elmo set points and answers: {len(cyc)} cycles, each with one JV + BG to each "
        f"of the 8 drives; TPDO1 per drive {ans.tpdo1} for {ans.syncs} SYNCs"
    )
    assert not short, f"drives that did not answer every SYNC with a TPDO1: {short}"


def _check_elmo_heartbeat_loss(r: Rig, say: Any, t_kill: float) -> None:
    """EMCY 0x8130 from all eight Harmonicas, then motor off and NMT stopped (error
    behaviour 0x1029:1 = 2): heartbeats say 0x04."""
    ok = _wait_for_every_emcy_8130(r, t_kill)
    codes = rig.emcy_codes(r.observer.frames(t_kill), NODES)
    say(
        f"CHECK elmo killed service: EMCY 0x8130 from "
        f"{sum(0x8130 in codes[n] for n in NODES)}/8 drives"
    )
    assert ok, f"not every drive reported the host heartbeat loss:\n{r.diagnostics()}"

    def nmt_stopped(fr: list[Frame]) -> bool:
        last = {rig.node_of(f.can_id, 0x700): f.data[:1] for f in fr if len(f.data) == 1}
        return all(last.get(n) == b"\x04" for n in NODES)

    ok = r.observer.wait_until(nmt_stopped, 30.0, t_kill)
    say(f"CHECK elmo drives after the kill: NMT stopped (heartbeat 0x04) from all 8: {ok}")
    assert ok, "not every drive went to NMT stopped after the host heartbeat loss"


@dataclass(frozen=True)
class Protocol:
    """What a dead-drive test reads off the wire for one drive protocol."""

    name: str
    split: Any  # rig.cycles or rig.interpreter_cycles
    #: the fault stop's set point on the wire, the same for every drive
    stop: tuple[int, int]
    #: the enable flag of a running set point (CiA 402 controlword; Elmo: BG follows JV)
    enable: int


PROTOCOLS = {
    "cia402": Protocol("cia402", rig.cycles, (0x0002, 0), 0x000F),
    "elmo": Protocol("elmo", rig.interpreter_cycles, (1, 0), 1),
}


def _wait_moving(r: Rig, proto: Protocol) -> None:
    """Every drive motor's set point above half the commanded wheel speed."""
    expected = _expected_drive_counts(r.config, VX)

    def moving(fr: list[Frame]) -> bool:
        cyc = proto.split(fr)
        return bool(cyc) and all(
            abs(cyc[-1].setpoints.get(n, [(0, 0)])[-1][1]) > 0.5 * e for n, e in expected.items()
        )

    assert r.observer.wait_until(moving, 60.0, time.time()), r.diagnostics()


def _silence_node_3_and_check_fault_stop(r: Rig, say: Any, sim: Proc, proto: Protocol) -> None:
    """Node 3 (steer2) falls silent: within 3 cycles every set point is the fault stop; the
    service stays alive."""
    t_kill = time.time()
    sim.command("inject silent:3")
    assert sim.wait_line(r"^ok inject silent:3", 30.0), sim.tail()

    def fault_stop(fr: list[Frame]) -> bool:
        cyc = proto.split(fr)
        return len(cyc) >= 3 and all(
            sorted(cy.setpoints) == sorted(NODES)
            and all(v == [proto.stop] for v in cy.setpoints.values())
            for cy in cyc[-3:]
        )

    ok = r.observer.wait_until(fault_stop, 60.0, t_kill)
    cyc = proto.split(r.observer.frames(t_kill))
    first = next(
        (k for k, cy in enumerate(cyc) if all(v == [proto.stop] for v in cy.setpoints.values())),
        None,
    )
    t_stop = cyc[first].sync_t - t_kill if first is not None else float("nan")
    what = "quick stop (controlword 0x0002, velocity 0)" if proto.name == "cia402" else "JV 0"
    say(
        f"CHECK dead drive (node 3 silenced): all 8 set points {what} from cycle {first} "
        f"after the fault, {t_stop:.2f} s"
    )
    assert ok, f"no fault stop after node 3 died:\n{r.diagnostics()}"
    assert r.service is not None and r.service.alive, "the service died instead of stopping"


def _check_fault_reported(r: Rig, say: Any) -> None:
    """FAULT on ppf/state and on ppf/status, naming node 3."""
    st = _wait_drive_chain(r, "fault", 30.0)
    assert st is not None, f"ppf/state never reported FAULT: {r.latest_state()}"
    status = r.client.get_status(timeout=10.0)
    faults = status["health"]["faults"]
    say(
        f"CHECK FAULT reported: ppf/state drive_chain={st['drive_chain']}, ppf/status "
        f"health.drive_chain={status['health']['drive_chain']}, faults={faults[:3]}"
    )
    assert status["health"]["drive_chain"] == "fault"
    assert status["health"]["ok"] is False
    assert any("node 3" in f for f in faults), faults


def _check_live_drives_held(r: Rig, say: Any, proto: Protocol) -> None:
    """The seven live drives are held: CiA 402 out of OPERATION_ENABLED; Elmo (TPDO2 carries
    interpreter replies, no state) standing still."""
    t_detected = time.time()
    n_sync = len(rig.sync_times(r.observer.frames()))
    r.observer.wait_until(lambda fr: len(rig.sync_times(fr)) >= n_sync + 3, 60.0)
    live = [n for n in NODES if n != 3]
    if proto.name == "cia402":
        tp1, held = rig.latest_tpdos(r.observer.frames(t_detected), NODES)
        say(
            "CHECK live drives held: "
            + ", ".join(f"{n}:{held[n].value}/{tp1[n][1]}" for n in live if n in held)
        )
        assert sorted(tp1) == sorted(held) == sorted(live), (sorted(tp1), sorted(held))
        assert all(held[n].name != "OPERATION_ENABLED" for n in live), held
        return

    def standing(fr: list[Frame]) -> bool:
        tp1 = rig.latest_tpdos(fr, NODES)[0]
        return all(abs(v) < STANDSTILL for n, (_, v) in tp1.items() if n in live)

    r.observer.wait_until(standing, 60.0, t_detected)
    tp1, _ = rig.latest_tpdos(r.observer.frames(t_detected), NODES)
    say("CHECK live drives stand: TPDO1 velocity " + str({n: tp1[n][1] for n in live}))
    assert sorted(tp1) == sorted(live), sorted(tp1)
    assert all(abs(tp1[n][1]) < STANDSTILL for n in live), tp1


def _clear_and_reset(r: Rig, say: Any, sim: Proc, proto: Protocol) -> None:
    """Node 3 comes back; {prefix}/reset (repeated while refused) re-enables all eight."""
    sim.command("clear 3")
    assert sim.wait_line(r"^ok clear 3", 30.0), sim.tail()
    # node 3's own heartbeat consumer saw the host go quiet while it was dead: it quick-stops
    # and sends EMCY 0x8130 at once; let that arrive before resetting.
    time.sleep(2.0)

    def enabled(fr: list[Frame]) -> bool:
        cyc = proto.split(fr)
        chain = (r.latest_state() or {}).get("drive_chain")
        up = proto.name == "cia402" or chain == "operational"
        return (
            up
            and len(cyc) >= 3
            and all(
                sorted(cy.setpoints) == sorted(NODES)
                and all(v[0][0] == proto.enable for v in cy.setpoints.values())
                for cy in cyc[-3:]
            )
        )

    t_reset = time.time()
    deadline = time.monotonic() + 150.0
    resets = 0
    ok = False
    while not ok and time.monotonic() < deadline:
        r.client.put("ppf/reset", json.dumps({"reset": True}).encode())
        resets += 1
        ok = r.observer.wait_until(enabled, 20.0, time.time())
    st = r.latest_state()
    say(
        f"CHECK reset: {resets} reset command(s); enabled set points to all 8 "
        f"{time.time() - t_reset:.1f} s after the first, ppf/state drive_chain="
        f"{st and st.get('drive_chain')}"
    )
    assert ok, f"no recovery after {{'reset': true}}:\n{r.diagnostics()}"
    assert _wait_drive_chain(r, "operational", 10.0) is not None, r.latest_state()


# ------------------------------------------------------------------------------ tests
def test_cycles_command_and_killed_service(make_rig: Rig, say: Any) -> None:
    """SYNC/set points/answers every cycle; a Zenoh twist moves the drives; SIGKILL of the
    service makes every drive quick-stop on its heartbeat consumer."""
    r = make_rig
    t0 = time.monotonic()
    r.start_sim()
    r.start_service()
    say(
        f"service and simulator up in {time.monotonic() - t0:.1f} s "
        f"(rate {RATE_HZ:g} Hz, emulated={EMULATED}, controller step "
        f"{(CALIBRATION_STEP_S or float('nan')) * 1e3:.1f} ms (numpy) in the test process; the "
        f"service's backend {CALIBRATION_BACKEND})"
    )
    _check_idle_cycles(r, say, 40 if EMULATED else 250)
    teleop = Teleop(r.client, (VX, 0.0, 0.0))
    try:
        since = _check_command_settles(r, say, rig.cycles, "")
        _check_drives_follow(r, say, since)
        t_kill = _kill_service(r)  # SIGKILL while moving: every drive quick-stops on its own
    finally:
        teleop.stop()
    _check_heartbeat_loss_timing(r, say, t_kill)
    _check_quick_stopped(r, say)
    _check_log(r.observer, say)


def test_elmo_cycles_command_and_killed_service(make_rig: Rig, say: Any, tmp_path: Path) -> None:
    """protocol = "elmo" as separate processes: the service homes the emulated Harmonicas,
    then per SYNC one JV + BG to each of the eight drives and a TPDO1 from each; a Zenoh twist
    changes the JV set points; SIGKILL of the service makes every drive stop on its own
    heartbeat consumer (EMCY 0x8130)."""
    r = make_rig
    r.config = rig.write_service_config(tmp_path / "ppf-elmo.toml", _elmo_overrides(), ELMO_CONFIG)
    t0 = time.monotonic()
    r.start_sim()
    r.start_service()
    say(f"elmo: service (with homing) and simulator up in {time.monotonic() - t0:.1f} s")
    _check_elmo_idle_cycles(r, say, 30 if EMULATED else 150)
    teleop = Teleop(r.client, (VX, 0.0, 0.0))
    try:
        _check_command_settles(r, say, rig.interpreter_cycles, "elmo ")
        t_kill = _kill_service(r)
    finally:
        teleop.stop()
    _check_elmo_heartbeat_loss(r, say, t_kill)
    _check_log(r.observer, say)


@pytest.mark.parametrize("protocol", ["cia402", "elmo"])
def test_dead_drive_fault_stop_and_reset(
    make_rig: Rig, say: Any, tmp_path: Path, protocol: str
) -> None:
    """A drive that falls silent puts the service into its fault stop (every set point zero:
    CiA 402 quick stop, Elmo JV 0 + BG; FAULT on ppf/state and ppf/status); {prefix}/reset
    brings it back; SIGTERM then ends the service with status 0."""
    r = make_rig
    proto = PROTOCOLS[protocol]
    if protocol == "elmo":
        r.config = rig.write_service_config(
            tmp_path / "ppf-elmo.toml", _elmo_overrides(), ELMO_CONFIG
        )
    sim = r.start_sim(control=True)
    r.start_service()
    teleop = Teleop(r.client, (VX, 0.0, 0.0))
    try:
        _wait_moving(r, proto)
        _silence_node_3_and_check_fault_stop(r, say, sim, proto)
        _check_fault_reported(r, say)
        _check_live_drives_held(r, say, proto)
    finally:
        teleop.stop()
    _clear_and_reset(r, say, sim, proto)
    assert r.service is not None
    rc = r.service.stop(60.0)
    say(f"CHECK SIGTERM: the service exited with status {rc}")
    assert rc == 0, r.service.tail()
    _check_log(r.observer, say)
