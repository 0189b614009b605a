"""The ``[dashboard]`` configuration table, parsed into a frozen dataclass.

[dashboard]
host = "127.0.0.1"        # bind address of the web server (0.0.0.0: every interface)
port = 8080               # http + websocket port
teleop_enabled = false    # browser teleop panel (2-D pad + rotation); off by default
prefix = "ppf"            # Zenoh key prefix of the service
update_hz = 15.0          # scene/panel refresh rate, decoupled from the telemetry rate
trail_length = 150        # points of the ICM and odometry trails
plot_window = 300         # samples per plot series
teleop_max_linear = 0.3   # m/s at full pad deflection
teleop_max_angular = 0.6  # rad/s at full rotation
teleop_rate_hz = 10.0     # cmd_vel rate while a teleop control is held
token = ""                # page token (>= 16 of A-Z a-z 0-9 - _ . ~); "" : none, or generated
token_file = ""           # read the token from this file instead (first line)
allowed_hosts = []        # DNS names the page may be opened by, besides IPs and localhost
estop_source = "dashboard"  # the source of its e-stop and release (the e-stop authority)

A token is required when the dashboard binds beyond loopback or teleop is on; when none is
configured (token, token_file, or the environment variable PPF_DASHBOARD_TOKEN) one is made
at start and logged with the URL (dashboard/gate.py).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ppf_driver.config_tables import (
    Check,
    check_fields,
    dataclass_from_table,
    flag,
    integer,
    number,
    text,
)
from ppf_driver.errors import ConfigError
from ppf_driver.service.zenoh_io import ZenohKeys

_TOKEN = re.compile(r"^[A-Za-z0-9_.~-]{16,256}$")
_HOSTNAME = re.compile(r"^[A-Za-z0-9]([A-Za-z0-9-]{0,62})(\.[A-Za-z0-9]([A-Za-z0-9-]{0,62}))*$")


def check_token(token: str, where: str) -> str:
    """A token must be 16-256 of A-Z a-z 0-9 - _ . ~ (safe in a URL and a cookie)."""
    if not isinstance(token, str) or not _TOKEN.match(token):
        shown = f"{len(token)} characters" if isinstance(token, str) else repr(token)
        raise ConfigError(
            f"{where}: expected 16-256 characters of A-Z a-z 0-9 - _ . ~, got {shown}"
        )
    return token


_CHECKS: dict[str, Check] = {
    "port": integer(0, 65535),
    "teleop_enabled": flag,
    "update_hz": number(0.5, 60.0),
    "teleop_max_linear": number(0.0, 2.0),
    "teleop_max_angular": number(0.0, 4.0),
    "teleop_rate_hz": number(1.0, 100.0),
    "trail_length": integer(2, 100_000),
    "plot_window": integer(2, 100_000),
    "token": text(empty=True),
    "token_file": text(empty=True),
}


@dataclass(frozen=True)
class DashboardConfig:
    """Settings of the dashboard (see the module docstring for the TOML form and units)."""

    host: str = "127.0.0.1"
    port: int = 8080
    teleop_enabled: bool = False
    prefix: str = "ppf"
    update_hz: float = 15.0
    trail_length: int = 150
    plot_window: int = 300
    teleop_max_linear: float = 0.3
    teleop_max_angular: float = 0.6
    teleop_rate_hz: float = 10.0
    token: str = ""
    token_file: str = ""
    allowed_hosts: tuple[str, ...] = ()
    estop_source: str = "dashboard"

    def __post_init__(self) -> None:
        where = "dashboard"
        if not isinstance(self.host, str) or not self.host:
            raise ConfigError(f"{where}.host: expected an address string, got {self.host!r}")
        if self.host != "localhost":
            try:
                ipaddress.ip_address(self.host)
            except ValueError as err:
                raise ConfigError(
                    f"{where}.host: expected an IP address or 'localhost', got {self.host!r}"
                ) from err
        try:
            ZenohKeys(prefix=self.prefix)
        except (ConfigError, TypeError, AttributeError) as err:
            raise ConfigError(f"{where}.prefix: {err}") from err
        check_fields(self, where, _CHECKS)
        if self.token:
            check_token(self.token, f"{where}.token")
        src = self.estop_source
        if not isinstance(src, str) or not 1 <= len(src) <= 64 or not src.isprintable():
            raise ConfigError(
                f"{where}.estop_source: expected 1..64 printable characters, got {src!r}"
            )
        hosts = self.allowed_hosts
        if isinstance(hosts, str) or not isinstance(hosts, list | tuple):
            raise ConfigError(f"{where}.allowed_hosts: expected a list of names, got {hosts!r}")
        for h in hosts:
            if not isinstance(h, str) or not _HOSTNAME.match(h):
                raise ConfigError(f"{where}.allowed_hosts: expected host names, got {h!r}")
        object.__setattr__(self, "allowed_hosts", tuple(h.lower() for h in hosts))

    @property
    def loopback(self) -> bool:
        """Bound to loopback only (127.x, ::1 or localhost)."""
        if self.host == "localhost":
            return True
        return ipaddress.ip_address(self.host).is_loopback

    @property
    def token_required(self) -> bool:
        """Beyond loopback, or with teleop on, the page needs a token."""
        return self.teleop_enabled or not self.loopback

    @property
    def keys(self) -> ZenohKeys:
        return ZenohKeys(prefix=self.prefix)

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{host}:{self.port}"

    def replace(self, **changes: Any) -> DashboardConfig:
        """A copy with `changes` (checked like the original)."""
        return dataclasses.replace(self, **changes)

    @classmethod
    def from_toml_table(
        cls, table: Mapping[str, Any] | None, *, where: str = "dashboard"
    ) -> DashboardConfig:
        """From a parsed ``[dashboard]`` table (None or empty: the defaults).

        Raises ConfigError naming the key and the value (unknown keys are errors too).
        """
        try:
            return dataclass_from_table(cls, table, where)
        except ConfigError as err:
            if where == "dashboard":
                raise
            raise ConfigError(str(err).replace("dashboard.", f"{where}.", 1)) from err
