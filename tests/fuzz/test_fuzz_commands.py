"""Fuzzing the command decoders (JSON and CDR cmd_vel, e-stop) and the command filter.

Whatever the bytes, a decoder returns a finite command or raises a CommandError subclass (the
edge counts it, the loop never sees an exception). Whatever sequence of decoded commands,
e-stops and decode failures reaches the filter, its output twist is finite and within the
limits; after an e-stop it ramps to zero and stays there until a release.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from ppf_driver.errors import CommandError, MalformedCommandError, NonFiniteCommandError
from ppf_driver.service.codecs import (
    CDR_BE_HEADER,
    CDR_LE_HEADER,
    CommandEncoding,
    EstopCommand,
    TwistCommand,
    estop_from_json,
    twist_from_cdr,
    twist_from_json,
)
from ppf_driver.service.command_filter import (
    CommandFilter,
    CommandState,
    FilterConfig,
    InputBatch,
    RejectReason,
)
from tests.fuzz.profile import FUZZ

json_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(10**400), max_value=10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=80),
)
json_values = st.recursive(
    json_scalars,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
twist_objects = st.fixed_dictionaries(
    {},
    optional={
        "vx": json_values,
        "vy": json_values,
        "wz": json_values,
        "stamp": json_values,
        "source": json_values,
    },
).flatmap(
    lambda d: st.dictionaries(st.text(max_size=6), json_values, max_size=2).map(
        lambda e: {**e, **d}
    )
)


def _finite_number(value: Any) -> bool:
    """A JSON number that is a finite float (bool is not a number; huge integers overflow)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def _dumps(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=True).encode()


def _decode_twist_json(payload: bytes) -> TwistCommand | None:
    try:
        cmd = twist_from_json(payload)
    except CommandError:
        return None
    assert all(math.isfinite(v) for v in cmd.as_tuple()), cmd
    assert isinstance(cmd.source, str) and 0 < len(cmd.source) <= 64
    assert cmd.stamp is None or math.isfinite(cmd.stamp)
    return cmd


@FUZZ
@given(payload=st.binary(max_size=2048))
def test_json_twist_from_any_bytes_is_a_command_or_a_command_error(payload: bytes) -> None:
    _decode_twist_json(payload)


@FUZZ
@given(obj=twist_objects)
def test_json_twist_objects_decode_exactly_when_valid(obj: dict[str, Any]) -> None:
    payload = _dumps(obj)
    cmd = _decode_twist_json(payload)
    numbers = [obj.get(k) for k in ("vx", "vy", "wz")]
    source = obj.get("source", "json")
    valid = (
        len(payload) <= 1024
        and all(_finite_number(v) for v in numbers)
        and ("stamp" not in obj or _finite_number(obj["stamp"]))
        and isinstance(source, str)
        and 0 < len(source) <= 64
        and source.isprintable()  # no newline or control character: it gets logged
    )
    assert (cmd is not None) == valid, (obj, cmd)
    if cmd is not None:
        assert cmd.as_tuple() == tuple(float(v) for v in numbers)  # type: ignore[arg-type]


@FUZZ
@given(
    header=st.sampled_from(
        [CDR_LE_HEADER, CDR_BE_HEADER, b"\x00\x01\x00\x01", b"\x01\x00\x00\x00"]
    ),
    body=st.binary(min_size=48, max_size=48),
    encoding=st.sampled_from([CommandEncoding.CDR_BRIDGE, CommandEncoding.CDR_RMW]),
)
def test_cdr_twist_of_52_bytes_is_finite_or_rejected(
    header: bytes, body: bytes, encoding: CommandEncoding
) -> None:
    payload = header + body
    try:
        cmd = twist_from_cdr(payload, encoding)
    except NonFiniteCommandError:
        fmt = "<6d" if header == CDR_LE_HEADER else ">6d"
        assert not all(math.isfinite(v) for v in struct.unpack(fmt, body))
        return
    except MalformedCommandError:
        assert header not in (CDR_LE_HEADER, CDR_BE_HEADER)
        return
    assert all(math.isfinite(v) for v in cmd.as_tuple()) and cmd.encoding is encoding


@FUZZ
@given(payload=st.binary(max_size=200))
def test_cdr_twist_from_any_bytes_is_a_command_or_a_command_error(payload: bytes) -> None:
    for encoding in (CommandEncoding.CDR_BRIDGE, CommandEncoding.CDR_RMW):
        try:
            cmd = twist_from_cdr(payload, encoding)
        except CommandError:
            continue
        assert len(payload) == 52 and all(math.isfinite(v) for v in cmd.as_tuple())


@FUZZ
@given(
    payload=st.one_of(st.binary(max_size=1100), json_values.map(_dumps), twist_objects.map(_dumps))
)
def test_estop_from_any_bytes_is_a_command_or_a_command_error(payload: bytes) -> None:
    try:
        cmd = estop_from_json(payload)
    except CommandError:
        return
    assert isinstance(cmd.stop, bool) and json.loads(payload)["stop"] is cmd.stop


# ------------------------------------------------------------------------- the command filter
CONFIG = FilterConfig()
finite = st.floats(min_value=-5.0, max_value=5.0, allow_nan=False)
any_float = st.floats(allow_nan=True, allow_infinity=True)
twists = st.builds(
    TwistCommand,
    st.one_of(finite, any_float),
    st.one_of(finite, any_float),
    st.one_of(finite, any_float),
    source=st.just("fuzz"),
)
events = st.lists(
    st.one_of(
        st.tuples(st.just("twist"), twists),
        st.tuples(st.just("estop"), st.booleans()),
        st.tuples(st.just("garbage"), st.sampled_from(list(RejectReason))),
        st.tuples(st.just("wait"), st.floats(min_value=0.001, max_value=1.0)),
    ),
    max_size=60,
)


@FUZZ
@given(events=events, period=st.sampled_from([0.005, 0.02, 0.1]))
def test_filter_output_is_finite_bounded_and_estop_holds(events: list[Any], period: float) -> None:
    f = CommandFilter(CONFIG)
    now = 100.0
    stopped_since: float | None = None
    for kind, value in events:
        twist = None
        estop: tuple[tuple[EstopCommand, float], ...] = ()
        rejections: tuple[tuple[RejectReason, int, str], ...] = ()
        if kind == "twist":
            twist = (value, now)
        elif kind == "estop":
            estop = ((EstopCommand(value, "fuzz"), now),)
        elif kind == "garbage":
            rejections = ((value, 3, "fuzz garbage"),)
        steps = max(1, int(value / period)) if kind == "wait" else 1
        f.ingest(InputBatch(twist, estop, rejections), now)
        for _ in range(steps):
            now += period
            out = f.step(now, period)
            v = out.twist
            assert np.all(np.isfinite(v)), out
            assert math.hypot(v[0], v[1]) <= CONFIG.max_linear_speed * (1 + 1e-9), out
            assert abs(v[2]) <= CONFIG.max_angular_speed * (1 + 1e-9), out
            if f.estop:
                stopped_since = now if stopped_since is None else stopped_since
                assert out.state is CommandState.ESTOP
                # ramped down at the e-stop decelerations, then held at zero
                bound_t = max(
                    CONFIG.max_linear_speed / CONFIG.estop_linear_decel,
                    CONFIG.max_angular_speed / CONFIG.estop_angular_decel,
                )
                if now - stopped_since > bound_t + 2 * period:
                    assert np.all(v == 0.0), out
            else:
                stopped_since = None
