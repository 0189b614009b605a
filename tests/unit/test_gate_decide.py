"""dashboard/gate.py `decide` (pure), teleop `labelled`, and the [dashboard] token keys."""

from __future__ import annotations

import pytest

from dashboard.config import DashboardConfig
from dashboard.gate import COOKIE, GatePolicy, Verdict, decide, host_allowed, origin_matches
from dashboard.teleop_panel import labelled
from ppf_driver.errors import ConfigError

TOKEN = "0123456789abcdef-token"
WS = {"Upgrade": "websocket"}


@pytest.mark.parametrize(
    ("host", "ok"),
    [
        ("127.0.0.1:8080", True),
        ("[::1]:8080", True),
        ("localhost:8080", True),
        ("192.168.1.5", True),
        ("evil.example:8080", False),
        ("robot1.local:8080", False),
        ("", False),
    ],
)
def test_host(host: str, ok: bool) -> None:
    assert host_allowed(host, GatePolicy()) is ok


def test_allowed_hosts_are_case_insensitive() -> None:
    assert host_allowed("Robot1.Local:8080", GatePolicy.of(None, ["robot1.local"]))


@pytest.mark.parametrize(
    ("origin", "host", "ok"),
    [
        ("http://127.0.0.1:8080", "127.0.0.1:8080", True),
        ("https://robot:443", "robot", True),
        ("http://127.0.0.1:8081", "127.0.0.1:8080", False),
        ("http://evil.example", "127.0.0.1:8080", False),
        ("null", "127.0.0.1:8080", False),
        ("file://", "127.0.0.1:8080", False),
    ],
)
def test_origin(origin: str, host: str, ok: bool) -> None:
    assert origin_matches(origin, host) is ok


def test_verdicts() -> None:
    open_ = GatePolicy()
    host = {"Host": "127.0.0.1:8080"}
    assert decide(open_, host, "/") is Verdict.ALLOW
    assert decide(open_, {**host, **WS}, "/") is Verdict.ALLOW  # no Origin: not a browser
    bad = {**host, **WS, "Origin": "http://evil.example"}
    assert decide(open_, bad, "/") is Verdict.BAD_ORIGIN
    assert decide(open_, {"Host": "evil.example:8080"}, "/") is Verdict.BAD_HOST
    assert decide(open_, {}, "/") is Verdict.BAD_HOST
    locked = GatePolicy.of(TOKEN)
    assert decide(locked, host, "/") is Verdict.NEED_TOKEN
    assert decide(locked, host, "/?token=wrong") is Verdict.NEED_TOKEN
    assert decide(locked, host, f"/?token={TOKEN}") is Verdict.ALLOW_SET_COOKIE
    assert decide(locked, {**host, **WS}, f"/?token={TOKEN}") is Verdict.ALLOW
    assert decide(locked, {**host, "Cookie": f"{COOKIE}={TOKEN}"}, "/") is Verdict.ALLOW
    assert decide(locked, {**host, "Cookie": f"{COOKIE}=x"}, "/") is Verdict.NEED_TOKEN
    assert decide(locked, {**host, "Cookie": "garbage;;=="}, "/") is Verdict.NEED_TOKEN
    # The origin check comes before the token: a foreign page with a stolen cookie is out.
    stolen = {**bad, "Cookie": f"{COOKIE}={TOKEN}"}
    assert decide(locked, stolen, "/") is Verdict.BAD_ORIGIN


@pytest.mark.parametrize(
    ("twist", "button", "ok"),
    [
        ((0.15, 0.0, 0.0), (1.0, 0.0, 0.0), True),
        ((-0.15, 0.0, 0.0), (1.0, 0.0, 0.0), False),
        ((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), False),
        ((0.1, 0.1, 0.0), (1.0, 0.0, 0.0), False),
        ((float("nan"), 0.0, 0.0), (1.0, 0.0, 0.0), False),
        ((0.4, 0.0, 0.0), (1.0, 0.0, 0.0), False),
        ((0.0, 0.0, -0.3), (0.0, 0.0, -1.0), True),
    ],
)
def test_labelled(
    twist: tuple[float, float, float], button: tuple[float, float, float], ok: bool
) -> None:
    assert labelled(twist, button, 0.3, 0.6) is ok


def test_token_required_beyond_loopback_or_with_teleop() -> None:
    assert not DashboardConfig().token_required
    assert DashboardConfig(teleop_enabled=True).token_required
    assert DashboardConfig(host="0.0.0.0").token_required
    assert not DashboardConfig(host="127.0.0.2").token_required


@pytest.mark.parametrize("token", ["short", "has space in it 0123", "x" * 300])
def test_a_bad_token_is_a_config_error_that_does_not_show_it(token: str) -> None:
    with pytest.raises(ConfigError, match=r"dashboard\.token") as info:
        DashboardConfig(token=token)
    assert token not in str(info.value)


def test_allowed_hosts_must_be_names() -> None:
    with pytest.raises(ConfigError, match="allowed_hosts"):
        DashboardConfig.from_toml_table({"allowed_hosts": "robot1.local"})
    with pytest.raises(ConfigError, match="allowed_hosts"):
        DashboardConfig.from_toml_table({"allowed_hosts": ["a b"]})
    assert DashboardConfig.from_toml_table({"allowed_hosts": ["Robot1.local"]}).allowed_hosts == (
        "robot1.local",
    )
