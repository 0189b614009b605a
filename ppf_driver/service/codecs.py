"""Wire messages of the Zenoh edge: typed dataclasses, decoded and encoded here and only here.

In (decoders raise only `CommandError` subclasses, whatever the bytes):

- ``ppf/cmd_vel``: JSON ``{"vx": m/s, "vy": m/s, "wz": rad/s}``, optional ``"stamp"`` (sender
  time, s) and ``"source"`` (a short name such as ``"teleop"``); other keys are ignored.
- ``cmd_vel`` / ``<domain>/cmd_vel/geometry_msgs::msg::dds_::Twist_/<hash>``: ROS 2
  ``geometry_msgs/Twist`` as CDR: a 4-byte encapsulation header (``00 01 00 00`` little endian,
  ``00 00 00 00`` big endian), then six float64 (linear x y z, angular x y z): 52 bytes.
  linear.z, angular.x and angular.y must be finite and are otherwise ignored (planar base).
- ``ppf/estop``: JSON ``{"stop": true|false}``, optional ``"source"``. Fail-safe: the service
  reads it with `estop_from_payload`, which never raises: anything that is not a well-formed
  release (``{"stop": false}`` with at most a valid ``"source"``) is an engage.
- ``ppf/reset``: JSON ``{"reset": true}``, optional ``"source"``.

Every payload has a size cap (`MAX_JSON_BYTES`; CDR exactly `CDR_TWIST_BYTES`), checked before
anything is parsed. A ``"source"`` is 1..MAX_SOURCE_CHARS printable characters (no newline,
no control character), so it can be logged; other text from outside is logged through
`log_safe` (escaped, capped).

Out: odometry, state and status as compact JSON (`encode_json`); non-finite floats become null.
"""

from __future__ import annotations

import functools
import json
import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import Enum
from typing import Any, TypeVar

from ppf_driver.errors import (
    CommandError,
    MalformedCommandError,
    NonFiniteCommandError,
    OversizeCommandError,
)

MAX_JSON_BYTES = 1024
"""Longest accepted JSON command payload (bytes); longer ones are malformed."""

MAX_SOURCE_CHARS = 64
"""Longest accepted ``"source"`` name."""

MAX_LOG_CHARS = 80
"""Longest piece of outside text written into a log line (see `log_safe`)."""

ANONYMOUS_ESTOP = "estop"
"""The source of an e-stop message that names none (or names one that is not valid)."""

_T = TypeVar("_T")

CDR_TWIST_BYTES = 52
CDR_LE_HEADER = b"\x00\x01\x00\x00"
CDR_BE_HEADER = b"\x00\x00\x00\x00"
_CDR_LE = struct.Struct("<6d")
_CDR_BE = struct.Struct(">6d")


class CommandEncoding(Enum):
    """How a velocity command reached the service (the key it came on)."""

    JSON = "json"
    CDR_BRIDGE = "cdr-bridge"
    CDR_RMW = "cdr-rmw"


@dataclass(frozen=True, slots=True)
class TwistCommand:
    """A decoded velocity command in the robot frame.

    vx, vy: m/s; wz: rad/s. source: the sender's name if it gave one, else the encoding's value.
    stamp: the sender's own time stamp (s) if it gave one; the service never compares it with
    its clock (command age is measured from arrival).
    """

    vx: float
    vy: float
    wz: float
    encoding: CommandEncoding = CommandEncoding.JSON
    source: str = "json"
    stamp: float | None = None

    def as_tuple(self) -> tuple[float, float, float]:
        """(vx, vy, wz) in m/s, m/s, rad/s."""
        return (self.vx, self.vy, self.wz)


@dataclass(frozen=True, slots=True)
class EstopCommand:
    """E-stop request: stop=True stops the base and holds it until a stop=False arrives.

    failsafe: why a message that was no well-formed release was taken as an engage (None for a
    well-formed message).
    """

    stop: bool
    source: str = ANONYMOUS_ESTOP
    failsafe: str | None = None


@dataclass(frozen=True, slots=True)
class ResetCommand:
    """Fault reset request (``{"reset": true}``) and its sender."""

    source: str = "reset"


@dataclass(frozen=True, slots=True)
class OdomMessage:
    """Odometry from the measured wheel states: time (s), pose (m, m, rad), body twist."""

    t: float
    x: float
    y: float
    yaw: float
    vx: float
    vy: float
    wz: float

    def to_dict(self) -> dict[str, float]:
        return {
            "t": self.t,
            "x": self.x,
            "y": self.y,
            "yaw": self.yaw,
            "vx": self.vx,
            "vy": self.vy,
            "wz": self.wz,
        }


# ---------------------------------------------------------------------------------- decoding


def log_safe(text: object, limit: int = MAX_LOG_CHARS) -> str:
    """`text` for a log line: non-printable characters escaped (no newline can forge a line),
    at most `limit` characters, a longer one cut and marked with its length."""
    s = text if isinstance(text, str) else repr(text)
    if not s.isprintable():
        s = "".join(c if c.isprintable() else repr(c)[1:-1] for c in s[: 4 * limit])
    if len(s) > limit:
        return f"{s[:limit]}... ({len(s)} chars)"
    return s


def check_size(size: int, cap: int, what: str) -> None:
    """Raise OversizeCommandError if a payload of `size` bytes is over `cap` (before parsing)."""
    if size > cap:
        raise OversizeCommandError(f"{what}: payload of {size} bytes, longer than {cap}")


def _decoder(what: str) -> Callable[[Callable[[bytes], _T]], Callable[[bytes], _T]]:
    """Whatever the bytes, the decoder raises only CommandError: any other exception (a
    RecursionError from deep nesting, a MemoryError, a bug) becomes a MalformedCommandError."""

    def wrap(fn: Callable[[bytes], _T]) -> Callable[[bytes], _T]:
        @functools.wraps(fn)
        def decode(payload: bytes) -> _T:
            try:
                return fn(payload)
            except CommandError:
                raise
            except Exception as err:
                raise MalformedCommandError(
                    f"{what}: cannot decode ({type(err).__name__}): {bytes(payload[:40])!r}"
                ) from err

        return decode

    return wrap


#: The C scanner of json's default decoder (what json.loads runs, without its Python layers).
_SCAN_JSON: Callable[[str, int], tuple[Any, int]] = json.JSONDecoder().scan_once  # type: ignore[attr-defined]


def _parse_json(text: str) -> Any:
    """json.loads(text): the C scanner called directly for a document that starts at once
    (a command arrives on a thread with cold caches, where json.loads' layers cost three
    times the scan); anything else (leading blanks, bad JSON) takes json.loads itself, which
    raises the same errors."""
    try:
        obj, end = _SCAN_JSON(text, 0)
    except (StopIteration, ValueError, RecursionError):
        return json.loads(text)
    if end != len(text) and not text[end:].isspace():
        return json.loads(text)  # extra data: json.loads says so
    return obj


def _load_json_object(payload: bytes, what: str) -> dict[str, Any]:
    check_size(len(payload), MAX_JSON_BYTES, what)
    try:
        obj = _parse_json(bytes(payload).decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as err:
        raise MalformedCommandError(f"{what}: not JSON: {payload[:80]!r}") from err
    if not isinstance(obj, dict):
        raise MalformedCommandError(f"{what}: expected a JSON object, got {obj!r:.80}")
    return obj


def _number(obj: Mapping[str, Any], key: str, what: str) -> float:
    value = obj.get(key)
    if type(value) is float and math.isfinite(value):  # the usual case, in one test
        return value
    return _checked_number(obj, key, what)


def _checked_number(obj: Mapping[str, Any], key: str, what: str) -> float:
    if key not in obj:
        raise MalformedCommandError(f"{what}: missing {key!r} in {dict(obj)!r:.120}")
    value = obj[key]
    # bool is an int in Python; true/false is not a velocity.
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MalformedCommandError(f"{what}: {key!r} must be a number, got {value!r:.40}")
    try:
        out = float(value)
    except OverflowError as err:  # a JSON integer too large for a float
        raise NonFiniteCommandError(f"{what}: {key!r} is too large: {value!r:.40}") from err
    if not math.isfinite(out):
        raise NonFiniteCommandError(f"{what}: {key!r} must be finite, got {out!r}")
    return out


def _source(obj: Mapping[str, Any], default: str, what: str) -> str:
    value = obj.get("source", default)
    if not valid_source(value):
        raise MalformedCommandError(
            f"{what}: 'source' must be a string of 1..{MAX_SOURCE_CHARS} printable "
            f"characters, got {value!r:.80}"
        )
    return str(value)


def valid_source(value: object) -> bool:
    """A sender name: a string of 1..MAX_SOURCE_CHARS printable characters."""
    return isinstance(value, str) and 0 < len(value) <= MAX_SOURCE_CHARS and value.isprintable()


@_decoder("cmd_vel JSON")
def twist_from_json(payload: bytes) -> TwistCommand:
    """Decode a JSON cmd_vel ``{"vx", "vy", "wz"[, "stamp"][, "source"]}``.

    Raises MalformedCommandError (not JSON, not an object, a field missing or not a number,
    over MAX_JSON_BYTES) or NonFiniteCommandError (NaN, Infinity, overflowing numbers).
    """
    what = "cmd_vel JSON"
    obj = _load_json_object(payload, what)
    vx, vy, wz = _number(obj, "vx", what), _number(obj, "vy", what), _number(obj, "wz", what)
    stamp = _number(obj, "stamp", what) if "stamp" in obj else None
    source = _source(obj, CommandEncoding.JSON.value, what)
    return TwistCommand(vx, vy, wz, CommandEncoding.JSON, source, stamp)


def twist_from_cdr(
    payload: bytes, encoding: CommandEncoding = CommandEncoding.CDR_BRIDGE
) -> TwistCommand:
    """Decode a CDR-serialised ``geometry_msgs/Twist`` (52 bytes, LE or BE encapsulation).

    encoding: the convention the key stands for (CDR_BRIDGE or CDR_RMW); it becomes the source.
    Raises MalformedCommandError (length other than 52, a header other than 00 01 00 00 or
    00 00 00 00) or NonFiniteCommandError (any of the six values NaN or Inf).
    """
    if encoding is CommandEncoding.JSON:
        raise ValueError("twist_from_cdr: encoding must be CDR_BRIDGE or CDR_RMW, got JSON")
    # the usual case in few operations (a command arrives on a thread with cold caches);
    # the message names are built only for an error
    header = payload[:4]
    if len(payload) == CDR_TWIST_BYTES and header == CDR_LE_HEADER:
        values = _CDR_LE.unpack_from(payload, 4)
    elif len(payload) == CDR_TWIST_BYTES and header == CDR_BE_HEADER:
        values = _CDR_BE.unpack_from(payload, 4)
    elif len(payload) != CDR_TWIST_BYTES:
        raise MalformedCommandError(
            f"cmd_vel CDR ({encoding.value}): expected {CDR_TWIST_BYTES} bytes, got "
            f"{len(payload)}: {payload[:16].hex()}"
        )
    else:
        raise MalformedCommandError(
            f"cmd_vel CDR ({encoding.value}): encapsulation header {bytes(header).hex(' ')} is "
            "neither CDR_LE (00 01 00 00) nor CDR_BE (00 00 00 00)"
        )
    vx, vy, vz, ax, ay, wz = values
    isfinite = math.isfinite
    if not (
        isfinite(vx)
        and isfinite(vy)
        and isfinite(vz)
        and isfinite(ax)
        and isfinite(ay)
        and isfinite(wz)
    ):
        raise NonFiniteCommandError(
            f"cmd_vel CDR ({encoding.value}): values must be finite, got {values!r}"
        )
    return TwistCommand(vx, vy, wz, encoding, encoding._value_, None)


_ESTOP_KEYS = frozenset({"stop", "source"})


@_decoder("estop JSON")
def estop_from_json(payload: bytes) -> EstopCommand:
    """Decode ``{"stop": true|false[, "source": str]}`` strictly; raises MalformedCommandError
    (also for keys other than stop and source, and for an invalid source)."""
    what = "estop JSON"
    obj = _load_json_object(payload, what)
    stop = obj.get("stop")
    if not isinstance(stop, bool):
        raise MalformedCommandError(f"{what}: 'stop' must be true or false, got {stop!r:.40}")
    extra = sorted(set(obj) - _ESTOP_KEYS)
    if extra:
        raise MalformedCommandError(f"{what}: unknown keys {log_safe(extra)}")
    return EstopCommand(stop, _source(obj, ANONYMOUS_ESTOP, what))


def estop_from_payload(payload: bytes) -> EstopCommand:
    """The e-stop as the service reads it: never raises, fails safe.

    A well-formed release (`estop_from_json` gives stop=False) releases; everything else
    engages: a well-formed stop, and any malformed message (``"stop": 1``, a null, empty or
    too long ``source``, unknown keys, over MAX_JSON_BYTES, not JSON). A malformed engage
    keeps the sender's name if it gave a valid one, else it is ANONYMOUS_ESTOP, and says why in
    `EstopCommand.failsafe`.
    """
    try:
        return estop_from_json(payload)
    except Exception as err:
        source = ANONYMOUS_ESTOP
        if len(payload) <= MAX_JSON_BYTES:
            try:
                obj = json.loads(bytes(payload).decode("utf-8"))
                if isinstance(obj, dict) and valid_source(obj.get("source")):
                    source = obj["source"]
            except Exception:
                pass
        return EstopCommand(True, source, log_safe(str(err), 160))


@_decoder("reset JSON")
def reset_from_json(payload: bytes) -> ResetCommand:
    """Decode ``{"reset": true[, "source": str]}``; raises MalformedCommandError."""
    what = "reset JSON"
    obj = _load_json_object(payload, what)
    if obj.get("reset") is not True:
        raise MalformedCommandError(
            f'{what}: expected {{"reset": true}}, got reset = {obj.get("reset")!r:.40}'
        )
    return ResetCommand(_source(obj, "reset", what))


def odom_from_json(payload: bytes) -> OdomMessage:
    """Decode a ``ppf/odom`` JSON (the client side); raises MalformedCommandError."""
    what = "odom JSON"
    try:
        obj = json.loads(bytes(payload).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:
        raise MalformedCommandError(f"{what}: not JSON: {payload[:80]!r}") from err
    if not isinstance(obj, dict):
        raise MalformedCommandError(f"{what}: expected a JSON object, got {obj!r:.80}")
    keys = ("t", "x", "y", "yaw", "vx", "vy", "wz")
    return OdomMessage(*(_number(obj, k, what) for k in keys))


# ---------------------------------------------------------------------------------- encoding


def twist_to_json(
    vx: float, vy: float, wz: float, *, source: str | None = None, stamp: float | None = None
) -> bytes:
    """Encode a JSON cmd_vel (the client side)."""
    obj: dict[str, Any] = {"vx": float(vx), "vy": float(vy), "wz": float(wz)}
    if stamp is not None:
        obj["stamp"] = float(stamp)
    if source is not None:
        obj["source"] = source
    return json.dumps(obj, separators=(",", ":")).encode()


def twist_to_cdr(vx: float, vy: float, wz: float, *, big_endian: bool = False) -> bytes:
    """Encode a ``geometry_msgs/Twist`` as CDR (52 bytes); linear.z, angular.x, y are zero."""
    values = (float(vx), float(vy), 0.0, 0.0, 0.0, float(wz))
    if big_endian:
        return CDR_BE_HEADER + _CDR_BE.pack(*values)
    return CDR_LE_HEADER + _CDR_LE.pack(*values)


def estop_to_json(stop: bool, *, source: str | None = None) -> bytes:
    obj: dict[str, Any] = {"stop": bool(stop)}
    if source is not None:
        obj["source"] = source
    return json.dumps(obj, separators=(",", ":")).encode()


def reset_to_json(*, source: str | None = None) -> bytes:
    obj: dict[str, Any] = {"reset": True}
    if source is not None:
        obj["source"] = source
    return json.dumps(obj, separators=(",", ":")).encode()


def _finite_or_none(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(v) for v in value]
    return value


def encode_json(obj: Mapping[str, Any]) -> bytes:
    """Compact JSON for odom, state and status; NaN and +-Inf become null (valid JSON).

    The values must be JSON types already (telemetry.py shapes them: floats, ints, str, bool,
    None, lists, dicts). Raises TypeError naming the value otherwise.
    """
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:  # a non-finite float somewhere: the slow path, rare
        text = json.dumps(_finite_or_none(obj), separators=(",", ":"), allow_nan=False)
    return text.encode()


def decode_json(payload: bytes) -> dict[str, Any]:
    """Decode a telemetry or status JSON object (the client side); raises MalformedCommandError."""
    try:
        obj = json.loads(bytes(payload).decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as err:
        raise MalformedCommandError(f"telemetry JSON: not JSON: {payload[:80]!r}") from err
    if not isinstance(obj, dict):
        raise MalformedCommandError(f"telemetry JSON: expected an object, got {obj!r:.80}")
    return obj
