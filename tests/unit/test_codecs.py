"""Wire codecs of the Zenoh edge: JSON and CDR twists, e-stop, telemetry JSON."""

from __future__ import annotations

import contextlib
import json
import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ppf_driver.errors import (
    CommandError,
    MalformedCommandError,
    NonFiniteCommandError,
    OversizeCommandError,
)
from ppf_driver.service.codecs import (
    CDR_TWIST_BYTES,
    CommandEncoding,
    EstopCommand,
    OdomMessage,
    TwistCommand,
    decode_json,
    encode_json,
    estop_from_json,
    estop_from_payload,
    estop_to_json,
    log_safe,
    odom_from_json,
    reset_from_json,
    twist_from_cdr,
    twist_from_json,
    twist_to_cdr,
    twist_to_json,
    valid_source,
)

# Two shared cores: no deadline, no slowness health check (these tests are about outcomes).
_relaxed = settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ------------------------------------------------------------------------------------ JSON


def test_json_twist_decodes_fields_and_defaults() -> None:
    cmd = twist_from_json(b'{"vx": 0.25, "vy": -0.1, "wz": 0.5}')
    assert cmd == TwistCommand(0.25, -0.1, 0.5, CommandEncoding.JSON, "json", None)


def test_json_twist_optional_stamp_source_and_ints() -> None:
    cmd = twist_from_json(
        b'{"vx": 1, "vy": 0, "wz": -1, "stamp": 12.5, "source": "teleop", "x": 3}'
    )
    assert cmd.as_tuple() == (1.0, 0.0, -1.0)
    assert isinstance(cmd.vx, float)
    assert cmd.stamp == 12.5
    assert cmd.source == "teleop"


def test_json_twist_roundtrip_through_encoder() -> None:
    payload = twist_to_json(0.3, 0.2, -0.7, source="dash", stamp=3.0)
    cmd = twist_from_json(payload)
    assert cmd.as_tuple() == (0.3, 0.2, -0.7)
    assert (cmd.source, cmd.stamp) == ("dash", 3.0)


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"not json",
        b"\xff\xfe",
        b"[1, 2, 3]",
        b'"vx"',
        b'{"vx": 0.1, "vy": 0.0}',  # wz missing
        b'{"vx": "0.1", "vy": 0.0, "wz": 0.0}',  # a string
        b'{"vx": true, "vy": 0.0, "wz": 0.0}',  # a bool is not a number
        b'{"vx": null, "vy": 0.0, "wz": 0.0}',
        b'{"vx": [0.1], "vy": 0.0, "wz": 0.0}',
        b'{"vx": 0, "vy": 0, "wz": 0, "source": 5}',
        b'{"vx": 0, "vy": 0, "wz": 0, "source": ""}',
        b'{"vx": 0, "vy": 0, "wz": 0, "stamp": "now"}',
        b'{"vx": 0, "vy": 0, "wz": 0, "pad": "' + b"x" * 1100 + b'"}',  # too long
    ],
)
def test_json_twist_malformed(payload: bytes) -> None:
    with pytest.raises(MalformedCommandError):
        twist_from_json(payload)


@pytest.mark.parametrize(
    "payload",
    [
        b'{"vx": NaN, "vy": 0.0, "wz": 0.0}',
        b'{"vx": 0.0, "vy": Infinity, "wz": 0.0}',
        b'{"vx": 0.0, "vy": 0.0, "wz": -Infinity}',
        b'{"vx": 1e400, "vy": 0.0, "wz": 0.0}',
        b'{"vx": 0.0, "vy": 0.0, "wz": 0.0, "stamp": NaN}',
        b'{"vx": ' + b"9" * 400 + b', "vy": 0, "wz": 0}',  # integer overflowing a float
    ],
)
def test_json_twist_non_finite(payload: bytes) -> None:
    with pytest.raises(NonFiniteCommandError):
        twist_from_json(payload)


def test_error_message_names_the_bad_value() -> None:
    with pytest.raises(MalformedCommandError, match="'wz'"):
        twist_from_json(b'{"vx": 0.1, "vy": 0.0}')
    with pytest.raises(NonFiniteCommandError, match=r"'vx'.*nan"):
        twist_from_json(b'{"vx": NaN, "vy": 0.0, "wz": 0.0}')


# ------------------------------------------------------------------------------------- CDR


def _ros_twist_le(lx: float, ly: float, lz: float, ax: float, ay: float, az: float) -> bytes:
    """What a ROS 2 publisher (rmw_zenoh, zenoh-bridge-ros2dds) puts on the wire."""
    return bytes([0, 1, 0, 0]) + struct.pack("<dddddd", lx, ly, lz, ax, ay, az)


def test_cdr_le_layout_matches_ros() -> None:
    payload = twist_to_cdr(0.5, -0.25, 1.5)
    assert len(payload) == CDR_TWIST_BYTES == 52
    assert payload[:4] == b"\x00\x01\x00\x00"
    assert payload == _ros_twist_le(0.5, -0.25, 0.0, 0.0, 0.0, 1.5)


def test_cdr_le_decodes_linear_xy_and_angular_z() -> None:
    cmd = twist_from_cdr(_ros_twist_le(0.5, -0.25, 0.1, 0.2, 0.3, 1.5), CommandEncoding.CDR_RMW)
    assert cmd.as_tuple() == (0.5, -0.25, 1.5)
    assert cmd.encoding is CommandEncoding.CDR_RMW
    assert cmd.source == "cdr-rmw"


def test_cdr_be_decodes() -> None:
    payload = bytes([0, 0, 0, 0]) + struct.pack(">6d", 0.5, -0.25, 0.0, 0.0, 0.0, 1.5)
    assert twist_to_cdr(0.5, -0.25, 1.5, big_endian=True) == payload
    cmd = twist_from_cdr(payload)
    assert cmd.as_tuple() == (0.5, -0.25, 1.5)
    assert cmd.encoding is CommandEncoding.CDR_BRIDGE


def test_cdr_le_bytes_read_as_be_would_differ() -> None:
    # Guards against ignoring the endianness byte: the same body with the other header decodes
    # to other values.
    body = struct.pack("<6d", 0.5, -0.25, 0.0, 0.0, 0.0, 1.5)
    le = twist_from_cdr(b"\x00\x01\x00\x00" + body)
    try:
        be = twist_from_cdr(b"\x00\x00\x00\x00" + body)
    except NonFiniteCommandError:
        return
    assert be.as_tuple() != le.as_tuple()


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\x00\x01\x00\x00",
        twist_to_cdr(0.1, 0.0, 0.0)[:-1],
        twist_to_cdr(0.1, 0.0, 0.0) + b"\x00",
        twist_to_cdr(0.1, 0.0, 0.0) + b"\x00" * 4,
        b"\x00\x02\x00\x00" + bytes(48),  # PL_CDR_BE
        b"\x00\x03\x00\x00" + bytes(48),  # PL_CDR_LE
        b"\x00\x07\x00\x00" + bytes(48),  # CDR2_LE
        b"\x01\x01\x00\x00" + bytes(48),
        b"\x00\x01\x00\x01" + bytes(48),  # options set
        b'{"vx": 0.1, "vy": 0.0, "wz": 0.0}',
    ],
)
def test_cdr_malformed(payload: bytes) -> None:
    with pytest.raises(MalformedCommandError):
        twist_from_cdr(payload)


@pytest.mark.parametrize("index", range(6))
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_cdr_non_finite_in_any_field(index: int, bad: float) -> None:
    values = [0.1, 0.0, 0.0, 0.0, 0.0, 0.2]
    values[index] = bad
    with pytest.raises(NonFiniteCommandError):
        twist_from_cdr(_ros_twist_le(*values))


def test_cdr_rejects_json_encoding_argument() -> None:
    with pytest.raises(ValueError, match="JSON"):
        twist_from_cdr(twist_to_cdr(0, 0, 0), CommandEncoding.JSON)


# ---------------------------------------------------------------------------------- e-stop


def test_estop_roundtrip_and_source() -> None:
    assert estop_from_json(b'{"stop": true}').stop is True
    assert estop_from_json(b'{"stop": false}').stop is False
    cmd = estop_from_json(estop_to_json(True, source="button"))
    assert (cmd.stop, cmd.source) == (True, "button")


@pytest.mark.parametrize(
    "payload", [b"{}", b'{"stop": 1}', b'{"stop": "true"}', b'{"stop": null}', b"true", b"stop"]
)
def test_estop_malformed(payload: bytes) -> None:
    with pytest.raises(MalformedCommandError):
        estop_from_json(payload)


# ------------------------------------------------------------------------------- telemetry


def test_encode_json_compact_and_non_finite_to_null() -> None:
    out = encode_json({"a": 1.5, "b": [math.nan, 2.0, math.inf], "c": {"d": -math.inf}})
    assert out == b'{"a":1.5,"b":[null,2.0,null],"c":{"d":null}}'
    json.loads(out)  # strict JSON


def test_odom_roundtrip() -> None:
    msg = OdomMessage(1.0, 2.0, 3.0, 0.5, 0.1, 0.2, 0.3)
    assert odom_from_json(encode_json(msg.to_dict())) == msg
    with pytest.raises(MalformedCommandError):
        odom_from_json(b'{"t": 1.0}')


def test_decode_json_object_only() -> None:
    assert decode_json(b'{"a": [1, 2]}') == {"a": [1, 2]}
    with pytest.raises(MalformedCommandError):
        decode_json(b"[1]")


# ------------------------------------------------------------------ never anything else but


@_relaxed
@given(st.binary(max_size=200))
def test_arbitrary_bytes_raise_only_command_error(payload: bytes) -> None:
    for decode in (
        twist_from_json,
        twist_from_cdr,
        lambda p: twist_from_cdr(p, CommandEncoding.CDR_RMW),
        estop_from_json,
    ):
        with contextlib.suppress(CommandError):
            decode(payload)


@_relaxed
@given(
    st.binary(min_size=48, max_size=48), st.sampled_from([b"\x00\x01\x00\x00", b"\x00\x00\x00\x00"])
)
def test_arbitrary_cdr_bodies_finite_or_rejected(body: bytes, header: bytes) -> None:
    try:
        cmd = twist_from_cdr(header + body)
    except NonFiniteCommandError:
        return
    assert all(math.isfinite(v) for v in cmd.as_tuple())


_scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=70)
_json_values = _scalars | st.lists(_scalars, max_size=3)


@_relaxed
@given(
    st.dictionaries(
        st.sampled_from(["vx", "vy", "wz", "stamp", "source", "stop", "other"]), _json_values
    )
)
def test_arbitrary_json_objects_decode_finite_or_raise_command_error(obj: dict) -> None:
    payload = json.dumps(obj).encode()
    try:
        cmd = twist_from_json(payload)
    except CommandError:
        pass
    else:
        assert all(math.isfinite(v) for v in cmd.as_tuple())
        assert all(type(v) is float for v in cmd.as_tuple())
    try:
        stop = estop_from_json(payload)
    except CommandError:
        pass
    else:
        assert stop.stop is obj["stop"]


@pytest.mark.parametrize(
    "payload",
    [
        b'{"stop": true, "source": null}',
        b'{"stop": false, "source": null}',
        b'{"stop": false, "source": ""}',
        b'{"stop": false, "source": "' + b"x" * 65 + b'"}',
        b'{"stop": 1}',
        b'{"stop": 0}',
        b'{"stop": "false"}',
        b'{"stop": false, "source": "a\\nb"}',
        b'{"stop": false, "extra": 1}',
        b'{"stop": false, "source": "pad' + b" " * 1100 + b'"}',
        b"garbage",
        b"\xff\xfe",
        b"",
        b"[" * 100_000 + b"]" * 100_000,
    ],
)
def test_estop_payload_fails_safe(payload: bytes) -> None:
    """Anything on the e-stop key that is not a well-formed release engages the stop."""
    cmd = estop_from_payload(payload)
    assert cmd.stop is True and cmd.failsafe is not None
    assert valid_source(cmd.source)


def test_estop_payload_keeps_a_valid_source_and_releases_only_when_well_formed() -> None:
    assert estop_from_payload(b'{"stop": 1, "source": "pendant"}').source == "pendant"
    release = estop_from_payload(b'{"stop": false, "source": "pendant"}')
    assert release == EstopCommand(False, "pendant")
    assert estop_from_payload(b'{"stop": true}') == EstopCommand(True, "estop")


def test_reset_decoder_caps_and_deep_nesting() -> None:
    assert reset_from_json(b'{"reset": true, "source": "op"}').source == "op"
    with pytest.raises(OversizeCommandError):
        reset_from_json(b'{"reset": true, "pad": "' + b"x" * 2000 + b'"}')
    for bad in (b'{"reset": 1}', b"[" * 100_000, b"\xff", b'{"reset": true, "source": "a\\rb"}'):
        with pytest.raises(MalformedCommandError):
            reset_from_json(bad)


def test_decoders_turn_any_error_into_a_command_error() -> None:
    import sys

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(120)  # 300-deep nesting fits the size cap and overflows the stack
    try:
        with pytest.raises(MalformedCommandError):
            twist_from_json(b"[" * 300 + b"]" * 300)
        assert estop_from_payload(b"[" * 300 + b"]" * 300).stop is True
    finally:
        sys.setrecursionlimit(limit)


def test_log_safe_escapes_and_caps() -> None:
    assert log_safe("a\nb") == "a\\nb"
    assert "\n" not in log_safe("x\n" * 100) and log_safe("x" * 200).endswith("(200 chars)")
    assert log_safe("line\u2028sep") == "line\\u2028sep"
