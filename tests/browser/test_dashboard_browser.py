"""The dashboard in a real headless Chromium (Debian's /usr/bin/chromium via Playwright).

Feeds: ``demo`` runs ``ppf-driver demo --port P`` (simulated undercarriage + service +
dashboard) as a subprocess; ``kinematic`` runs the dashboard beside the kinematic stand-in of
the service (real Zenoh edge, command filter and PPF controller, ideal wheels). In both an
outside Zenoh client drives the base, the page must show the ICM panel and the scene and update,
and the page's E-STOP button must stop the base (odometry velocity -> 0). The window is
1400x900: the panel must be complete on the first load and the key plots visible without
scrolling. Screenshots go to build/screenshots/ (untracked; PPF_SCREENSHOTS=docs/img retakes the
documented images). Skipped without chromium or playwright unless PPF_REQUIRE_BROWSER=1.
PPF_DEMO_COMMAND replaces ``ppf-driver demo`` (e.g. to try a variant of the demo).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from dashboard.panels import ICM_PANEL_TITLE
from ppf_driver.service.client import PpfClient
from ppf_driver.service.zenoh_config import loopback_config
from testkit.net import free_port

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
REPO = Path(__file__).resolve().parents[2]
IMG = REPO / os.environ.get("PPF_SCREENSHOTS", "build/screenshots")
VIEWPORT = {"width": 1400, "height": 900}
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--use-gl=swiftshader",
    "--enable-unsafe-swiftshader",
]


def _require_browser() -> Any:
    missing = None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        missing = "playwright is not installed"
    if missing is None and not Path(CHROMIUM).exists():
        missing = f"{CHROMIUM} is missing (apt-get install chromium)"
    if missing is not None:
        if os.environ.get("PPF_REQUIRE_BROWSER") == "1":
            pytest.fail(f"PPF_REQUIRE_BROWSER=1 but {missing}")
        pytest.skip(missing)
    return sync_playwright


def wait_for(cond: Callable[[], object], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.1)
    return bool(cond())


class Feed:
    """A running dashboard + service: url and the Zenoh port an outside client connects to."""

    def __init__(
        self, url: str, zenoh_port: int, stop: Callable[[], None], log: list[str] | None = None
    ) -> None:
        self.url, self.zenoh_port, self.stop = url, zenoh_port, stop
        self.log = log if log is not None else []
        self.kind = ""

    @property
    def suffix(self) -> str:
        """Of the screenshot names: none for the demo (the documented images)."""
        return "" if self.kind == "demo" else f"-{self.kind}"


def _demo_feed(state_dir: Path) -> Feed:
    exe = shutil.which("ppf-driver", path=str(Path(sys.executable).parent)) or "ppf-driver"
    command = os.environ.get("PPF_DEMO_COMMAND", f"{exe} demo").split()
    port = free_port()
    proc = subprocess.Popen(
        [*command, "--port", str(port)],
        stdout=subprocess.PIPE,  # the demo's own lines (print)
        stderr=subprocess.PIPE,  # the log
        text=True,
        # Module-scoped, so tests/conftest.py's per-test STATE_DIRECTORY is not set yet.
        env={**os.environ, "STATE_DIRECTORY": str(state_dir)},
    )
    lines: list[str] = []
    found: dict[str, str] = {}

    def pump_out() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if m := re.search(r"Zenoh tcp/127\.0\.0\.1:(\d+)\s*$", line):
                found["zenoh"] = m.group(1)
            if "dashboard at" in line:
                found["url"] = f"http://127.0.0.1:{port}"

    def pump() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)

    threading.Thread(target=pump_out, daemon=True).start()
    threading.Thread(target=pump, daemon=True).start()

    def stop() -> None:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    if not wait_for(lambda: ("url" in found and "zenoh" in found) or proc.poll() is not None, 60):
        stop()
        pytest.fail("demo did not start:\n" + "".join(lines[-30:]))
    if proc.poll() is not None:
        pytest.fail("demo exited:\n" + "".join(lines[-30:]))
    return Feed(found["url"], int(found["zenoh"]), stop, lines)


def _kinematic_feed() -> Feed:
    from dashboard.app import DashboardApp
    from dashboard.config import DashboardConfig
    from testkit.synthetic import KinematicService

    zport = free_port()
    service = KinematicService(loopback_config(listen_port=zport)).start()
    app = DashboardApp(DashboardConfig(port=free_port()), loopback_config(connect=[zport])).start()

    def stop() -> None:
        app.stop()
        service.stop()

    return Feed(app.url, zport, stop)


@pytest.fixture(scope="module", params=["demo", "kinematic"])
def feed(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Feed]:
    """One feed for all the tests of this module (in their order: first load, motion, e-stop),
    so the demo and Chromium start once per feed."""
    _require_browser()
    state_dir = tmp_path_factory.mktemp("state")
    f = _demo_feed(state_dir) if request.param == "demo" else _kinematic_feed()
    f.kind = request.param
    yield f
    f.stop()


def _icm_text(page: Any) -> str:
    text = page.inner_text("body")
    m = re.search(r"state: rho ([^\n]*)", text)
    return m.group(1) if m else ""


def _dismiss_toasts(page: Any) -> None:
    """Close viser's "software WebGL" notice so it does not cover the screenshot."""
    close = page.locator(".mantine-Notification-closeButton")
    for i in range(close.count()):
        with contextlib.suppress(Exception):  # a notice that went away by itself
            close.nth(i).click(timeout=2000)
    # a notice raised after the clicks (viser shows it once the canvas is up) is hidden too
    page.add_style_tag(content="[class*='mantine-Notification'] { visibility: hidden !important; }")


PANEL_SECTIONS = (
    "E-STOP",
    "Release e-stop",
    "Status",
    "Plots",
    "Twist: commanded vs measured",
    "Steering rates vs limit",
    ICM_PANEL_TITLE,
    "Drives and loop",
    "EMCY log",
)


def _assert_key_plots_visible(page: Any) -> None:
    """The twist and steering plots lie inside the 1400x900 window, nothing scrolled."""
    assert page.evaluate("window.scrollY") == 0
    for title in ("Twist: commanded vs measured", "Steering rates vs limit"):
        box = page.get_by_text(title).first.bounding_box()
        assert box is not None, title
        plot = page.locator(".uplot").filter(has_text=title).first.bounding_box()
        assert plot is not None, title
        bottom = plot["y"] + plot["height"]
        assert box["y"] >= 0 and bottom <= VIEWPORT["height"], (title, box, plot)


class Driver:
    """An outside Zenoh client sending (0.25, 0.1, 0.3) every 0.1 s on a thread, and the
    odometry speeds (|vx| + |vy| + |wz|) it receives."""

    def __init__(self, zenoh_port: int) -> None:
        self.client = PpfClient(loopback_config(connect=[zenoh_port]), source="browser-test")
        self.odom: list[float] = []
        self.client.subscribe_odom(lambda o: self.odom.append(abs(o.vx) + abs(o.vy) + abs(o.wz)))
        self._done = threading.Event()
        self._sender = threading.Thread(target=self._drive, daemon=True)
        self._sender.start()

    def _drive(self) -> None:
        while not self._done.is_set():
            self.client.send_twist(0.25, 0.1, 0.3)
            time.sleep(0.1)

    def close(self) -> None:
        self._done.set()
        self._sender.join(2)
        self.client.close()


@pytest.fixture(scope="module")
def driver(feed: Feed) -> Iterator[Driver]:
    d = Driver(feed.zenoh_port)
    yield d
    d.close()


@pytest.fixture(scope="module")
def page(feed: Feed, driver: Driver, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """Chromium (1400x900) on the dashboard, the ICM panel shown."""
    sync_playwright = _require_browser()
    with sync_playwright() as p:
        browser = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")),
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_ARGS,
            viewport=VIEWPORT,
        )
        try:
            page = browser.new_page()
            page.set_default_timeout(90_000)
            page.goto(feed.url)
            page.get_by_text(ICM_PANEL_TITLE).first.wait_for()
            yield page
        finally:
            browser.close()


def _wait_moving(feed: Feed, driver: Driver) -> None:
    if not wait_for(lambda: driver.odom and driver.odom[-1] > 0.1, 60):
        health = driver.client.get_status().get("health")
        pytest.fail(
            f"the base did not move: odom {driver.odom[-3:]}, health {health}\n"
            + "".join(line for line in feed.log if "ERROR" in line)[-3000:]
        )


def test_the_dashboard_is_complete_on_the_first_load(feed: Feed, page: Any) -> None:
    assert page.locator("canvas").count() >= 1  # the 3-D scene
    # Complete on the first load: every section there, the status lines filled.
    assert wait_for(lambda: "CAN bus:" in page.inner_text("body"), 30)
    body = page.inner_text("body")
    for panel in PANEL_SECTIONS:
        assert panel in body, panel
    assert "Share" not in body
    if feed.kind == "demo":  # the kinematic stand-in has no CAN
        assert wait_for(lambda: "CAN bus: OK" in page.inner_text("body"), 60)
    _assert_key_plots_visible(page)


def test_the_dashboard_shows_the_base_moving_and_updates(
    feed: Feed, driver: Driver, page: Any
) -> None:
    # The base moves: odometry velocity up, the ICM panel shows a moving ICM.
    _wait_moving(feed, driver)
    assert wait_for(lambda: "+0.000 m/s" not in _icm_text(page), 60), _icm_text(page)
    IMG.mkdir(parents=True, exist_ok=True)
    shot = IMG / f"dashboard{feed.suffix}.png"
    _dismiss_toasts(page)
    page.wait_for_timeout(4000)  # the scene fades in; let the trail grow
    page.screenshot(path=str(shot))  # while it moves
    assert shot.stat().st_size > 10_000
    first = page.inner_text("body")
    assert wait_for(lambda: page.inner_text("body") != first, 30)  # it updates


def test_the_pages_estop_stops_the_base(feed: Feed, driver: Driver, page: Any) -> None:
    """The base stops although the client keeps sending."""
    _wait_moving(feed, driver)
    page.get_by_role("button", name="E-STOP", exact=True).click()
    assert wait_for(lambda: driver.odom and driver.odom[-1] < 1e-3, 60), f"odom {driver.odom[-5:]}"
    assert wait_for(lambda: "E-STOP ENGAGED" in page.inner_text("body"), 30)
    IMG.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(IMG / f"dashboard{feed.suffix}-estop.png"))
    page.get_by_role("button", name="Release e-stop", exact=True).click()
