"""The viser dashboard app: Zenoh telemetry in, a web page out, e-stop and teleop back.

    from dashboard.app import DashboardApp
    from dashboard.config import DashboardConfig, check_token
from dashboard.estop_authority import ReleaseDecision, release_decision, release_quiet_s
from dashboard.gate import GateCounters, GatePolicy, gated_viser_server

    app = DashboardApp(DashboardConfig(port=8080), zenoh_config)   # zenoh.Config or None
    app.start()          # returns at once; serves http://127.0.0.1:8080
    ...
    app.stop()

Threads (all named, daemon):

- Zenoh callbacks (``ppf/state``, ``ppf/odom``, ``ppf/alive``) only store the raw payload in a
  latest-wins slot: no decoding on the telemetry path, nothing ever queues up.
- ``ppf-dashboard-update``: an absolute-deadline loop at ``update_hz`` (default 15 Hz) takes
  the newest payloads, decodes and shapes them (`dashboard.model`) and moves the viser nodes.
  The telemetry rate (50 Hz) and the page rate are independent; a slow browser never reaches
  back to the service, which runs its loop in its own thread or process.
- ``ppf-dashboard-status``: queries ``ppf/status`` for the undercarriage geometry.
- viser's own threads: the web server and GUI callbacks. The e-stop button's callback puts
  ``{"stop": true}`` on ``ppf/estop`` directly from there: it depends on neither the update
  thread nor on telemetry arriving.

Bad telemetry (wrong shapes, not JSON) is counted and logged, never fatal; any other error of
the update thread ends it and is re-raised by `check()`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import threading
import time
from collections.abc import Mapping
from typing import Any

import viser
import zenoh

from dashboard.config import DashboardConfig, check_token
from dashboard.estop_authority import ReleaseDecision, release_decision, release_quiet_s
from dashboard.gate import GateCounters, GatePolicy, gated_viser_server
from dashboard.model import DashboardModel, Frame
from dashboard.panels import Panels
from dashboard.scene import DashboardScene
from dashboard.shaping import BaseGeometry
from dashboard.teleop_panel import TeleopPanel
from ppf_driver.errors import CommandError, ConfigError, PpfError, ZenohError
from ppf_driver.service.codecs import decode_json, estop_to_json, twist_to_json
from ppf_driver.service.loop import FixedRateLoop
from ppf_driver.service.zenoh_io import LatestSlot

_log = logging.getLogger(__name__)

ESTOP_SOURCE = "dashboard"  # the default [dashboard] estop_source
#: How long a permitted release is repeated, beyond the service's release_quiet_s (s).
RELEASE_EXTRA_S = 1.5
RELEASE_PERIOD = 0.1
TELEOP_SOURCE = "dashboard-teleop"
TOKEN_ENV = "PPF_DASHBOARD_TOKEN"


def resolve_token(config: DashboardConfig) -> tuple[str | None, bool]:
    """(the page token, made here) from config.token, config.token_file or $PPF_DASHBOARD_TOKEN;
    a fresh random one when none is set and `config.token_required`; else (None, False)."""
    if config.token:
        return config.token, False
    if config.token_file:
        try:
            text = open(config.token_file, encoding="utf-8").readline().strip()  # noqa: SIM115
        except OSError as err:
            raise ConfigError(f"dashboard.token_file {config.token_file!r}: {err}") from err
        return check_token(text, f"dashboard.token_file {config.token_file!r}"), False
    env = os.environ.get(TOKEN_ENV)
    if env:
        return check_token(env.strip(), f"${TOKEN_ENV}"), False
    if config.token_required:
        return secrets.token_urlsafe(24), True
    return None, False


def _configuration(status: Mapping[str, Any]) -> Mapping[str, Any]:
    for key in ("configuration", "config"):
        value = status.get(key)
        if isinstance(value, Mapping):
            return value
    return status


def geometry_from_status(status: Mapping[str, Any]) -> BaseGeometry | None:
    """The undercarriage in a ``ppf/status`` reply (``undercarriage`` under ``configuration``
    or at the top), or None if it has none. Raises ValueError for a malformed table."""
    table = _configuration(status).get("undercarriage", status.get("undercarriage"))
    if not isinstance(table, Mapping):
        return None
    return BaseGeometry.from_table(table)


def zone_r0_from_status(status: Mapping[str, Any]) -> float | None:
    """The zones' r_0 of the controller configuration in a ``ppf/status`` reply, or None."""
    controller = _configuration(status).get("controller")
    value = controller.get("r_0") if isinstance(controller, Mapping) else None
    if isinstance(value, int | float) and not isinstance(value, bool) and value > 0:
        return float(value)
    return None


class DashboardApp:
    """The dashboard: a viser server fed by Zenoh telemetry (see the module docstring).

    config: host, port, prefix, rates, teleop. zenoh_config: a zenoh.Config (None: the client
    default of `ppf_driver.teleop.session.client_config`). geometry: the undercarriage drawn
    until ``ppf/status`` names one (None: Care-O-bot 3).
    """

    def __init__(
        self,
        config: DashboardConfig | None = None,
        zenoh_config: zenoh.Config | None = None,
        *,
        geometry: BaseGeometry | None = None,
    ) -> None:
        self.config = config or DashboardConfig()
        self.keys = self.config.keys
        self._zenoh_config = zenoh_config
        self.geometry = geometry or BaseGeometry.care_o_bot_3()
        self._session: zenoh.Session | None = None
        self._entities: list[Any] = []
        self._state_slot = LatestSlot[bytes]()
        self._odom_slot = LatestSlot[bytes]()
        self._geometry_slot = LatestSlot[BaseGeometry]()
        self._status_slot = LatestSlot[dict[str, Any]]()
        self.last_status: dict[str, Any] | None = None
        self._lock = threading.Lock()
        self.server: viser.ViserServer | None = None
        self.scene: DashboardScene | None = None
        self.panels: Panels | None = None
        self.teleop: TeleopPanel | None = None
        self.model = DashboardModel(
            self.geometry, self.config.trail_length, self.config.plot_window
        )
        self._loop: FixedRateLoop | None = None
        self._status_stop = threading.Event()
        self._status_thread: threading.Thread | None = None
        # Counters and latest values (read by tests, the bench and the status line).
        self.states_received = 0
        self.frames_drawn = 0
        self.bad_messages = 0
        self.estops_sent = 0
        self.releases_refused = 0
        self.last_release = ""
        self.twists_sent = 0
        self.service_alive: bool | None = None
        self.last_state: dict[str, Any] | None = None
        self.last_odom: dict[str, Any] | None = None
        self.last_frame: Frame | None = None
        self.token: str | None = None
        self.gate = GateCounters()
        self._state_at = -1.0
        self._ticks = 0
        self._last_bad_log = -1e9

    # ---------------------------------------------------------------------- lifecycle

    def start(self) -> DashboardApp:
        """Open the Zenoh session, start the web server and the update thread; returns self."""
        if self._session is not None:
            raise PpfError("DashboardApp.start: already started")
        if self._zenoh_config is None:
            from ppf_driver.teleop.session import client_config

            self._zenoh_config = client_config()
        try:
            self._session = zenoh.open(self._zenoh_config)
        except zenoh.ZError as err:
            raise ZenohError(f"dashboard: cannot open the Zenoh session: {err}") from err
        try:
            self._start_server()
            self._declare()
        except BaseException:
            self.stop()
            raise
        self._loop = FixedRateLoop(
            1.0 / self.config.update_hz, self._tick, name="ppf-dashboard-update"
        )
        self._loop.start()
        self._status_thread = threading.Thread(
            target=self._poll_status, name="ppf-dashboard-status", daemon=True
        )
        self._status_thread.start()
        if self.config.port not in (0, self.port):
            _log.warning("dashboard: port %d is taken, serving on %d", self.config.port, self.port)
        _log.info(
            "dashboard on %s (teleop %s), telemetry %s",
            self.url,
            "on" if self.config.teleop_enabled else "off",
            self.keys.state,
        )
        return self

    def _start_server(self) -> None:
        token, made = resolve_token(self.config)
        self.token = token
        policy = GatePolicy.of(token, self.config.allowed_hosts)
        server = gated_viser_server(
            policy, self.gate, host=self.config.host, port=self.config.port, verbose=False
        )
        self.server = server
        if made:
            why = "teleop is on" if self.config.teleop_enabled else "it binds beyond loopback"
            _log.warning(
                "dashboard: a token is required (%s) and none is set: open %s", why, self.url
            )
        server.gui.configure_theme(
            show_share_button=False, show_logo=False, control_width="large", dark_mode=False
        )
        server.gui.set_panel_label("ppf-driver dashboard")
        self.scene = DashboardScene(server, self.geometry)
        plots = {
            "twist": self.model.twist_plot,
            "steer": self.model.steer_plot,
            "jitter": self.model.jitter_plot,
        }
        self.panels = Panels(server, plots, self.estop)
        if self.config.teleop_enabled:
            self.teleop = TeleopPanel(
                server,
                self.publish_twist,
                max_linear=self.config.teleop_max_linear,
                max_angular=self.config.teleop_max_angular,
                rate_hz=self.config.teleop_rate_hz,
            )

    def _declare(self) -> None:
        session = self._require_session()
        keys = self.keys

        def on_state(sample: zenoh.Sample) -> None:
            self._state_slot.put(sample.payload.to_bytes())
            self.states_received += 1

        def on_odom(sample: zenoh.Sample) -> None:
            self._odom_slot.put(sample.payload.to_bytes())

        def on_alive(sample: zenoh.Sample) -> None:
            self.service_alive = sample.kind == zenoh.SampleKind.PUT

        self._entities = [
            session.declare_subscriber(keys.state, on_state),
            session.declare_subscriber(keys.odom, on_odom),
            session.liveliness().declare_subscriber(keys.alive, on_alive, history=True),
        ]
        self._estop_pub = session.declare_publisher(keys.estop)
        self._twist_pub = session.declare_publisher(keys.cmd_vel)
        self._entities += [self._estop_pub, self._twist_pub]

    def stop(self) -> None:
        """Stop the threads and the web server, close the Zenoh session (idempotent)."""
        self._status_stop.set()
        if self.teleop is not None:
            try:
                self.teleop.close()
            except PpfError:
                _log.exception("teleop panel close failed")
            self.teleop = None
        if self._loop is not None:
            self._loop.stop()
        if self._status_thread is not None:
            self._status_thread.join(2.0)
            self._status_thread = None
        if self.server is not None:
            self.server.stop()
            self.server = None
        for entity in self._entities:
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        self._entities = []
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> DashboardApp:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        """The bound port (the configured one, or the one chosen for port 0)."""
        return self.server.get_port() if self.server is not None else self.config.port

    @property
    def url(self) -> str:
        """The page's address, with ``?token=`` when the page needs one."""
        base = self.config.replace(port=self.port).url
        return f"{base}/?token={self.token}" if self.token else base

    def check(self) -> None:
        """Re-raise an error that ended the update thread."""
        if self._loop is not None:
            self._loop.raise_if_failed()

    def _require_session(self) -> zenoh.Session:
        if self._session is None:
            raise ZenohError("dashboard: not started")
        return self._session

    # ------------------------------------------------------------------ commands out

    def estop(self, stop: bool = True) -> None:
        """Engage (True) the e-stop on ``{prefix}/estop``, or release it (False: `release`)."""
        if not stop:
            self.release()
            return
        self._estop_pub.put(estop_to_json(True, source=self.config.estop_source))
        self.estops_sent += 1
        _log.warning("dashboard: e-stop ENGAGED (source %r)", self.config.estop_source)

    def _query_status(self, timeout: float) -> dict[str, Any] | None:
        session = self._session
        if session is None:
            return None
        try:
            for reply in session.get(self.keys.status, timeout=timeout):
                if reply.ok is not None:
                    return decode_json(reply.ok.payload.to_bytes())
        except (zenoh.ZError, CommandError) as err:
            _log.debug("dashboard: status query: %s", err)
        return None

    def release(self) -> ReleaseDecision:
        """Release the e-stop as `estop_source`, under the service's authority rules
        (dashboard/estop_authority.py): nothing is sent when the service's status says the
        stop is held by others only; a permitted release is repeated (every RELEASE_PERIOD)
        until the status shows it counted, at most release_quiet_s + RELEASE_EXTRA_S. Blocks
        up to that long (the button runs it on a thread of its own)."""
        source = self.config.estop_source
        status = self._query_status(1.0)
        decision = release_decision(status, source)
        self.last_release = decision.reason
        if not decision.allowed:
            self.releases_refused += 1
            _log.warning("dashboard: release not sent: %s", decision.reason)
            self._release_note(f"release not sent: {decision.reason}")
            return decision
        payload = estop_to_json(False, source=source)
        if not decision.known:
            self._estop_pub.put(payload)
            self.estops_sent += 1
            self._release_note(decision.reason)
            return decision
        end = time.monotonic() + release_quiet_s(status) + RELEASE_EXTRA_S
        while True:
            self._estop_pub.put(payload)
            self.estops_sent += 1
            time.sleep(RELEASE_PERIOD)
            now_status = self._query_status(0.5)
            after = release_decision(now_status, source)
            done = after.known and not (
                after.holders and (source in after.holders or decision.frees_all)
            )
            if done:
                note = "released" if not after.holders else f"{decision.reason}"
                _log.warning("dashboard: e-stop release by %r: %s", source, note)
                self._release_note(note)
                return decision
            if time.monotonic() > end:
                self.releases_refused += 1
                note = f"the service refused the release (still held by {after.holders})"
                _log.warning("dashboard: %s", note)
                self._release_note(note)
                return ReleaseDecision(False, note, decision.frees_all, after.holders)

    def _release_note(self, text: str) -> None:
        if self.panels is not None:
            self.panels.release_note.content = text

    def publish_twist(self, vx: float, vy: float, wz: float) -> None:
        """cmd_vel from the browser teleop (m/s, m/s, rad/s)."""
        self._twist_pub.put(twist_to_json(vx, vy, wz, source=TELEOP_SOURCE))
        self.twists_sent += 1

    # ------------------------------------------------------------------ update thread

    def _decode(self, raw: bytes | None, what: str) -> dict[str, Any] | None:
        if raw is None:
            return None
        try:
            return decode_json(raw)
        except CommandError as err:
            self._bad(what, err)
            return None

    def _bad(self, what: str, err: Exception) -> None:
        self.bad_messages += 1
        now = time.monotonic()
        if now - self._last_bad_log > 5.0:
            self._last_bad_log = now
            _log.warning("dashboard: bad %s message (%d so far): %s", what, self.bad_messages, err)

    def _tick(self, now: float, _dt: float) -> None:
        self._ticks += 1
        geometry = self._geometry_slot.take()
        if geometry is not None and self.scene is not None:
            self.geometry = geometry
            self.model.set_geometry(geometry)
            self.scene.set_geometry(geometry)
        status = self._status_slot.take()
        if status is not None:
            self.last_status = status
            r_0 = zone_r0_from_status(status)
            if r_0 is not None:
                self.model.zone_r0 = r_0
            emcy = status.get("emcy")
            if isinstance(emcy, list):
                self.model.emcy.add_status_lines([str(e) for e in emcy])
        state = self._decode(self._state_slot.take(), "state")
        odom = self._decode(self._odom_slot.take(), "odom")
        if odom is not None:
            self.last_odom = odom
        fresh = state is not None
        if fresh:
            self.last_state = state
            self._state_at = now
        server, scene, panels = self.server, self.scene, self.panels
        if server is None or scene is None or panels is None:
            return
        age = now - self._state_at if self._state_at >= 0 else float("inf")
        if self.last_state is None:
            if self._ticks % max(1, int(self.config.update_hz)) == 1:
                panels.draw_text(None, age, self.service_alive, ())
            return
        if not fresh:  # nothing new: refresh the status text (telemetry age) at ~2 Hz only
            if self._ticks % max(1, int(self.config.update_hz / 2)) == 0 and self.last_frame:
                panels.draw_text(self.last_frame, age, self.service_alive, self.model.emcy.lines)
            return
        try:
            frame = self.model.update(self.last_state, self.last_odom)
        except (ValueError, TypeError) as err:
            self._bad("state", err)
            return
        with server.atomic():
            scene.draw(frame)
            panels.draw_text(frame, age, self.service_alive, self.model.emcy.lines)
            if self._ticks % 2 == 0:
                panels.draw_plots(
                    {
                        "twist": self.model.twist_plot,
                        "steer": self.model.steer_plot,
                        "jitter": self.model.jitter_plot,
                    }
                )
        self.last_frame = frame
        self.frames_drawn += 1

    # ------------------------------------------------------------------ status poller

    def _poll_status(self) -> None:
        known: BaseGeometry | None = None
        while not self._status_stop.is_set():
            session = self._session
            if session is None:
                return
            try:
                for reply in session.get(self.keys.status, timeout=1.0):
                    if reply.ok is None:
                        continue
                    status = decode_json(reply.ok.payload.to_bytes())
                    self._status_slot.put(status)
                    geometry = geometry_from_status(status)
                    if geometry is not None and geometry != known:
                        known = geometry
                        self._geometry_slot.put(geometry)
                        _log.info("dashboard: undercarriage %r from ppf/status", geometry.name)
            except (zenoh.ZError, CommandError, ValueError) as err:
                _log.debug("dashboard: status query: %s", err)
            self._status_stop.wait(2.0)
