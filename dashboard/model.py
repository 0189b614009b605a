"""The dashboard's history (trails, plot series, EMCY log) and one drawable frame. Pure.

`DashboardModel.update(state, odom)` is called by the app's update thread at the dashboard
rate (not the telemetry rate) with the newest ``ppf/state`` and ``ppf/odom`` dicts; it pushes
one sample into every history and returns a `Frame`: everything the scene and the panels draw,
as numpy arrays and small dataclasses. Times come from the messages (s); no clock here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from dashboard.shaping import (
    BaseGeometry,
    EmcyLog,
    FloatArray,
    IcmView,
    PlotSeries,
    RingBuffer,
    StatusView,
    TopView,
    body_from_odom,
    fade_colors,
    icm_view,
    jitter_ms,
    seam_segments,
    sphere_from_phi_theta,
    status_view,
    steer_rate_row,
    top_view,
    twist_row,
)

TWIST_LABELS = ("vx cmd", "vx meas", "vy cmd", "vy meas", "wz cmd", "wz meas")
JITTER_KEYS = ("jitter", "jitter_p50", "jitter_p99", "jitter_max")

ICM_RGB = (0.1, 0.35, 0.9)
ODOM_RGB = (0.2, 0.6, 0.2)
BACKGROUND_RGB = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class Frame:
    """One drawable frame (see DashboardModel.update)."""

    t: float
    icm: IcmView
    status: StatusView
    top: TopView
    sphere_trail: FloatArray  # (L - 1, 2, 3) segments on the unit sphere
    plane_trail: FloatArray  # (2(L - 1), 2, 2) seam-split segments in the plane
    trail_colors: FloatArray  # (L - 1, 2, 3) 0..1, oldest faded
    odom_trail: FloatArray  # (L - 1, 2, 2) robot-frame segments (m)
    odom_colors: FloatArray  # (L - 1, 2, 3)
    odom: Mapping[str, Any] | None
    emcy_new: tuple[str, ...]


def trail_points(buffer: RingBuffer) -> FloatArray:
    """The buffer's rows padded at the old end with its oldest row to full capacity (so that
    the drawn arrays keep one shape); (capacity, width), nan if empty."""
    rows = buffer.rows()
    cap = buffer.capacity
    if rows.shape[0] == 0:
        return np.full((cap, buffer.width), np.nan)
    if rows.shape[0] < cap:
        pad = np.repeat(rows[:1], cap - rows.shape[0], axis=0)
        rows = np.concatenate([pad, rows])
    return rows


class DashboardModel:
    """Histories of the dashboard; one `update` per dashboard tick."""

    def __init__(self, geometry: BaseGeometry, trail_length: int = 150, plot_window: int = 300):
        self.geometry = geometry
        self.trail_length = trail_length
        self._icm_trail = RingBuffer(trail_length, 2)
        self._odom_trail = RingBuffer(trail_length, 2)
        m = geometry.num_wheels
        self.twist_plot = PlotSeries.make(TWIST_LABELS, plot_window)
        self.steer_plot = PlotSeries.make(
            [*(f"wheel {i + 1}" for i in range(m)), "+limit", "-limit"], plot_window
        )
        self.jitter_plot = PlotSeries.make([f"{k} (ms)" for k in JITTER_KEYS], plot_window)
        self.emcy = EmcyLog()
        # r_0 of the zones for a ppf/state without zones.r_0 (an older service): ppf/status
        # configuration.controller.r_0 once read; None: unknown, no outlines drawn
        self.zone_r0: float | None = None
        self._last_t = -math.inf
        self.samples = 0

    def set_geometry(self, geometry: BaseGeometry) -> None:
        """A new undercarriage (from ppf/status): the steering plot is rebuilt for its wheels."""
        if geometry.num_wheels != self.geometry.num_wheels:
            self.steer_plot = PlotSeries.make(
                [*(f"wheel {i + 1}" for i in range(geometry.num_wheels)), "+limit", "-limit"],
                self.steer_plot.buffer.capacity,
            )
        self.geometry = geometry

    def update(self, state: Mapping[str, Any], odom: Mapping[str, Any] | None = None) -> Frame:
        """Push the newest state (and odometry) into the histories; the frame to draw.

        A state with the same t as the last one (no new telemetry since the last tick) adds
        no samples. Raises ValueError for a state whose arrays have the wrong shapes.
        """
        icm = icm_view(state, r_0=self.zone_r0)
        status = status_view(state)
        t = status.t
        fresh = math.isfinite(t) and t != self._last_t
        if math.isfinite(t) and t < self._last_t:  # the service restarted
            self._icm_trail.clear()
            self._odom_trail.clear()
        if fresh:
            self._last_t = t
            self.samples += 1
            if np.all(np.isfinite(icm.state[1:])):
                self._icm_trail.push(icm.state[1:])
            self.twist_plot.push(t, twist_row(state))
            self.steer_plot.push(
                t, steer_rate_row(state, self.geometry.num_wheels, self.geometry.max_steer_rate)
            )
            jit = jitter_ms(status.loop)
            self.jitter_plot.push(t, [jit.get(k, math.nan) for k in JITTER_KEYS])
            if odom is not None:
                x, y = odom.get("x"), odom.get("y")
                if isinstance(x, int | float) and isinstance(y, int | float):
                    self._odom_trail.push([float(x), float(y)])
        emcy_new = tuple(self.emcy.update(status, state)) if fresh else ()

        icm_pts = trail_points(self._icm_trail)
        sphere = sphere_from_phi_theta(icm_pts)
        sphere_trail = np.stack([sphere[:-1], sphere[1:]], axis=1)
        plane_trail = seam_segments(icm_pts)
        colors = fade_colors(self.trail_length, ICM_RGB, BACKGROUND_RGB)

        odom_pts = trail_points(self._odom_trail)
        pose = _pose(odom)
        if pose is not None and np.all(np.isfinite(odom_pts)):
            body = body_from_odom(odom_pts, *pose)
        else:
            body = np.zeros_like(odom_pts)
        odom_trail = np.stack([body[:-1], body[1:]], axis=1)

        top = top_view(self.geometry, state.get("wheels") or {}, icm.state[1:])
        return Frame(
            t=t,
            icm=icm,
            status=status,
            top=top,
            sphere_trail=np.nan_to_num(sphere_trail),
            plane_trail=np.nan_to_num(plane_trail),
            trail_colors=colors,
            odom_trail=odom_trail,
            odom_colors=fade_colors(self.trail_length, ODOM_RGB, BACKGROUND_RGB),
            odom=odom,
            emcy_new=emcy_new,
        )


def _pose(odom: Mapping[str, Any] | None) -> tuple[float, float, float] | None:
    if odom is None:
        return None
    values = [odom.get(k) for k in ("x", "y", "yaw")]
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        return None
    x, y, yaw = (float(v) for v in values)  # type: ignore[arg-type]
    return x, y, yaw
