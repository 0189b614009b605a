"""Opening a python-can bus from the configuration, and decoding error frames."""

from __future__ import annotations

import errno
import logging

import can

from hw.config import BusConfig
from hw.types import BusHealth
from ppf_driver.errors import BusError

logger = logging.getLogger(__name__)

# SocketCAN error classes (linux/can/error.h), in the arbitration ID of an error frame.
CAN_ERR_TX_TIMEOUT = 0x001
CAN_ERR_CRTL = 0x004
CAN_ERR_PROT = 0x008
CAN_ERR_ACK = 0x020
CAN_ERR_BUSOFF = 0x040
CAN_ERR_BUSERROR = 0x080
CAN_ERR_RESTARTED = 0x100
# data[1] of a CAN_ERR_CRTL frame
CAN_ERR_CRTL_WARNING = 0x04 | 0x08
CAN_ERR_CRTL_PASSIVE = 0x10 | 0x20


def bus_hint(bus: BusConfig, err: BaseException) -> str:
    """What to do about a failure to open `bus` (docs/robot.md, troubleshooting); "" if none."""
    code = getattr(err, "errno", None)
    if code == errno.EAFNOSUPPORT:
        return (
            "this kernel has no SocketCAN (modprobe can can_raw; in containers and CI use "
            "--bus virtual:NAME or --sim)"
        )
    if code == errno.ENODEV:
        return (
            f"no interface {bus.channel!r}: check `ip -details link show {bus.channel}` "
            "(USB adapter plugged in? driver loaded?)"
        )
    if code == errno.ENETDOWN:
        return (
            f"{bus.channel} is down: ip link set {bus.channel} up type can bitrate "
            f"{bus.bitrate} (docs/robot.md)"
        )
    return ""


def open_bus(bus: BusConfig) -> can.BusABC:
    """Open the configured bus, e.g. socketcan:can0 or virtual:ppf; BusError on failure."""
    try:
        if bus.interface == "socketcan":  # socketcan takes the bitrate from `ip link`
            return can.Bus(interface=bus.interface, channel=bus.channel)
        return can.Bus(interface=bus.interface, channel=bus.channel, bitrate=bus.bitrate)
    except (can.CanError, OSError, ValueError, ImportError) as err:
        hint = bus_hint(bus, err)
        raise BusError(
            f"cannot open CAN bus {bus.spec}: {err}" + (f"; {hint}" if hint else "")
        ) from err


def health_from_error_frame(msg: can.Message) -> BusHealth | None:
    """The controller state an error frame reports (None: an error that changes no state)."""
    cls = msg.arbitration_id
    if cls & CAN_ERR_BUSOFF:
        return BusHealth.BUS_OFF
    if cls & CAN_ERR_RESTARTED:
        return BusHealth.ACTIVE
    if cls & CAN_ERR_CRTL and len(msg.data) > 1:
        if msg.data[1] & CAN_ERR_CRTL_PASSIVE:
            return BusHealth.PASSIVE
        if msg.data[1] & CAN_ERR_CRTL_WARNING:
            return BusHealth.WARNING
    return None


def describe_error_frame(msg: can.Message) -> str:
    names = [
        (CAN_ERR_TX_TIMEOUT, "TX timeout"),
        (CAN_ERR_CRTL, "controller problem"),
        (CAN_ERR_PROT, "protocol violation"),
        (CAN_ERR_ACK, "no ACK"),
        (CAN_ERR_BUSOFF, "bus off"),
        (CAN_ERR_BUSERROR, "bus error"),
        (CAN_ERR_RESTARTED, "controller restarted"),
    ]
    found = [name for bit, name in names if msg.arbitration_id & bit]
    what = ", ".join(found) or "unknown"
    return f"error frame 0x{msg.arbitration_id:03X} ({what}) data {bytes(msg.data).hex()}"
