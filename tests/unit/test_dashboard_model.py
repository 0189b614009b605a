"""DashboardModel (histories, frames), the [dashboard] config table and the panel texts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dashboard.config import DashboardConfig
from dashboard.model import DashboardModel, trail_points
from dashboard.panels import (
    BUS_WORDS,
    ICM_PANEL_TITLE,
    bus_words,
    drives_markdown,
    emcy_markdown,
    icm_markdown,
    status_markdown,
)
from dashboard.shaping import BaseGeometry, RingBuffer
from ppf_driver.core import singular_points
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.errors import ConfigError

UC = Undercarriage.care_o_bot_3()


def _state(t: float, phi: float, theta: float = 0.3) -> dict[str, object]:
    return {
        "t": t,
        "icm": {"target": [0.3, phi, theta], "state": [0.3, phi, theta], "predicted": []},
        "twist": {"commanded": [0.1, 0.0, 0.2], "measured": [0.1, 0.0, 0.2]},
        "zones": {"singular_points": singular_points(UC).tolist(), "axes": [0.75, 0.45]},
        "wheels": {
            "steer_target": [0.0] * 4,
            "steer_meas": [0.0] * 4,
            "drive_rate_cmd": [1.0] * 4,
            "drive_rate_meas": [1.0] * 4,
            "steer_rate_cmd": [0.5] * 4,
        },
        "drives": [{"state": "OPERATION_ENABLED", "fault": None}] * 4,
        "command": {"state": "active", "age": 0.0, "source": "x", "estop": False},
        "loop": {"jitter_p99": 0.001},
    }


def test_model_samples_only_new_states() -> None:
    model = DashboardModel(BaseGeometry.from_undercarriage(UC), trail_length=10, plot_window=50)
    model.update(_state(1.0, 0.1))
    model.update(_state(1.0, 0.1))  # no new telemetry since the last tick
    model.update(_state(1.1, 0.2))
    assert model.samples == 2
    x, *_ = model.twist_plot.data()
    assert x.tolist() == [1.0, 1.1]
    _, _, _, _, _, limit, neg = model.steer_plot.data()
    assert limit.tolist() == [UC.max_steer_rate] * 2 and neg.tolist() == [-UC.max_steer_rate] * 2
    assert model.jitter_plot.data()[3].tolist() == [1.0, 1.0]  # jitter_p99 in ms


def test_frame_trail_keeps_its_shape_and_crosses_the_seam() -> None:
    model = DashboardModel(BaseGeometry.from_undercarriage(UC), trail_length=6, plot_window=10)
    frame = model.update(_state(0.0, 3.0))
    assert frame.sphere_trail.shape == (5, 2, 3) and frame.plane_trail.shape == (10, 2, 2)
    for i, phi in enumerate([3.1, -3.1, -3.0]):
        frame = model.update(_state(1.0 + i, phi))
    assert frame.sphere_trail.shape == (5, 2, 3) and frame.plane_trail.shape == (10, 2, 2)
    assert np.all(np.abs(frame.plane_trail[:, 1, 0] - frame.plane_trail[:, 0, 0]) < 0.5)
    # The newest sphere segment ends at the newest ICM.
    end = frame.sphere_trail[-1, 1]
    np.testing.assert_allclose(
        end, [math.cos(0.3) * math.cos(-3.0), math.cos(0.3) * math.sin(-3.0), math.sin(0.3)]
    )
    assert frame.top.icm_floor is not None


def test_trail_points_pad_with_the_oldest() -> None:
    rb = RingBuffer(4, 2)
    assert np.isnan(trail_points(rb)).all()
    rb.push([1.0, 2.0])
    rb.push([3.0, 4.0])
    assert trail_points(rb).tolist() == [[1, 2], [1, 2], [1, 2], [3, 4]]


def test_model_rejects_bad_shapes() -> None:
    model = DashboardModel(BaseGeometry.from_undercarriage(UC))
    bad = _state(1.0, 0.0)
    bad["wheels"] = {"steer_target": [0.0, 0.0]}
    with pytest.raises(ValueError, match="steer_target"):
        model.update(bad)


def test_dashboard_config_defaults_and_errors() -> None:
    c = DashboardConfig.from_toml_table(None)
    assert (c.host, c.port, c.teleop_enabled, c.prefix) == ("127.0.0.1", 8080, False, "ppf")
    c2 = DashboardConfig.from_toml_table({"port": 9000, "teleop_enabled": True, "update_hz": 10})
    assert c2.port == 9000 and c2.teleop_enabled and c2.update_hz == 10.0
    assert c2.keys.estop == "ppf/estop"
    cases = {
        "port": (70000, "dashboard.port"),
        "host": ("example.org", "dashboard.host"),
        "teleop_enabled": ("yes", "dashboard.teleop_enabled"),
        "update_hz": (1000.0, "dashboard.update_hz"),
        "prefix": ("a/*", "dashboard.prefix"),
        "trail_length": (1, "dashboard.trail_length"),
    }
    for key, (value, where) in cases.items():
        with pytest.raises(ConfigError, match=where) as info:
            DashboardConfig.from_toml_table({key: value})
        assert repr(value) in str(info.value) or str(value) in str(info.value)
    with pytest.raises(ConfigError, match="unknown key"):
        DashboardConfig.from_toml_table({"prot": 1})


def test_panel_texts() -> None:
    model = DashboardModel(BaseGeometry.from_undercarriage(UC))
    frame = model.update(_state(1.0, 0.1))
    text = icm_markdown(frame.icm)
    assert ICM_PANEL_TITLE in text and "phi +0.100 rad" in text and "nearest zone" in text
    status = status_markdown(frame.status, 0.1, True)
    assert "alive" in status and "e-stop: released" in status and "OPERATION_ENABLED" in status
    stopped = _state(2.0, 0.1)
    stopped["command"] = {"state": "estop", "estop": True, "age": None, "source": None}
    assert "ENGAGED" in status_markdown(model.update(stopped).status, 0.1, False)
    assert "NO TELEMETRY" in status_markdown(frame.status, math.inf, None)
    assert emcy_markdown([]) == "EMCY log: no faults"
    assert "`b`" in emcy_markdown(["a", "b"])
    assert "| 1 | OPERATION_ENABLED | - |" in drives_markdown(frame.status)


def test_can_states_in_plain_words() -> None:
    """The healthy state does not read as an alarm; every BusHealth value has words."""
    from hw.types import BusHealth

    assert bus_words("error active").startswith("OK")
    assert bus_words("bus off").startswith("OFF")
    assert {b.value for b in BusHealth} <= set(BUS_WORDS)
    assert bus_words("something new") == "something new"
