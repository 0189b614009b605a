"""The drive-protocol registry: one entry per protocol, in the style of python-can's BACKENDS.

Each entry names, as "module:attribute" strings resolved on first use (so this module
imports no implementation and no implementation imports it back):

* protocol: the `hw.protocol.DriveProtocol` class, built as ``cls(config, send, clock)``;
* emulator: the `sim_backend` factory of the emulated drives, called as
  ``factory(config, network, counts_per_rad, home_switch_steer) -> list[EmulatedDrive]``;
* options: optional, the parser of the protocol's own `[drives]` keys, called as
  ``parser(table, num_wheels, motors_by_kind) -> options dataclass`` (kept in
  `DrivesConfig.options`); None: the protocol has no keys of its own.

Adding a protocol: its module, its emulator, and one `register()` call (or one line in
`PROTOCOLS`). `[drives] protocol = "<name>"` then selects it everywhere: `hw.config` checks
the name and parses the options, `hw.driver` builds the protocol, `sim_backend.sim` the
emulated drives. An unknown name is a ConfigError listing the registered ones.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from ppf_driver.errors import ConfigError


@dataclass(frozen=True)
class ProtocolEntry:
    """One drive protocol: where its host side, its emulator and its options parser live."""

    protocol: str
    emulator: str
    options: str | None = None

    def __post_init__(self) -> None:
        for key in ("protocol", "emulator", "options"):
            spec = getattr(self, key)
            if spec is None and key == "options":
                continue
            if not isinstance(spec, str) or spec.count(":") != 1 or not all(spec.split(":")):
                raise ValueError(f"ProtocolEntry.{key} = {spec!r}: expected 'module:attribute'")


#: The registered protocols, by their `[drives] protocol` name.
PROTOCOLS: dict[str, ProtocolEntry] = {
    "cia402": ProtocolEntry(
        protocol="hw.cia402:Cia402Protocol",
        emulator="sim_backend.emulators:cia402_drives",
    ),
    "elmo": ProtocolEntry(
        protocol="hw.elmo:ElmoProtocol",
        emulator="sim_backend.emulators:elmo_drives",
        options="hw.config:elmo_options_from_table",
    ),
}


def register(name: str, entry: ProtocolEntry) -> None:
    """Add a protocol under `name` (ValueError if the name is taken or not a plain name)."""
    if (
        not isinstance(name, str)
        or not name
        or not name.replace("-", "").replace("_", "").isalnum()
    ):
        raise ValueError(f"protocol name {name!r}: expected letters, digits, '-' and '_'")
    if name in PROTOCOLS:
        raise ValueError(f"protocol {name!r} is already registered: {PROTOCOLS[name]}")
    PROTOCOLS[name] = entry


def unregister(name: str) -> None:
    """Remove a protocol added with `register` (KeyError if it is not there)."""
    del PROTOCOLS[name]


def entry(name: str, *, where: str = "drives.protocol") -> ProtocolEntry:
    """The entry of `name`; ConfigError naming `where` and the registered protocols."""
    found = PROTOCOLS.get(name) if isinstance(name, str) else None
    if found is None:
        raise ConfigError(f"{where} = {name!r}: expected one of {sorted(PROTOCOLS)}")
    return found


def resolve(spec: str) -> Any:
    """The object a "module:attribute" string names (imported on first use)."""
    module, _, attribute = spec.partition(":")
    return getattr(importlib.import_module(module), attribute)
