"""`ppf-driver dashboard`: the viser dashboard alone, fed from the service's Zenoh telemetry.

    ppf-driver dashboard [--config FILE] [--zenoh-config FILE] [--host H] [--port N] [--teleop]
                         [--token-file FILE] [--allowed-host NAME]...

FILE's ``[dashboard]`` table sets the defaults; the options override it. Bound to 127.0.0.1
unless configured otherwise. Runs until Ctrl-C (or --duration S).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from ppf_driver.errors import ConfigError, PpfError

HELP = "the viser dashboard alone, fed from Zenoh"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="TOML file with a [dashboard] table")
    parser.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 configuration file")
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="the service's Zenoh endpoint, e.g. tcp/robot.local:7448 (default: a demo running "
        "on this host, else tcp/127.0.0.1:7448; never scouts the LAN)",
    )
    parser.add_argument("--host", help="bind address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, help="http port (default 8080)")
    parser.add_argument("--prefix", help="Zenoh key prefix of the service (default ppf)")
    parser.add_argument(
        "--teleop", action="store_true", help="enable the browser teleop panel (off by default)"
    )
    parser.add_argument(
        "--token-file",
        help="file whose first line is the page token (default: [dashboard] token_file, "
        "$PPF_DASHBOARD_TOKEN, or one made at start when required)",
    )
    parser.add_argument(
        "--allowed-host",
        action="append",
        default=None,
        help="a DNS name the page may be opened by (besides IP addresses and localhost)",
    )
    parser.add_argument("--duration", type=float, help="stop after S seconds")


def config_from_args(args: argparse.Namespace) -> Any:
    """The DashboardConfig of the file's [dashboard] table with the options applied."""
    from dashboard.config import DashboardConfig
    from ppf_driver.commands.teleop import load_tables
    from ppf_driver.config_file import table_of

    tables = load_tables(args.config)
    config = table_of(args.config, tables, "dashboard", DashboardConfig.from_toml_table)
    changes: dict[str, Any] = {}
    if args.host is not None:
        changes["host"] = args.host
    if args.port is not None:
        changes["port"] = args.port
    if args.prefix is not None:
        changes["prefix"] = args.prefix
    if args.teleop:
        changes["teleop_enabled"] = True
    if getattr(args, "token_file", None):
        changes["token_file"] = args.token_file
    if getattr(args, "allowed_host", None):
        changes["allowed_hosts"] = tuple(args.allowed_host)
    return config.replace(**changes) if changes else config


def run(args: argparse.Namespace) -> int:
    from dashboard.app import DashboardApp
    from ppf_driver.teleop.session import client_config

    try:
        config = config_from_args(args)
        zconf = client_config(
            None if args.zenoh_config is None else str(args.zenoh_config), args.connect
        )
    except (ConfigError, ValueError) as err:
        print(f"ppf-driver dashboard: {err}", file=sys.stderr)
        return 2
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_a: done.set())
    app = DashboardApp(config, zconf)
    try:
        app.start()
    except (PpfError, OSError) as err:
        print(f"ppf-driver dashboard: {err}", file=sys.stderr)
        return 1
    print(f"dashboard: {app.url}", file=sys.stderr, flush=True)
    try:
        done.wait(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    app.check()
    return 0
