"""Who may drive: the client roles and the Zenoh configurations of `ppf-driver certs` (pure).

No I/O: the command (`ppf_driver/commands/certs.py`) writes what these functions return.

Roles (a client certificate's common name is the client's NAME; the robot's ACL grants by it):

- ``drive``: velocity commands (ppf/cmd_vel, the ROS 2 cmd_vel keys), ppf/estop, ppf/reset,
  and everything ``view`` may.
- ``estop``: ppf/estop only (engage, and release under the e-stop authority rules), and
  everything ``view`` may.
- ``view``: subscribe (ppf/odom, ppf/state, the ROS outputs), query ppf/status, watch the
  liveliness token. No put on any key.

A session without a certificate signed by the CA cannot connect at all (mutual TLS), and a
certificate of the CA whose name is not in the ACL matches no subject: everything it sends is
denied (``default_permission: deny``).
"""

from __future__ import annotations

import ipaddress
import re
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

from ppf_driver.errors import ConfigError

DEFAULT_LISTEN = "tls/[::]:7447"
#: The robot's certificate common name (clients verify its address, not this name).
ROBOT_NAME = "ppf-driver-robot"
#: Names a client may not take: they are the CA's and the robot's files.
RESERVED_NAMES = frozenset({"ca", "robot"})
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,62}$")
_ENDPOINT = re.compile(r"^tls/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):(\d{1,5})$")
_WILDCARD_HOSTS = frozenset({"0.0.0.0", "::"})


class Role(Enum):
    """What a client's certificate lets it do (see the module docstring)."""

    DRIVE = "drive"
    ESTOP = "estop"
    VIEW = "view"


@dataclass(frozen=True)
class ClientSpec:
    """One client of `ppf-driver certs`: its certificate name and its role."""

    name: str
    role: Role


@dataclass(frozen=True)
class TlsEndpoint:
    """A ``tls/HOST:PORT`` endpoint; `host` without brackets."""

    host: str
    port: int

    @property
    def wildcard(self) -> bool:
        return self.host in _WILDCARD_HOSTS

    def text(self, host: str | None = None) -> str:
        h = self.host if host is None else host
        return f"tls/[{h}]:{self.port}" if ":" in h else f"tls/{h}:{self.port}"


def parse_client(spec: str) -> ClientSpec:
    """``NAME`` or ``NAME:ROLE`` (role drive, estop or view; default drive)."""
    name, sep, role_text = spec.partition(":")
    if not _NAME.match(name):
        raise ConfigError(
            f"--client {spec!r}: NAME must be 1-63 letters, digits, '.', '_' or '-' "
            f"(starting with a letter or digit), got {name!r}"
        )
    if name.lower() in RESERVED_NAMES:
        raise ConfigError(f"--client {spec!r}: the name {name!r} is reserved (its files exist)")
    if not sep:
        return ClientSpec(name, Role.DRIVE)
    try:
        role = Role(role_text)
    except ValueError:
        roles = ", ".join(r.value for r in Role)
        raise ConfigError(
            f"--client {spec!r}: unknown role {role_text!r} (expected one of {roles})"
        ) from None
    return ClientSpec(name, role)


def parse_clients(specs: Sequence[str]) -> list[ClientSpec]:
    """Every spec parsed; duplicate names (case-insensitive, as file names may be) are errors."""
    clients = [parse_client(s) for s in specs]
    seen: dict[str, str] = {}
    for c in clients:
        key = c.name.lower()
        if key in seen:
            raise ConfigError(f"--client: the name {c.name!r} is given twice ({seen[key]!r})")
        seen[key] = c.name
    return clients


def parse_endpoint(text: str) -> TlsEndpoint:
    """``tls/HOST:PORT`` (HOST an IP address, ``[IPv6]`` or a host name; PORT 1..65535)."""
    match = _ENDPOINT.match(text)
    if match is None:
        raise ConfigError(
            f"--listen: expected tls/HOST:PORT (e.g. tls/[::]:7447, tls/192.168.1.5:7447), "
            f"got {text!r}"
        )
    host = match.group(1)
    if host.startswith("["):
        host = host[1:-1]
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise ConfigError(f"--listen {text!r}: {host!r} is not an IPv6 address") from None
    port = int(match.group(2))
    if not 0 < port < 65536:
        raise ConfigError(f"--listen {text!r}: port must be 1..65535, got {port}")
    return TlsEndpoint(host, port)


def command_keys(prefix: str = "ppf", ros_topic: str = "cmd_vel") -> list[str]:
    """The velocity command keys: JSON, zenoh-bridge-ros2dds and rmw_zenoh (any ROS type)."""
    return [f"{prefix}/cmd_vel", ros_topic, f"*/{ros_topic}/*/*"]


def _read_rule() -> dict[str, Any]:
    return {
        "id": "read",
        "messages": [
            "declare_subscriber",
            "query",
            "declare_liveliness_subscriber",
            "liveliness_query",
        ],
        "flows": ["ingress"],
        "permission": "allow",
        "key_exprs": ["**"],
    }


def access_control(
    clients: Sequence[ClientSpec], prefix: str = "ppf", ros_topic: str = "cmd_vel"
) -> dict[str, Any]:
    """The robot's ``access_control`` section: rules per role, subjects by certificate name."""
    rules: list[dict[str, Any]] = [
        {
            "id": "drive-in",
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [*command_keys(prefix, ros_topic), f"{prefix}/estop", f"{prefix}/reset"],
        },
        {
            "id": "estop-in",
            "messages": ["put"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": [f"{prefix}/estop"],
        },
        _read_rule(),
        {
            "id": "service-out",
            "messages": [
                "put",
                "delete",
                "declare_subscriber",
                "query",
                "reply",
                "declare_queryable",
                "liveliness_token",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": ["**"],
        },
    ]
    role_rules = {
        Role.DRIVE: ["drive-in", "read", "service-out"],
        Role.ESTOP: ["estop-in", "read", "service-out"],
        Role.VIEW: ["read", "service-out"],
    }
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role in Role:
        names = sorted(c.name for c in clients if c.role is role)
        if not names:
            # An empty cert_common_names list would match every session: leave the role out.
            continue
        subject = f"role-{role.value}"
        subjects.append({"id": subject, "cert_common_names": names})
        policies.append({"id": f"{role.value}", "rules": role_rules[role], "subjects": [subject]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _no_scouting() -> dict[str, Any]:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def robot_config(
    directory: str,
    listen: TlsEndpoint,
    clients: Sequence[ClientSpec],
    prefix: str = "ppf",
    ros_topic: str = "cmd_vel",
) -> dict[str, Any]:
    """zenoh-robot.json5: listen on `listen` only (mTLS), no scouting, the ACL by name."""
    return {
        "mode": "peer",
        "scouting": _no_scouting(),
        "listen": {"endpoints": [listen.text()]},
        "connect": {"endpoints": []},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": f"{directory}/ca.pem",
                    "listen_certificate": f"{directory}/robot.pem",
                    "listen_private_key": f"{directory}/robot.key",
                    "connect_certificate": f"{directory}/robot.pem",
                    "connect_private_key": f"{directory}/robot.key",
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            }
        },
        "access_control": access_control(clients, prefix, ros_topic),
    }


def client_config(directory: str, connect: str, client: ClientSpec) -> dict[str, Any]:
    """zenoh-NAME.json5: connect to the robot's endpoint with NAME's certificate."""
    return {
        "mode": "peer",
        "scouting": _no_scouting(),
        "listen": {"endpoints": []},
        "connect": {"endpoints": [connect]},
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": f"{directory}/ca.pem",
                    "connect_certificate": f"{directory}/{client.name}.pem",
                    "connect_private_key": f"{directory}/{client.name}.key",
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            }
        },
    }


def connect_endpoint(listen: TlsEndpoint, host: str | None) -> str:
    """Where clients connect: the listen host, or `host` when it listens on a wildcard."""
    if not listen.wildcard:
        return listen.text()
    if not host:
        raise ConfigError(
            f"--listen {listen.text()!r} listens on every address: --host NAME must say "
            "where clients reach the robot"
        )
    return listen.text(host)


def robot_hosts(listen: TlsEndpoint, host: str | None) -> list[str]:
    """The names and addresses in the robot certificate: what clients may connect to."""
    hosts = [h for h in (host, None if listen.wildcard else listen.host) if h]
    hosts += ["localhost", "127.0.0.1", "::1"]
    out: list[str] = []
    for h in hosts:
        if h not in out:
            out.append(h)
    return out
