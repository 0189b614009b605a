"""The one exception hierarchy of ppf-driver (core, hw, sim_backend, service, dashboard)."""

from __future__ import annotations


class PpfError(Exception):
    """Base of every error raised on purpose by ppf-driver."""


class ConfigError(PpfError, ValueError):
    """A configuration file, key or value is invalid; the message names file, key and value."""


class CommandError(PpfError, ValueError):
    """An incoming command (cmd_vel, e-stop) is malformed, non-finite or out of range."""


class DriveError(PpfError):
    """A drive (motor controller) failed: start-up, timeout, fault, lost heartbeat."""


class BusError(PpfError):
    """The CAN bus failed: cannot open, bus-off, send failure."""


class MalformedCommandError(CommandError):
    """A command's bytes do not decode: bad JSON, wrong CDR length or header, missing fields."""


class OversizeCommandError(MalformedCommandError):
    """A command's payload is over its size cap (checked before it is parsed)."""


class NonFiniteCommandError(CommandError):
    """A command decoded but holds NaN or Inf."""


class ZenohError(PpfError):
    """A Zenoh session could not be opened or used, or a query got no answer."""
