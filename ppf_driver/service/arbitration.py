"""Arbitration between velocity-command senders, in the spirit of ROS's twist_mux. Pure.

No Zenoh and no clock (but a rate-limited log line per new conflicting source): every method
takes the time ``now`` (s, the clock the arrival times are taken with).

An *input* is a class of senders: one command key (an encoding), optionally narrowed to a set
of source names (JSON ``source`` field, or rmw_zenoh GIDs as 32 hex digits). Each input has a
priority and a timeout (s). A *source* is one sender on an input: its JSON ``source`` name,
its rmw_zenoh publisher GID, or the input's one anonymous source, named after the encoding
(``cdr-bridge``: the bridge's CDR carries no identity; ``json``: a JSON command without
``source``; ``cdr-rmw``: an rmw command offered without a GID, which the service never does:
its rmw screening drops samples without a readable attachment, ros_io.RosEdge).

Rules (`Arbiter.offer`), for a command from `source` on input `i` at time `now`:

1. **One holder per input.** The first source on an idle input holds it. Another source is
   rejected (CONFLICT) until the holder has been silent for longer than the input's timeout;
   the next command of any source then takes the input over.
2. **Priority between inputs.** An input is active while its holder has sent within its
   timeout. A command is driven only if no other active input has a higher priority; between
   equal priorities the input held first wins (its holder's holding period started earlier).
   Otherwise it is rejected (OVERRIDDEN). A lower input takes over once every higher one has
   been silent for its own timeout. An overridden sender still holds its own input: it is
   the one that takes over.
3. **Never blended.** Exactly one sender's commands pass at any time; a rejected command is
   dropped at the edge, so it never reaches the command filter and never refreshes its stale
   timer.

The e-stop is not an input: it always wins (command_filter.py).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from ppf_driver.config_tables import renamed_keys
from ppf_driver.errors import ConfigError
from ppf_driver.service.codecs import CommandEncoding

_log = logging.getLogger(__name__)

OTHER_SOURCES = "(other)"
"""Counters of sources past `max_sources` on one input are added up under this name."""

_SOURCE_CHARS = 64


class Verdict(Enum):
    """What the arbiter decided for one command."""

    ACCEPTED = "accepted"
    CONFLICT = "conflict"  # another source holds this input
    OVERRIDDEN = "overridden"  # an active input of higher (or equal, earlier) priority wins


def quoted(text: str) -> str:
    """`printable(text)` in single quotes, for log lines."""
    return f"'{printable(text)}'"


def printable(text: str, limit: int = _SOURCE_CHARS) -> str:
    """`text` safe for one log line: control and other non-printable characters escaped."""
    out = "".join(c if c.isprintable() else f"\\x{ord(c):02x}" for c in text[:limit])
    return out + ("..." if len(text) > limit else "")


def _number(value: Any, where: str, *, positive: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(f"{where}: expected a number > 0, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class InputConfig:
    """One input: `encoding` (the key), optional `sources` it is narrowed to, priority, timeout.

    priority: larger wins. timeout_s: s of silence after which the holder loses the input (and
    the input stops overriding lower ones). sources: JSON source names or rmw GIDs (32 hex
    digits); empty: every source of the encoding not claimed by another input.
    """

    name: str
    encoding: CommandEncoding
    priority: int
    timeout_s: float = 0.5
    sources: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        where = f"arbitration.inputs.{self.name}"
        if not isinstance(self.name, str) or not self.name:
            raise ConfigError(
                f"arbitration.inputs: an input name must be a string, got {self.name!r}"
            )
        if not isinstance(self.encoding, CommandEncoding):
            raise ConfigError(
                f"{where}.encoding: expected a CommandEncoding, got {self.encoding!r}"
            )
        p = self.priority
        if isinstance(p, bool) or not isinstance(p, int) or not -1000 <= p <= 1000:
            raise ConfigError(f"{where}.priority: expected an integer -1000..1000, got {p!r}")
        _number(self.timeout_s, f"{where}.timeout_s", positive=True)
        if self.sources and self.encoding is CommandEncoding.CDR_BRIDGE:
            raise ConfigError(
                f"{where}.sources: the bridge's CDR carries no sender identity, so a "
                f"cdr-bridge input cannot list sources, got {list(self.sources)!r}"
            )
        for s in self.sources:
            if not isinstance(s, str) or not 0 < len(s) <= _SOURCE_CHARS:
                raise ConfigError(
                    f"{where}.sources: expected names of 1..{_SOURCE_CHARS} characters, got {s!r}"
                )


#: The packaged inputs: a human at a handset over an autonomous sender, any JSON client over
#: a ROS 2 stack (both ROS 2 routes are one priority: first held wins).
DEFAULT_INPUTS: tuple[InputConfig, ...] = (
    InputConfig(
        "teleop",
        CommandEncoding.JSON,
        100,
        0.5,
        ("dashboard-teleop", "teleop-keyboard", "teleop-joystick"),
    ),
    InputConfig("json", CommandEncoding.JSON, 50, 0.5),
    InputConfig("rmw", CommandEncoding.CDR_RMW, 10, 0.5),
    InputConfig("bridge", CommandEncoding.CDR_BRIDGE, 10, 0.5),
)

_INPUT_KEYS = {"encoding", "priority", "timeout_s", "sources"}
#: Keys read under their old names for one release (with a deprecation warning).
RENAMED_KEYS = {"log_interval": "log_interval_s"}
RENAMED_INPUT_KEYS = {"timeout": "timeout_s"}


@dataclass(frozen=True)
class ArbitrationConfig:
    """[arbitration]: enabled, log_interval_s, max_sources (per input), the inputs.

    Every encoding has exactly one catch-all input (no `sources`); a source name belongs to
    at most one input of its encoding.
    """

    enabled: bool = True
    log_interval_s: float = 1.0
    max_sources: int = 32
    inputs: tuple[InputConfig, ...] = DEFAULT_INPUTS

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"arbitration.enabled: expected true or false, got {self.enabled!r}")
        _number(self.log_interval_s, "arbitration.log_interval_s", positive=True)
        m = self.max_sources
        if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= 10_000:
            raise ConfigError(f"arbitration.max_sources: expected an integer 1..10000, got {m!r}")
        names = [i.name for i in self.inputs]
        if len(set(names)) != len(names):
            raise ConfigError(f"arbitration.inputs: duplicate input names in {names}")
        for enc in CommandEncoding:
            catch_all = [i.name for i in self.inputs if i.encoding is enc and not i.sources]
            if len(catch_all) != 1:
                raise ConfigError(
                    f"arbitration.inputs: encoding {enc.value!r} needs exactly one input "
                    f"without `sources` (the catch-all), got {catch_all}"
                )
            claimed: dict[str, str] = {}
            for i in self.inputs:
                if i.encoding is not enc:
                    continue
                for s in i.sources:
                    if s in claimed:
                        raise ConfigError(
                            f"arbitration.inputs.{i.name}.sources: {s!r} is already in "
                            f"input {claimed[s]!r}"
                        )
                    claimed[s] = i.name

    def input_for(self, encoding: CommandEncoding, source: str) -> InputConfig:
        """The input a command of `encoding` from `source` belongs to."""
        catch_all = None
        for i in self.inputs:
            if i.encoding is encoding:
                if source in i.sources:
                    return i
                if not i.sources:
                    catch_all = i
        assert catch_all is not None  # __post_init__: one catch-all per encoding
        return catch_all

    @classmethod
    def from_mapping(cls, table: Mapping[str, Any] | None) -> ArbitrationConfig:
        """Build from the [arbitration] TOML table; `inputs.NAME` tables override or add."""
        if table is None:
            return cls()
        if not isinstance(table, Mapping):
            raise ConfigError(f"arbitration: expected a table, got {table!r}")
        table = renamed_keys(table, RENAMED_KEYS, "arbitration")
        unknown = sorted(set(table) - {"enabled", "log_interval_s", "max_sources", "inputs"})
        if unknown:
            raise ConfigError(
                f"arbitration: unknown key(s) {unknown}; known: "
                "['enabled', 'inputs', 'log_interval_s', 'max_sources']"
            )
        inputs = {i.name: i for i in DEFAULT_INPUTS}
        given = table.get("inputs", {})
        if not isinstance(given, Mapping):
            raise ConfigError(f"arbitration.inputs: expected a table of inputs, got {given!r}")
        for name, entry in given.items():
            inputs[name] = _input_from(name, entry, inputs.get(name))
        values: dict[str, Any] = {
            k: table[k] for k in ("enabled", "log_interval_s", "max_sources") if k in table
        }
        return cls(inputs=tuple(inputs.values()), **values)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, for ppf/status."""
        return {
            "enabled": self.enabled,
            "log_interval_s": self.log_interval_s,
            "log_interval": self.log_interval_s,  # the old name, kept for one release
            "max_sources": self.max_sources,
            "inputs": {
                i.name: {
                    "encoding": i.encoding.value,
                    "priority": i.priority,
                    "timeout_s": i.timeout_s,
                    "timeout": i.timeout_s,  # the old name, kept for one release
                    "sources": list(i.sources),
                }
                for i in self.inputs
            },
        }


def _input_from(name: str, entry: Any, base: InputConfig | None) -> InputConfig:
    where = f"arbitration.inputs.{name}"
    if not isinstance(entry, Mapping):
        raise ConfigError(f"{where}: expected a table, got {entry!r}")
    entry = renamed_keys(entry, RENAMED_INPUT_KEYS, where)
    unknown = sorted(set(entry) - _INPUT_KEYS)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(_INPUT_KEYS)}")
    if base is None and not {"encoding", "priority"} <= set(entry):
        raise ConfigError(f"{where}: a new input needs `encoding` and `priority`")
    encoding = base.encoding if base is not None else None
    if "encoding" in entry:
        try:
            encoding = CommandEncoding(entry["encoding"])
        except ValueError as err:
            choices = [e.value for e in CommandEncoding]
            raise ConfigError(
                f"{where}.encoding: expected one of {choices}, got {entry['encoding']!r}"
            ) from err
    sources: Any = entry.get("sources", base.sources if base is not None else ())
    if not isinstance(sources, list | tuple):
        raise ConfigError(f"{where}.sources: expected a list of names, got {sources!r}")
    assert encoding is not None
    return InputConfig(
        name=name,
        encoding=encoding,
        priority=entry.get("priority", base.priority if base is not None else 0),
        timeout_s=_number(
            entry.get("timeout_s", base.timeout_s if base is not None else 0.5),
            f"{where}.timeout_s",
            positive=True,
        ),
        sources=tuple(sources),
    )


@dataclass(frozen=True)
class Decision:
    """The arbiter's answer for one command: verdict, the command's input and source, and
    (when rejected) the input and source that hold instead."""

    verdict: Verdict
    input: str
    source: str
    winner_input: str | None = None
    winner_source: str | None = None

    @property
    def accepted(self) -> bool:
        return self.verdict is Verdict.ACCEPTED


@dataclass
class _InputState:
    holder: str | None = None
    since: float = -math.inf  # start of the holder's holding period
    last_seen: float = -math.inf  # the holder's last command


@dataclass
class _SourceCount:
    accepted: int = 0
    conflict: int = 0
    overridden: int = 0
    last_seen: float = -math.inf

    def to_dict(self, now: float) -> dict[str, Any]:
        return {
            "accepted": self.accepted,
            "conflict": self.conflict,
            "overridden": self.overridden,
            "silent_for": max(0.0, now - self.last_seen),
        }


@dataclass
class _RateLimit:
    """At most one log line per `interval` (s); the lines held back are counted in the next."""

    interval: float
    last: float = -math.inf
    held_back: int = 0

    def note(self, now: float, line: str, emit: Callable[..., None]) -> None:
        if now - self.last < self.interval:
            self.held_back += 1
            return
        more = f" (+{self.held_back} more since the last report)" if self.held_back else ""
        emit("arbitration: %s%s", line, more)
        self.last, self.held_back = now, 0


@dataclass
class Arbiter:
    """Holds the state of the arbitration; `offer` one command at a time, in arrival order.

    Not thread-safe: the Zenoh edge calls it under its lock.
    """

    config: ArbitrationConfig = field(default_factory=ArbitrationConfig)

    def __post_init__(self) -> None:
        self._inputs = {i.name: i for i in self.config.inputs}
        self._state = {i.name: _InputState() for i in self.config.inputs}
        self._counts: dict[str, dict[str, _SourceCount]] = {i.name: {} for i in self.config.inputs}
        self._logged: dict[str, set[str]] = {i.name: set() for i in self.config.inputs}
        self._warn = _RateLimit(self.config.log_interval_s)
        self._info = _RateLimit(self.config.log_interval_s)
        self._driver: tuple[str, str] | None = None
        self._accepted: Decision | None = None  # the last ACCEPTED decision
        # The last offer, if it was accepted: (encoding, source, its input's state, its
        # counts, the input's timeout); None after any other offer (see offer's first lines).
        self._repeat: tuple[CommandEncoding, str, _InputState, _SourceCount, float] | None = None
        self._takeovers = 0

    # -------------------------------------------------------------------------------- core

    def _active(self, name: str, now: float) -> bool:
        st = self._state[name]
        return st.holder is not None and now - st.last_seen <= self._inputs[name].timeout_s

    def offer(self, encoding: CommandEncoding, source: str, now: float) -> Decision:
        """Decide whether a command of `encoding` from `source`, arriving at `now`, drives."""
        repeat = self._repeat
        if repeat is not None and repeat[0] is encoding and repeat[1] == source:
            # The sender of the last offer, which was accepted, and no offer since: it still
            # holds its input; while that input is active it is still the winner (the other
            # inputs cannot have become active without an offer, only gone silent), so the
            # full rules below give ACCEPTED again, with these counts.
            st, count = repeat[2], repeat[3]
            if now - st.last_seen <= repeat[4]:
                count.accepted += 1
                count.last_seen = max(count.last_seen, now)
                st.last_seen = max(st.last_seen, now)
                assert self._accepted is not None
                return self._accepted
        self._repeat = None
        inp = self.config.input_for(encoding, source)
        st = self._state[inp.name]
        count = self._count(inp.name, source)
        count.last_seen = max(count.last_seen, now)
        if not self._active(inp.name, now):  # idle, or its holder silent past the timeout
            if st.holder is not None and st.holder != source:
                self._takeovers += 1
            st.holder, st.since = source, now
        if st.holder != source:
            count.conflict += 1
            self._conflict(inp.name, source, st.holder, now)
            return Decision(Verdict.CONFLICT, inp.name, source, inp.name, st.holder)
        st.last_seen = max(st.last_seen, now)
        winner = self._winner(now)
        if winner is not None and winner != inp.name:
            count.overridden += 1
            return Decision(
                Verdict.OVERRIDDEN, inp.name, source, winner, self._state[winner].holder
            )
        count.accepted += 1
        self._repeat = (encoding, source, st, count, inp.timeout_s)
        last = self._accepted
        if last is not None and last.input == inp.name and last.source == source:
            return last  # the same answer as the last time (immutable, so shared)
        if self._driver != (inp.name, source):
            was = "nobody"
            if self._driver is not None:
                was = f"input {self._driver[0]!r}, source {quoted(self._driver[1])}"
            self._info.note(
                now,
                f"now driving: input {inp.name!r}, source {quoted(source)} (was {was})",
                _log.info,
            )
            self._driver = (inp.name, source)
        self._accepted = Decision(Verdict.ACCEPTED, inp.name, source)
        return self._accepted

    def _winner(self, now: float) -> str | None:
        """The active input that drives: highest priority, then earliest held, then name."""
        best: tuple[float, float, str] | None = None
        for name, inp in self._inputs.items():
            if self._active(name, now):
                key = (-inp.priority, self._state[name].since, name)
                if best is None or key < best:
                    best = key
        return None if best is None else best[2]

    def active(self, now: float) -> tuple[str, str] | None:
        """(input, source) whose commands drive at `now`, or None (no input active)."""
        winner = self._winner(now)
        if winner is None:
            return None
        holder = self._state[winner].holder
        assert holder is not None
        return winner, holder

    # ---------------------------------------------------------------------------- counters

    def _count(self, name: str, source: str) -> _SourceCount:
        counts = self._counts[name]
        count = counts.get(source)
        if count is not None:
            return count
        if len(counts) >= self.config.max_sources:
            source = OTHER_SOURCES
        return counts.setdefault(source, _SourceCount())

    def snapshot(self, now: float) -> dict[str, Any]:
        """JSON-ready state for ppf/status: the active input and source, each input's holder,
        and per source the accepted, conflict and overridden counts."""
        active = self.active(now)
        inputs: dict[str, Any] = {}
        for name, inp in self._inputs.items():
            st = self._state[name]
            inputs[name] = {
                "priority": inp.priority,
                "timeout_s": inp.timeout_s,
                "timeout": inp.timeout_s,  # the old name, kept for one release
                "active": self._active(name, now),
                "holder": st.holder,
                "silent_for": None if st.holder is None else max(0.0, now - st.last_seen),
                "sources": {s: c.to_dict(now) for s, c in self._counts[name].items()},
            }
        return {
            "enabled": True,
            "active": None if active is None else {"input": active[0], "source": active[1]},
            "conflicts": sum(c.conflict for cs in self._counts.values() for c in cs.values()),
            "overridden": sum(c.overridden for cs in self._counts.values() for c in cs.values()),
            "takeovers": self._takeovers,
            "inputs": inputs,
        }

    # ---------------------------------------------------------------------------------- log

    def _conflict(self, name: str, source: str, holder: str | None, now: float) -> None:
        logged = self._logged[name]
        key = (
            source if (source in logged or len(logged) < self.config.max_sources) else OTHER_SOURCES
        )
        if key in logged:
            return
        logged.add(key)
        self._warn.note(
            now,
            f"input {name!r}: commands from {quoted(source)} rejected, "
            f"{quoted(holder or '')} holds the input (first sender holds it until silent "
            f"for {self._inputs[name].timeout_s:g} s)",
            _log.warning,
        )
