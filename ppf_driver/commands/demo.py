"""`ppf-driver demo`: simulated undercarriage + driver service + dashboard, nothing to configure.

The simulated drives run in a process of their own (`sim_backend.process.SimProcess`),
joined to the service by a CAN bus over a Unix socket pair (`hw.socket_bus`: no network, no
address), so the service's CPU figures are its own; the dashboard has its own process too.
The Zenoh session listens on tcp/127.0.0.1 only (port 7450, or the next free one up to 7499;
never rmw_zenohd's 7447), prints the endpoint and writes it to an endpoint file (see
ppf_driver.service.endpoints), where clients on this machine find it with nothing configured:

    ppf-driver teleop --keyboard
    python -c "from ppf_driver.service.client import PpfClient; PpfClient().send_twist(...)"

It also connects to a Zenoh router on this host (tcp/127.0.0.1:7447: rmw_zenohd), retried in
the background while none runs, so ROS 2 nodes with rmw_zenoh see the demo's node.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
from typing import Any

HELP = "simulated undercarriage + service + dashboard in one command, nothing to configure"

log = logging.getLogger("ppf_driver.demo")


#: The demo's simulated drives run in their own process, but on a busy laptop that process
#: may be starved and their answers late by tens of milliseconds (measured at load 4 to 6 on
#: 2 cores: the packaged pdo_max_missed = 2 trips at 200 Hz). These supervision times are
#: loosened for the demo only; `run` uses the configured ones.
DEMO_DRIVE_SUPERVISION = {
    "pdo_max_missed": 10,
    "steer_heartbeat_timeout_ms": 1500,
    "drive_heartbeat_timeout_ms": 1500,
    "host_heartbeat_timeout_ms": 1500,
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--headless", action="store_true", help="no dashboard")
    parser.add_argument(
        "--duration",
        type=float,
        default=None,
        help="run for S seconds, then stop (default: until Ctrl-C)",
    )
    parser.add_argument("--port", type=int, default=8080, help="dashboard port (127.0.0.1)")
    parser.add_argument(
        "--zenoh-config",
        default=None,
        help="Zenoh JSON5 file for the service (default: listen on "
        "tcp/127.0.0.1:7450 or the next free port, scouting off)",
    )
    parser.add_argument(
        "--config", default=None, help="TOML config (default: the packaged Care-O-bot 3 profile)"
    )
    parser.add_argument(
        "--controller",
        choices=["ppf", "pf"],
        default=None,
        help="override [service].controller (mpc and pf-classic are study baselines: simulate)",
    )
    parser.add_argument(
        "--teleop", action="store_true", help="enable the dashboard's browser teleop pad"
    )


def _loopback_endpoints(config: object) -> list[int | str]:
    """Where a client on this machine reaches a session with `config`: its tcp listen
    endpoints, with a wildcard host replaced by 127.0.0.1 (empty: none)."""
    import json

    try:
        endpoints = json.loads(config.get_json("listen/endpoints"))  # type: ignore[attr-defined]
    except Exception:
        endpoints = []
    out: list[int | str] = []
    for endpoint in endpoints if isinstance(endpoints, list) else []:
        if not isinstance(endpoint, str) or not endpoint.startswith("tcp/"):
            continue
        port = endpoint.rsplit(":", 1)[-1]
        if port.isdigit():
            out.append(f"tcp/127.0.0.1:{port}")
    return out


def dashboard_zenoh(zenoh_file: str, config: object) -> dict[str, Any] | str:
    """The dashboard's Zenoh settings for a service on `zenoh_file`: its tcp endpoints on
    loopback, or else (a TLS-only service, as `ppf-driver certs` writes) the client file
    ``zenoh-dashboard.json5`` beside it."""
    from pathlib import Path

    from ppf_driver.errors import ConfigError
    from ppf_driver.service.zenoh_config import loopback_settings

    connect = _loopback_endpoints(config)
    if connect:
        return loopback_settings(connect=connect)
    beside = Path(zenoh_file).resolve().parent / "zenoh-dashboard.json5"
    if beside.is_file():
        return str(beside)
    raise ConfigError(
        f"--zenoh-config {zenoh_file!r}: no tcp listen endpoint and no {str(beside)!r} for "
        "the dashboard (ppf-driver certs writes one; or run with --headless)"
    )


def run(args: argparse.Namespace) -> int:
    from ppf_driver.commands.run import serve
    from ppf_driver.errors import PpfError
    from ppf_driver.service.app import DriverService
    from ppf_driver.service.config import (
        config_from_document,
        load_config,
        service_settings_from_table,
    )
    from ppf_driver.service.endpoints import ROUTER_PORT, EndpointFile, free_demo_port
    from ppf_driver.service.zenoh_config import load_config as load_zenoh_config
    from ppf_driver.service.zenoh_config import loopback_config, loopback_settings
    from sim_backend.process import SimProcess

    try:
        config = load_config(args.config)
        document = dict(config.document)
        document["drives"] = {**document["drives"], **DEMO_DRIVE_SUPERVISION}
        config = config_from_document(document, config.source + " (demo supervision)")
        config = dataclasses.replace(
            config, hw=config.hw.with_bus(f"socketpair:ppf-demo-sim-{os.getpid()}")
        )
        if args.controller:
            table = {**config.document.get("service", {}), "controller": args.controller}
            config = dataclasses.replace(
                config, service=service_settings_from_table(table, "--controller")
            )
        if args.zenoh_config:
            zenoh_config = load_zenoh_config(args.zenoh_config)
            connect = _loopback_endpoints(zenoh_config)
            dash_zenoh: dict[str, Any] | str = (
                {} if args.headless else dashboard_zenoh(args.zenoh_config, zenoh_config)
            )
            endpoint_note = f"as configured in {args.zenoh_config}"
        else:
            port = free_demo_port()
            zenoh_config = loopback_config(listen_port=port, connect=[ROUTER_PORT])
            connect = [f"tcp/127.0.0.1:{port}"]
            dash_zenoh = loopback_settings(connect=connect)
            endpoint_note = f"tcp/127.0.0.1:{port}"
    except (PpfError, OSError) as err:
        print(f"ppf-driver demo: {err}", file=sys.stderr)
        return 2

    try:
        sim = SimProcess(document).start()
    except PpfError as err:
        print(f"ppf-driver demo: {err}", file=sys.stderr)
        return 1
    dashboard = None
    # A TLS-only service (ppf-driver certs) has no plain endpoint to advertise: its clients
    # connect with their zenoh-NAME.json5.
    endpoint_file = EndpointFile(str(connect[0])) if connect else None

    def start_dashboard() -> None:
        nonlocal dashboard
        print(f"ppf-driver demo: service up; Zenoh {endpoint_note}", flush=True)
        if endpoint_file is None:
            where = "not written (no tcp endpoint): clients connect with their Zenoh file"
        else:
            try:
                where = f"written to {endpoint_file.write()}: clients on this host find it"
            except OSError as err:
                where = f"not written ({err}): clients need --connect {connect[0]}"
        print(f"ppf-driver demo: endpoint {where}", flush=True)
        if args.headless:
            return
        from dashboard.process import DashboardProcess

        dash_config = config.dashboard.replace(
            host="127.0.0.1",
            port=args.port,
            prefix=config.zenoh.prefix,
            teleop_enabled=config.dashboard.teleop_enabled or args.teleop,
        )
        # Its own process: the dashboard (viser's import, its server, its redraws) never
        # competes with the control loop and the simulated drives for this process's GIL.
        dashboard = DashboardProcess(dash_config, dash_zenoh).start()
        print(f"ppf-driver demo: dashboard at {dashboard.url}", flush=True)

    try:
        return serve(
            DriverService(config, bus=sim.bus, zenoh_config=zenoh_config),
            args.duration,
            on_started=start_dashboard,
        )
    finally:
        if endpoint_file is not None:
            endpoint_file.remove()
        if dashboard is not None:
            dashboard.stop()
        sim.stop()
