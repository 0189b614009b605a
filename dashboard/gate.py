"""Who may open the dashboard: the Host and Origin check and the optional token.

See docs/security.md, "The dashboard".

Every HTTP request and websocket handshake to the dashboard's port passes `decide` first:

1. **Host.** The ``Host`` header must name an IP address, ``localhost`` or one of
   ``[dashboard] allowed_hosts``. A DNS name an attacker controls (DNS rebinding: a page of
   evil.example whose name then resolves to the robot) is refused (403).
2. **Origin** (websocket only). A browser sends the page's origin with every websocket
   handshake; it must be this dashboard itself (``http(s)://`` + the Host header). A page of
   another site that opens ``ws://robot:8080`` is refused (403): it could otherwise read the
   telemetry, press E-STOP or release, and with teleop drive the base. A handshake without an
   Origin header is not a browser's (any program can send any Origin, so it would prove
   nothing) and passes this check; the token, when set, still applies.
3. **Token** (when configured or required). The request must carry the cookie
   ``ppf_dashboard_token`` or the query parameter ``token``; a page loaded with the right
   ``?token=`` gets the cookie (HttpOnly, SameSite=Strict), so the viser websocket that page
   opens carries it. Otherwise 401.

viser (1.1) has no hook for its websocket handshake: `install` wraps the ``process_request``
that viser's server hands to ``websockets.asyncio.server.serve`` (through a namespace that
replaces only that one function in viser's ``_infra`` module; nothing else in the process
sees it). A viser version whose ``_infra`` does not call it so fails the check in `install`,
and the dashboard refuses to start rather than serve ungated.
"""

from __future__ import annotations

import hmac
import http
import ipaddress
import logging
import threading
import urllib.parse
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from enum import Enum
from http.cookies import CookieError, SimpleCookie
from typing import Any

from ppf_driver.errors import PpfError

_log = logging.getLogger(__name__)

COOKIE = "ppf_dashboard_token"
QUERY = "token"


class Verdict(Enum):
    ALLOW = "allow"
    ALLOW_SET_COOKIE = "allow, set the token cookie"
    BAD_HOST = "host not allowed"
    BAD_ORIGIN = "origin not this dashboard"
    NEED_TOKEN = "token missing or wrong"


@dataclass(frozen=True)
class GatePolicy:
    """token: None (no token asked) or the secret; allowed_hosts: DNS names besides IPs and
    localhost that the Host header may carry (lower case)."""

    token: str | None = None
    allowed_hosts: frozenset[str] = frozenset()

    @classmethod
    def of(cls, token: str | None, allowed_hosts: Iterable[str] = ()) -> GatePolicy:
        return cls(token or None, frozenset(h.lower() for h in allowed_hosts))


def _hostname(host_header: str) -> str | None:
    """The host part of a Host header (``name``, ``name:port``, ``[v6]:port``)."""
    h = host_header.strip().lower()
    if not h:
        return None
    if h.startswith("["):
        end = h.find("]")
        return h[1:end] if end > 0 else None
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


def host_allowed(host_header: str | None, policy: GatePolicy) -> bool:
    name = _hostname(host_header or "")
    if name is None:
        return False
    if name == "localhost" or name in policy.allowed_hosts:
        return True
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def origin_matches(origin: str, host_header: str) -> bool:
    """The Origin is this dashboard: http(s) and the same host[:port] as the Host header."""
    try:
        parts = urllib.parse.urlsplit(origin.strip())
    except ValueError:
        return False
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return False
    default = {"http": ":80", "https": ":443"}[parts.scheme]

    def norm(netloc: str) -> str:
        n = netloc.lower()
        return n[: -len(default)] if n.endswith(default) else n

    return norm(parts.netloc) == norm(host_header.strip())


def _cookie_token(cookie_header: str | None) -> str | None:
    if not cookie_header:
        return None
    jar: SimpleCookie = SimpleCookie()
    try:
        jar.load(cookie_header)
    except CookieError:
        return None
    morsel = jar.get(COOKIE)
    return None if morsel is None else morsel.value


def _same(a: str | None, b: str) -> bool:
    return a is not None and hmac.compare_digest(a.encode(), b.encode())


_MULTIPLE = object()


def _one(headers: Mapping[str, str], name: str) -> Any:
    """The header's value, None when absent, `_MULTIPLE` when it is given more than once."""
    get_all = getattr(headers, "get_all", None)
    if get_all is not None:
        values = get_all(name)
        if len(values) > 1:
            return _MULTIPLE
        return values[0] if values else None
    return headers.get(name)


def _shown(headers: Mapping[str, str], name: str) -> str | None:
    value = _one(headers, name)
    return "(given more than once)" if value is _MULTIPLE else value


def decide(policy: GatePolicy, headers: Mapping[str, str], path: str) -> Verdict:
    """The verdict on one request (pure). headers: case-insensitive names are the caller's
    job (websockets' Headers is); path: the request target with its query. A Host or Origin
    header given twice is refused."""
    host = _one(headers, "Host")
    if not isinstance(host, str) or not host_allowed(host, policy):
        return Verdict.BAD_HOST
    websocket = str(_one(headers, "Upgrade") or "").lower() == "websocket"
    origin = _one(headers, "Origin")
    if (
        websocket
        and origin is not None
        and (not isinstance(origin, str) or not origin_matches(origin, host))
    ):
        return Verdict.BAD_ORIGIN
    if policy.token is None:
        return Verdict.ALLOW
    cookie = _one(headers, "Cookie")
    if isinstance(cookie, str) and _same(_cookie_token(cookie), policy.token):
        return Verdict.ALLOW
    query = urllib.parse.parse_qs(urllib.parse.urlsplit(path).query)
    if any(_same(v, policy.token) for v in query.get(QUERY, [])):
        return Verdict.ALLOW if websocket else Verdict.ALLOW_SET_COOKIE
    return Verdict.NEED_TOKEN


class GateCounters:
    """Refusals per verdict (thread-safe), for tests and the log."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.counts: dict[Verdict, int] = {v: 0 for v in Verdict}

    def add(self, verdict: Verdict) -> None:
        with self._lock:
            self.counts[verdict] += 1

    def refused(self) -> int:
        with self._lock:
            return sum(
                n
                for v, n in self.counts.items()
                if v not in (Verdict.ALLOW, Verdict.ALLOW_SET_COOKIE)
            )


# ------------------------------------------------------------------------- the viser hook

_install_lock = threading.Lock()
#: The policy of the viser server being constructed (held under `_construct_lock`).
_pending: list[tuple[GatePolicy, GateCounters]] = []
_construct_lock = threading.Lock()
_DEFAULT = (GatePolicy(), GateCounters())


class _Namespace:
    """Attributes of `real`, some replaced."""

    def __init__(self, real: Any, **replaced: Any) -> None:
        self._real = real
        self.__dict__.update(replaced)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._real, name)


def _respond(connection: Any, verdict: Verdict, body: str) -> Any:
    status = (
        http.HTTPStatus.UNAUTHORIZED if verdict is Verdict.NEED_TOKEN else http.HTTPStatus.FORBIDDEN
    )
    return connection.respond(status, body + "\n")


def _gated(
    inner: Callable[[Any, Any], Any] | None, policy: GatePolicy, counters: GateCounters
) -> Callable[[Any, Any], Any]:
    def process_request(connection: Any, request: Any) -> Any:
        try:
            verdict = decide(policy, request.headers, request.path)
        except Exception:  # fail closed: a request the gate cannot judge is refused
            _log.exception("dashboard: the gate failed on a request; refused")
            return connection.respond(http.HTTPStatus.BAD_REQUEST, "bad request\n")
        counters.add(verdict)
        if verdict is Verdict.NEED_TOKEN:
            _log.warning("dashboard: refused %s (no valid token)", request.path.split("?")[0])
            return _respond(connection, verdict, "ppf-driver dashboard: open it with ?token=...")
        if verdict in (Verdict.BAD_HOST, Verdict.BAD_ORIGIN):
            _log.warning(
                "dashboard: refused a request (%s): Host %r, Origin %r",
                verdict.value,
                _shown(request.headers, "Host"),
                _shown(request.headers, "Origin"),
            )
            return _respond(connection, verdict, f"ppf-driver dashboard: {verdict.value}")
        response = inner(connection, request) if inner is not None else None
        if verdict is Verdict.ALLOW_SET_COOKIE and response is not None and policy.token:
            response.headers["Set-Cookie"] = (
                f"{COOKIE}={policy.token}; Path=/; HttpOnly; SameSite=Strict"
            )
        return response

    return process_request


def install() -> None:
    """Put the gate into viser's server (idempotent); raises PpfError when viser's internals
    are not what the gate expects (the dashboard must not then serve)."""
    import websockets
    import websockets.asyncio.server

    try:
        import viser.infra._infra as infra
    except ImportError as err:
        raise PpfError(f"dashboard gate: viser.infra._infra not found ({err})") from err
    with _install_lock:
        current = getattr(infra, "websockets", None)
        if isinstance(current, _Namespace):
            return
        if current is not websockets:
            raise PpfError("dashboard gate: viser's server no longer uses websockets as expected")
        real_serve = websockets.asyncio.server.serve

        def serve(*args: Any, process_request: Any = None, **kwargs: Any) -> Any:
            policy, counters = _pending[-1] if _pending else _DEFAULT
            return real_serve(
                *args, process_request=_gated(process_request, policy, counters), **kwargs
            )

        infra.websockets = _Namespace(  # type: ignore[assignment]
            websockets,
            asyncio=_Namespace(
                websockets.asyncio,
                server=_Namespace(websockets.asyncio.server, serve=serve),
            ),
        )


def gated_viser_server(policy: GatePolicy, counters: GateCounters, **kwargs: Any) -> Any:
    """A viser.ViserServer whose every request passes `decide(policy, ...)`."""
    import viser

    install()
    with _construct_lock:
        _pending.append((policy, counters))
        try:
            return viser.ViserServer(**kwargs)
        finally:
            _pending.pop()
