"""One rule for where the Zenoh clients (teleop, dashboard, PpfClient) find the service.

The demo listens on tcp/127.0.0.1:DEMO_PORT (7450, or the next free port up to 7499: never
7447, rmw_zenohd's and zenoh-bridge-ros2dds's port, nor 7448, the robot service's), prints
that endpoint, and writes it to ``<runtime dir>/ppf-driver/demo-<pid>.json`` while it runs
(runtime dir: $XDG_RUNTIME_DIR, else /tmp/ppf-driver-<uid>); the file goes when it stops.

A client, with nothing configured, connects (multicast scouting off: it never scouts the LAN):

1. ``--zenoh-config FILE``: that standard Zenoh JSON5 file, whatever it says;
2. ``--connect ENDPOINT`` (or $PPF_ZENOH_CONNECT): that endpoint;
3. a demo running on this host (its endpoint file, the process alive): the demo's endpoint;
   two demos at once: an error that lists both and asks for --connect;
4. else tcp/127.0.0.1:7448, a service on this host with the robot's default configuration.
"""

from __future__ import annotations

import json
import logging
import os
import re
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from ppf_driver.errors import ConfigError
from ppf_driver.service.zenoh_config import DEFAULT_LISTEN_PORT, load_config

_log = logging.getLogger(__name__)

DEMO_PORT = 7450
DEMO_PORT_LAST = 7499
ROUTER_PORT = 7447
ENV_CONNECT = "PPF_ZENOH_CONNECT"
LOCAL_SERVICE = f"tcp/127.0.0.1:{DEFAULT_LISTEN_PORT}"
_ENDPOINT = re.compile(r"^(tcp|tls|udp|quic)/[^\s/]+:\d{1,5}$")


def runtime_dir() -> Path:
    """Where running demos leave their endpoint files (per user)."""
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base and Path(base).is_dir():
        return Path(base) / "ppf-driver"
    return Path("/tmp") / f"ppf-driver-{os.getuid()}"


def free_demo_port(first: int = DEMO_PORT, last: int = DEMO_PORT_LAST) -> int:
    """The first port in first..last free on 127.0.0.1; OSError if none."""
    for port in range(first, last + 1):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise OSError(f"no free TCP port on 127.0.0.1 in {first}..{last}")


@dataclass(frozen=True)
class DemoEndpoint:
    """A running demo's endpoint, as written to its file."""

    pid: int
    endpoint: str
    path: Path


class EndpointFile:
    """The demo's endpoint file: written on `write()`, removed on `remove()` (and on exit)."""

    def __init__(self, endpoint: str, directory: Path | None = None) -> None:
        self.endpoint = endpoint
        self.directory = directory or runtime_dir()
        self.path = self.directory / f"demo-{os.getpid()}.json"

    def write(self) -> Path:
        self.directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"pid": os.getpid(), "endpoint": self.endpoint}) + "\n")
        tmp.replace(self.path)
        return self.path

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def running_demos(directory: Path | None = None) -> list[DemoEndpoint]:
    """Demos running on this host (files of dead processes are removed)."""
    d = directory or runtime_dir()
    out: list[DemoEndpoint] = []
    for path in sorted(d.glob("demo-*.json")) if d.is_dir() else []:
        try:
            data: Any = json.loads(path.read_text())
            pid, endpoint = int(data["pid"]), str(data["endpoint"])
        except (OSError, ValueError, KeyError, TypeError):
            _log.warning("ignoring the unreadable demo endpoint file %s", path)
            continue
        if not _alive(pid):
            path.unlink(missing_ok=True)
            continue
        out.append(DemoEndpoint(pid, endpoint, path))
    return out


def check_endpoint(endpoint: str) -> str:
    if not isinstance(endpoint, str) or not _ENDPOINT.match(endpoint):
        raise ConfigError(
            f"--connect: expected a Zenoh endpoint such as tcp/127.0.0.1:7450 or "
            f"tcp/robot.local:7448, got {endpoint!r}"
        )
    return endpoint


def client_endpoint(connect: str | None = None, directory: Path | None = None) -> str:
    """The endpoint a client connects to by the rule above (steps 2 to 4)."""
    chosen = connect or os.environ.get(ENV_CONNECT) or None
    if chosen:
        return check_endpoint(chosen)
    demos = running_demos(directory)
    if len(demos) > 1:
        listing = ", ".join(f"{d.endpoint} (pid {d.pid})" for d in demos)
        raise ConfigError(
            f"{len(demos)} demos run on this host: {listing}; pick one with --connect"
        )
    if demos:
        return demos[0].endpoint
    return LOCAL_SERVICE


def client_settings(endpoint: str) -> dict[str, Any]:
    """Peer, scouting off, no listener, one connect endpoint (retried while absent)."""
    return {
        "mode": "peer",
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "listen/endpoints": [],
        "connect/endpoints": [endpoint],
    }


def client_config(
    zenoh_config: str | Path | None = None,
    connect: str | None = None,
    directory: Path | None = None,
) -> zenoh.Config:
    """The Zenoh config of a client by the rule above."""
    if zenoh_config is not None:
        return load_config(zenoh_config)
    config = zenoh.Config()
    for key, value in client_settings(client_endpoint(connect, directory)).items():
        try:
            config.insert_json5(key, json.dumps(value))
        except zenoh.ZError as err:
            raise ConfigError(f"zenoh config: cannot set {key} = {value!r}: {err}") from err
    return config
