"""The arbiter (ppf_driver/service/arbitration.py): tables of offers, properties, config, log."""

from __future__ import annotations

import logging
from dataclasses import replace

import pytest
import zenoh.ext
from hypothesis import given, settings
from hypothesis import strategies as st

from ppf_driver.errors import ConfigError, MalformedCommandError
from ppf_driver.service.arbitration import (
    DEFAULT_INPUTS,
    OTHER_SOURCES,
    Arbiter,
    ArbitrationConfig,
    InputConfig,
    Verdict,
    printable,
)
from ppf_driver.service.codecs import CommandEncoding
from ppf_driver.service.rmw_attachment import (
    attachment_from_bytes,
    attachment_to_bytes,
)

JSON, RMW, BRIDGE = CommandEncoding.JSON, CommandEncoding.CDR_RMW, CommandEncoding.CDR_BRIDGE
A, C, R = Verdict.ACCEPTED, Verdict.CONFLICT, Verdict.OVERRIDDEN


def arbiter(**inputs: dict[str, object]) -> Arbiter:
    return Arbiter(ArbitrationConfig.from_mapping({"inputs": inputs}))


# (encoding, source, time, expected verdict): each table is one arbiter's history.
TABLES = {
    "first sender holds one input": [
        (JSON, "a", 0.0, A),
        (JSON, "b", 0.01, C),
        (JSON, "a", 0.02, A),
        (JSON, "b", 0.03, C),
        (JSON, "b", 0.52, C),  # a sent 0.50 s ago: still within the 0.5 s timeout
        (JSON, "b", 0.53, A),  # a silent for 0.51 s: b takes the input over
        (JSON, "a", 0.54, C),  # and now a is the one rejected
    ],
    "the holder itself comes back after its timeout": [
        (JSON, "a", 0.0, A),
        (JSON, "a", 2.0, A),
        (JSON, "b", 2.1, C),
    ],
    "a higher input overrides a lower one and releases it": [
        (RMW, "gid1", 0.0, A),
        (JSON, "script", 0.1, A),  # json (50) over rmw (10)
        (RMW, "gid1", 0.12, R),
        (JSON, "script", 0.2, A),
        (RMW, "gid1", 0.6, R),  # json last sent at 0.2: active until 0.7
        (RMW, "gid1", 0.71, A),  # json silent 0.51 s: rmw drives again
        (JSON, "script", 0.72, A),  # and json takes over again at once
    ],
    "an overridden sender still holds its own input": [
        (RMW, "gid1", 0.0, A),
        (JSON, "dashboard-teleop", 0.1, A),  # teleop (100)
        (RMW, "gid1", 0.2, R),
        (RMW, "gid2", 0.3, C),  # gid1 holds rmw even while overridden
        (RMW, "gid1", 0.4, R),
        (RMW, "gid1", 0.61, A),  # teleop silent 0.51 s
        (RMW, "gid2", 0.62, C),
    ],
    "equal priorities: the input held first wins": [
        (RMW, "gid1", 0.0, A),
        (BRIDGE, "cdr-bridge", 0.1, R),  # bridge (10) = rmw (10), rmw held first
        (RMW, "gid1", 0.2, A),
        (BRIDGE, "cdr-bridge", 0.3, R),
        (BRIDGE, "cdr-bridge", 0.71, A),  # rmw silent 0.51 s
        (RMW, "gid1", 0.72, R),  # now the bridge was held first
    ],
    "teleop sources are one input of their own": [
        (JSON, "script", 0.0, A),
        (JSON, "teleop-joystick", 0.1, A),
        (JSON, "dashboard-teleop", 0.2, C),  # the joystick holds the teleop input
        (JSON, "script", 0.3, R),
    ],
}


@pytest.mark.parametrize("history", TABLES.values(), ids=list(TABLES))
def test_tables(history: list[tuple[CommandEncoding, str, float, Verdict]]) -> None:
    arb = Arbiter()
    got = [arb.offer(enc, src, t).verdict for enc, src, t, _ in history]
    assert got == [v for *_, v in history]


def test_counts_per_source_and_the_active_sender() -> None:
    arb = Arbiter()
    for k in range(50):
        t = k * 0.02
        arb.offer(JSON, "a", t)
        arb.offer(JSON, "b", t + 0.01)
        arb.offer(RMW, "gid", t + 0.015)
    snap = arb.snapshot(1.0)
    json_sources = snap["inputs"]["json"]["sources"]
    assert json_sources["a"]["accepted"] == 50 and json_sources["a"]["conflict"] == 0
    assert json_sources["b"]["conflict"] == 50 and json_sources["b"]["accepted"] == 0
    assert snap["inputs"]["rmw"]["sources"]["gid"]["overridden"] == 50
    assert snap["active"] == {"input": "json", "source": "a"}
    assert (snap["conflicts"], snap["overridden"]) == (50, 50)
    assert arb.active(1.0) == ("json", "a")
    assert arb.active(1.49) == ("rmw", "gid")  # json (last 0.98) silent, rmw (0.995) not
    assert arb.active(10.0) is None


def test_source_counters_are_bounded() -> None:
    arb = Arbiter(ArbitrationConfig(max_sources=3))
    for k in range(100):
        arb.offer(JSON, f"spam{k}", 0.001 * k)
    sources = arb.snapshot(1.0)["inputs"]["json"]["sources"]
    assert sorted(sources) == sorted(["spam0", "spam1", "spam2", OTHER_SOURCES])
    assert sources[OTHER_SOURCES]["conflict"] == 97


def test_timeout_and_priority_come_from_the_config() -> None:
    arb = arbiter(json={"timeout_s": 2.0}, rmw={"priority": 60})
    assert arb.offer(JSON, "a", 0.0).verdict is A
    assert arb.offer(JSON, "b", 1.9).verdict is C
    assert arb.offer(JSON, "b", 2.1).verdict is A
    assert arb.offer(RMW, "g", 2.2).verdict is A  # rmw (60) over json (50) now


def test_rmw_gids_can_form_an_input() -> None:
    gid = "00112233445566778899aabbccddeeff"
    arb = arbiter(nav={"encoding": "cdr-rmw", "priority": 20, "sources": [gid]})
    assert arb.offer(RMW, "other", 0.0).verdict is A
    assert arb.offer(RMW, gid, 0.1).verdict is A  # its own input, above rmw (10)
    assert arb.offer(RMW, "other", 0.2).verdict is R


# ----------------------------------------------------------------------------- properties

TIMEOUT = 5.0  # integer-valued times: no rounding at the boundaries
SENDERS = [
    (JSON, "a"),
    (JSON, "b"),
    (JSON, "dashboard-teleop"),
    (JSON, "teleop-keyboard"),
    (RMW, "g1"),
    (RMW, "g2"),
    (BRIDGE, "cdr-bridge"),
]
PROPERTY_CONFIG = ArbitrationConfig(
    inputs=tuple(replace(i, timeout_s=TIMEOUT) for i in DEFAULT_INPUTS)
)


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(range(len(SENDERS))), st.sampled_from([0, 1, 2, 4, 5, 6])),
        max_size=60,
    )
)
def test_properties(steps: list[tuple[int, int]]) -> None:
    """First holds; a higher active input always wins; a free sender always drives; the
    accepted sender is the active one (never two at once)."""
    arb = Arbiter(PROPERTY_CONFIG)
    cfg = arb.config
    history: list[tuple[float, str, str, Verdict]] = []  # time, input, source, verdict
    t = 0.0
    for index, dt in steps:
        t += dt
        enc, src = SENDERS[index]
        inp = cfg.input_for(enc, src)
        d = arb.offer(enc, src, t)
        recent = [h for h in history if t - h[0] <= TIMEOUT]
        holders = [h for h in recent if h[3] is not C]  # offers made by an input's holder
        # First holds: another holder of the same input sent within the timeout -> conflict.
        if any(h[1] == inp.name and h[2] != src for h in holders):
            assert d.verdict is C
        # Priority: an input above this one had its holder send within the timeout -> not A.
        prio = {i.name: i.priority for i in cfg.inputs}
        if any(prio[h[1]] > inp.priority for h in holders):
            assert d.verdict is not A
        # A free sender drives: nobody else on its input, nobody at or above its priority.
        if not any(
            (h[1] == inp.name and h[2] != src) or (h[1] != inp.name and prio[h[1]] >= inp.priority)
            for h in recent
        ):
            assert d.verdict is A
        if d.verdict is A:
            assert arb.active(t) == (inp.name, src)
        history.append((t, inp.name, src, d.verdict))


# ---------------------------------------------------------------------------------- config


def test_defaults_cover_every_input_of_the_service() -> None:
    cfg = ArbitrationConfig.from_mapping(None)
    names = {i.name: (i.encoding, i.priority, i.timeout_s) for i in cfg.inputs}
    assert names == {
        "teleop": (JSON, 100, 0.5),
        "json": (JSON, 50, 0.5),
        "rmw": (RMW, 10, 0.5),
        "bridge": (BRIDGE, 10, 0.5),
    }
    assert cfg.input_for(JSON, "dashboard-teleop").name == "teleop"
    assert cfg.input_for(JSON, "json").name == "json"
    assert cfg.input_for(BRIDGE, "cdr-bridge").name == "bridge"


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"enabled": "yes"}, "arbitration.enabled"),
        ({"log_interval_s": 0}, "arbitration.log_interval_s"),
        ({"max_sources": 0}, "arbitration.max_sources"),
        ({"colour": 1}, "unknown key(s) ['colour']"),
        ({"inputs": []}, "arbitration.inputs: expected a table"),
        ({"inputs": {"json": {"priority": "high"}}}, "arbitration.inputs.json.priority"),
        ({"inputs": {"json": {"priority": True}}}, "arbitration.inputs.json.priority"),
        ({"inputs": {"json": {"timeout_s": -1}}}, "arbitration.inputs.json.timeout"),
        ({"inputs": {"json": {"timeout_s": float("nan")}}}, "arbitration.inputs.json.timeout"),
        ({"inputs": {"json": {"speed": 1}}}, "unknown key(s) ['speed']"),
        ({"inputs": {"json": {"encoding": "xml"}}}, "arbitration.inputs.json.encoding"),
        ({"inputs": {"new": {"priority": 3}}}, "needs `encoding` and `priority`"),
        ({"inputs": {"json": {"sources": ["x"]}}}, "encoding 'json' needs exactly one input"),
        ({"inputs": {"bridge": {"sources": ["x"]}}}, "cdr-bridge input cannot list sources"),
        (
            {"inputs": {"x": {"encoding": "json", "priority": 1, "sources": ["teleop-keyboard"]}}},
            "'teleop-keyboard' is already in input 'teleop'",
        ),
        ({"inputs": {"json": {"sources": "a"}}}, "arbitration.inputs.json.sources"),
    ],
)
def test_config_errors_name_key_and_value(table: dict[str, object], message: str) -> None:
    with pytest.raises(
        ConfigError,
        match=message.replace("(", r"\(")
        .replace(")", r"\)")
        .replace("[", r"\[")
        .replace("]", r"\]"),
    ):
        ArbitrationConfig.from_mapping(table)


def test_an_input_config_checks_its_values() -> None:
    with pytest.raises(ConfigError, match="priority"):
        InputConfig("x", JSON, 5000)


def test_the_service_config_reads_the_section() -> None:
    import tomllib

    from ppf_driver.service.config import DEFAULT_CONFIG, config_from_document

    doc = tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))
    doc["arbitration"] = {"inputs": {"bridge": {"priority": 70}}}
    cfg = config_from_document(doc, "x.toml")
    assert cfg.arbitration.input_for(BRIDGE, "cdr-bridge").priority == 70
    assert cfg.summary()["arbitration"]["inputs"]["bridge"]["priority"] == 70
    doc["arbitration"] = {"inputs": {"bridge": {"priority": 1.5}}}
    with pytest.raises(ConfigError, match=r"x\.toml: arbitration\.inputs\.bridge\.priority"):
        config_from_document(doc, "x.toml")


# ------------------------------------------------------------------------------------- log


def test_a_conflict_is_logged_once_per_new_source_and_sanitised(
    caplog: pytest.LogCaptureFixture,
) -> None:
    arb = Arbiter(ArbitrationConfig(log_interval_s=1.0))
    caplog.set_level(logging.INFO, logger="ppf_driver.service.arbitration")
    for k in range(100):  # a holds the input; b conflicts again and again
        arb.offer(JSON, "a", 0.02 * k)
        arb.offer(JSON, "b", 0.02 * k + 0.01)
    arb.offer(JSON, "evil\nWARNING forged line", 2.0)  # a new source, logged at once
    arb.offer(JSON, "c", 2.1)  # a new one within log_interval: held back, counted
    arb.offer(JSON, "b", 2.2)  # b again: never a second line
    arb.offer(JSON, "a", 3.0)
    arb.offer(JSON, "d", 3.2)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 3, warnings
    assert "'b' rejected, 'a' holds the input" in warnings[0]
    assert "\n" not in warnings[1] and "'evil\\x0aWARNING forged line' rejected" in warnings[1]
    assert "'d' rejected" in warnings[2] and "(+1 more since the last report)" in warnings[2]
    infos = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert infos == ["arbitration: now driving: input 'json', source 'a' (was nobody)"]


def test_printable() -> None:
    assert printable("a\x1b[31mb\r\n") == "a\\x1b[31mb\\x0d\\x0a"
    assert printable("x" * 100) == "x" * 64 + "..."


# -------------------------------------------------------------------------- rmw attachment


def test_rmw_attachment_matches_zenohs_own_serializer() -> None:
    gid = bytes(range(16))
    ours = attachment_to_bytes(7, -3, gid)
    theirs = zenoh.ext.z_serialize((zenoh.ext.Int64(7), zenoh.ext.Int64(-3), gid)).to_bytes()
    assert ours == theirs and len(ours) == 33
    a = attachment_from_bytes(ours)
    assert (a.sequence_number, a.source_timestamp, a.gid_hex) == (7, -3, gid.hex())
    assert attachment_from_bytes(ours[:16] + ours[17:]).gid == gid  # the fixed-array form


@pytest.mark.parametrize(
    "data", [b"", b"\x00" * 31, b"\x00" * 34, b"\x00" * 16 + b"\x11" + b"\x00" * 16]
)
def test_rmw_attachment_rejects_other_shapes(data: bytes) -> None:
    with pytest.raises(MalformedCommandError, match="rmw attachment"):
        attachment_from_bytes(data)


def test_the_arbiter_is_pure() -> None:
    """A fresh interpreter imports the module without zenoh, can or viser."""
    import subprocess
    import sys

    code = (
        "import sys, ppf_driver.service.arbitration; "
        "print(sorted(m for m in ('zenoh', 'can', 'viser') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


_toml_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=10,
)
_input_tables = st.dictionaries(
    st.sampled_from(["encoding", "priority", "timeout_s", "sources", "x"]),
    _toml_values | st.sampled_from(["json", "cdr-rmw", "cdr-bridge", 5, 0.5, ["a"]]),
    max_size=4,
)


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["enabled", "log_interval_s", "max_sources", "inputs", "y"]),
        _toml_values
        | st.dictionaries(st.sampled_from(["json", "rmw", "new", ""]), _input_tables, max_size=3),
        max_size=4,
    )
)
def test_any_table_loads_or_is_a_config_error(table: dict[str, object]) -> None:
    try:
        cfg = ArbitrationConfig.from_mapping(table)
    except ConfigError:
        return
    for enc in CommandEncoding:
        assert cfg.input_for(enc, "whoever").encoding is enc


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.sampled_from([JSON, RMW, BRIDGE]),
            st.sampled_from(["a", "b", "teleop-keyboard"]),
            st.sampled_from([0.0, 0.01, 0.2, 0.5, 0.51, 1.0]),
        ),
        min_size=1,
        max_size=40,
    )
)
def test_the_repeat_shortcut_decides_as_the_full_rules(
    offers: list[tuple[CommandEncoding, str, float]],
) -> None:
    """offer's shortcut for a repeat of the last accepted sender gives what the full rules
    give (the twin forgets the shortcut before every offer): verdicts, counts and state."""
    fast, full = Arbiter(), Arbiter()
    now = 0.0
    for encoding, source, dt in offers:
        now += dt
        full._repeat = None
        a, b = fast.offer(encoding, source, now), full.offer(encoding, source, now)
        assert (a.verdict, a.input, a.source) == (b.verdict, b.input, b.source)
        assert fast.snapshot(now) == full.snapshot(now)
        assert fast._state == full._state  # holders, holding periods (ties), last seen
