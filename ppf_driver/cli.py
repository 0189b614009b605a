"""The `ppf-driver` console script: one sub-command per module in `ppf_driver.commands`.

Each command module defines ``HELP: str``, ``add_arguments(parser)`` and ``run(args) -> int``;
it is imported only when its command runs, so `ppf-driver bench` never loads viser or zenoh.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

COMMANDS: dict[str, str] = {
    "demo": "simulated undercarriage + service + dashboard in one command",
    "run": "the driver service on the configured bus (the systemd unit)",
    "sim": "the simulated undercarriage alone on a CAN bus",
    "simulate": "closed-loop kinematic simulation without CAN (studies, Fig. 5)",
    "certs": "CA, robot and client certificates, Zenoh configs of mutual TLS + ACL",
    "bench": "controller step timing",
    "dashboard": "the viser dashboard alone, fed from Zenoh",
    "teleop": "publish cmd_vel from a joystick or the keyboard",
    "fig4": "plot the steering rate an ICM motion demands over the (phi, theta) plane",
}


def _module_for(command: str) -> str:
    return f"ppf_driver.commands.{command}"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ppf-driver",
        description="Predictive potential field driver for pseudo-omnidirectional bases.",
    )
    parser.add_argument(
        "--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"]
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, summary in COMMANDS.items():
        sub.add_parser(name, help=summary, description=summary, add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args_in = list(sys.argv[1:] if argv is None else argv)
    top = build_parser()
    # Parse only the command name first, then let the command's own module add its options.
    known, rest = top.parse_known_args(args_in)
    command: str = known.command
    try:
        module = importlib.import_module(_module_for(command))
    except ModuleNotFoundError as err:
        if err.name == _module_for(command):
            print(f"ppf-driver {command}: not available in this build", file=sys.stderr)
            return 2
        raise
    parser = argparse.ArgumentParser(
        prog=f"ppf-driver {command}", description=getattr(module, "HELP", COMMANDS[command])
    )
    module.add_arguments(parser)
    args = parser.parse_args(rest)
    logging.basicConfig(
        level=getattr(logging, known.log_level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    # canopen logs every SDO and NMT exchange at INFO: keep it to warnings unless debugging.
    if known.log_level != "DEBUG":
        logging.getLogger("canopen").setLevel(logging.WARNING)
    return int(module.run(args))


if __name__ == "__main__":
    raise SystemExit(main())
