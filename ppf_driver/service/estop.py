"""The e-stop latch: who holds the stop, who may release it, deadman stations. Pure.

Rules (docs/service.md, "E-stop"):

1. Fail safe: any message on ``{prefix}/estop`` that is not a well-formed release engages
   (the Zenoh edge decodes with `codecs.estop_from_payload`).
2. Latched per source: the stop holds while any source holds it. A release clears the latch of
   its own source; a source named in ``[estop] release_stations`` clears every latch. Any
   other release is refused and counted (``not_engager``).
3. Stopping wins: a release that comes less than ``release_quiet_s`` after the last engage
   message (from anyone) is refused and counted (``stop_still_sent``). A stop sender at 5 Hz
   therefore holds the stop against any release spam; the release must come after the stop
   sender went quiet.
4. Deadman stations (``[estop] deadman``): each names a source and a timeout; once nothing
   has come from it for that long (from the first cycle on), the stop engages in its name.
   Any message of the station (a stop or a release) feeds it.
5. The latch state (`EstopState`) is persisted by the service after every change and restored
   at start-up, so a stop survives a restart.

No clock and no I/O: every method takes the time (s, the loop's monotonic clock).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from ppf_driver.config_tables import renamed_keys
from ppf_driver.errors import ConfigError
from ppf_driver.service.codecs import ANONYMOUS_ESTOP, EstopCommand, log_safe, valid_source

_log = logging.getLogger(__name__)

#: Upper bound of every time in [estop] (s): a value in ms by mistake is an error, not a window
#: that never lets a release through.
_MAX_SECONDS = 60.0
#: At most this many sources hold the stop at once; more engage as ANONYMOUS_ESTOP (bounded).
MAX_LATCHES = 32


class ReleaseRefusal(Enum):
    """Why a release was not honoured."""

    STOP_STILL_SENT = "stop_still_sent"
    NOT_ENGAGER = "not_engager"


@dataclass(frozen=True)
class DeadmanStation:
    """An e-stop station that must be heard at least every `timeout_s` (s) or the stop engages."""

    source: str
    timeout_s: float


@dataclass(frozen=True)
class EstopSettings:
    """[estop]: release authority, the quiet window and deadman stations.

    release_stations: sources that may release a stop whoever engaged it.
    release_quiet_s: a release counts only this long (s) after the last engage message.
    deadman: stations whose silence engages the stop.
    log_interval_s: time between two log lines of refused releases (the rest are counted).
    """

    release_stations: tuple[str, ...] = ()
    release_quiet_s: float = 0.5
    deadman: tuple[DeadmanStation, ...] = ()
    log_interval_s: float = 1.0

    @classmethod
    def from_table(cls, table: Mapping[str, Any], where: str = "estop") -> EstopSettings:
        """Build from the TOML table; every error names the key and the value."""
        table = renamed_keys(table, {"log_interval": "log_interval_s"}, where)
        known = {"release_stations", "release_quiet_s", "deadman", "log_interval_s"}
        unknown = sorted(set(table) - known)
        if unknown:
            raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
        stations = table.get("release_stations", [])
        if not isinstance(stations, list) or not all(valid_source(s) for s in stations):
            raise ConfigError(
                f"{where}.release_stations: expected a list of source names (1..64 printable "
                f"characters), got {stations!r}"
            )
        values: dict[str, float] = {}
        for key in ("release_quiet_s", "log_interval_s"):
            v = table.get(key, getattr(cls, key))
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ConfigError(f"{where}.{key}: expected a number > 0 (s), got {v!r}")
            if not 0 < v <= _MAX_SECONDS:
                raise ConfigError(
                    f"{where}.{key}: expected a number in (0, {_MAX_SECONDS}] s, got {v!r}"
                )
            values[key] = float(v)
        deadman_table = table.get("deadman", [])
        if not isinstance(deadman_table, list):
            raise ConfigError(f"{where}.deadman: expected a list of tables, got {deadman_table!r}")
        deadman = []
        for i, entry in enumerate(deadman_table):
            at = f"{where}.deadman[{i}]"
            if not isinstance(entry, dict) or set(entry) != {"source", "timeout_s"}:
                raise ConfigError(f"{at}: expected {{source = NAME, timeout_s = S}}, got {entry!r}")
            source, timeout = entry["source"], entry["timeout_s"]
            if not valid_source(source):
                raise ConfigError(f"{at}.source: expected a source name, got {source!r}")
            if (
                isinstance(timeout, bool)
                or not isinstance(timeout, int | float)
                or not (math.isfinite(timeout) and 0 < timeout <= _MAX_SECONDS)
            ):
                raise ConfigError(
                    f"{at}.timeout_s: expected a number in (0, {_MAX_SECONDS}] s, got {timeout!r}"
                )
            deadman.append(DeadmanStation(source, float(timeout)))
        return cls(
            tuple(stations), values["release_quiet_s"], tuple(deadman), values["log_interval_s"]
        )

    def summary(self) -> dict[str, Any]:
        return {
            "release_stations": list(self.release_stations),
            "release_quiet_s": self.release_quiet_s,
            "deadman": [{"source": d.source, "timeout_s": d.timeout_s} for d in self.deadman],
        }


@dataclass(frozen=True)
class EstopState:
    """What is persisted: the sources holding the stop and why (source -> reason)."""

    holders: tuple[tuple[str, str], ...] = ()

    @property
    def engaged(self) -> bool:
        return bool(self.holders)

    def to_dict(self) -> dict[str, Any]:
        return {"engaged": self.engaged, "holders": [list(h) for h in self.holders]}

    @classmethod
    def from_dict(cls, obj: Any) -> EstopState:
        """Parse a state file's object; raises ValueError (the caller then engages)."""
        if not isinstance(obj, dict) or not isinstance(obj.get("engaged"), bool):
            raise ValueError(f"not an e-stop state: {log_safe(obj)}")
        holders = obj.get("holders")
        if not isinstance(holders, list):
            raise ValueError(f"e-stop state: 'holders' is not a list: {log_safe(holders)}")
        out = []
        for h in holders[:MAX_LATCHES]:
            if not (isinstance(h, list) and len(h) == 2 and valid_source(h[0])):
                raise ValueError(f"e-stop state: bad holder {log_safe(h)}")
            out.append((str(h[0]), log_safe(h[1], 160)))
        if obj["engaged"] and not out:
            out.append((ANONYMOUS_ESTOP, "state file: engaged"))
        return cls(tuple(out))


@dataclass
class _RefusalLog:
    last_logged: float = -math.inf
    suppressed: int = 0


@dataclass
class EstopLatch:
    """The e-stop state machine (see the module docstring). Single-threaded: the loop owns it."""

    settings: EstopSettings = field(default_factory=EstopSettings)
    restored: EstopState = field(default_factory=EstopState)

    def __post_init__(self) -> None:
        self._holders: dict[str, str] = dict(self.restored.holders)
        #: The stop holds (any holder). An attribute kept with the holders, read every cycle.
        self.engaged = bool(self._holders)
        self._last_engage = -math.inf
        self._released_at = -math.inf
        self._deadman_seen: dict[str, float] = {}
        self._refused: dict[ReleaseRefusal, int] = dict.fromkeys(ReleaseRefusal, 0)
        self._refusal_logs = {r: _RefusalLog() for r in ReleaseRefusal}
        self._failsafe = 0
        self._engages = 0
        self._releases = 0
        self.version = 0  # bumped on every change of the holders (the service persists then)
        self._stations = frozenset(self.settings.release_stations)
        self._deadman_names = frozenset(d.source for d in self.settings.deadman)

    # ------------------------------------------------------------------------------ events

    def offer(self, command: EstopCommand, at: float) -> bool:
        """Apply one e-stop message received at `at` (s). Returns True if it released the stop."""
        if command.source in self._deadman_names:
            self._deadman_seen[command.source] = max(
                self._deadman_seen.get(command.source, -math.inf), at
            )
        if command.stop:
            self._last_engage = max(self._last_engage, at)
            if command.failsafe is not None:
                self._failsafe += 1
            reason = "stop" if command.failsafe is None else f"fail-safe: {command.failsafe}"
            self.engage(command.source, reason)
            return False
        return self._release(command.source, at)

    def engage(self, source: str, reason: str) -> None:
        """Hold the stop in the name of `source` (reason: for the log and the status)."""
        if source not in self._holders and len(self._holders) >= MAX_LATCHES:
            source = ANONYMOUS_ESTOP
        if source in self._holders:
            return
        if not self._holders:
            _log.warning("e-stop engaged by %s (%s)", log_safe(source), log_safe(reason, 200))
        else:
            _log.warning("e-stop also held by %s (%s)", log_safe(source), log_safe(reason, 200))
        self._holders[source] = log_safe(reason, 160)
        self.engaged = True
        self._engages += 1
        self.version += 1

    def _release(self, source: str, at: float) -> bool:
        if not self._holders:
            return False  # a release while not stopped (a periodic state message): a no-op
        quiet = at - self._last_engage
        if quiet < self.settings.release_quiet_s:
            self._refuse(
                ReleaseRefusal.STOP_STILL_SENT,
                f"release by {log_safe(source)} {quiet:.3f} s after the last stop message "
                f"(needs {self.settings.release_quiet_s} s of quiet)",
                at,
            )
            return False
        if source in self._stations:
            self._holders.clear()
        elif source in self._holders:
            del self._holders[source]
        else:
            self._refuse(
                ReleaseRefusal.NOT_ENGAGER,
                f"release by {log_safe(source)}: the stop is held by "
                f"{log_safe(sorted(self._holders))}, and it is no release station",
                at,
            )
            return False
        self.engaged = bool(self._holders)
        self.version += 1
        if self._holders:
            _log.warning(
                "e-stop: %s released its stop; still held by %s",
                log_safe(source),
                log_safe(sorted(self._holders)),
            )
            return False
        _log.warning("e-stop released by %s", log_safe(source))
        self._releases += 1
        self._released_at = at
        return True

    def watch(self, now: float) -> None:
        """Deadman supervision at `now` (s): a silent station engages the stop."""
        for station in self.settings.deadman:
            seen = self._deadman_seen.setdefault(station.source, now)  # watched from here on
            if now - seen > station.timeout_s and station.source not in self._holders:
                self.engage(
                    station.source,
                    f"deadman: nothing from {station.source} for {now - seen:.3f} s "
                    f"(timeout {station.timeout_s} s)",
                )

    def _refuse(self, why: ReleaseRefusal, detail: str, now: float) -> None:
        self._refused[why] += 1
        log = self._refusal_logs[why]
        if now - log.last_logged >= self.settings.log_interval_s:
            more = f" (+{log.suppressed} more since the last report)" if log.suppressed else ""
            _log.warning(
                "e-stop release refused (%s, %d so far): %s%s",
                why.value,
                self._refused[why],
                detail,
                more,
            )
            log.last_logged, log.suppressed = now, 0
        else:
            log.suppressed += 1

    # ------------------------------------------------------------------------------- state

    @property
    def released_at(self) -> float:
        """When the stop was last released (s; -inf if never)."""
        return self._released_at

    def state(self) -> EstopState:
        return EstopState(tuple(self._holders.items()))

    def refused(self) -> dict[ReleaseRefusal, int]:
        return dict(self._refused)

    def summary(self) -> dict[str, Any]:
        """JSON-ready, for ppf/status."""
        return {
            "engaged": self.engaged,
            "holders": [{"source": s, "reason": r} for s, r in self._holders.items()],
            "engages": self._engages,
            "releases": self._releases,
            "failsafe_engages": self._failsafe,
            "refused_releases": {r.value: n for r, n in self._refused.items()},
        }
