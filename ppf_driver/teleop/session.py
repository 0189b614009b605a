"""Zenoh configuration of the clients (teleop, dashboard): the shared endpoint rule.

See ppf_driver.service.endpoints: --zenoh-config FILE, else --connect ENDPOINT (or
$PPF_ZENOH_CONNECT), else a demo running on this host, else tcp/127.0.0.1:7448; multicast
scouting always off unless a file turns it on.
"""

from __future__ import annotations

import zenoh

from ppf_driver.service.endpoints import client_config as _client_config


def client_config(path: str | None = None, connect: str | None = None) -> zenoh.Config:
    """The Zenoh config of a client: `path` (JSON5 file) if given, else the endpoint rule."""
    return _client_config(path, connect)
