"""The dashboard on a real viser server (127.0.0.1) fed by real Zenoh messages on loopback.

A websocket client speaks viser's protocol as a browser tab does: it sees the scene nodes
move when ppf/state messages arrive and presses the GUI's buttons.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
import zenoh

from dashboard.app import DashboardApp
from dashboard.config import DashboardConfig
from dashboard.scene import PLANE_SCALE
from dashboard.shaping import sphere_from_phi_theta
from ppf_driver.core import singular_points
from ppf_driver.core.base_controller import BaseController
from ppf_driver.core.controllers import ControllerParams
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.service.client import PpfClient
from ppf_driver.service.codecs import encode_json
from ppf_driver.service.command_filter import CommandFilter
from ppf_driver.service.telemetry import state_message
from ppf_driver.service.zenoh_config import loopback_config
from testkit.net import free_port
from testkit.synthetic import KinematicService
from testkit.wsclient import ViserWsClient

UC = Undercarriage.care_o_bot_3()


def wait_for(cond: Callable[[], object], timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


@pytest.fixture
def router() -> Iterator[tuple[zenoh.Session, int]]:
    """A Zenoh peer listening on loopback that the dashboard connects to (plays the service)."""
    port = free_port()
    session = zenoh.open(loopback_config(listen_port=port))
    yield session, port
    session.close()


def _real_state(t: float, twist: tuple[float, float, float]) -> tuple[dict, np.ndarray]:  # type: ignore[type-arg]
    """A ppf/state message of the real controller after a few cycles towards `twist`."""
    params = ControllerParams()
    controller = BaseController(UC, params)
    steer = UC.neutral_steer.copy()
    controller.reset(steer)
    filt = CommandFilter()
    for i in range(60):
        command = filt.step(i * 0.02, 0.02)
        cycle = controller.step(np.array(twist), steer, 0.02)
        steer = cycle.steer_target
    message = state_message(
        t=t,
        cycle=cycle,  # type: ignore[arg-type]
        command=command,
        steer_meas=steer,
        drive_rate_meas=cycle.rolling_cmd,
        measured_twist=cycle.twist,
        drive_states=["OPERATION_ENABLED"] * 4,
        drive_faults=[None, None, None, "overcurrent"],
        singular_points=singular_points(UC),
        zone_axes=[params.a, params.b],
        timing={"jitter_p99": 0.002, "period": 0.02},
    )
    return message, np.asarray(cycle.icm)


def _last_position(client: ViserWsClient, name: str) -> np.ndarray | None:
    found = [m for m in client.find("SetPositionMessage") if m.get("name") == name]
    return None if not found else np.asarray(found[-1]["position"])


def test_scene_follows_state_messages_and_estop_publishes(
    router: tuple[zenoh.Session, int],
) -> None:
    session, port = router
    estops: list[dict] = []  # type: ignore[type-arg]
    sub = session.declare_subscriber(
        "ppf/estop", lambda s: estops.append(json.loads(s.payload.to_bytes()))
    )
    app = DashboardApp(
        DashboardConfig(port=0, update_hz=20.0), loopback_config(connect=[port])
    ).start()
    client = ViserWsClient(app.url)
    try:
        assert app.server is not None and app.server.get_host() == "127.0.0.1"
        assert wait_for(lambda: client.find("GuiButtonMessage", label="E-STOP"))
        theme = client.find("ThemeConfigurationMessage")
        assert theme and theme[-1]["show_share_button"] is False
        assert not client.find("GuiFolderMessage", label="Teleop (browser)")  # off by default

        for i, twist in enumerate([(0.3, 0.0, 0.4), (0.0, 0.3, -0.4)]):
            message, icm = _real_state(10.0 + i, twist)
            expected = sphere_from_phi_theta(icm[1:]) * 1.01
            pub_until = time.monotonic() + 10
            ok = False
            while time.monotonic() < pub_until and not ok:
                session.put("ppf/state", encode_json(message))
                time.sleep(0.05)
                pos = _last_position(client, "/sphere/icm")
                ok = pos is not None and np.allclose(pos, expected, atol=1e-3)
            assert ok, f"sphere ICM at {_last_position(client, '/sphere/icm')}, want {expected}"
            plane = _last_position(client, "/plane/icm")
            assert plane is not None
            np.testing.assert_allclose(plane[:2], icm[1:] * PLANE_SCALE, atol=1e-3)
        assert app.frames_drawn >= 2 and app.bad_messages == 0
        assert "overcurrent" in app.panels._content["status"]  # type: ignore[union-attr]

        # Garbage on ppf/state is counted, not fatal.
        session.put("ppf/state", b"not json")
        assert wait_for(lambda: app.bad_messages == 1)
        app.check()

        # The e-stop button, pressed over the websocket, reaches a real Zenoh subscriber.
        uuid = client.find("GuiButtonMessage", label="E-STOP")[0]["uuid"]
        client.click(uuid)
        assert wait_for(lambda: estops)
        assert estops[0] == {"stop": True, "source": "dashboard"}
        release = client.find("GuiButtonMessage", label="Release e-stop")[0]["uuid"]
        client.click(release)
        assert wait_for(lambda: len(estops) == 2)
        assert estops[1]["stop"] is False
        assert client.error is None
    finally:
        client.close()
        app.stop()
        sub.undeclare()


def test_estop_works_without_any_telemetry(router: tuple[zenoh.Session, int]) -> None:
    session, port = router
    estops: list[bytes] = []
    sub = session.declare_subscriber("ppf/estop", lambda s: estops.append(s.payload.to_bytes()))
    app = DashboardApp(DashboardConfig(port=0), loopback_config(connect=[port])).start()
    client = ViserWsClient(app.url)
    try:
        assert wait_for(lambda: client.find("GuiButtonMessage", label="E-STOP"))
        time.sleep(0.5)  # the Zenoh sessions connect
        client.click(client.find("GuiButtonMessage", label="E-STOP")[0]["uuid"])
        assert wait_for(lambda: estops)
        assert json.loads(estops[0])["stop"] is True
        assert app.last_state is None  # never got a state message
    finally:
        client.close()
        app.stop()
        sub.undeclare()


def test_browser_teleop_drives_the_kinematic_service_and_release_stops_it() -> None:
    port = free_port()
    service = KinematicService(loopback_config(listen_port=port)).start()
    app = DashboardApp(
        DashboardConfig(port=0, teleop_enabled=True, teleop_rate_hz=10.0, teleop_max_linear=0.3),
        loopback_config(connect=[port]),
    ).start()
    client = ViserWsClient(app.url)
    observer = PpfClient(loopback_config(connect=[port]))
    odoms: list[float] = []
    lock = threading.Lock()

    def on_odom(o) -> None:  # type: ignore[no-untyped-def]
        with lock:
            odoms.append(o.vx)

    observer.subscribe_odom(on_odom)
    try:
        assert wait_for(lambda: client.find("GuiButtonMessage", label="↑ fwd"))
        uuid = client.find("GuiButtonMessage", label="↑ fwd")[0]["uuid"]
        end = time.monotonic() + 15
        while time.monotonic() < end and not (odoms and odoms[-1] > 0.1):
            client.hold(uuid, 10.0)
            time.sleep(0.1)
        assert odoms and odoms[-1] > 0.1  # 0.5 (speed) * 0.3 m/s = 0.15 m/s forward
        assert service.filter.counters()["accepted"] > 0
        # Release: the watchdog sends zero and the base stops (well before the stale timeout
        # would matter, but the test only checks that it stops).
        assert wait_for(lambda: abs(odoms[-1]) < 1e-3, timeout=10)
        assert app.teleop is not None and app.teleop.last_twist == (0.0, 0.0, 0.0)
    finally:
        observer.close()
        client.close()
        app.stop()
        service.stop()


def test_dashboard_process_serves_and_its_estop_publishes(
    router: tuple[zenoh.Session, int],
) -> None:
    from dashboard.process import DashboardProcess
    from ppf_driver.service.zenoh_config import loopback_settings

    session, port = router
    estops: list[bytes] = []
    sub = session.declare_subscriber("ppf/estop", lambda s: estops.append(s.payload.to_bytes()))
    dash = DashboardProcess(DashboardConfig(port=0), loopback_settings(connect=[port])).start()
    client = ViserWsClient(dash.url)
    try:
        assert dash.alive and dash.port != 0
        assert wait_for(lambda: client.find("GuiButtonMessage", label="E-STOP"), 30)
        time.sleep(0.5)
        client.click(client.find("GuiButtonMessage", label="E-STOP")[0]["uuid"])
        assert wait_for(lambda: estops)
        assert json.loads(estops[0]) == {"stop": True, "source": "dashboard"}
    finally:
        client.close()
        dash.stop()
        sub.undeclare()
    assert not dash.alive


def test_dashboard_process_reports_a_start_failure() -> None:
    from dashboard.process import DashboardProcess
    from ppf_driver.errors import PpfError

    with pytest.raises(PpfError, match="failed to start"):
        DashboardProcess(DashboardConfig(port=0), {"mode": "no-such-mode"}).start()


def _stop_within(dash: Any, seconds: float) -> bool:
    """Whether dash.stop() returned within `seconds` (it runs on a daemon thread)."""
    done = threading.Event()

    def stop() -> None:
        dash.stop()
        done.set()

    threading.Thread(target=stop, daemon=True).start()
    return done.wait(seconds)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_dashboard_process_stop_returns_when_the_child_was_killed(
    router: tuple[zenoh.Session, int], sig: signal.Signals
) -> None:
    # A SIGTERM to the whole process group (timeout(1), kill -- -PGID, a service manager)
    # kills the child while it waits to be told to stop; stop() must not wait for it forever.
    from dashboard.process import DashboardProcess
    from ppf_driver.service.zenoh_config import loopback_settings

    _, port = router
    dash = DashboardProcess(DashboardConfig(port=0), loopback_settings(connect=[port])).start()
    assert dash.pid is not None and dash.alive
    os.kill(dash.pid, sig)
    assert wait_for(lambda: not dash.alive, 10)
    assert _stop_within(dash, 20), "DashboardProcess.stop() hangs on a killed child"


def test_dashboard_process_ignores_the_terminals_hang_up(
    router: tuple[zenoh.Session, int],
) -> None:
    # A closed terminal sends SIGHUP to the whole group: the parent decides (the demo stops
    # gracefully on it), the child keeps serving until told.
    from dashboard.process import DashboardProcess
    from ppf_driver.service.zenoh_config import loopback_settings

    _, port = router
    dash = DashboardProcess(DashboardConfig(port=0), loopback_settings(connect=[port])).start()
    try:
        assert dash.pid is not None
        os.kill(dash.pid, signal.SIGHUP)
        os.kill(dash.pid, signal.SIGINT)
        time.sleep(1.0)
        assert dash.alive
        client = ViserWsClient(dash.url)
        try:
            assert wait_for(lambda: client.find("GuiButtonMessage", label="E-STOP"), 30)
        finally:
            client.close()
    finally:
        assert _stop_within(dash, 20)
    assert not dash.alive


_ORPHAN_PARENT = """
import sys, time
from dashboard.config import DashboardConfig
from dashboard.process import DashboardProcess
from ppf_driver.service.zenoh_config import loopback_settings
dash = DashboardProcess(DashboardConfig(port=0), loopback_settings(connect=[int(sys.argv[1])]))
dash.start()
print("dashboard pid", dash.pid, flush=True)
time.sleep(600)
"""


def test_the_dashboard_process_ends_when_its_parent_is_killed(
    router: tuple[zenoh.Session, int],
) -> None:
    # A parent killed with SIGKILL runs no clean-up: the child sees the end of its stop pipe
    # and exits, instead of serving (and holding its port) for nobody.
    _, port = router
    parent = subprocess.Popen(
        [sys.executable, "-c", _ORPHAN_PARENT, str(port)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert parent.stdout is not None
        line = ""
        while not line.startswith("dashboard pid"):  # (viser prints its banner there too)
            line = parent.stdout.readline()
            assert line, "the parent ended before its dashboard served"
        child = int(line.split()[-1])
        assert _pid_alive(child)
        parent.kill()
        parent.wait(10)
        assert wait_for(lambda: not _pid_alive(child), 20), "the dashboard outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def _pid_alive(pid: int) -> bool:
    """Whether `pid` runs (a zombie, dead but not reaped, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
