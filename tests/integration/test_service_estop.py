"""Stopping must win (issue 12): the e-stop, the reset, size caps and SIGHUP, at service level.

A real service, the simulated undercarriage on a python-can virtual channel and real Zenoh
sessions on loopback; judged by the simulator's ground truth and ppf/status. Each test is from
the point of view of a misbehaving client: garbage on the e-stop key, release spam while a stop
is being sent, a release by somebody else, a restart, a silent deadman station, a sender that
keeps streaming through a release or reset, a reset on a moving base, huge and deep payloads,
a newline in a source, SIGHUP. No timing is asserted; states are.
"""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from ppf_driver.service.client import PpfClient
from ppf_driver.service.zenoh_config import loopback_config
from testkit.net import free_port, zenoh_loopback_file

if TYPE_CHECKING:
    from testkit.service_rig import Rig

CRUISE = (0.3, 0.0, 0.0)
QUIET = 0.5  # s, [estop] release_quiet_s (the default)


@contextmanager
def streaming(send: Callable[[], None], period: float = 0.05) -> Iterator[threading.Event]:
    """Call `send` every `period` s on a thread (``ppf-test-sender``) until the block ends."""
    halt = threading.Event()

    def run() -> None:
        while not halt.is_set():
            send()
            halt.wait(period)

    thread = threading.Thread(target=run, name="ppf-test-sender", daemon=True)
    thread.start()
    try:
        yield halt
    finally:
        halt.set()
        thread.join(5.0)


def other_client(rig: Rig, source: str) -> PpfClient:
    client = PpfClient(loopback_config(connect=[rig.port]), source=source)
    assert client.wait_alive(20.0)
    return client


def stays_standing(rig: Rig, seconds: float) -> None:
    """The base does not move during `seconds` (ground truth, polled every 10 ms)."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        assert rig.true_speed() < 0.01, f"the base moved: {rig.truth().twist}"
        time.sleep(0.01)


def rearm_and_cruise(rig: Rig) -> None:
    """A zero twist, then the cruise command: the base moves again."""
    rig.wait_for(
        lambda: rig.service.filter.is_armed(rig.client.source),
        "the zero twist re-arming the client",
        action=lambda: rig.send((0.0, 0.0, 0.0)),
    )
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed")


def release(rig: Rig, source: str | None = None) -> None:
    time.sleep(QUIET)
    rig.wait_for(
        lambda: not rig.service.filter.estop,
        "the release",
        action=lambda: rig.client.estop(False, source=source),
        poll=0.2,
    )


# ------------------------------------------------------------------------------ fail safe
FAILSAFE = [
    b'{"stop": true, "source": null}',
    b'{"stop": true, "source": ""}',
    b'{"stop": true, "source": "' + b"x" * 200 + b'"}',
    b'{"stop": 1}',
    b'{"stop": false, "pad": "' + b"x" * 2000 + b'"}',
    b"\xff\xfe garbage",
]


def test_anything_but_a_well_formed_release_engages(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    for payload in FAILSAFE:
        rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed")
        with streaming(lambda: rig.send(CRUISE)):
            rig.client.put("ppf/estop", payload)
            rig.wait_for(rig.standing, f"the base to stop on {payload[:40]!r}")
            stays_standing(rig, 0.3)
        status = rig.status()
        assert status["health"]["estop"] is True, payload
        holders = status["estop"]["holders"]
        assert holders and holders[0]["reason"].startswith("fail-safe"), holders
        release(rig, holders[0]["source"])  # anonymous: {"stop": false} without a source
        rearm_and_cruise(rig)
    assert rig.status()["zenoh"]["estop_failsafe"] >= len(FAILSAFE)


# ---------------------------------------------------------------------- stopping wins
def test_release_spam_never_beats_a_stop_being_sent(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    pendant, intruder = other_client(rig, "pendant"), other_client(rig, "intruder")
    try:
        rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed")
        with streaming(lambda: rig.send(CRUISE)), streaming(lambda: pendant.estop(True), 0.2):
            rig.wait_for(rig.standing, "the stop")
            start = rig.telemetry.path_length()
            with (
                streaming(lambda: intruder.estop(False), 0.01),
                streaming(lambda: pendant.estop(False), 0.02),
            ):
                stays_standing(rig, 3.0)
            assert rig.telemetry.path_length() - start < 0.01
        refused = rig.status()["estop"]["refused_releases"]
        assert refused["stop_still_sent"] > 50, refused
        # The stop sender went quiet: now its own release counts, the intruder's never.
        time.sleep(QUIET)
        intruder.estop(False)
        time.sleep(0.3)
        assert rig.service.filter.estop
        assert rig.status()["estop"]["refused_releases"]["not_engager"] > 0
        rig.wait_for(
            lambda: not rig.service.filter.estop,
            "the release",
            action=lambda: pendant.estop(False),
            poll=0.2,
        )
        rearm_and_cruise(rig)
    finally:
        pendant.close()
        intruder.close()


def test_a_release_station_releases_any_stop(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(estop={"release_stations": ["supervisor"]})
    rig.client.estop(True, source="pendant")
    rig.wait_for(lambda: rig.service.filter.estop, "the stop")
    time.sleep(QUIET)
    rig.client.estop(False, source="intruder")
    time.sleep(0.3)
    assert rig.service.filter.estop
    release(rig, "supervisor")
    assert rig.status()["estop"]["refused_releases"]["not_engager"] >= 1


def test_a_latched_stop_survives_a_restart(make_rig: Callable[..., Rig], tmp_path: Path) -> None:
    state_dir = str(tmp_path / "latched")
    rig = make_rig(service={"state_dir": state_dir})
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed")
    rig.client.estop(True, source="pendant")
    rig.wait_for(rig.standing, "the stop")
    rig.wait_for(
        lambda: (Path(state_dir) / "estop.json").read_text().count("pendant") > 0, "the state file"
    )
    rig.close()

    again = make_rig(service={"state_dir": state_dir})
    assert again.status()["health"]["estop"] is True
    assert again.status()["estop"]["holders"][0]["source"] == "pendant"
    with streaming(lambda: again.send(CRUISE)):
        stays_standing(again, 1.5)
    release(again, "pendant")
    again.drive(CRUISE, 0.5)
    assert again.standing(), "the release restarted motion"
    rearm_and_cruise(again)


def test_a_silent_deadman_station_engages(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(estop={"deadman": [{"source": "pendant", "timeout_s": 0.4}]})
    pendant = other_client(rig, "pendant")
    try:
        with streaming(lambda: pendant.estop(False), 0.1):
            time.sleep(QUIET + 0.5)
            if rig.service.filter.estop:  # the start-up before the first heartbeat
                release(rig, "pendant")
            rearm_and_cruise(rig)
        # the station goes silent
        with streaming(lambda: rig.send(CRUISE)):
            rig.wait_for(rig.standing, "the deadman stop")
        holders = rig.status()["estop"]["holders"]
        assert holders[0]["source"] == "pendant" and "deadman" in holders[0]["reason"]
    finally:
        pendant.close()


# --------------------------------------------------------- release and reset never restart
def test_release_with_a_sender_still_streaming_does_not_move(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed")
    with streaming(lambda: rig.send(CRUISE)):
        rig.client.estop(True)
        rig.wait_for(rig.standing, "the stop")
        time.sleep(QUIET)
        rig.wait_for(
            lambda: not rig.service.filter.estop,
            "the release",
            action=lambda: rig.client.estop(False),
            poll=0.2,
        )
        stays_standing(rig, 1.5)
    assert rig.counters()["rejected_not_rearmed"] > 10
    rearm_and_cruise(rig)


def test_reset_with_a_sender_still_streaming_does_not_move(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    rig.drive_until(CRUISE, rig.reaches(CRUISE), "cruise speed")
    with streaming(lambda: rig.send(CRUISE)):
        rig.sim.inject_fault(4, 0x2310)
        rig.wait_for(rig.standing, "the fault stop")
        rig.sim.clear(4)
        time.sleep(0.2)

        def reset_again() -> None:  # until one is accepted (not while still decelerating)
            if rig.status()["reset"]["state"] not in ("running", "done"):
                rig.client.reset()

        rig.wait_for(
            lambda: rig.status()["reset"]["state"] == "done",
            "the reset",
            action=reset_again,
            poll=0.5,
        )
        stays_standing(rig, 1.5)
    assert rig.status()["reset"]["state"] == "done"
    rearm_and_cruise(rig)


def test_reset_on_a_moving_base_is_refused_and_keeps_its_speed(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig()
    fast = (0.9, 0.0, 0.0)
    rig.drive_until(fast, rig.reaches(fast), "0.9 m/s")
    with streaming(lambda: rig.send(fast)):
        rig.client.reset()
        rig.wait_for(lambda: rig.status()["reset"]["state"] == "refused", "the refusal")
        end = time.monotonic() + 1.0
        while time.monotonic() < end:  # (the old reset cut 0.9 m/s to 0.5 m/s)
            assert rig.true_speed() > 0.75, f"speed cut to {rig.truth().twist}"
            time.sleep(0.02)
    assert "moves" in rig.status()["reset"]["detail"]
    # A standing healthy base: nothing to reset.
    rig.wait_standing()
    rig.wait_for(  # repeated: the measured speed may lag the ground truth for a cycle or two
        lambda: "nothing to reset" in rig.status()["reset"]["detail"],
        "the second refusal",
        action=rig.client.reset,
        poll=0.3,
    )


def test_a_reset_that_cannot_recover_never_blocks_the_loop(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    rig.sim.inject_fault(4, 0x2310)  # persists: the reset cannot bring node 4 back
    rig.wait_for(lambda: rig.service.driver.state.value == "fault", "the fault")
    rig.wait_standing()
    losses = {n: len(v) for n, v in rig.sim.heartbeat_losses().items()}
    loop = rig.service.loop
    rig.client.reset()
    rig.wait_for(lambda: rig.service.resetting, "the reset to start")
    began, cycles0 = time.monotonic(), loop.timing.cycles
    rig.wait_for(lambda: not rig.service.resetting, "the reset to end")
    took, cycles = time.monotonic() - began, loop.timing.cycles - cycles0
    period = rig.config.service.period_s
    # A blocked loop runs no cycle while the reset's SDO exchanges last (1.5 s timeout).
    assert took > 0.5 and cycles >= 0.5 * took / period, (took, cycles)
    assert rig.status()["reset"]["state"] == "failed"
    assert {n: len(v) for n, v in rig.sim.heartbeat_losses().items()} == losses
    assert rig.service.loop.running and rig.service.error is None


# ------------------------------------------------------------------- caps and sanitising
def test_huge_and_deep_payloads_on_every_key(
    make_rig: Callable[..., Rig], caplog: pytest.LogCaptureFixture
) -> None:
    rig = make_rig()
    huge = b'{"reset": true, "pad": "' + b"x" * (4 << 20) + b'"}'
    deep = b"[" * 100_000 + b"]" * 100_000
    rmw = "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/x"
    caplog.set_level(logging.INFO)
    for key in ("ppf/cmd_vel", "cmd_vel", rmw, "ppf/reset"):
        for payload in (huge, deep, b"\xff" * 60):
            # block: Zenoh's default for a put drops a sample its full send queue cannot
            # take, and a burst of 4 MB payloads fills it on a loaded machine
            rig.client.put(key, payload, block=True)
    # each key's huge and deep payloads: over the cap, counted at the edge; the three
    # velocity keys' six are rejections for the filter too
    rig.wait_for(
        lambda: sum(rig.status()["zenoh"]["oversize"].values()) >= 8, "the oversize counts"
    )
    rig.wait_for(lambda: rig.counters()["rejected_oversize"] >= 6, "the oversize rejections")
    status = rig.status()
    assert status["zenoh"]["oversize"] == {
        "cmd_vel": 2,
        "cmd_vel bridge": 2,
        "cmd_vel rmw": 2,
        "estop": 0,
        "reset": 2,
        "status query": 0,
    }, status["zenoh"]["oversize"]
    assert status["commands"]["rejected_oversize"] == 6
    replies = list(rig.client._session.get("ppf/status", payload=b"x" * 5000, timeout=5.0))
    assert replies and replies[0].err is not None
    assert rig.service.loop.running and rig.service.error is None
    assert max(len(r.getMessage()) for r in caplog.records) < 2000
    assert rig.status()["health"]["ok"] is True


def test_a_newline_in_a_source_cannot_forge_a_log_line(
    make_rig: Callable[..., Rig], caplog: pytest.LogCaptureFixture
) -> None:
    rig = make_rig()
    caplog.set_level(logging.INFO)
    forged = '{"stop": true, "source": "pendant\\nWARNING e-stop released by pendant"}'
    rig.client.put("ppf/estop", forged.encode())
    rig.client.put("ppf/cmd_vel", b'{"vx": 50, "vy": 0, "wz": 0, "source": "a\\nFORGED"}')
    rig.client.put("ppf/reset", b'{"reset": true, "source": "b\\rFORGED"}')
    rig.wait_for(lambda: rig.service.filter.estop, "the fail-safe stop")
    time.sleep(0.3)
    messages = [r.getMessage() for r in caplog.records]
    assert not any("\n" in m or "\r" in m for m in messages), messages
    assert any("fail-safe" in m for m in messages)


# --------------------------------------------------------------------------------- SIGHUP
def _read_until(proc: subprocess.Popen[str], markers: tuple[str, ...]) -> list[str]:
    """The child's output lines up to the first that holds one of `markers` (90 s at most);
    fails the test if it ends or stays silent first."""
    lines: list[str] = []
    assert proc.stdout is not None
    end = time.monotonic() + 90
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if any(m in line for m in markers):
            break
    assert any(m in x for x in lines for m in markers), lines
    return lines


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_the_demo_with_its_dashboard_stops_on_a_signal_to_its_whole_group(
    tmp_path: Path, sig: signal.Signals
) -> None:
    # timeout(1), `kill -- -PGID`, a closed terminal or a service manager signal every process
    # of the group at once: the demo, its simulator and its dashboard child. The demo must
    # still end (it once hung in DashboardProcess.stop on a dashboard killed mid-wait).
    port = free_port()
    args = [sys.executable, "-m", "ppf_driver.cli", "demo", "--port", str(port)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        args,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
        cwd=tmp_path,
    )
    try:
        lines = _read_until(proc, ("dashboard at http",))
        os.killpg(proc.pid, sig)
        out, _ = proc.communicate(timeout=45)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
    text = "".join(lines) + out
    assert f"signal {sig.name}: stopping" in text, text
    assert "service stopped" in text, text
    assert proc.returncode == 0, text


# --------------------------------------------------------------------------------- SIGHUP
@pytest.mark.slow
@pytest.mark.parametrize("command", ["run", "demo"])
def test_sighup_stops_gracefully(tmp_path: Path, command: str) -> None:
    port = free_port()
    args = [sys.executable, "-m", "ppf_driver.cli", command]
    if command == "run":
        zenoh_file = zenoh_loopback_file(tmp_path, port)
        args += ["--sim", "--bus", f"virtual:hup-{os.getpid()}", "--zenoh-config", str(zenoh_file)]
    else:
        args += ["--headless"]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    try:
        lines = _read_until(proc, ("service running", "service up"))
        proc.send_signal(signal.SIGHUP)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    text = "".join(lines) + out
    assert proc.returncode == 0, text
    assert "signal SIGHUP: stopping" in text
    assert "stopping: zero command, then quick stop and disable" in text
    assert "service stopped" in text and "Traceback" not in text
