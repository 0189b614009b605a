"""`ppf-driver demo`: simulated undercarriage + driver service + dashboard, nothing to configure.

Everything runs in this process on a private in-process CAN bus (python-can `virtual`); the
Zenoh session listens on tcp/127.0.0.1 only (port 7447, or the next free one), so outside
clients on this machine can drive the base:

    ppf-driver teleop --keyboard
    python -c "from ppf_driver.service.client import PpfClient; ..."
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import socket
import sys

HELP = "simulated undercarriage + service + dashboard in one command, nothing to configure"

log = logging.getLogger("ppf_driver.demo")

DEMO_ZENOH_PORT = 7447

#: The demo's simulated drives share this process (and its GIL) with the service and the
#: dashboard, so on a busy laptop their answers can be late by tens of milliseconds. These
#: supervision times are loosened for the demo only; `run` uses the configured ones.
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
        "tcp/127.0.0.1:7447 or the next free port, scouting off)",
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


def _free_loopback_port(preferred: int) -> int:
    for port in [preferred, *range(preferred + 1, preferred + 50)]:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise OSError(f"no free TCP port on 127.0.0.1 in {preferred}..{preferred + 49}")


def _loopback_endpoints(config: object) -> list[int | str]:
    """Where a client on this machine reaches a session with `config`: its tcp listen
    endpoints, with a wildcard host replaced by 127.0.0.1."""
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
    if not out:
        from ppf_driver.errors import ConfigError

        raise ConfigError("--zenoh-config: the demo needs a tcp listen endpoint for its dashboard")
    return out


def run(args: argparse.Namespace) -> int:
    from ppf_driver.commands.run import serve, start_sim
    from ppf_driver.errors import PpfError
    from ppf_driver.service.app import DriverService
    from ppf_driver.service.config import (
        config_from_document,
        load_config,
        service_settings_from_table,
    )
    from ppf_driver.service.zenoh_config import load_config as load_zenoh_config
    from ppf_driver.service.zenoh_config import loopback_config, loopback_settings

    try:
        config = load_config(args.config)
        document = dict(config.document)
        document["drives"] = {**document["drives"], **DEMO_DRIVE_SUPERVISION}
        config = config_from_document(document, config.source + " (demo supervision)")
        config = dataclasses.replace(
            config, hw=config.hw.with_bus(f"virtual:ppf-demo-{os.getpid()}")
        )
        if args.controller:
            table = {**config.document.get("service", {}), "controller": args.controller}
            config = dataclasses.replace(
                config, service=service_settings_from_table(table, "--controller")
            )
        if args.zenoh_config:
            zenoh_config = load_zenoh_config(args.zenoh_config)
            connect = _loopback_endpoints(zenoh_config)
            endpoint_note = f"as configured in {args.zenoh_config}"
        else:
            port = _free_loopback_port(DEMO_ZENOH_PORT)
            zenoh_config = loopback_config(listen_port=port)
            connect = [f"tcp/127.0.0.1:{port}"]
            endpoint_note = f"tcp/127.0.0.1:{port}"
    except (PpfError, OSError) as err:
        print(f"ppf-driver demo: {err}", file=sys.stderr)
        return 2

    sim = start_sim(config.hw)
    dashboard = None

    def start_dashboard() -> None:
        nonlocal dashboard
        print(f"ppf-driver demo: service up; Zenoh {endpoint_note}", flush=True)
        if args.headless:
            return
        from dashboard.config import DashboardConfig
        from dashboard.process import DashboardProcess

        table = {k: v for k, v in config.dashboard.items()}
        table.update(host="127.0.0.1", port=args.port, prefix=config.zenoh.prefix)
        if args.teleop:
            table["teleop_enabled"] = True
        dash_config = DashboardConfig.from_toml_table(table)
        # Its own process: the dashboard (viser's import, its server, its redraws) never
        # competes with the control loop and the simulated drives for this process's GIL.
        dashboard = DashboardProcess(dash_config, loopback_settings(connect=connect)).start()
        print(f"ppf-driver demo: dashboard at {dashboard.url}", flush=True)

    try:
        return serve(
            DriverService(config, zenoh_config=zenoh_config),
            args.duration,
            on_started=start_dashboard,
        )
    finally:
        if dashboard is not None:
            dashboard.stop()
        sim.stop()
