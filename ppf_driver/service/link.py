"""Waiting for a network interface (a SocketCAN link) to be up before the bus is opened.

Under systemd the unit starts once the interface's device exists (``BindsTo=`` its device
unit), which may be before anything set the link up (``ip link set can0 up``, networkd). The
service waits for the link instead of failing at once, logging what it waits for.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

from ppf_driver.errors import BusError

log = logging.getLogger(__name__)

SYS_CLASS_NET = Path("/sys/class/net")
IFF_UP = 0x1  # linux/if.h: the interface is administratively up


def link_is_up(interface: str, sys_class_net: Path = SYS_CLASS_NET) -> bool | None:
    """True if `interface` is up, False if it exists but is down, None if it does not exist."""
    flags_file = sys_class_net / interface / "flags"
    try:
        flags = int(flags_file.read_text().strip(), 16)
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as err:
        raise BusError(f"cannot read {flags_file}: {err}") from err
    return bool(flags & IFF_UP)


def wait_for_link(
    interface: str,
    timeout_s: float,
    sys_class_net: Path = SYS_CLASS_NET,
    poll_s: float = 0.2,
    log_every_s: float = 5.0,
    clock: Callable[[], float] = time.monotonic,
    sleep: Callable[[float], None] = time.sleep,
) -> float:
    """Block until `interface` is up; the seconds waited. BusError naming it after `timeout_s`."""
    if "/" in interface or interface in ("", ".", ".."):
        raise BusError(f"invalid network interface name {interface!r}")
    start = clock()
    next_log = start
    while True:
        state = link_is_up(interface, sys_class_net)
        now = clock()
        if state:
            waited = now - start
            if waited > 0:
                log.info("link %s is up after %.1f s", interface, waited)
            return waited
        if now - start >= timeout_s:
            what = "does not exist" if state is None else "is down"
            raise BusError(
                f"network interface {interface} {what} after {timeout_s:g} s "
                f"(bring it up: ip link set {interface} up type can bitrate 1000000, "
                "or systemd-networkd with systemd/80-can0.network)"
            )
        if now >= next_log:
            what = "to appear" if state is None else "to come up"
            log.info("waiting for network interface %s %s", interface, what)
            next_log = now + log_every_s
        sleep(poll_s)
