"""ppf/status, the liveliness token, and `ppf-driver demo` driven from outside.

The demo runs as a subprocess (`ppf-driver demo --headless --duration 8 --zenoh-config F`,
F a loopback Zenoh file); an outside PpfClient connects to it, drives it and sees it move.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from ppf_driver.service.client import PpfClient
from ppf_driver.service.codecs import OdomMessage
from ppf_driver.service.zenoh_config import loopback_config
from testkit.net import free_port, zenoh_loopback_file

if TYPE_CHECKING:
    from testkit.service_rig import Rig


def test_status_answers_configuration_health_and_drives(rig: Rig) -> None:
    status = rig.status()
    assert status["mode"] == "running"
    cfg = status["configuration"]
    assert cfg["source"].endswith("care-o-bot-3.toml" if rig.protocol == "cia402" else "-elmo.toml")
    assert cfg["service"] == {"rate_hz": 50.0, "controller": "ppf", "telemetry_divisor": 1}
    assert cfg["bus"] == f"virtual:{rig.channel}"
    assert cfg["protocol"] == rig.protocol
    assert cfg["undercarriage"]["name"] == "care-o-bot-3"
    assert cfg["command_filter"]["stale_timeout_s"] == 0.5
    assert cfg["command_filter"]["stale_timeout"] == 0.5  # the old name, for one release
    assert cfg["zenoh"]["prefix"] == "ppf"

    health = status["health"]
    assert health["ok"] is True and health["faults"] == [] and health["estop"] is False
    assert health["drive_chain"] == "operational" and health["bus"] == "error active"
    assert health["loop"]["period"] == pytest.approx(0.02)

    drives = status["drives"]
    assert [d["node"] for d in drives] == [1, 3, 5, 7, 2, 4, 6, 8]
    assert [d["name"] for d in drives] == [f"steer{i}" for i in range(1, 5)] + [
        f"drive{i}" for i in range(1, 5)
    ]
    assert all(d["state"] == "enabled" for d in drives), drives
    assert all(0 <= d["heartbeat_age"] < 5 and 0 <= d["feedback_age"] < 5 for d in drives)
    assert set(status["commands"]) >= {"accepted", "rejected_malformed", "rejected_non_finite"}
    # the descent monitor's counters (issue 14): nothing stalled or diverged at rest
    assert status["controller"] == {
        "stalls": 0,
        "divergences": 0,
        "state": "ok",
        "guard_restarts": 0,
    }
    assert status["zenoh"]["keys"]["cmd_vel"] == "ppf/cmd_vel"

    # The snapshot follows the loop: a command shows in the counters and the cycle count grows.
    rig.wait_for(lambda: rig.status()["health"]["loop"]["cycles"] > 0, "cycles in ppf/status")
    cycles = rig.status()["health"]["loop"]["cycles"]
    rig.drive((0.1, 0.0, 0.0), 0.3)
    rig.wait_for(lambda: rig.counters()["accepted"] > 0, "the accepted count")
    assert rig.status()["health"]["loop"]["cycles"] > cycles


def test_status_is_built_by_the_loop_only_for_a_query(rig: Rig) -> None:
    """No query, no snapshot (the loop's cycles build none); each query gets one the loop
    built after the query arrived: its loop counters are newer than the last answer's."""
    first = rig.status()
    builds = rig.service._status_builds
    cycles = rig.service.loop.timing.cycles
    rig.wait_for(lambda: rig.service.loop.timing.cycles > cycles + 20, "20 cycles")
    assert rig.service._status_builds == builds  # nobody asked
    second = rig.status()
    assert rig.service._status_builds == builds + 1
    assert second["health"]["loop"]["cycles"] > first["health"]["loop"]["cycles"] + 20
    assert second["mode"] == "running" and second["health"]["ok"] is True


def test_a_flood_of_queries_reuses_a_fresh_snapshot_but_never_across_an_estop(rig: Rig) -> None:
    """Queries right after one another share a snapshot (at most one build per 0.1 s), but
    one after a change of the e-stop (or the drive chain, or the reset report) gets a new one."""
    service = rig.service
    builds = service._status_builds
    for _ in range(20):
        assert service._status()["health"]["estop"] is False
    assert service._status_builds - builds < 20
    rig.client.estop(True)
    rig.wait_for(lambda: service.filter.estop, "the e-stop engaged")
    assert service._status()["health"]["estop"] is True  # not the snapshot of just before
    assert service._status()["health"]["ok"] is True  # the chain itself stays operational


def test_status_reports_rate_and_telemetry_divisor(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(service={"rate_hz": 100.0, "telemetry_divisor": 4})
    cfg = rig.status()["configuration"]["service"]
    assert cfg == {"rate_hz": 100.0, "controller": "ppf", "telemetry_divisor": 4}
    # Telemetry every 4th cycle of 100 Hz: ppf/odom time stamps 40 ms apart.
    rig.wait_for(lambda: len(rig.telemetry.odom) > 10, "ten odom messages")
    with rig.telemetry.lock:
        ts = [o.t for o in rig.telemetry.odom[-10:]]
    gaps = sorted(b - a for a, b in itertools.pairwise(ts))
    assert gaps[len(gaps) // 2] == pytest.approx(0.04, abs=0.01)  # 1 or 2 cycles: 0.01, 0.02


def test_liveliness_token_comes_and_goes_with_the_service(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig()
    events: list[bool] = []
    with PpfClient(loopback_config(connect=[rig.port])) as watcher:
        watcher.watch_alive(events.append)
        rig.wait_for(lambda: watcher.service_alive, "the token")
        rig.service.request_stop()
        rig.service.stop()
        rig.wait_for(lambda: not watcher.service_alive, "the token to go")
    assert events[0] is True and events[-1] is False


def _read_lines(proc: subprocess.Popen[str], out: list[str]) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        out.append(line)


@pytest.mark.slow
def _child_cmdlines(pid: int) -> list[str]:
    """The command lines of the child processes of `pid` (from /proc)."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            with contextlib.suppress(OSError):
                out.append(
                    Path(f"/proc/{child}/cmdline").read_bytes().replace(b"\0", b" ").decode()
                )
    return out


def test_demo_subprocess_driven_from_outside(tmp_path: Path) -> None:
    port = free_port()
    zenoh_file = zenoh_loopback_file(tmp_path, port)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ppf_driver.cli",
            "demo",
            "--headless",
            "--duration",
            "8",
            "--zenoh-config",
            str(zenoh_file),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    lines: list[str] = []
    reader = threading.Thread(target=_read_lines, args=(proc, lines), daemon=True)
    reader.start()
    odom: list[OdomMessage] = []
    status: dict[str, Any] = {}
    try:
        with PpfClient(loopback_config(connect=[port]), source="outside") as client:
            client.subscribe_odom(odom.append)
            assert client.wait_alive(60.0), "".join(lines)
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                client.send_twist(0.2, 0.0, 0.0)
                time.sleep(0.05)
            status = client.get_status(timeout=5.0)
            children = _child_cmdlines(proc.pid)
            assert odom, "no ppf/odom from the demo"
            cruising = [o for o in odom if abs(o.vx - 0.2) < 0.02]
            assert cruising, f"the demo never drove at 0.2 m/s: {odom[-1]}\n" + "".join(lines)
            assert odom[-1].x > 0.2, f"{odom[-1]}\n" + "".join(lines)
        assert proc.wait(timeout=60) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(5)
    out = "".join(lines)
    assert "ppf-driver demo: service up" in out, out
    assert "Traceback" not in out, out
    assert status["commands"]["accepted"] > 0
    # the simulated drives ran in their own process, on a socket-pair bus
    assert status["configuration"]["bus"].startswith("socketpair:ppf-demo-sim-")
    assert any("sim_backend.process" in c for c in children), children
    assert status["health"]["drive_chain"] == "operational", status["health"]


def test_state_and_status_report_the_wheels_agreement(rig: Rig) -> None:
    """ppf/state carries this cycle's slip residual and ICM disagreement; ppf/status their
    recent worst. The simulated wheels follow a slow straight drive: they agree."""
    rig.drive((0.2, 0.0, 0.0), 1.5)
    state = rig.state_where(
        lambda s: bool(s.get("agreement")) and s["agreement"]["slip_residual"] is not None,
        "an agreement section in ppf/state",
    )
    agreement = state["agreement"]
    assert set(agreement) >= {
        "slip_residual",
        "icm_measured",
        "icm_disagreement",
        "steer_inconsistency",
        "steer_error",
        "speed_scale",
    }
    assert 0.0 <= agreement["slip_residual"] < 0.05
    assert len(agreement["steer_error"]) == 4 and len(agreement["icm_measured"]) == 2
    rig.wait_for(lambda: rig.status()["agreement"]["cycles"] > 10, "agreement in ppf/status")
    summary = rig.status()["agreement"]
    assert 0.0 <= summary["slip_residual_p99"] <= summary["slip_residual_max"]
    assert 0.0 <= summary["slowed_share"] <= 1.0


@pytest.mark.slow
def test_demo_default_endpoint_is_found_by_a_client_with_nothing_configured(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The demo prints and writes its endpoint (not 7447 or 7448); PpfClient() finds it."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    monkeypatch.delenv("PPF_ZENOH_CONNECT", raising=False)
    proc = subprocess.Popen(
        [sys.executable, "-m", "ppf_driver.cli", "demo", "--headless", "--duration", "8"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    lines: list[str] = []
    reader = threading.Thread(target=_read_lines, args=(proc, lines), daemon=True)
    reader.start()
    endpoint_file = tmp_path / "ppf-driver" / f"demo-{proc.pid}.json"
    try:
        deadline = time.monotonic() + 60.0
        while not endpoint_file.exists() and time.monotonic() < deadline:
            assert proc.poll() is None, "".join(lines)
            time.sleep(0.1)
        endpoint = json.loads(endpoint_file.read_text())["endpoint"]
        port = int(endpoint.rsplit(":", 1)[1])
        assert endpoint.startswith("tcp/127.0.0.1:") and 7450 <= port <= 7499
        odom: list[OdomMessage] = []
        with PpfClient(source="nothing-configured") as client:
            client.subscribe_odom(odom.append)
            assert client.wait_alive(30.0), "".join(lines)
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                client.send_twist(0.2, 0.0, 0.0)
                time.sleep(0.05)
            assert odom and odom[-1].x > 0.05, "".join(lines)
        assert proc.wait(timeout=60) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(5)
    out = "".join(lines)
    assert f"Zenoh {endpoint}\n" in out, out
    assert f"endpoint written to {endpoint_file}" in out, out
    assert not endpoint_file.exists(), "the demo left its endpoint file behind"
