"""Pure data shaping of the dashboard: ``ppf/state`` JSON -> scene and plot data.

No viser, no Zenoh, no clock: dicts and arrays in, numpy arrays and small dataclasses out.
The app (`dashboard.app`) only copies what these functions return into viser handles.

Conventions (rad, m, m/s, rad/s):

- The ICM (rho, phi, theta) is drawn as the point on the unit sphere of the spherical twist,
  ``(cos theta cos phi, cos theta sin phi, sin theta)``: the direction of (vx, vy, wz*d_max).
- The (phi, theta) plane: phi in (-pi, pi] (x), theta in [-pi/2, pi/2] (y). The seam phi = +-pi
  is the same line of the sphere; polylines that cross it are split there into pieces that end
  and start exactly on the seam (`split_at_seam`).
- A repulsive zone j is the ellipse ``r_j = r_0`` with
  ``r_j = sqrt((wrap(phi - phi_j)/a)^2 + ((theta - theta_j)/b)^2)``: semi-axes r_0*a, r_0*b.
- Top view: robot frame, x forward, y left (m).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

TWO_PI = 2.0 * math.pi


def _array(value: ArrayLike, name: str, tail: tuple[int, ...]) -> FloatArray:
    """float64 array whose trailing shape is `tail` (None entries -> nan); ValueError otherwise."""
    try:
        arr = np.asarray(_nones_to_nan(value), dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected numbers of shape (..., {tail}), got {value!r}") from err
    if arr.ndim < len(tail) or tuple(arr.shape[arr.ndim - len(tail) :]) != tail:
        raise ValueError(
            f"{name}: expected shape (..., {', '.join(map(str, tail))}), got {arr.shape}"
        )
    return arr


def _nones_to_nan(value: Any) -> Any:
    if value is None:
        return math.nan
    if isinstance(value, list | tuple):
        return [_nones_to_nan(v) for v in value]
    return value


def wrap(angle: ArrayLike) -> FloatArray:
    """Angles (rad) wrapped to (-pi, pi], elementwise."""
    a = np.asarray(angle, dtype=np.float64)
    w = np.mod(a + math.pi, TWO_PI) - math.pi
    return np.where(w <= -math.pi, w + TWO_PI, w)


# ------------------------------------------------------------------------------ sphere / plane


def sphere_from_phi_theta(phi_theta: ArrayLike) -> FloatArray:
    """(..., 2) (phi, theta) rad -> (..., 3) points on the unit sphere."""
    p = _array(phi_theta, "phi_theta", (2,))
    phi, theta = p[..., 0], p[..., 1]
    c = np.cos(theta)
    return np.stack([c * np.cos(phi), c * np.sin(phi), np.sin(theta)], axis=-1)


def split_at_seam(phi_theta: ArrayLike) -> list[FloatArray]:
    """Split a (phi, theta) polyline (N, 2) into pieces that do not cross the seam phi = +-pi.

    Consecutive points are joined the short way round (|wrap(dphi)| <= pi). Where that way
    crosses the seam, the current piece ends on the seam (phi = +pi or -pi at the interpolated
    theta) and the next one starts on the other side of it. Returned pieces have phi in
    [-pi, pi] and at least 2 points (single points are dropped); an empty list for N < 2.
    """
    p = _array(phi_theta, "phi_theta", (2,))
    if p.ndim != 2:
        raise ValueError(f"phi_theta: expected shape (N, 2), got {p.shape}")
    if p.shape[0] == 0:
        return []
    p = p[np.all(np.isfinite(p), axis=1)]
    if p.shape[0] < 2:
        return []
    phi = wrap(p[:, 0])
    theta = p[:, 1]
    pieces: list[FloatArray] = []
    current: list[tuple[float, float]] = [(float(phi[0]), float(theta[0]))]
    for i in range(1, phi.shape[0]):
        a, b = float(phi[i - 1]), float(phi[i])
        step = float(wrap(b - a))
        end = a + step  # the unwrapped end point, continuous with a
        if end > math.pi or end < -math.pi:
            edge = math.pi if end > math.pi else -math.pi
            frac = (edge - a) / step if step != 0.0 else 0.0
            t_edge = float(theta[i - 1] + frac * (theta[i] - theta[i - 1]))
            current.append((edge, t_edge))
            pieces.append(np.asarray(current))
            current = [(-edge, t_edge)]
        current.append((b, float(theta[i])))
    pieces.append(np.asarray(current))
    return [piece for piece in pieces if piece.shape[0] >= 2]


def seam_segments(phi_theta: ArrayLike) -> FloatArray:
    """A (phi, theta) polyline (N, 2) as 2(N - 1) plane segments (2(N - 1), 2, 2), seam split.

    Segment i of the polyline (the short way round) gives rows 2i and 2i + 1: when it crosses
    the seam, the part up to the seam and the part from the other side of the seam; otherwise
    the segment itself and a zero-length copy of its end. The count depends on N only, so a
    trail of fixed length keeps its array shape (viser updates it in place). Non-finite points
    give zero-length segments at the last finite point (or the origin).
    """
    p = _array(phi_theta, "phi_theta", (2,))
    if p.ndim != 2:
        raise ValueError(f"phi_theta: expected shape (N, 2), got {p.shape}")
    n = p.shape[0]
    if n < 2:
        return np.zeros((0, 2, 2))
    p = p.copy()
    ok = np.all(np.isfinite(p), axis=1)
    if not ok.all():  # hold the last finite point (the first finite one before it starts)
        idx = np.where(ok, np.arange(n), -1)
        idx = np.maximum.accumulate(idx)
        first = int(np.argmax(ok)) if ok.any() else -1
        idx[idx < 0] = first
        p = p[idx] if first >= 0 else np.zeros_like(p)
    phi, theta = wrap(p[:, 0]), p[:, 1]
    a, b = phi[:-1], phi[1:]
    step = wrap(b - a)
    end = a + step
    crosses = (end > math.pi) | (end < -math.pi)
    edge = np.where(end > math.pi, math.pi, -math.pi)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(crosses, (edge - a) / np.where(step == 0.0, 1.0, step), 1.0)
    t_edge = theta[:-1] + frac * (theta[1:] - theta[:-1])
    out = np.empty((2 * (n - 1), 2, 2))
    first_end = np.where(
        crosses[:, None], np.stack([edge, t_edge], -1), np.stack([b, theta[1:]], -1)
    )
    second_start = np.where(
        crosses[:, None], np.stack([-edge, t_edge], -1), np.stack([b, theta[1:]], -1)
    )
    out[0::2, 0] = np.stack([a, theta[:-1]], -1)
    out[0::2, 1] = first_end
    out[1::2, 0] = second_start
    out[1::2, 1] = np.stack([b, theta[1:]], -1)
    return out


def zone_outlines(
    singular_points: ArrayLike, axes: ArrayLike, r_0: float, n: int = 48
) -> FloatArray:
    """The zone boundaries r_j = r_0 as closed, unwrapped (phi, theta) polylines: (K, n + 1, 2).

    r_0: the zones' radius (ppf/state ``zones.r_0``, the controller's configuration).
    singular_points: (K, 2) centres (phi_j, theta_j). axes: (2,) one (a, b) for every zone or
    (K, 2) one per zone (rad). phi of the outline is NOT wrapped (it may leave (-pi, pi]): pass
    each outline through `split_at_seam` for the plane, or `sphere_from_phi_theta` (which
    does not care) for the sphere.
    """
    centres = _array(singular_points, "singular_points", (2,)).reshape(-1, 2)
    k = centres.shape[0]
    ab = np.asarray(_nones_to_nan(axes), dtype=np.float64)
    if ab.size == 0:
        return np.zeros((0, n + 1, 2))
    if ab.shape == (2,):
        ab = np.broadcast_to(ab, (k, 2))
    if ab.shape != (k, 2):
        raise ValueError(f"zone axes: expected shape (2,) or ({k}, 2), got {ab.shape}")
    if not (math.isfinite(r_0) and r_0 > 0):
        raise ValueError(f"zone r_0: must be finite and > 0, got {r_0!r}")
    if n < 3:
        raise ValueError(f"zone outline points n: must be >= 3, got {n!r}")
    t = np.linspace(0.0, TWO_PI, n + 1)
    ring = np.stack([np.cos(t), np.sin(t)], axis=-1)  # (n+1, 2)
    return centres[:, None, :] + r_0 * ab[:, None, :] * ring[None, :, :]


def elliptic_distances(
    phi_theta: ArrayLike, singular_points: ArrayLike, axes: ArrayLike
) -> FloatArray:
    """Elliptic distances r_j (K,) of one point (phi, theta) to the zone centres (K, 2)."""
    p = _array(phi_theta, "phi_theta", (2,)).reshape(2)
    centres = _array(singular_points, "singular_points", (2,)).reshape(-1, 2)
    ab = np.broadcast_to(np.asarray(_nones_to_nan(axes), dtype=np.float64), centres.shape)
    d = p[None, :] - centres
    d[:, 0] = wrap(d[:, 0])
    out: FloatArray = np.hypot(d[:, 0] / ab[:, 0], d[:, 1] / ab[:, 1])
    return out


def polyline_segments(points: ArrayLike) -> FloatArray:
    """(N, D) polyline -> (N - 1, 2, D) segments (start, end) for viser's line segments."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2:
        raise ValueError(f"points: expected shape (N, D), got {p.shape}")
    if p.shape[0] < 2:
        return np.zeros((0, 2, p.shape[1]))
    return np.stack([p[:-1], p[1:]], axis=1)


def fade_colors(
    n_points: int, rgb: Sequence[float], background: Sequence[float] = (1.0, 1.0, 1.0)
) -> FloatArray:
    """Per-vertex colours (n_points - 1, 2, 3) in 0..1 for a trail's segments, oldest faded.

    The first point (oldest) has the background colour, the last (newest) `rgb`; in between
    linear in the point index.
    """
    if n_points < 2:
        return np.zeros((0, 2, 3))
    w = np.linspace(0.0, 1.0, n_points)[:, None]
    fg, bg = np.asarray(rgb, dtype=np.float64), np.asarray(background, dtype=np.float64)
    colours = bg[None, :] * (1.0 - w) + fg[None, :] * w
    return np.stack([colours[:-1], colours[1:]], axis=1)


def plane_xyz(phi_theta: ArrayLike, scale: float = 1.0) -> FloatArray:
    """(N, 2) (phi, theta) -> (N, 3) points (phi*scale, theta*scale, 0) of the plane's frame."""
    p = _array(phi_theta, "phi_theta", (2,)).reshape(-1, 2)
    return np.concatenate([p * scale, np.zeros((p.shape[0], 1))], axis=1)


# ------------------------------------------------------------------------------ top view


def icm_floor_point(
    phi: float, theta: float, d_max: float, view_radius: float
) -> FloatArray | None:
    """The ICM on the floor, robot frame (m): d_max*cot(theta)*(-sin phi, cos phi), or None.

    None when the motion is a pure translation (theta = 0: the ICM is at infinity) or the ICM
    is farther than view_radius (m) from the robot centre. The same point for both antipodal
    representations (phi + pi, -theta).
    """
    if not (math.isfinite(phi) and math.isfinite(theta)):
        return None
    s = math.sin(theta)
    if abs(s) < 1e-9:
        return None
    dist = d_max * math.cos(theta) / s
    if abs(dist) > view_radius:
        return None
    return np.array([-dist * math.sin(phi), dist * math.cos(phi)])


@dataclass(frozen=True, eq=False)
class BaseGeometry:
    """What the top view needs of the undercarriage (m, rad/s).

    steer_axes: (M, 2) steering axis positions; wheel_offset: wheel centre to the right of the
    heading; d_max: norming length of the spherical twist; max_steer_rate: the limit drawn in
    the steering-rate plot.
    """

    steer_axes: FloatArray
    wheel_radius: float
    wheel_offset: float
    d_max: float
    max_steer_rate: float
    max_drive_rate: float
    name: str = "undercarriage"

    @classmethod
    def from_table(cls, table: Mapping[str, Any]) -> BaseGeometry:
        """From an ``[undercarriage]`` TOML table (as in ``ppf/status``); ValueError naming keys."""
        from ppf_driver.core.undercarriage import Undercarriage

        return cls.from_undercarriage(Undercarriage.from_toml_table(dict(table)))

    @classmethod
    def from_undercarriage(cls, uc: Any) -> BaseGeometry:
        return cls(
            steer_axes=np.array(uc.steer_axes, dtype=np.float64),
            wheel_radius=float(uc.wheel_radius),
            wheel_offset=float(uc.wheel_offset),
            d_max=float(uc.d_max),
            max_steer_rate=float(uc.max_steer_rate),
            max_drive_rate=float(uc.max_drive_rate),
            name=str(uc.name),
        )

    @classmethod
    def care_o_bot_3(cls) -> BaseGeometry:
        from ppf_driver.core.undercarriage import Undercarriage

        return cls.from_undercarriage(Undercarriage.care_o_bot_3())

    @property
    def num_wheels(self) -> int:
        return int(self.steer_axes.shape[0])

    def _key(self) -> tuple[Any, ...]:
        return (
            self.steer_axes.tolist(),
            self.wheel_radius,
            self.wheel_offset,
            self.d_max,
            self.max_steer_rate,
            self.max_drive_rate,
            self.name,
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, BaseGeometry):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(repr(self._key()))

    def outline(self, margin: float = 0.12) -> FloatArray:
        """Closed polygon (5, 2) around the steering axes (m): the base's footprint."""
        lo = self.steer_axes.min(axis=0) - margin
        hi = self.steer_axes.max(axis=0) + margin
        return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]], lo])


@dataclass(frozen=True)
class TopView:
    """Top-view geometry in the robot frame (m). Arrows are (M, 2, 2): start, end.

    heading_cmd / heading_meas: fixed-length arrows along the commanded / measured steering
    angle; drive_cmd / drive_meas: along the same headings, length = rolling speed
    (drive rate * wheel radius, m/s) * arrow_scale (s), pointing backwards when negative;
    wheels: (M, 2) wheel centres (axis + offset to the right of the measured heading).
    """

    axes: FloatArray
    wheels: FloatArray
    heading_cmd: FloatArray
    heading_meas: FloatArray
    drive_cmd: FloatArray
    drive_meas: FloatArray
    icm_floor: FloatArray | None


def _heading(angles: FloatArray) -> FloatArray:
    return np.stack([np.cos(angles), np.sin(angles)], axis=-1)


def top_view(
    geometry: BaseGeometry,
    wheels: Mapping[str, Any],
    icm_phi_theta: ArrayLike | None,
    *,
    heading_length: float = 0.15,
    arrow_scale: float = 0.5,
    view_radius: float = 2.5,
) -> TopView:
    """Module arrows and the ICM floor point from the ``wheels`` part of ppf/state.

    wheels: {"steer_target", "steer_meas", "drive_rate_cmd", "drive_rate_meas"}: (M,) each
    (rad, rad/s); missing or null values give nan. icm_phi_theta: (2,) the ICM to put on the
    floor (None: none).
    """
    m = geometry.num_wheels
    axes = geometry.steer_axes

    def vec(key: str) -> FloatArray:
        raw = wheels.get(key)
        arr = np.full(m, np.nan) if raw is None else _array(raw, f"wheels.{key}", (m,))
        return arr.reshape(m)

    s_cmd, s_meas = vec("steer_target"), vec("steer_meas")
    h_cmd, h_meas = _heading(s_cmd), _heading(s_meas)
    right_meas = np.stack([h_meas[:, 1], -h_meas[:, 0]], axis=-1)
    centres = axes + geometry.wheel_offset * np.nan_to_num(right_meas)
    v_cmd = vec("drive_rate_cmd") * geometry.wheel_radius * arrow_scale
    v_meas = vec("drive_rate_meas") * geometry.wheel_radius * arrow_scale

    def arrows(start: FloatArray, direction: FloatArray, length: FloatArray | float) -> FloatArray:
        end = start + direction * np.asarray(length).reshape(-1, 1)
        return np.stack([start, end], axis=1)

    floor = None
    if icm_phi_theta is not None:
        pt = _array(icm_phi_theta, "icm_phi_theta", (2,)).reshape(2)
        floor = icm_floor_point(float(pt[0]), float(pt[1]), geometry.d_max, view_radius)
    return TopView(
        axes=axes,
        wheels=centres,
        heading_cmd=arrows(axes, h_cmd, heading_length),
        heading_meas=arrows(axes, h_meas, heading_length * 0.8),
        drive_cmd=arrows(centres, h_cmd, v_cmd),
        drive_meas=arrows(centres, h_meas, v_meas),
        icm_floor=floor,
    )


def body_from_odom(points_xy: ArrayLike, x: float, y: float, yaw: float) -> FloatArray:
    """Odometry-frame points (N, 2) (m) expressed in the robot frame at pose (x, y, yaw)."""
    p = _array(points_xy, "points_xy", (2,)).reshape(-1, 2)
    c, s = math.cos(yaw), math.sin(yaw)
    d = p - np.array([x, y])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=-1)


# ------------------------------------------------------------------------------ ring buffers


class RingBuffer:
    """Fixed-capacity history of rows (capacity, width); oldest first on read. No allocation
    per push; not thread-safe (the dashboard's update thread owns it)."""

    def __init__(self, capacity: int, width: int) -> None:
        if capacity < 2 or width < 1:
            raise ValueError(f"RingBuffer: capacity >= 2 and width >= 1, got {capacity}, {width}")
        self._data = np.full((capacity, width), np.nan)
        self._n = 0

    @property
    def capacity(self) -> int:
        return int(self._data.shape[0])

    @property
    def width(self) -> int:
        return int(self._data.shape[1])

    def __len__(self) -> int:
        return min(self._n, self.capacity)

    def push(self, row: ArrayLike) -> None:
        r = np.asarray(_nones_to_nan(row), dtype=np.float64).reshape(-1)
        if r.shape[0] != self.width:
            raise ValueError(f"RingBuffer.push: expected {self.width} values, got {r.shape[0]}")
        self._data[self._n % self.capacity] = r
        self._n += 1

    def clear(self) -> None:
        self._data[:] = np.nan
        self._n = 0

    def rows(self) -> FloatArray:
        """(len, width), oldest first (a copy)."""
        n, cap = len(self), self.capacity
        if self._n <= cap:
            return self._data[:n].copy()
        i = self._n % cap
        return np.concatenate([self._data[i:], self._data[:i]])

    def last(self) -> FloatArray | None:
        if self._n == 0:
            return None
        return self._data[(self._n - 1) % self.capacity].copy()


@dataclass
class PlotSeries:
    """uPlot series: x (time, s) and named y columns, oldest first."""

    labels: tuple[str, ...]
    buffer: RingBuffer

    @classmethod
    def make(cls, labels: Sequence[str], capacity: int) -> PlotSeries:
        return cls(tuple(labels), RingBuffer(capacity, len(labels) + 1))

    def push(self, t: float, values: Sequence[float | None]) -> None:
        if len(values) != len(self.labels):
            raise ValueError(
                f"PlotSeries {self.labels}: expected {len(self.labels)} values, got {len(values)}"
            )
        last = self.buffer.last()
        if last is not None and math.isfinite(last[0]) and t < last[0]:
            self.buffer.clear()  # the service restarted (its clock went back)
        self.buffer.push(np.array([t, *(math.nan if v is None else v for v in values)]))

    def data(self) -> tuple[FloatArray, ...]:
        """(x, y_1, ..., y_k) 1-D arrays of equal length for ``add_uplot(data=...)``."""
        rows = self.buffer.rows()
        return tuple(np.ascontiguousarray(rows[:, i]) for i in range(rows.shape[1]))


# ------------------------------------------------------------------------------ one frame


def _get(obj: Mapping[str, Any] | None, *path: str) -> Any:
    cur: Any = obj
    for key in path:
        if not isinstance(cur, Mapping):
            return None
        cur = cur.get(key)
    return cur


def _float(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    return float(value)


def _triple(value: Any) -> FloatArray:
    if not isinstance(value, list | tuple) or len(value) != 3:
        return np.full(3, np.nan)
    return np.array([_float(v) for v in value])


def jitter_ms(loop: Mapping[str, Any] | None) -> dict[str, float]:
    """Loop jitter figures (ms) from the ``loop`` part of ppf/state.

    Takes every key that names a jitter in seconds (``jitter``, ``jitter_p50``, ``jitter_p99``,
    ``jitter_max``, ...) and returns it in ms; an empty dict when there are none.
    """
    out: dict[str, float] = {}
    for key, value in (loop or {}).items():
        if "jitter" in key and not isinstance(value, bool) and isinstance(value, int | float):
            out[key] = float(value) * 1e3
    return out


@dataclass(frozen=True)
class ZoneStatus:
    """The zone nearest the ICM: index j, elliptic distance r (r < r_0: inside the zone)."""

    index: int
    distance: float
    inside: bool


@dataclass(frozen=True)
class IcmView:
    """ICM scene data of one state message (rad; sphere points on the unit sphere)."""

    state: FloatArray  # (3,) rho, phi, theta
    target: FloatArray  # (3,)
    predicted: FloatArray  # (N, 2)
    zones_centres: FloatArray  # (K, 2)
    zone_outlines: FloatArray  # (K, n+1, 2), unwrapped
    nearest_zone: ZoneStatus | None


def icm_view(state: Mapping[str, Any], r_0: float | None = None, n: int = 48) -> IcmView:
    """The ICM part of one ppf/state message (missing parts: nan / empty).

    The zones' radius is the message's ``zones.r_0`` (the service's configuration); `r_0` is
    used only for a message without it (a service older than that key; the dashboard passes
    ppf/status ``configuration.controller.r_0``). With neither, the zone outlines are not
    drawn and no zone counts as entered: the dashboard never makes a size up."""
    icm = _triple(_get(state, "icm", "state"))
    target = _triple(_get(state, "icm", "target"))
    raw_pred = _get(state, "icm", "predicted") or []
    predicted = (
        _array(raw_pred, "icm.predicted", (2,)).reshape(-1, 2) if raw_pred else np.zeros((0, 2))
    )
    raw_pts = _get(state, "zones", "singular_points") or []
    centres = (
        _array(raw_pts, "zones.singular_points", (2,)).reshape(-1, 2)
        if raw_pts
        else (np.zeros((0, 2)))
    )
    axes = _get(state, "zones", "axes") or []
    zr0 = _get(state, "zones", "r_0")
    r0 = float(zr0) if isinstance(zr0, int | float) and not isinstance(zr0, bool) else r_0
    if r0 is not None and not (math.isfinite(r0) and r0 > 0):
        r0 = None  # a bad value on the wire draws nothing rather than raising per frame
    outlines = (
        zone_outlines(centres, axes, r0, n)
        if centres.shape[0] and axes and r0 is not None
        else np.zeros((0, n + 1, 2))
    )
    nearest = None
    if centres.shape[0] and axes and np.all(np.isfinite(icm[1:])):
        r = elliptic_distances(icm[1:], centres, axes)
        j = int(np.nanargmin(r))
        nearest = ZoneStatus(j, float(r[j]), r0 is not None and bool(r[j] < r0))
    return IcmView(icm, target, predicted, centres, outlines, nearest)


@dataclass(frozen=True)
class DriveRow:
    """One drive's line of the status panel."""

    index: int
    state: str
    fault: str | None


@dataclass(frozen=True)
class StatusView:
    """The status panel's content of one state message."""

    t: float
    command_state: str
    command_age: float
    command_source: str | None
    estop: bool
    clamped: bool
    drives: tuple[DriveRow, ...]
    bus: str
    desaturation: float
    loop: dict[str, Any] = field(default_factory=dict)


def status_view(state: Mapping[str, Any]) -> StatusView:
    """Drive states and faults, bus state, command age and source, e-stop, loop figures."""
    command = _get(state, "command") or {}
    drives = tuple(
        DriveRow(i, str(d.get("state")), None if d.get("fault") is None else str(d.get("fault")))
        for i, d in enumerate(_get(state, "drives") or [])
        if isinstance(d, Mapping)
    )
    bus = _get(state, "bus")
    if isinstance(bus, Mapping):
        bus = bus.get("state")
    src = command.get("source")
    return StatusView(
        t=_float(state.get("t")),
        command_state=str(command.get("state", "unknown")),
        command_age=_float(command.get("age")),
        command_source=None if src is None else str(src),
        estop=bool(command.get("estop", False)),
        clamped=bool(command.get("clamped", False)),
        drives=drives,
        bus="unknown" if bus is None else str(bus),
        desaturation=_float(_get(state, "wheels", "desaturation")),
        loop=dict(_get(state, "loop") or {}),
    )


class EmcyLog:
    """Fault transitions of the drives (and EMCY entries a state message carries), newest last.

    A drive whose fault changes from null to a value (or to another value) adds one line; a
    message's optional ``"emcy"`` list of {"drive", "code", "text", "t"} entries is appended
    as is. Keeps the last `capacity` lines.
    """

    def __init__(self, capacity: int = 50) -> None:
        self.capacity = capacity
        self.lines: list[str] = []
        self._faults: dict[int, str | None] = {}
        self._seen_emcy: set[tuple[Any, ...]] = set()

    def update(self, status: StatusView, state: Mapping[str, Any]) -> list[str]:
        """Add the lines of one message; returns the new ones."""
        new: list[str] = []
        for row in status.drives:
            before = self._faults.get(row.index)
            if row.fault is not None and row.fault != before:
                new.append(f"t={status.t:.2f} s drive {row.index + 1}: {row.fault}")
            elif row.fault is None and before is not None:
                new.append(f"t={status.t:.2f} s drive {row.index + 1}: fault cleared")
            self._faults[row.index] = row.fault
        for entry in state.get("emcy") or []:
            if not isinstance(entry, Mapping):
                continue
            key = tuple(sorted((k, str(v)) for k, v in entry.items()))
            if key in self._seen_emcy:
                continue
            self._seen_emcy.add(key)
            code = entry.get("code")
            code_txt = f"{code:#06x}" if isinstance(code, int) else str(code)
            drive = entry.get("drive")
            new.append(
                f"t={_float(entry.get('t', status.t)):.2f} s drive {drive}: EMCY {code_txt} "
                f"{entry.get('text', '')}".rstrip()
            )
        self._append(new)
        return new

    def add_status_lines(self, lines: Sequence[str]) -> list[str]:
        """Add the EMCY lines of a ``ppf/status`` reply not seen before; returns the new ones."""
        new = []
        for line in lines:
            key = ("status", line)
            if key not in self._seen_emcy:
                self._seen_emcy.add(key)
                new.append(f"EMCY {line}")
        self._append(new)
        return new

    def _append(self, new: list[str]) -> None:
        self.lines.extend(new)
        del self.lines[: max(0, len(self.lines) - self.capacity)]


def twist_row(state: Mapping[str, Any]) -> list[float]:
    """[vx_cmd, vx_meas, vy_cmd, vy_meas, wz_cmd, wz_meas] (m/s, rad/s; nan when missing)."""
    cmd = _triple(_get(state, "twist", "commanded"))
    meas = _triple(_get(state, "twist", "measured"))
    return [
        float(cmd[0]),
        float(meas[0]),
        float(cmd[1]),
        float(meas[1]),
        float(cmd[2]),
        float(meas[2]),
    ]


def steer_rate_row(state: Mapping[str, Any], m: int, limit: float) -> list[float]:
    """[rate_1 .. rate_m, +limit, -limit] (rad/s): the commanded steering rates and the limit."""
    raw = _get(state, "wheels", "steer_rate_cmd")
    rates = [math.nan] * m
    if isinstance(raw, list):
        rates = [_float(v) for v in raw[:m]] + [math.nan] * max(0, m - len(raw))
    return [*rates, limit, -limit]
