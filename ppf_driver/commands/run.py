"""`ppf-driver run --config FILE [--bus IFACE:CHANNEL] [--zenoh-config FILE]`: the service."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ppf_driver.service.app import DriverService

HELP = "the driver service on the configured bus (what the systemd unit runs)"

log = logging.getLogger("ppf_driver.run")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        default=None,
        help="TOML config file (default: the packaged Care-O-bot 3 profile)",
    )
    parser.add_argument(
        "--bus",
        default=None,
        help="override [bus].channel, python-can IFACE:CHANNEL (socketcan:can0)",
    )
    parser.add_argument(
        "--zenoh-config",
        default=None,
        help="standard Zenoh JSON5 config file (overrides [zenoh].config_file)",
    )
    parser.add_argument("--rate", type=float, default=None, help="override [service].rate_hz")
    parser.add_argument(
        "--sim",
        action="store_true",
        help="also run the simulated undercarriage in this process, on the same bus",
    )
    parser.add_argument(
        "--check-config",
        action="store_true",
        help="validate the config, print its summary and exit",
    )


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import json

    from ppf_driver.errors import PpfError
    from ppf_driver.service.app import DriverService
    from ppf_driver.service.config import load_config
    from ppf_driver.service.zenoh_config import load_config as load_zenoh_config

    try:
        config = load_config(args.config)
        if args.rate is not None:
            # Re-validate the whole document: the rate must suit the controller's gains.
            from ppf_driver.service.config import config_from_document

            document = dict(config.document)
            document["service"] = {**document.get("service", {}), "rate_hz": args.rate}
            config = config_from_document(document, f"{config.source} (--rate {args.rate:g})")
        if args.bus:
            config = dataclasses.replace(config, hw=config.hw.with_bus(args.bus))
        zenoh_config = load_zenoh_config(args.zenoh_config) if args.zenoh_config else None
    except PpfError as err:
        print(f"ppf-driver run: {err}", file=sys.stderr)
        return 2
    if args.check_config:
        print(json.dumps(config.summary(), indent=2))
        return 0
    log.info("configuration: %s", json.dumps(config.summary()))
    if config.hw.bus.interface == "socketcan":
        from ppf_driver.service.link import wait_for_link

        try:
            wait_for_link(config.hw.bus.channel, config.service.start_timeout_s)
        except PpfError as err:
            log.error("start-up failed: %s", err)
            print(f"ppf-driver: start-up failed: {err}", file=sys.stderr)
            return 1
    sim = start_sim(config.hw) if args.sim else None
    try:
        return serve(DriverService(config, zenoh_config=zenoh_config))
    finally:
        if sim is not None:
            sim.stop()


def start_sim(hw_config: Any) -> Any:
    """The simulated undercarriage on its own bus object on the configured channel."""
    import can

    from sim_backend.sim import SimUndercarriage

    bus = can.Bus(interface=hw_config.bus.interface, channel=hw_config.bus.channel)
    return SimUndercarriage(hw_config, bus, own_bus=True).start()


def serve(
    service: DriverService,
    duration_s: float | None = None,
    on_started: Callable[[], None] | None = None,
) -> int:
    """Start `service`, run until SIGTERM, SIGINT or SIGHUP (or `duration_s`), stop it
    gracefully: zero command, ramp, quick stop, disable, one log line naming the signal.
    SIGHUP (the terminal closed, or `systemctl kill -s HUP`) is a graceful stop too, never
    a silent death; there is nothing to reload. Exit status 0 (the unit's Restart= decides
    whether systemd starts it again; docs/service.md).

    on_started: called once the service is up (the demo starts its dashboard there).
    Returns the process exit status: 0 clean stop, 1 failure.
    """
    from ppf_driver.errors import PpfError

    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        stop.set()

    previous = {
        s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)
    }
    try:
        try:
            service.start()
        except (PpfError, OSError) as err:
            log.error("start-up failed: %s", err)
            print(f"ppf-driver: start-up failed: {err}", file=sys.stderr)
            return 1
        if on_started is not None:
            on_started()
        import time

        until = None if duration_s is None else time.monotonic() + duration_s
        while not stop.is_set() and not service.wait(0.1):
            if until is not None and time.monotonic() >= until:
                break
        service.request_stop()
        try:
            service.stop()
        except PpfError as err:
            log.error("%s", err)
            print(f"ppf-driver: {err}", file=sys.stderr)
            return 1
        return 0
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
