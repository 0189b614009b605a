"""`ppf-driver teleop --joystick [DEVICE] | --keyboard`: publish cmd_vel from a joystick or keys.

Both publish ``{prefix}/cmd_vel`` at ``[teleop].rate_hz`` while a control is held (the
joystick's deadman button, a key) and send zero when it is released, on quit and on exit.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path
from typing import Any

from ppf_driver.errors import ConfigError, PpfError

HELP = "publish cmd_vel from a joystick (Linux joystick API) or the keyboard"

_log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    mode = parser.add_mutually_exclusive_group(required=True)
    mode.add_argument(
        "--joystick",
        nargs="?",
        const="",
        default=None,
        metavar="DEVICE",
        help="joystick device (default: [teleop].device, /dev/input/js0)",
    )
    mode.add_argument("--keyboard", action="store_true", help="keys in this terminal")
    parser.add_argument("--config", type=Path, help="TOML file with [teleop] (and [dashboard])")
    parser.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 configuration file")
    parser.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="the service's Zenoh endpoint, e.g. tcp/robot.local:7448 (default: a demo running "
        "on this host, else tcp/127.0.0.1:7448; never scouts the LAN)",
    )
    parser.add_argument("--prefix", default=None, help="Zenoh key prefix (default ppf)")
    parser.add_argument(
        "--duration", type=float, default=None, help="stop after S seconds (tests, demos)"
    )


def load_tables(path: Path | None) -> dict[str, Any]:
    """The parsed TOML file (empty without one); ConfigError naming the file."""
    from ppf_driver.config_file import read_tables

    return read_tables(path)


def run(args: argparse.Namespace) -> int:
    from ppf_driver.config_file import table_of
    from ppf_driver.service.client import PpfClient
    from ppf_driver.service.zenoh_io import ZenohKeys
    from ppf_driver.teleop.config import TeleopConfig
    from ppf_driver.teleop.session import client_config

    try:
        tables = load_tables(args.config)
        config = table_of(args.config, tables, "teleop", TeleopConfig.from_toml_table)
        prefix = args.prefix or (tables.get("dashboard") or {}).get("prefix", "ppf")
        keys = ZenohKeys(prefix=prefix)
        zconf = client_config(
            None if args.zenoh_config is None else str(args.zenoh_config), args.connect
        )
    except (ConfigError, ValueError) as err:
        print(f"ppf-driver teleop: {err}", file=sys.stderr)
        return 2
    source_name = "teleop-keyboard" if args.keyboard else "teleop-joystick"
    try:
        client = PpfClient(zconf, keys=keys, source=source_name)
    except PpfError as err:
        print(f"ppf-driver teleop: {err}", file=sys.stderr)
        return 1
    try:
        if args.keyboard:
            return _keyboard(client, config, args.duration)
        device = args.joystick or config.device
        return _joystick(client, config, device, args.duration)
    finally:
        client.close()


def _joystick(client: Any, config: Any, device: str, duration: float | None) -> int:
    from ppf_driver.teleop.joystick import JoystickError, JoystickReader
    from ppf_driver.teleop.mapping import joystick_twist
    from ppf_driver.teleop.publisher import TeleopPublisher

    try:
        reader = JoystickReader(device).start()
    except JoystickError as err:
        print(f"ppf-driver teleop: {err}", file=sys.stderr)
        return 1

    def source(_now: float) -> tuple[tuple[float, float, float], bool]:
        if not reader.alive:  # unplugged: stop
            return (0.0, 0.0, 0.0), False
        return joystick_twist(reader.snapshot(), config)

    publisher = TeleopPublisher(client, source, config.rate_hz, config.stop_repeats)
    print(
        f"joystick teleop on {device}: hold button {config.deadman_button} to drive "
        f"(max {config.max_linear} m/s, {config.max_angular} rad/s); Ctrl-C quits",
        file=sys.stderr,
    )
    publisher.start()
    end = None if duration is None else time.monotonic() + duration
    code = 0
    try:
        while end is None or time.monotonic() < end:
            if not reader.alive:
                print(f"ppf-driver teleop: joystick lost: {reader.error}", file=sys.stderr)
                code = 1
                break
            if publisher.wait(0.1):
                break
    except KeyboardInterrupt:
        pass
    finally:
        publisher.stop()
        reader.close()
    publisher.raise_if_failed()
    return code


def _keyboard(client: Any, config: Any, duration: float | None) -> int:
    from ppf_driver.teleop.keyboard import HELP_TEXT, KeyboardSource, RawTerminal
    from ppf_driver.teleop.mapping import KeyboardMapper
    from ppf_driver.teleop.publisher import TeleopPublisher

    source = KeyboardSource(KeyboardMapper(config))
    publisher = TeleopPublisher(client, source, config.rate_hz, config.stop_repeats)
    try:
        terminal = RawTerminal()
    except PpfError as err:
        print(f"ppf-driver teleop: {err}", file=sys.stderr)
        return 2
    print(HELP_TEXT, file=sys.stderr)
    end = None if duration is None else time.monotonic() + duration
    publisher.start()
    try:
        with terminal:
            while not source.quit and (end is None or time.monotonic() < end):
                data = terminal.read(0.05)
                if data:
                    source.feed(data, time.monotonic())
                twist, active = source(time.monotonic())
                state = "driving" if active else "stopped"
                sys.stderr.write(
                    f"\r{state:8s} vx {twist[0]:+.2f} m/s  vy {twist[1]:+.2f} m/s  "
                    f"wz {twist[2]:+.2f} rad/s   "
                )
                sys.stderr.flush()
    finally:
        publisher.stop()
        sys.stderr.write("\r\nkeyboard teleop closed: zero sent\n")
    publisher.raise_if_failed()
    return 0
