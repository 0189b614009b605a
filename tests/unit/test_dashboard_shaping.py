"""Dashboard data shaping: state JSON -> scene and plot data (pure, no viser, no Zenoh)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dashboard.shaping import (
    BaseGeometry,
    EmcyLog,
    PlotSeries,
    RingBuffer,
    body_from_odom,
    elliptic_distances,
    fade_colors,
    icm_floor_point,
    icm_view,
    jitter_ms,
    seam_segments,
    sphere_from_phi_theta,
    split_at_seam,
    status_view,
    steer_rate_row,
    top_view,
    twist_row,
    wrap,
    zone_outlines,
)
from ppf_driver.core import icm_from_twist, singular_points
from ppf_driver.core.undercarriage import Undercarriage

UC = Undercarriage.care_o_bot_3()
GEOM = BaseGeometry.from_undercarriage(UC)


def test_sphere_point_is_the_twist_direction() -> None:
    twist = np.array([0.3, -0.2, 0.5])
    _rho, phi, theta = icm_from_twist(twist, UC.d_max)
    p = sphere_from_phi_theta([phi, theta])
    scaled = np.array([twist[0], twist[1], twist[2] * UC.d_max])
    np.testing.assert_allclose(p, scaled / np.linalg.norm(scaled), atol=1e-12)
    assert np.isclose(np.linalg.norm(p), 1.0)


def test_split_at_seam_ends_pieces_on_the_seam() -> None:
    # From phi = 3.0 to phi = -3.0 the short way crosses +pi.
    pieces = split_at_seam([[3.0, 0.0], [-3.0, 0.2]])
    assert len(pieces) == 2
    a, b = pieces
    assert a[-1, 0] == pytest.approx(math.pi)
    assert b[0, 0] == pytest.approx(-math.pi)
    # theta interpolated at the crossing, the same on both sides: halfway (0.2832 of 0.5664 rad)
    assert a[-1, 1] == pytest.approx(0.1) and b[0, 1] == pytest.approx(0.1)
    assert a[0].tolist() == [3.0, 0.0] and b[-1].tolist() == [-3.0, 0.2]


def test_split_at_seam_keeps_a_line_that_does_not_cross() -> None:
    pieces = split_at_seam([[-1.0, 0.0], [0.0, 0.1], [1.0, 0.2]])
    assert len(pieces) == 1 and pieces[0].shape == (3, 2)


def test_seam_segments_fixed_count_and_no_segment_spans_the_plane() -> None:
    pts = np.array([[2.8, 0.0], [3.1, 0.1], [-3.0, 0.2], [-2.5, 0.3]])
    segs = seam_segments(pts)
    assert segs.shape == (6, 2, 2)
    # No drawn segment is longer than the real step (a seam bug draws one across the plane).
    assert np.max(np.abs(segs[:, 1, 0] - segs[:, 0, 0])) < 0.6
    crossing = segs[2:4]
    assert crossing[0, 1, 0] == pytest.approx(math.pi)
    assert crossing[1, 0, 0] == pytest.approx(-math.pi)


@given(st.lists(st.tuples(st.floats(-10, 10), st.floats(-1.5, 1.5)), min_size=2, max_size=30))
def test_seam_segments_never_longer_than_pi_in_phi(points: list[tuple[float, float]]) -> None:
    segs = seam_segments(np.array(points))
    assert segs.shape == (2 * (len(points) - 1), 2, 2)
    assert np.all(np.abs(segs[..., 0]) <= math.pi + 1e-9)
    assert np.all(np.abs(segs[:, 1, 0] - segs[:, 0, 0]) <= math.pi + 1e-9)


def test_zone_outline_is_the_r0_ellipse() -> None:
    pts = singular_points(UC)
    outlines = zone_outlines(pts, [0.75, 0.45], r_0=1.0, n=32)
    assert outlines.shape == (8, 33, 2)
    for j in range(8):
        r = [elliptic_distances(p, pts[j : j + 1], [0.75, 0.45])[0] for p in outlines[j]]
        np.testing.assert_allclose(r, 1.0, atol=1e-9)
    half = zone_outlines(pts, [0.75, 0.45], r_0=0.5, n=32)
    np.testing.assert_allclose(
        half - pts[:, None, :], 0.5 * (outlines - pts[:, None, :]), atol=1e-12
    )


def test_zone_near_the_seam_is_drawn_on_both_sides() -> None:
    outline = zone_outlines([[math.pi - 0.1, 0.0]], [0.75, 0.45], r_0=1.0, n=64)[0]
    pieces = split_at_seam(outline)
    sides = {np.sign(np.mean(piece[:, 0])) for piece in pieces}
    assert sides == {1.0, -1.0}
    for piece in pieces:
        assert np.all(np.abs(piece[:, 0]) <= math.pi + 1e-12)


def test_elliptic_distance_wraps_phi() -> None:
    d = elliptic_distances([math.pi - 0.05, 0.0], [[-math.pi + 0.05, 0.0]], [1.0, 1.0])
    assert d[0] == pytest.approx(0.1)


def test_icm_floor_point_is_where_the_velocity_vanishes() -> None:
    twist = np.array([0.2, 0.1, 0.5])
    _rho, phi, theta = icm_from_twist(twist, UC.d_max)
    p = icm_floor_point(phi, theta, UC.d_max, view_radius=5.0)
    assert p is not None
    # Velocity of the floor point p in the robot frame: v + w x p = 0.
    v = twist[:2] + twist[2] * np.array([-p[1], p[0]])
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    # The antipodal representation gives the same point.
    q = icm_floor_point(float(wrap(phi + math.pi)), -theta, UC.d_max, view_radius=5.0)
    np.testing.assert_allclose(q, p, atol=1e-12)


def test_icm_floor_point_none_for_translation_and_out_of_view() -> None:
    assert icm_floor_point(0.3, 0.0, 0.3, 5.0) is None
    assert icm_floor_point(0.3, 0.01, 0.3, 5.0) is None  # 30 m away
    assert icm_floor_point(0.3, 1.0, 0.3, 5.0) is not None


def test_top_view_arrows() -> None:
    wheels = {
        "steer_target": [0.0, math.pi / 2, 0.0, 0.0],
        "steer_meas": [0.1, math.pi / 2, 0.0, 0.0],
        "drive_rate_cmd": [2.0, -2.0, 0.0, 1.0],
        "drive_rate_meas": [2.0, -2.0, 0.0, None],
    }
    tv = top_view(GEOM, wheels, None, heading_length=0.2, arrow_scale=1.0)
    assert tv.heading_cmd.shape == (4, 2, 2)
    np.testing.assert_allclose(tv.heading_cmd[:, 0], GEOM.steer_axes)
    np.testing.assert_allclose(tv.heading_cmd[0, 1] - tv.heading_cmd[0, 0], [0.2, 0.0], atol=1e-12)
    np.testing.assert_allclose(tv.heading_cmd[1, 1] - tv.heading_cmd[1, 0], [0.0, 0.2], atol=1e-12)
    # Drive arrow 2: negative rate points backwards along the heading (-y), r*2 long.
    d = tv.drive_cmd[1, 1] - tv.drive_cmd[1, 0]
    np.testing.assert_allclose(d, [0.0, -2.0 * GEOM.wheel_radius], atol=1e-12)
    # Wheel centres: offset to the right of the measured heading.
    right = np.array([np.sin(0.1), -np.cos(0.1)])
    np.testing.assert_allclose(tv.wheels[0], GEOM.steer_axes[0] + GEOM.wheel_offset * right)
    assert np.isnan(tv.drive_meas[3, 1]).all()  # a null measurement stays nan (not drawn as 0)
    assert tv.icm_floor is None


def test_top_view_rejects_wrong_wheel_count() -> None:
    with pytest.raises(ValueError, match="steer_target"):
        top_view(GEOM, {"steer_target": [0.0, 0.0]}, None)


def test_body_from_odom() -> None:
    pts = body_from_odom([[1.0, 1.0], [0.0, 0.0]], 1.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(pts, [[1.0, 0.0], [0.0, 1.0]], atol=1e-12)


def test_ring_buffer_order_and_capacity() -> None:
    rb = RingBuffer(3, 1)
    assert rb.rows().shape == (0, 1) and rb.last() is None
    for v in range(5):
        rb.push([v])
    assert rb.rows()[:, 0].tolist() == [2.0, 3.0, 4.0]
    assert len(rb) == 3 and rb.last()[0] == 4.0  # type: ignore[index]
    with pytest.raises(ValueError, match="expected 1 values"):
        rb.push([1.0, 2.0])


def test_plot_series_for_uplot() -> None:
    ps = PlotSeries.make(["a", "b"], 4)
    for t in range(6):
        ps.push(float(t), [t * 1.0, None])
    x, a, b = ps.data()
    assert x.tolist() == [2.0, 3.0, 4.0, 5.0] and a.tolist() == x.tolist()
    assert np.isnan(b).all()
    ps.push(0.5, [1.0, 1.0])  # the service restarted: its clock went back
    assert ps.data()[0].tolist() == [0.5]
    with pytest.raises(ValueError, match="expected 2 values"):
        ps.push(1.0, [1.0])


def test_fade_colors() -> None:
    c = fade_colors(5, (0.0, 0.0, 1.0), (1.0, 1.0, 1.0))
    assert c.shape == (4, 2, 3)
    np.testing.assert_allclose(c[0, 0], [1.0, 1.0, 1.0])  # oldest: background
    np.testing.assert_allclose(c[-1, 1], [0.0, 0.0, 1.0])  # newest: full colour
    assert np.all(np.diff(c[:, 0, 0]) < 0)


def _state(**over: object) -> dict[str, object]:
    base: dict[str, object] = {
        "t": 12.5,
        "icm": {
            "target": [0.3, 0.2, 0.1],
            "state": [0.25, 0.15, 0.05],
            "rate": [0, 0, 0],
            "predicted": [[0.15, 0.05], [0.17, 0.06]],
        },
        "twist": {"commanded": [0.2, 0.1, 0.3], "measured": [0.19, None, 0.29]},
        "zones": {
            "singular_points": singular_points(UC).tolist(),
            "axes": [0.75, 0.45],
            "r_0": 1.0,
        },
        "wheels": {"steer_rate_cmd": [1.0, -2.0, 3.0, -4.0], "desaturation": 1.0},
        "drives": [{"state": "OPERATION_ENABLED", "fault": None}] * 3
        + [{"state": "FAULT", "fault": "overcurrent"}],
        "command": {"state": "active", "age": 0.05, "source": "teleop", "estop": True},
        "loop": {"jitter_p50": 1e-4, "jitter_p99": 2e-3, "cycles": 10, "period": 0.02},
        "bus": "active",
    }
    base.update(over)
    return base


def test_icm_view_nearest_zone() -> None:
    view = icm_view(_state())
    assert view.zone_outlines.shape[0] == 8
    assert view.predicted.shape == (2, 2)
    z = view.nearest_zone
    assert z is not None
    r = elliptic_distances([0.15, 0.05], singular_points(UC), [0.75, 0.45])
    assert z.index == int(np.argmin(r)) and z.distance == pytest.approx(r.min())
    assert z.inside == bool(r.min() < 1.0)
    # r_0 from the message wins over the caller's (ppf/status) one.
    assert icm_view(_state(zones={**_state()["zones"], "r_0": 10.0}), r_0=0.01).nearest_zone.inside  # type: ignore[dict-item,union-attr]


def test_icm_view_zone_size_from_the_message_else_the_callers_else_none() -> None:
    zones = {k: v for k, v in _state()["zones"].items() if k != "r_0"}  # type: ignore[attr-defined]
    older = _state(zones=zones)  # a service before ppf/state zones.r_0
    unknown = icm_view(older)
    assert unknown.zone_outlines.shape[0] == 0  # no size made up
    assert unknown.nearest_zone is not None and not unknown.nearest_zone.inside
    small, large = icm_view(older, r_0=0.5), icm_view(older, r_0=2.0)
    assert small.zone_outlines.shape[0] == 8
    np.testing.assert_allclose(
        large.zone_outlines - large.zones_centres[:, None, :],
        4.0 * (small.zone_outlines - small.zones_centres[:, None, :]),
        atol=1e-12,
    )


def test_icm_view_tolerates_missing_parts() -> None:
    view = icm_view({"t": 1.0})
    assert np.isnan(view.state).all() and view.nearest_zone is None
    assert view.zone_outlines.shape[0] == 0


def test_status_view_and_rows() -> None:
    st_ = status_view(_state())
    assert st_.estop and st_.command_source == "teleop" and st_.bus == "active"
    assert st_.drives[3].fault == "overcurrent" and st_.drives[0].fault is None
    row = twist_row(_state())
    assert row[:2] == [0.2, 0.19] and math.isnan(row[3])
    assert steer_rate_row(_state(), 4, 24.4) == [1.0, -2.0, 3.0, -4.0, 24.4, -24.4]
    assert jitter_ms(_state()["loop"]) == {"jitter_p50": 0.1, "jitter_p99": 2.0}  # type: ignore[arg-type]


def test_emcy_log_records_fault_transitions_once() -> None:
    log = EmcyLog(capacity=3)
    s = _state()
    assert len(log.update(status_view(s), s)) == 1
    assert log.update(status_view(s), s) == []  # the same fault again: no new line
    cleared = _state(drives=[{"state": "OPERATION_ENABLED", "fault": None}] * 4)
    assert "cleared" in log.update(status_view(cleared), cleared)[0]
    with_emcy = _state(emcy=[{"drive": 2, "code": 0x2310, "text": "overcurrent", "t": 3.0}])
    new = log.update(status_view(with_emcy), with_emcy)
    assert any("0x2310" in line for line in new)
    assert log.add_status_lines(["node 3 0x8130"]) == ["EMCY node 3 0x8130"]
    assert log.add_status_lines(["node 3 0x8130"]) == []
    assert len(log.lines) == 3


def test_geometry_from_table_names_the_bad_key() -> None:
    table = UC.to_toml_table()
    assert BaseGeometry.from_table(table) == GEOM
    table["wheel_radius"] = -1.0
    with pytest.raises(ValueError, match="wheel_radius"):
        BaseGeometry.from_table(table)
