"""The dashboard's gate and teleop input checks (issue 16), on a real DashboardApp on
127.0.0.1 with real websocket and HTTP clients; telemetry from a real loopback Zenoh peer."""

from __future__ import annotations

import http.client
import math
import threading
import time
from collections.abc import Iterator

import msgspec.msgpack
import pytest
import viser
import websockets.sync.client
import zenoh
from websockets.exceptions import InvalidStatus
from websockets.typing import Subprotocol

from dashboard.app import DashboardApp
from dashboard.config import DashboardConfig
from dashboard.gate import COOKIE, Verdict
from ppf_driver.service.codecs import decode_json
from ppf_driver.service.zenoh_config import loopback_config
from testkit.net import free_port
from testkit.wsclient import ViserWsClient

WAIT = 10.0


def _wait(predicate, timeout: float = WAIT) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return bool(predicate())


@pytest.fixture
def peer() -> Iterator[tuple[zenoh.Session, int]]:
    port = free_port()
    session = zenoh.open(loopback_config(listen_port=port))
    yield session, port
    session.close()


def _app(port: int, **config: object) -> DashboardApp:
    return DashboardApp(DashboardConfig(port=0, **config), loopback_config(connect=[port])).start()  # type: ignore[arg-type]


def _ws(url: str, origin: str | None, headers: dict[str, str] | None = None) -> object:
    return websockets.sync.client.connect(
        url.replace("http://", "ws://", 1),
        subprotocols=[Subprotocol(f"viser-v{viser.__version__}")],
        origin=origin,  # type: ignore[arg-type]
        additional_headers=headers,
        open_timeout=5,
    )


def _handshake(port: int, host: str, origin: str) -> int:
    """A websocket opening handshake with exactly these Host and Origin headers: the status."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request(
        "GET",
        "/",
        headers={
            "Host": host,
            "Origin": origin,
            "Upgrade": "websocket",
            "Connection": "Upgrade",
            "Sec-WebSocket-Key": "dGhlIHNhbXBsZSBub25jZQ==",
            "Sec-WebSocket-Version": "13",
            "Sec-WebSocket-Protocol": f"viser-v{viser.__version__}",
        },
    )
    status = conn.getresponse().status
    conn.close()
    return status


def _get(port: int, path: str, headers: dict[str, str] | None = None) -> http.client.HTTPResponse:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("GET", path, headers=headers or {})
    response = conn.getresponse()
    response.read()
    conn.close()
    return response


@pytest.mark.parametrize(
    "origin",
    ["http://evil.example", "https://evil.example:443", "http://127.0.0.1:1", "null"],
)
def test_a_foreign_origin_is_refused_and_presses_nothing(
    peer: tuple[zenoh.Session, int], origin: str
) -> None:
    session, zport = peer
    estops: list[bytes] = []
    sub = session.declare_subscriber("ppf/estop", lambda s: estops.append(s.payload.to_bytes()))
    app = _app(zport)
    try:
        with pytest.raises(InvalidStatus) as info:
            _ws(app.url, origin)
        assert info.value.response.status_code == 403
        assert app.gate.counts[Verdict.BAD_ORIGIN] == 1
        # The same page's origin is accepted (the control), sees the GUI and can press E-STOP.
        client = ViserWsClient(app.url, origin=f"http://127.0.0.1:{app.port}")
        try:
            assert _wait(lambda: client.find("GuiButtonMessage", label="E-STOP"))
            assert estops == []  # the refused one never got to press anything
            client.click(client.find("GuiButtonMessage", label="E-STOP")[0]["uuid"])
            assert _wait(lambda: bool(estops))
            assert decode_json(estops[-1])["stop"] is True
        finally:
            client.close()
    finally:
        app.stop()
        sub.undeclare()


def test_dns_rebinding_host_is_refused(peer: tuple[zenoh.Session, int]) -> None:
    _session, zport = peer
    app = _app(zport)
    try:
        # A page of rebind.example, its name pointed at 127.0.0.1: same-origin, foreign Host.
        host = f"rebind.example:{app.port}"
        assert _handshake(app.port, host, f"http://{host}") == 403
        assert _get(app.port, "/", {"Host": host}).status == 403
        # The same handshake by the dashboard's own address is accepted (the control).
        own = f"127.0.0.1:{app.port}"
        assert _handshake(app.port, own, f"http://{own}") == 101
        assert _get(app.port, "/").status == 200
        # A second Host header (one allowed, one not) is refused too.
        with pytest.raises(InvalidStatus) as info:
            _ws(app.url, f"http://{host}", {"Host": host})
        assert info.value.response.status_code == 403
        assert app.gate.counts[Verdict.BAD_HOST] == 3
    finally:
        app.stop()


def test_allowed_hosts_admit_a_configured_name(peer: tuple[zenoh.Session, int]) -> None:
    _session, zport = peer
    app = _app(zport, allowed_hosts=["robot1.local"])
    try:
        host = f"robot1.local:{app.port}"
        assert _get(app.port, "/", {"Host": host}).status == 200
        assert _handshake(app.port, host, f"http://{host}") == 101
        assert _handshake(app.port, "other.local:1", "http://other.local:1") == 403
    finally:
        app.stop()


def test_teleop_requires_a_token_for_page_and_websocket(peer: tuple[zenoh.Session, int]) -> None:
    _session, zport = peer
    app = _app(zport, teleop_enabled=True)
    try:
        assert app.token and f"token={app.token}" in app.url
        origin = f"http://127.0.0.1:{app.port}"
        assert _get(app.port, "/").status == 401
        assert _get(app.port, "/?token=wrong-token-of-some-length").status == 401
        with pytest.raises(InvalidStatus) as info:
            _ws(f"http://127.0.0.1:{app.port}/", origin)
        assert info.value.response.status_code == 401
        with pytest.raises(InvalidStatus):
            _ws(f"http://127.0.0.1:{app.port}/", origin, {"Cookie": f"{COOKIE}=nottheone"})
        # The page with the token sets the cookie; the websocket with that cookie is in.
        page = _get(app.port, f"/?token={app.token}")
        assert page.status == 200
        cookie = page.getheader("Set-Cookie") or ""
        assert cookie.startswith(f"{COOKIE}={app.token}") and "HttpOnly" in cookie
        client = ViserWsClient(
            f"http://127.0.0.1:{app.port}/", origin=origin, headers={"Cookie": cookie.split(";")[0]}
        )
        try:
            assert _wait(lambda: client.find("GuiButtonMessage", label="↑ fwd"))
        finally:
            client.close()
        assert app.gate.counts[Verdict.NEED_TOKEN] == 4
    finally:
        app.stop()


def test_a_configured_token_is_required_without_teleop(peer: tuple[zenoh.Session, int]) -> None:
    _session, zport = peer
    token = "a-configured-token-0123"
    app = _app(zport, token=token)
    try:
        assert _get(app.port, "/").status == 401
        assert _get(app.port, f"/?token={token}").status == 200
    finally:
        app.stop()


def test_no_token_on_loopback_without_teleop(peer: tuple[zenoh.Session, int]) -> None:
    _session, zport = peer
    app = _app(zport)
    try:
        assert app.token is None
        assert _get(app.port, "/").status == 200
    finally:
        app.stop()


def _send_update(client: ViserWsClient, uuid: str, value: object) -> None:
    message = {"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}}
    client._ws.send(msgspec.msgpack.encode(message))


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf"), 5.0, 0.0, "fast"])
def test_teleop_refuses_a_bad_speed_and_never_drives_against_its_label(
    peer: tuple[zenoh.Session, int], bad: object
) -> None:
    session, zport = peer
    twists: list[dict[str, float]] = []
    lock = threading.Lock()

    def on_twist(sample: zenoh.Sample) -> None:
        with lock:
            twists.append(decode_json(sample.payload.to_bytes()))

    sub = session.declare_subscriber("ppf/cmd_vel", on_twist)
    app = _app(zport, teleop_enabled=True, teleop_rate_hz=10.0, teleop_max_linear=0.3)
    client = ViserWsClient(app.url, origin=f"http://127.0.0.1:{app.port}")
    try:
        assert _wait(lambda: client.find("GuiSliderMessage", label="speed"))
        assert _wait(lambda: client.find("GuiButtonMessage", label="↑ fwd"))
        slider = client.find("GuiSliderMessage", label="speed")[0]["uuid"]
        fwd = client.find("GuiButtonMessage", label="↑ fwd")[0]["uuid"]
        assert app.teleop is not None
        _send_update(client, slider, bad)
        if not isinstance(bad, str):  # viser itself refuses a string (float() fails)
            assert _wait(lambda: app.teleop is not None and app.teleop.rejected >= 1)
        for _ in range(10):
            client.hold(fwd, 10.0)
            time.sleep(0.05)
        time.sleep(0.4)
        with lock:
            moving = [t for t in twists if (t["vx"], t["vy"], t["wz"]) != (0.0, 0.0, 0.0)]
        # The slider was set back to its last good value (0.5): forward at 0.15 m/s, or
        # nothing; never backwards, never faster, never NaN.
        assert all(math.isfinite(t["vx"]) and 0.0 < t["vx"] <= 0.3 + 1e-9 for t in moving)
        assert all(t["vy"] == 0.0 and t["wz"] == 0.0 for t in moving)
        assert float(app.teleop.speed.value) == 0.5
        app.check()
    finally:
        client.close()
        app.stop()
        sub.undeclare()
