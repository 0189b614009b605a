"""The pure command filter: latest wins, stale stop, validation, e-stop hold, ramp."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ppf_driver.errors import ConfigError, MalformedCommandError, NonFiniteCommandError
from ppf_driver.service.codecs import CommandEncoding, EstopCommand, TwistCommand
from ppf_driver.service.command_filter import (
    CommandFilter,
    CommandState,
    FilterConfig,
    InputBatch,
    RejectReason,
    ramp_twist,
    reason_for,
)
from ppf_driver.service.estop import DeadmanStation, EstopSettings, ReleaseRefusal

DT = 0.02
# Large accelerations: the output equals the request after one step unless a test wants a ramp.
FAST = FilterConfig(
    linear_accel=1e6, angular_accel=1e6, estop_linear_decel=1e6, estop_angular_decel=1e6
)


def twist(vx: float, vy: float = 0.0, wz: float = 0.0, source: str = "test") -> TwistCommand:
    return TwistCommand(vx, vy, wz, CommandEncoding.JSON, source)


def run_until(f: CommandFilter, t0: float, t1: float) -> tuple[float, list]:
    outs = []
    t = t0
    while t < t1 - 1e-12:
        t += DT
        outs.append(f.step(t, DT))
    return t, outs


def test_no_command_gives_zero_and_infinite_age() -> None:
    out = CommandFilter(FAST).step(1.0, DT)
    assert out.state is CommandState.NO_COMMAND
    np.testing.assert_array_equal(out.twist, np.zeros(3))
    assert out.command_age == math.inf
    assert out.source is None


def test_fresh_command_passes_with_age_and_source() -> None:
    f = CommandFilter(FAST)
    assert f.offer_twist(twist(0.3, 0.1, 0.2, source="teleop"), 10.0) is None
    out = f.step(10.1, DT)
    assert out.state is CommandState.ACTIVE
    np.testing.assert_allclose(out.twist, [0.3, 0.1, 0.2])
    assert out.command_age == pytest.approx(0.1)
    assert out.source == "teleop"
    assert f.accepted == 1


def test_latest_arrival_wins_regardless_of_offer_order() -> None:
    f = CommandFilter(FAST)
    f.offer_twist(twist(0.2, source="b"), 5.0)
    f.offer_twist(twist(0.1, source="a"), 4.9)  # older, handed over late: ignored
    out = f.step(5.0, DT)
    np.testing.assert_allclose(out.twist, [0.2, 0, 0])
    assert out.source == "b"
    f.offer_twist(twist(-0.1, source="c"), 5.01)
    np.testing.assert_allclose(f.step(5.02, DT).twist, [-0.1, 0, 0])


def test_stale_command_ramps_to_zero_after_timeout() -> None:
    cfg = FilterConfig(stale_timeout_s=0.5, linear_accel=1.0)
    f = CommandFilter(cfg)
    f.offer_twist(twist(0.4), 0.0)
    t, outs = run_until(f, 0.0, 0.48)  # ramp up at 1 m/s^2: 0.4 m/s after 0.4 s
    assert outs[-1].state is CommandState.ACTIVE
    assert outs[-1].twist[0] == pytest.approx(0.4)
    t, outs = run_until(f, t, 0.56)
    stale = [o for o in outs if o.state is CommandState.STALE]
    assert stale, "the command must go stale after 0.5 s"
    assert stale[0].twist[0] == pytest.approx(0.4 - 1.0 * DT)  # ramping down, not a jump
    t, outs = run_until(f, t, 1.2)
    assert outs[-1].twist[0] == 0.0
    zero_at = next(0.56 + (i + 1) * DT for i, o in enumerate(outs) if o.twist[0] == 0.0)
    # zero within timeout + ramp (0.5 s + 0.4 m/s / 1 m/s^2)
    assert zero_at == pytest.approx(0.9, abs=1.5 * DT)


def test_configurable_stale_timeout() -> None:
    f = CommandFilter(FilterConfig(stale_timeout_s=2.0, linear_accel=1e6))
    f.offer_twist(twist(0.2), 0.0)
    assert f.step(1.9, DT).state is CommandState.ACTIVE
    assert f.step(2.1, DT).state is CommandState.STALE


def test_ramp_keeps_the_icm_from_rest() -> None:
    f = CommandFilter(FilterConfig(linear_accel=0.5, angular_accel=0.5))
    f.offer_twist(twist(0.4, 0.3, 0.9), 0.0)
    first = f.step(DT, DT).twist
    # wz limits the step: 0.5 rad/s^2 * 0.02 s = 0.01 rad/s; the others in the same ratio
    assert first[2] == pytest.approx(0.01)
    np.testing.assert_allclose(
        first / np.linalg.norm(first), np.array([0.4, 0.3, 0.9]) / np.linalg.norm([0.4, 0.3, 0.9])
    )


def test_ramp_twist_limits_both_parts() -> None:
    out = ramp_twist(np.zeros(3), np.array([3.0, 4.0, 0.0]), 0.5, 1.0)
    np.testing.assert_allclose(out, [0.3, 0.4, 0.0])
    out = ramp_twist(np.array([0.1, 0.0, 0.0]), np.array([0.1, 0.0, 0.05]), 0.5, 1.0)
    np.testing.assert_allclose(out, [0.1, 0.0, 0.05])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_rejected_and_previous_command_kept(bad: float) -> None:
    f = CommandFilter(FAST)
    f.offer_twist(twist(0.2), 0.0)
    assert f.offer_twist(twist(0.1, bad, 0.0), 0.1) is RejectReason.NON_FINITE
    out = f.step(0.15, DT)
    assert np.all(np.isfinite(out.twist))
    np.testing.assert_allclose(out.twist, [0.2, 0, 0])
    assert out.command_age == pytest.approx(0.15)  # still the old command, ageing
    assert f.rejected[RejectReason.NON_FINITE] == 1


def test_limits_clamp_within_margin_keeping_the_ratio() -> None:
    cfg = FilterConfig(
        max_linear_speed=1.0,
        max_angular_speed=2.0,
        clamp_margin=1.0,
        linear_accel=1e6,
        angular_accel=1e6,
    )
    f = CommandFilter(cfg)
    assert f.offer_twist(twist(1.2, 0.0, 0.6), 0.0) is None  # 1.2 times the limit
    out = f.step(0.01, DT)
    np.testing.assert_allclose(out.twist, [1.0, 0.0, 0.5])
    assert out.clamped
    assert f.offer_twist(twist(0.0, 0.0, -3.0), 0.02) is None
    np.testing.assert_allclose(f.step(0.03, DT).twist, [0.0, 0.0, -2.0])


def test_limits_reject_beyond_margin() -> None:
    cfg = FilterConfig(
        max_linear_speed=1.0, max_angular_speed=2.0, clamp_margin=1.0, linear_accel=1e6
    )
    f = CommandFilter(cfg)
    assert f.offer_twist(twist(1.5, 1.5, 0.0), 0.0) is RejectReason.OUT_OF_RANGE  # |v| = 2.12
    assert f.offer_twist(twist(0.0, 0.0, 4.5), 0.0) is RejectReason.OUT_OF_RANGE
    assert f.offer_twist(twist(300.0), 0.0) is RejectReason.OUT_OF_RANGE  # mm/s sent as m/s
    assert f.step(0.01, DT).state is CommandState.NO_COMMAND
    assert f.rejected[RejectReason.OUT_OF_RANGE] == 3
    zero_margin = CommandFilter(FilterConfig(max_linear_speed=1.0, clamp_margin=0.0))
    assert zero_margin.offer_twist(twist(1.01), 0.0) is RejectReason.OUT_OF_RANGE
    assert zero_margin.offer_twist(twist(1.0), 0.0) is None


def test_estop_holds_until_released_and_needs_a_fresh_command() -> None:
    f = CommandFilter(FAST)
    f.offer_twist(twist(0.3), 0.0)
    assert f.step(0.02, DT).twist[0] == pytest.approx(0.3)
    f.offer_estop(EstopCommand(True, "button"), 0.03)
    out = f.step(0.04, DT)
    assert out.state is CommandState.ESTOP and out.estop
    np.testing.assert_array_equal(out.twist, np.zeros(3))
    # commands during the e-stop are rejected, however fresh
    assert f.offer_twist(twist(0.3), 0.05) is RejectReason.DURING_ESTOP
    _t, outs = run_until(f, 0.04, 2.0)
    assert all(o.state is CommandState.ESTOP and not o.twist.any() for o in outs)
    f.offer_estop(EstopCommand(False, "button"), 2.0)
    # a command sent before the release (handed over late) does not move the base
    assert f.offer_twist(twist(0.3), 1.99) is RejectReason.DURING_ESTOP
    out = f.step(2.01, DT)
    assert out.state is CommandState.NO_COMMAND and not out.twist.any()
    # the re-arm gate: the sender still streaming its command does not restart the base ...
    assert f.offer_twist(twist(0.1), 2.02) is RejectReason.NOT_REARMED
    assert not f.step(2.025, DT).twist.any()
    # ... until it sent a zero twist, then a new command
    assert f.offer_twist(twist(0.0), 2.03) is None
    assert f.offer_twist(twist(0.1), 2.04) is None
    assert f.step(2.05, DT).twist[0] == pytest.approx(0.1)
    assert f.rejected[RejectReason.DURING_ESTOP] == 2
    assert f.rejected[RejectReason.NOT_REARMED] == 1


def test_periodic_release_messages_do_not_reject_commands() -> None:
    # e-stop buttons often publish their state periodically: {"stop": false} at 10 Hz
    f = CommandFilter(FAST)
    batch = InputBatch(twist=(twist(0.2), 1.05), estop=((EstopCommand(False), 1.1),))
    out = f.step(1.1, DT, batch)
    assert out.state is CommandState.ACTIVE
    assert out.twist[0] == pytest.approx(0.2)
    assert f.rejected[RejectReason.DURING_ESTOP] == 0


def test_estop_decelerates_with_its_own_limit() -> None:
    cfg = FilterConfig(linear_accel=0.5, estop_linear_decel=5.0)
    f = CommandFilter(cfg)
    for i in range(1, 126):  # a 50 Hz sender for 2.5 s: ramped up to 1 m/s
        f.offer_twist(twist(1.0), i * DT)
        f.step(i * DT, DT)
    f.offer_estop(EstopCommand(True), 2.5)
    out = f.step(2.52, DT)
    assert out.twist[0] == pytest.approx(1.0 - 5.0 * DT)
    _t, outs = run_until(f, 2.52, 2.52 + 0.2)
    assert outs[-1].twist[0] == 0.0  # 1 m/s at 5 m/s^2: 0.2 s


def test_ingest_batch_and_decoder_rejections() -> None:
    f = CommandFilter(FAST)
    batch = InputBatch(
        twist=(twist(0.2), 1.0),
        estop=(),
        rejections=(
            (RejectReason.MALFORMED, 3, "cmd_vel JSON: not JSON"),
            (RejectReason.NON_FINITE, 1, "nan"),
        ),
    )
    out = f.step(1.0, DT, batch)
    assert out.twist[0] == pytest.approx(0.2)
    assert f.rejected[RejectReason.MALFORMED] == 3
    assert f.counters()["rejected_non_finite"] == 1
    assert f.counters()["accepted"] == 1


def test_ingest_stop_then_release_in_one_batch() -> None:
    f = CommandFilter(FAST)
    f.offer_twist(twist(0.3), 0.0)
    batch = InputBatch(estop=((EstopCommand(True), 0.01), (EstopCommand(False), 0.015)))
    out = f.step(0.02, DT, batch)
    # the stop dropped the held command; a release 5 ms after the stop is refused (stopping
    # wins within release_quiet_s), so the stop holds
    assert out.state is CommandState.ESTOP and not out.twist.any()
    assert f.latch.refused()[ReleaseRefusal.STOP_STILL_SENT] == 1


def test_reason_for_decoder_errors() -> None:
    assert reason_for(NonFiniteCommandError("x")) is RejectReason.NON_FINITE
    assert reason_for(MalformedCommandError("x")) is RejectReason.MALFORMED


def test_rejection_log_is_rate_limited(caplog: pytest.LogCaptureFixture) -> None:
    f = CommandFilter(FilterConfig(log_interval_s=1.0))
    with caplog.at_level(logging.WARNING, logger="ppf_driver.service.command_filter"):
        for i in range(100):
            f.offer_twist(twist(math.nan), 10.0 + i * 0.001)
        f.offer_twist(twist(math.nan), 11.5)
    lines = [r.getMessage() for r in caplog.records if "rejected" in r.getMessage()]
    assert len(lines) == 2
    assert "non_finite" in lines[0]
    assert "+99 more" in lines[1]
    assert f.rejected[RejectReason.NON_FINITE] == 101


def test_step_needs_a_positive_dt() -> None:
    with pytest.raises(ValueError, match="dt"):
        CommandFilter().step(0.0, 0.0)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"stale_timeout_s": 0.0},
        {"max_linear_speed": -1.0},
        {"linear_accel": math.nan},
        {"clamp_margin": -0.1},
        {"stale_timeout_s": True},
    ],
)
def test_config_validation_names_the_key(kwargs: dict) -> None:
    key = next(iter(kwargs))
    with pytest.raises(ConfigError, match=key):
        FilterConfig(**kwargs)


def test_config_from_mapping() -> None:
    assert FilterConfig.from_mapping({"stale_timeout_s": 1.0}).stale_timeout_s == 1.0
    with pytest.raises(ConfigError, match="stale_timout"):
        FilterConfig.from_mapping({"stale_timout": 1.0})


_component = st.floats(allow_nan=True, allow_infinity=True, width=64) | st.floats(-3.0, 3.0)


@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow], max_examples=60)
@given(
    st.lists(
        st.tuples(
            st.sampled_from(["twist", "stop", "release", "step"]),
            _component,
            _component,
            _component,
        ),
        max_size=60,
    )
)
def test_output_always_finite_within_limits_and_ramped(events: list) -> None:
    cfg = FilterConfig()
    f = CommandFilter(cfg)
    t = 0.0
    prev = np.zeros(3)
    for kind, a, b, c in events:
        t += 0.01
        if kind == "twist":
            f.offer_twist(twist(a, b, c), t)
        elif kind == "stop":
            f.offer_estop(EstopCommand(True), t)
        elif kind == "release":
            f.offer_estop(EstopCommand(False), t)
        out = f.step(t, DT)
        assert np.all(np.isfinite(out.twist))
        assert math.hypot(out.twist[0], out.twist[1]) <= cfg.max_linear_speed + 1e-9
        assert abs(out.twist[2]) <= cfg.max_angular_speed + 1e-9
        step = out.twist - prev
        lin_limit = max(cfg.linear_accel, cfg.estop_linear_decel) * DT
        assert math.hypot(step[0], step[1]) <= lin_limit + 1e-9
        if out.estop:
            assert out.state is CommandState.ESTOP and not out.requested.any()
        prev = out.twist


def test_release_needs_quiet_after_the_last_stop_message() -> None:
    """Stopping wins: a release within release_quiet_s of any stop message is refused."""
    f = CommandFilter(FAST, EstopSettings(release_quiet_s=0.5))
    for i in range(10):  # a stop sender at 5 Hz, and release spam in between
        f.offer_estop(EstopCommand(True, "pendant"), i * 0.2)
        f.offer_estop(EstopCommand(False, "pendant"), i * 0.2 + 0.1)
        assert f.step(i * 0.2 + 0.15, DT).estop
    refused = f.latch.refused()
    assert refused[ReleaseRefusal.STOP_STILL_SENT] == 10
    f.offer_estop(EstopCommand(False, "pendant"), 2.35)  # after the sender went quiet
    assert not f.step(2.36, DT).estop


def test_release_only_by_the_engager_or_a_release_station() -> None:
    f = CommandFilter(FAST, EstopSettings(release_stations=("supervisor",), release_quiet_s=0.1))
    f.offer_estop(EstopCommand(True, "pendant"), 0.0)
    f.offer_estop(EstopCommand(True, "dashboard"), 0.0)
    f.offer_estop(EstopCommand(False, "intruder"), 1.0)
    assert f.estop and f.latch.refused()[ReleaseRefusal.NOT_ENGAGER] == 1
    f.offer_estop(EstopCommand(False, "pendant"), 1.1)
    assert f.estop  # the dashboard still holds it
    f.offer_estop(EstopCommand(False, "supervisor"), 1.2)
    assert not f.estop and f.gated  # released; the re-arm gate is closed


def test_deadman_station_silence_engages() -> None:
    station = DeadmanStation("pendant", 0.3)
    f = CommandFilter(FAST, EstopSettings(deadman=(station,), release_quiet_s=0.1))
    f.step(0.0, DT)  # watched from the first cycle
    for t in (0.1, 0.2, 0.3, 0.4):
        f.offer_estop(EstopCommand(False, "pendant"), t)
        assert not f.step(t, DT).estop
    assert not f.step(0.7, DT).estop
    assert f.step(0.71, DT).estop  # 0.31 s of silence
    assert f.latch.summary()["holders"][0]["source"] == "pendant"
    f.offer_estop(EstopCommand(False, "pendant"), 1.0)  # back: its release is its own
    assert not f.step(1.0, DT).estop


def test_reset_disarms_until_a_zero_or_silence_per_source() -> None:
    f = CommandFilter(FAST)
    for i in range(10):
        f.offer_twist(twist(0.3, source="teleop"), i * DT)
    f.disarm(0.2, "fault reset")
    assert not f.step(0.2, DT).twist.any()  # the held command is gone
    assert f.offer_twist(twist(0.3, source="teleop"), 0.21) is RejectReason.NOT_REARMED
    # another sender that starts after the reset moves only after its own zero, or silence
    assert f.offer_twist(twist(0.2, source="nav"), 0.22) is RejectReason.NOT_REARMED
    assert f.offer_twist(twist(0.2, source="nav"), 0.8) is None  # stale since 0.22 + 0.5
    for t in (0.4, 0.6):  # teleop streams on: never stale, never re-armed
        assert f.offer_twist(twist(0.3, source="teleop"), t) is RejectReason.NOT_REARMED
    assert f.is_armed("nav") and not f.is_armed("teleop")
    assert f.offer_twist(twist(0.3, source="teleop"), 0.81) is RejectReason.NOT_REARMED
    assert f.offer_twist(twist(0.0, source="teleop"), 0.83) is None  # its zero re-arms it
    assert f.offer_twist(twist(0.3, source="teleop"), 0.85) is None


def test_a_zero_replaced_within_one_cycle_still_rearms() -> None:
    """The edge keeps the newest zero aside: zero then cruise in one cycle re-arms and moves."""
    f = CommandFilter(FAST)
    f.disarm(1.0, "fault reset")
    batch = InputBatch(twist=(twist(0.2), 1.02), zero=(twist(0.0), 1.01))
    assert f.step(1.03, DT, batch).twist[0] == pytest.approx(0.2)
    f.disarm(2.0, "fault reset")
    assert not f.step(2.03, DT, InputBatch(twist=(twist(0.2), 2.02))).twist.any()
