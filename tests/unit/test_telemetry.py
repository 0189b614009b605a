"""Telemetry shaping: odometry integration and the ppf/odom, ppf/state messages."""

from __future__ import annotations

import json
import math
from enum import Enum
from types import SimpleNamespace

import numpy as np
import pytest

from ppf_driver.service.codecs import encode_json
from ppf_driver.service.command_filter import CommandFilter, FilterConfig
from ppf_driver.service.telemetry import (
    OdometryIntegrator,
    Pose2D,
    odom_message,
    pose_from_twist,
    state_message,
)


def test_straight_line_in_the_heading_direction() -> None:
    pose = pose_from_twist(Pose2D(1.0, 2.0, math.pi / 2), [0.5, 0.0, 0.0], 2.0)
    assert (pose.x, pose.y, pose.yaw) == pytest.approx((1.0, 3.0, math.pi / 2))
    pose = pose_from_twist(Pose2D(0.0, 0.0, 0.0), [0.0, 0.5, 0.0], 2.0)  # sideways: left
    assert (pose.x, pose.y) == pytest.approx((0.0, 1.0))


def test_full_circle_returns_home_for_any_step_count() -> None:
    # vx = 1 m/s, wz = 1 rad/s: a circle of radius 1 m about (0, 1); exact arcs, no drift
    for steps in (4, 7, 500):
        odo = OdometryIntegrator()
        for _ in range(steps):
            odo.step([1.0, 0.0, 1.0], 2 * math.pi / steps)
        assert (odo.pose.x, odo.pose.y) == pytest.approx((0.0, 0.0), abs=1e-9)
        assert odo.distance == pytest.approx(2 * math.pi)
    half = pose_from_twist(Pose2D(), [1.0, 0.0, 1.0], math.pi)
    assert (half.x, half.y, abs(half.yaw)) == pytest.approx((0.0, 2.0, math.pi))


def test_matches_fine_euler_with_a_sideways_component() -> None:
    twist = np.array([0.3, -0.2, 0.7])
    exact = pose_from_twist(Pose2D(0.1, 0.2, 0.3), twist, 1.0)
    x, y, yaw = 0.1, 0.2, 0.3
    n = 100_000
    h = 1.0 / n
    for _ in range(n):
        c, s = math.cos(yaw), math.sin(yaw)
        x += (c * twist[0] - s * twist[1]) * h
        y += (s * twist[0] + c * twist[1]) * h
        yaw += twist[2] * h
    assert (exact.x, exact.y, exact.yaw) == pytest.approx((x, y, yaw), abs=1e-5)


def test_small_rotation_series_is_continuous() -> None:
    a = pose_from_twist(Pose2D(), [1.0, 0.5, 1e-7], 1.0)
    b = pose_from_twist(Pose2D(), [1.0, 0.5, 2e-6], 1.0)
    assert (a.x, a.y) == pytest.approx((b.x, b.y), abs=1e-5)


def test_yaw_wraps() -> None:
    pose = pose_from_twist(Pose2D(0, 0, 3.0), [0, 0, 1.0], 1.0)
    assert -math.pi < pose.yaw <= math.pi
    assert pose.yaw == pytest.approx(4.0 - 2 * math.pi)


def test_bad_input_raises() -> None:
    with pytest.raises(ValueError, match="dt"):
        pose_from_twist(Pose2D(), [0, 0, 0], -1.0)
    with pytest.raises(ValueError, match="finite"):
        pose_from_twist(Pose2D(), [math.nan, 0, 0], 0.1)
    with pytest.raises(ValueError, match="shape"):
        pose_from_twist(Pose2D(), [0, 0], 0.1)


def test_odom_message_fields() -> None:
    msg = odom_message(1.5, Pose2D(1.0, 2.0, 0.5), np.array([0.1, 0.2, 0.3]))
    assert msg == {"t": 1.5, "x": 1.0, "y": 2.0, "yaw": 0.5, "vx": 0.1, "vy": 0.2, "wz": 0.3}
    assert all(type(v) is float for v in msg.values())


class _Drive(Enum):
    OPERATION_ENABLED = 1
    FAULT = 2


def _cycle(m: int = 4, n: int = 5) -> SimpleNamespace:
    return SimpleNamespace(
        target_icm=np.array([0.5, 0.1, 0.2]),
        icm=np.array([0.4, 0.1, 0.15]),
        icm_rate=np.array([0.1, 0.0, 0.01]),
        twist=np.array([0.3, 0.03, 0.1]),
        predicted=np.arange(2 * n, dtype=float).reshape(n, 2),
        steer_target=np.linspace(0, 1, m),
        steer_rate_demand=np.ones(m),
        steer_rate_cmd=np.ones(m) * 0.5,
        rolling_cmd=np.ones(m) * 2.0,
        drive_rate_cmd=np.ones(m) * 3.0,
        desaturation=0.8,
    )


def test_state_message_sections_and_json() -> None:
    f = CommandFilter(FilterConfig())
    command = f.step(1.0, 0.02)  # no command yet: age inf
    msg = state_message(
        t=2.0,
        cycle=_cycle(),
        command=command,
        steer_meas=np.zeros(4),
        drive_rate_meas=np.ones(4),
        measured_twist=np.array([0.29, 0.03, 0.1]),
        drive_states=[_Drive.OPERATION_ENABLED] * 3 + [_Drive.FAULT],
        drive_faults=[None, None, None, "peak current"],
        singular_points=np.zeros((8, 2)),
        zone_axes=np.array([0.3, 0.2]),
        timing={"period": 0.02, "overruns": 0},
        counters=f.counters(),
    )
    assert msg["icm"]["target"] == [0.5, 0.1, 0.2]
    assert len(msg["icm"]["predicted"]) == 5
    assert msg["wheels"]["desaturation"] == 0.8
    assert msg["wheels"]["drive_rate_meas"] == [1.0] * 4
    assert msg["drives"][3] == {"state": "FAULT", "fault": "peak current"}
    assert msg["zones"]["axes"] == [0.3, 0.2]
    assert len(msg["zones"]["singular_points"]) == 8
    assert msg["command"]["state"] == "no_command"
    assert msg["command"]["counters"]["accepted"] == 0
    assert msg["loop"] == {"period": 0.02, "overruns": 0}
    decoded = json.loads(encode_json(msg))
    assert decoded["command"]["age"] is None  # inf is not JSON: null
    assert decoded["twist"]["measured"] == [0.29, 0.03, 0.1]


def test_typed_state_message_carries_r0_and_the_service_section() -> None:
    from ppf_driver.service.telemetry import StateMessage

    command = CommandFilter(FilterConfig()).step(1.0, 0.02)
    base = {
        "t": 2.0,
        "cycle": _cycle(),
        "command": command,
        "steer_meas": np.zeros(4),
        "drive_rate_meas": np.ones(4),
        "singular_points": np.zeros((8, 2)),
        "zone_axes": np.array([0.3, 0.2]),
    }
    plain = StateMessage(**base).to_dict()  # type: ignore[arg-type]
    assert "r_0" not in plain["zones"] and "drive_chain" not in plain
    assert plain == state_message(**base)  # type: ignore[arg-type]
    full = StateMessage(
        **base,  # type: ignore[arg-type]
        zone_r0=0.7,
        drive_chain="operational",
        bus="active",
        arbitration={"input": "json", "source": "pytest"},
        agreement={"slip_residual": 0.001},
    ).to_dict()
    assert full["zones"]["r_0"] == 0.7
    assert full["drive_chain"] == "operational" and full["bus"] == "active"
    assert full["arbitration"] == {"input": "json", "source": "pytest"}
    assert full["agreement"] == {"slip_residual": 0.001}
    assert {
        k: v for k, v in full.items() if k not in ("drive_chain", "bus", "arbitration", "agreement")
    } | {"zones": plain["zones"]} == plain
    json.loads(encode_json(full))


def test_state_message_checks_wheel_shapes() -> None:
    cycle = _cycle()
    cycle.rolling_cmd = np.ones(3)
    command = CommandFilter().step(1.0, 0.02)
    with pytest.raises(ValueError, match="rolling_cmd"):
        state_message(
            t=0.0, cycle=cycle, command=command, steer_meas=np.zeros(4), drive_rate_meas=np.zeros(4)
        )
    with pytest.raises(ValueError, match="predicted"):
        bad = _cycle()
        bad.predicted = np.zeros((5, 3))
        state_message(
            t=0.0, cycle=bad, command=command, steer_meas=np.zeros(4), drive_rate_meas=np.zeros(4)
        )


def test_loop_quantiles_match_numpy_percentile() -> None:
    """timing.quantiles (one partition) gives np.percentile's linear-method values."""
    import numpy as np

    from ppf_driver.service.timing import quantiles

    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 10, 101, 4096):
        for values in (rng.random(n), rng.exponential(1e-3, n), np.round(rng.random(n), 2)):
            want = np.percentile(values, (50, 99))
            got = quantiles(values.copy(), (0.50, 0.99))
            assert np.allclose(got, want, rtol=1e-15, atol=0.0), (n, got, want)
    with pytest.raises(ValueError, match="no values"):
        quantiles(np.zeros(0), (0.5,))


def test_agreement_monitor_reports_slip_and_disagreement() -> None:
    import numpy as np

    from ppf_driver.core import Undercarriage
    from ppf_driver.core.base_controller import BaseController
    from ppf_driver.core.controllers import ControllerParams
    from ppf_driver.core.kinematics import wheel_states_from_twist
    from ppf_driver.service.telemetry import AgreementMonitor

    uc = Undercarriage.care_o_bot_3()
    monitor = AgreementMonitor(uc, window=3)
    assert monitor.summary() == {"cycles": 0} and monitor.section() == {}
    ctl = BaseController(uc, ControllerParams())
    ctl.reset(np.zeros(4))
    cycle = ctl.step((0.3, 0.0, 0.0), np.zeros(4), 0.02)
    steer, rolling = wheel_states_from_twist(uc, (0.3, 0.0, 0.0), np.zeros(4))
    monitor.update(cycle, steer, np.zeros(4), rolling)  # a rigid motion: no slip
    assert monitor.section()["slip_residual"] < 1e-9
    bad = steer + np.array([0.3, 0.0, 0.0, 0.0])  # one wheel 0.3 rad off: it slides
    for _ in range(4):
        monitor.update(cycle, bad, np.zeros(4), rolling)
    summary = monitor.summary()
    assert summary["cycles"] == 3  # the window
    assert summary["slip_residual_max"] > 0.02
    assert np.all(monitor.window[:, 0] > 0.02)  # the rigid cycle's row is the one replaced
    assert summary["slip_residual_p99"] <= summary["slip_residual_max"]
    with pytest.raises(ValueError, match="window"):
        AgreementMonitor(uc, window=0)
