"""The command filter: from the latest received commands to this cycle's target twist. Pure.

No clock and no I/O (but a rate-limited log line per rejection reason): every method takes the
time ``now`` (s, any monotonic clock, the same one the arrival times were taken with).

Rules, in order:

1. E-stop: while the latch (`estop.EstopLatch`: fail safe, per-source authority, quiet
   window, deadman stations) is engaged the target is zero (ramped with the e-stop
   decelerations); the command held before the stop is dropped, and every velocity command
   that arrived before the release is rejected (DURING_ESTOP).
1a. Re-arm gate: after a release, or once a fault reset is accepted (`disarm`), the held
   command is dropped and a source's velocity commands are rejected (NOT_REARMED) until that
   source has sent a zero twist (which passes) or has gone stale (nothing from it for
   stale_timeout_s, after the release or reset): a sender still streaming the old command does
   not restart the base.
2. Validation of each velocity command: non-finite -> NON_FINITE; over the twist limits by a
   ratio r = max(|(vx, vy)|/max_linear_speed, |wz|/max_angular_speed):
   r <= 1 passes; 1 < r <= 1 + clamp_margin is scaled down by 1/r (all three components by one
   factor, so the ICM, i.e. the shape of the motion, is kept); r > 1 + clamp_margin ->
   OUT_OF_RANGE. The choice: a teleop source a little over the limit (another robot's
   max speed, a joystick's corner) still drives, at the limit; a value far over it (with the
   default margin 1.0: more than twice the limit) means a unit or sender bug (mm/s for m/s,
   deg/s for rad/s) and is rejected, not driven at full speed.
   A rejected command is never passed on: the last valid command stays in force and ages.
3. The latest valid command wins (latest arrival time).
4. Stale: once the command is older than stale_timeout_s (default 0.5 s) the target is zero.
5. Ramp: the output moves towards the target by at most linear_accel*dt in (vx, vy) and
   angular_accel*dt in wz, with one common factor for all three components, so that a ramp
   from (or to) rest keeps the ICM where the command puts it.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from enum import Enum
from typing import Any, ClassVar, NamedTuple

import numpy as np

from ppf_driver.config_tables import (
    check_fields,
    dataclass_from_table,
    number,
    positive_as_given,
)
from ppf_driver.errors import (
    MalformedCommandError,
    NonFiniteCommandError,
    OversizeCommandError,
)
from ppf_driver.named_tuples import new_named_tuple
from ppf_driver.service.codecs import EstopCommand, TwistCommand, log_safe
from ppf_driver.service.estop import EstopLatch, EstopSettings, EstopState

_log = logging.getLogger(__name__)


class RejectReason(Enum):
    """Why a command was not passed on."""

    MALFORMED = "malformed"
    NON_FINITE = "non_finite"
    OUT_OF_RANGE = "out_of_range"
    DURING_ESTOP = "during_estop"
    OVERSIZE = "oversize"
    NOT_REARMED = "not_rearmed"


#: At most this many senders are remembered for the re-arm gate (the oldest are forgotten).
_MAX_SOURCES = 64


def reason_for(error: Exception) -> RejectReason:
    """The RejectReason of a decoder error (NON_FINITE, OVERSIZE, else MALFORMED)."""
    if isinstance(error, NonFiniteCommandError):
        return RejectReason.NON_FINITE
    if isinstance(error, OversizeCommandError):
        return RejectReason.OVERSIZE
    if isinstance(error, MalformedCommandError):
        return RejectReason.MALFORMED
    return RejectReason.MALFORMED


class CommandState(Enum):
    """Where the target of this cycle comes from."""

    NO_COMMAND = "no_command"  # nothing valid received yet (or dropped by an e-stop)
    ACTIVE = "active"  # a fresh command
    STALE = "stale"  # the latest command is older than stale_timeout_s: ramping to zero
    ESTOP = "estop"  # e-stop held


@dataclass(frozen=True)
class FilterConfig:
    """Limits and timing of the command filter (SI units: s, m/s, rad/s, m/s^2, rad/s^2)."""

    max_linear_speed: float = 1.1
    max_angular_speed: float = 1.8
    stale_timeout_s: float = 0.5
    clamp_margin: float = 1.0
    linear_accel: float = 1.0
    angular_accel: float = 2.0
    estop_linear_decel: float = 3.0
    estop_angular_decel: float = 6.0
    log_interval_s: float = 1.0

    #: Keys read under their old names for one release (with a deprecation warning).
    RENAMED_KEYS: ClassVar[dict[str, str]] = {
        "stale_timeout": "stale_timeout_s",
        "log_interval": "log_interval_s",
    }

    def __post_init__(self) -> None:
        check_fields(
            self,
            "command_filter",
            {
                f.name: number(0.0, as_float=False)
                if f.name == "clamp_margin"
                else positive_as_given
                for f in fields(self)
            },
        )

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> FilterConfig:
        """Build from a TOML table; unknown keys raise ConfigError naming them."""
        return dataclass_from_table(cls, values, "command_filter")


def limit_ratio(config: FilterConfig, values: tuple[float, float, float]) -> float:
    """max(|(vx, vy)| / max_linear_speed, |wz| / max_angular_speed): 1.0 is at the limits."""
    return max(
        math.hypot(values[0], values[1]) / config.max_linear_speed,
        abs(values[2]) / config.max_angular_speed,
    )


def screen_twist(config: FilterConfig, command: TwistCommand) -> tuple[RejectReason, str] | None:
    """Why `command` can never be driven (NON_FINITE, OUT_OF_RANGE) and a log line, or None.

    Stateless, so the Zenoh edge screens each command before it enters the latest-value slot:
    a rejected command must not displace a valid one that the loop has not taken yet.
    """
    vx, vy, wz = command.vx, command.vy, command.wz
    isfinite = math.isfinite
    if not (isfinite(vx) and isfinite(vy) and isfinite(wz)):
        values = (vx, vy, wz)
        return RejectReason.NON_FINITE, f"{log_safe(command.source)}: {values} is not finite"
    ratio = max(math.hypot(vx, vy) / config.max_linear_speed, abs(wz) / config.max_angular_speed)
    if ratio > 1.0 + config.clamp_margin:
        values = (vx, vy, wz)
        return (
            RejectReason.OUT_OF_RANGE,
            f"{log_safe(command.source)}: {values} is {ratio:.3g} times the twist limits "
            f"({config.max_linear_speed} m/s, {config.max_angular_speed} rad/s)",
        )
    return None


class InputBatch(NamedTuple):
    """What the Zenoh edge received since the last cycle (see ZenohIO.take_inputs).

    twist: the newest decoded velocity command and its arrival time (s), or None.
    estop: e-stop events (command, arrival time), oldest first (at most a few).
    rejections: decoder failures: (reason, count, last message) per reason.
    zero: the newest zero twist, if a newer twist replaced it (it re-arms its sender).
    """

    twist: tuple[TwistCommand, float] | None = None
    estop: tuple[tuple[EstopCommand, float], ...] = ()
    rejections: tuple[tuple[RejectReason, int, str], ...] = ()
    zero: tuple[TwistCommand, float] | None = None


class FilterOutput(NamedTuple):
    """The filter's answer for one cycle (built every cycle, by one C call: new_named_tuple).

    twist: (3,) target (vx, vy, wz) for the controller this cycle (m/s, m/s, rad/s), ramped.
    requested: (3,) the command in force before the ramp (zero when stale, stopped or none).
    command_age: s since the command in force arrived (inf if none). source: its sender.
    The two arrays are read-only (a cycle's may be the same object as the one before).
    """

    twist: np.ndarray
    requested: np.ndarray
    state: CommandState
    command_age: float
    source: str | None
    estop: bool
    clamped: bool


@dataclass
class _ReasonLog:
    last_logged: float = -math.inf
    suppressed: int = 0


class _Held(NamedTuple):
    twist: tuple[float, float, float]
    received_at: float
    source: str
    clamped: bool


@dataclass
class CommandFilter:
    """Latest-command-wins filter with stale timeout, validation, e-stop hold and ramp.

    Single-threaded: the control loop owns it; the Zenoh callbacks never touch it.
    estop: the e-stop rules; restored: the persisted e-stop state to start from.
    """

    config: FilterConfig = field(default_factory=FilterConfig)
    estop_settings: EstopSettings = field(default_factory=EstopSettings)
    restored: EstopState = field(default_factory=EstopState)

    def __post_init__(self) -> None:
        self._held: _Held | None = None
        self.latch = EstopLatch(self.estop_settings, self.restored)
        self._released_at = -math.inf
        self._disarmed_at: float | None = None  # None: no gate; else since when (s)
        self._armed: set[str] = set()
        self._last_from: dict[str, float] = {}  # arrival of each source's last twist (s)
        self._out: tuple[float, float, float] = _ZERO  # the ramped output (vx, vy, wz)
        # read-only arrays of the output and the request, rebuilt only when they change
        self._out_array = _frozen_array(_ZERO)
        self._requested_key: tuple[float, float, float] = _ZERO
        self._requested_array = self._out_array
        self._counts: dict[RejectReason, int] = dict.fromkeys(RejectReason, 0)
        self._accepted = 0
        self._logs: dict[RejectReason, _ReasonLog] = {r: _ReasonLog() for r in RejectReason}
        self._watch = bool(self.estop_settings.deadman)  # deadman stations to supervise

    # ------------------------------------------------------------------------------- inputs

    def offer_twist(self, command: TwistCommand, received_at: float) -> RejectReason | None:
        """Validate a velocity command that arrived at `received_at` (s); None if accepted."""
        vx, vy, wz = command.vx, command.vy, command.wz
        previous = self._seen(command.source, received_at)
        if self.latch.engaged or received_at < self._released_at:
            return self._reject(
                RejectReason.DURING_ESTOP,
                f"{log_safe(command.source)}: {(vx, vy, wz)} arrived while the e-stop was held",
                received_at,
            )
        # screen_twist's tests, written out (its ratio is limit_ratio's, used below)
        config = self.config
        isfinite = math.isfinite
        finite = isfinite(vx) and isfinite(vy) and isfinite(wz)
        ratio = math.inf
        if finite:
            ratio = max(
                math.hypot(vx, vy) / config.max_linear_speed, abs(wz) / config.max_angular_speed
            )
        if not finite or ratio > 1.0 + config.clamp_margin:
            rejection = screen_twist(config, command)
            assert rejection is not None  # the same tests
            return self._reject(*rejection, received_at)
        if self._disarmed_at is not None:
            gated = self._gate(command, previous, received_at)
            if gated is not None:
                return gated
        if self._held is not None and received_at < self._held.received_at:
            return None  # older than the command in force: latest wins, nothing to do
        clamped = ratio > 1.0
        values = (vx / ratio, vy / ratio, wz / ratio) if clamped else (vx, vy, wz)
        self._held = _Held(values, received_at, command.source, clamped)
        self._accepted += 1
        return None

    def offer_estop(self, command: EstopCommand, received_at: float) -> None:
        """An e-stop message received at `received_at` (s), through the latch's rules."""
        if self.latch.offer(command, received_at):
            self._released_at = max(self._released_at, received_at)
            self.disarm(received_at, "e-stop release")
        if self.latch.engaged:
            self._held = None

    def disarm(self, at: float, why: str) -> None:
        """Close the re-arm gate as of `at` (s): after a release or a fault reset, no sender
        moves the base before it has sent a zero twist or gone stale (rule 1a)."""
        self._held = None
        self._set_out(_ZERO)  # the base stands (a fault or stop): the ramp starts at rest
        self._disarmed_at = at
        self._armed.clear()
        _log.info("%s: velocity commands wait for a zero twist (or silence) per sender", why)

    def restart_ramp(self) -> None:
        """The base stands (a fault reset is done): the output ramps up from rest."""
        self._set_out(_ZERO)

    def _set_out(self, values: tuple[float, float, float]) -> None:
        self._out = values
        self._out_array = _frozen_array(values)

    def _seen(self, source: str, at: float) -> float:
        """Record a twist of `source` at `at`; returns the arrival of its previous one."""
        previous = self._last_from.pop(source, -math.inf)
        self._last_from[source] = max(previous, at)
        if len(self._last_from) > _MAX_SOURCES:
            del self._last_from[next(iter(self._last_from))]
        return previous

    def _gate(self, command: TwistCommand, previous: float, at: float) -> RejectReason | None:
        since = self._disarmed_at
        if since is None or command.source in self._armed:
            return None
        if at <= since:
            return self._reject(
                RejectReason.NOT_REARMED,
                f"{log_safe(command.source)}: {command.as_tuple()} was sent before the "
                "release or reset",
                at,
            )
        zero = not any(command.as_tuple())
        stale = at - max(previous, since) > self.config.stale_timeout_s
        if zero or stale:
            self._armed.add(command.source)
            if len(self._armed) > _MAX_SOURCES:
                self._armed.pop()
            return None
        return self._reject(
            RejectReason.NOT_REARMED,
            f"{log_safe(command.source)}: {command.as_tuple()} after a release or reset; "
            "send a zero twist first (or stop sending for the stale timeout)",
            at,
        )

    def count_rejected(self, reason: RejectReason, count: int, detail: str, now: float) -> None:
        """Count `count` commands the edge could not decode (detail: the last error message)."""
        if count > 0:
            self._reject(reason, detail, now, count)

    def ingest(self, inputs: InputBatch, now: float) -> None:
        """Apply what the edge received: rejections, e-stop events in order, then the twist."""
        for reason, count, detail in inputs.rejections:
            self.count_rejected(reason, count, detail, now)
        for command, at in inputs.estop:
            self.offer_estop(command, at)
        if inputs.zero is not None:
            self.offer_twist(*inputs.zero)
        if inputs.twist is not None:
            self.offer_twist(*inputs.twist)

    # ------------------------------------------------------------------------------- output

    def step(self, now: float, dt: float, inputs: InputBatch | None = None) -> FilterOutput:
        """The target twist for the cycle at `now` (s), ramped over `dt` (s) from the last one."""
        if not 0.0 < dt < math.inf:  # False for NaN too
            raise ValueError(f"CommandFilter.step: dt must be a finite number > 0, got {dt!r}")
        if inputs is not None:
            self.ingest(inputs, now)
        latch = self.latch
        if self._watch:  # (without deadman stations watch() does nothing)
            latch.watch(now)
        engaged = latch.engaged
        if engaged:
            self._held = None
        if self._disarmed_at is not None:
            self._lift_gate(now)
        held = self._held
        age = math.inf if held is None else max(0.0, now - held.received_at)
        if engaged:
            state = CommandState.ESTOP
        elif held is None:
            state = CommandState.NO_COMMAND
        elif age > self.config.stale_timeout_s:
            state = CommandState.STALE
        else:
            state = CommandState.ACTIVE
        requested = held.twist if state is CommandState.ACTIVE and held is not None else _ZERO
        if state is CommandState.ESTOP:
            lin, ang = self.config.estop_linear_decel, self.config.estop_angular_decel
        else:
            lin, ang = self.config.linear_accel, self.config.angular_accel
        out = self._out
        if out is not requested:  # identical once the ramp has reached the request
            self._set_out(_ramp_floats(out, requested, lin * dt, ang * dt))
        if requested is not self._requested_key:
            self._requested_key = requested
            self._requested_array = _frozen_array(requested)
        return new_named_tuple(
            FilterOutput,
            (
                self._out_array,
                self._requested_array,
                state,
                age,
                None if held is None else held.source,
                engaged,
                held is not None and held.clamped and state is CommandState.ACTIVE,
            ),
        )

    # ------------------------------------------------------------------------------ counters

    @property
    def rejected(self) -> dict[RejectReason, int]:
        """Rejected commands so far, per reason."""
        return dict(self._counts)

    @property
    def accepted(self) -> int:
        """Velocity commands accepted so far."""
        return self._accepted

    @property
    def estop(self) -> bool:
        return self.latch.engaged

    @property
    def gated(self) -> bool:
        """The re-arm gate is closed (after a release or reset, see rule 1a)."""
        return self._disarmed_at is not None

    def is_armed(self, source: str) -> bool:
        """Velocity commands of `source` may move the base (no gate, or it re-armed)."""
        return self._disarmed_at is None or source in self._armed

    def _lift_gate(self, now: float) -> None:
        """Open the gate for all once every sender is stale since the release or reset."""
        since = self._disarmed_at
        if since is None:
            return
        last = max(self._last_from.values(), default=-math.inf)
        if now - max(since, last) > self.config.stale_timeout_s:
            self._disarmed_at = None
            self._armed.clear()

    def counters(self) -> dict[str, int]:
        """Accepted and per-reason rejected counts, for status and telemetry (JSON-ready)."""
        out = {"accepted": self._accepted}
        out.update({f"rejected_{r.value}": n for r, n in self._counts.items()})
        return out

    def _reject(
        self, reason: RejectReason, detail: str, now: float, count: int = 1
    ) -> RejectReason:
        self._counts[reason] += count
        log = self._logs[reason]
        if now - log.last_logged >= self.config.log_interval_s:
            more = f" (+{log.suppressed} more since the last report)" if log.suppressed else ""
            _log.warning(
                "command rejected (%s, %d so far): %s%s",
                reason.value,
                self._counts[reason],
                detail,
                more,
            )
            log.last_logged = now
            log.suppressed = count - 1
        else:
            log.suppressed += count
        return reason


_ZERO: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _frozen_array(values: tuple[float, float, float]) -> np.ndarray:
    out = np.array(values, dtype=np.float64)
    out.setflags(write=False)
    return out


def _ramp_floats(
    current: tuple[float, float, float],
    target: tuple[float, float, float],
    max_linear_step: float,
    max_angular_step: float,
) -> tuple[float, float, float]:
    """`ramp_twist` on floats (the same arithmetic); `target` itself once it is reached."""
    d0, d1, d2 = target[0] - current[0], target[1] - current[1], target[2] - current[2]
    lin = math.hypot(d0, d1)
    ang = abs(d2)
    scale = 1.0
    if lin > max_linear_step:
        scale = max_linear_step / lin
    if ang > max_angular_step:
        scale = min(scale, max_angular_step / ang)
    if scale >= 1.0:
        return target
    return (current[0] + scale * d0, current[1] + scale * d1, current[2] + scale * d2)


def ramp_twist(
    current: np.ndarray, target: np.ndarray, max_linear_step: float, max_angular_step: float
) -> np.ndarray:
    """Move `current` (3,) towards `target` (3,) by at most the given steps, one common factor.

    max_linear_step bounds the change of (vx, vy) (m/s), max_angular_step that of wz (rad/s).
    Scaling the whole difference by one factor keeps a ramp from rest on the target's ICM.
    """
    delta = target - current
    lin = math.hypot(delta[0], delta[1])
    ang = abs(delta[2])
    scale = 1.0
    if lin > max_linear_step:
        scale = max_linear_step / lin
    if ang > max_angular_step:
        scale = min(scale, max_angular_step / ang)
    if scale >= 1.0:
        return np.array(target, dtype=np.float64)
    return np.asarray(current + scale * delta, dtype=np.float64)
