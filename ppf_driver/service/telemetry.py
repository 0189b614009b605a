"""Telemetry shaping (pure): odometry integration and the ``ppf/odom`` / ``ppf/state`` messages.

Arrays and plain values in, JSON-ready dicts out (floats, lists, str, bool, None); encoding
and publishing are ZenohIO's. Non-finite floats are kept here and become null on the wire.

`state_message` takes the controller's per-cycle result as any object with the attributes of
``ppf_driver.core.base_controller.CycleCommand`` (target_icm, icm, icm_rate, twist: (3,);
predicted: (N, 2); steer_target, steer_rate_demand, steer_rate_cmd, rolling_cmd,
drive_rate_cmd: (M,); desaturation: float); it does not import the controller.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from ppf_driver.service.command_filter import FilterOutput


class CycleLike(Protocol):
    """What state_message reads from the controller's cycle result (read-only attributes)."""

    @property
    def target_icm(self) -> Any: ...

    @property
    def icm(self) -> Any: ...

    @property
    def icm_rate(self) -> Any: ...

    @property
    def twist(self) -> Any: ...

    @property
    def predicted(self) -> Any: ...

    @property
    def steer_target(self) -> Any: ...

    @property
    def steer_rate_demand(self) -> Any: ...

    @property
    def steer_rate_cmd(self) -> Any: ...

    @property
    def rolling_cmd(self) -> Any: ...

    @property
    def drive_rate_cmd(self) -> Any: ...

    @property
    def desaturation(self) -> float: ...


@dataclass(frozen=True, slots=True)
class Pose2D:
    """Pose of the base in the odometry frame: x, y (m), yaw (rad, wrapped to (-pi, pi])."""

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0


def _wrap(angle: float) -> float:
    wrapped = math.remainder(angle, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def pose_from_twist(pose: Pose2D, twist: ArrayLike, dt: float) -> Pose2D:
    """The pose after moving with body twist (vx, vy, wz) (m/s, m/s, rad/s) for dt (s).

    Exact for a twist constant over dt (motion on a circular arc about the ICM), so no drift
    on curves from the integration itself. Raises ValueError for a non-finite twist or dt < 0.
    """
    vx, vy, wz = _vec(twist, "twist", 3)
    return _pose_step(pose, vx, vy, wz, dt)


def _pose_step(pose: Pose2D, vx: float, vy: float, wz: float, dt: float) -> Pose2D:
    if not (math.isfinite(dt) and dt >= 0.0):
        raise ValueError(f"pose_from_twist: dt must be finite and >= 0, got {dt!r}")
    if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(wz)):
        raise ValueError(f"pose_from_twist: twist must be finite, got {(vx, vy, wz)!r}")
    a = wz * dt
    if abs(a) < 1e-6:  # series of sin(a)/a and (1-cos(a))/a
        s = 1.0 - a * a / 6.0
        c = a / 2.0 - a**3 / 24.0
    else:
        s = math.sin(a) / a
        c = (1.0 - math.cos(a)) / a
    dx_body = (s * vx - c * vy) * dt
    dy_body = (c * vx + s * vy) * dt
    cos_y, sin_y = math.cos(pose.yaw), math.sin(pose.yaw)
    return Pose2D(
        pose.x + cos_y * dx_body - sin_y * dy_body,
        pose.y + sin_y * dx_body + cos_y * dy_body,
        _wrap(pose.yaw + a),
    )


class OdometryIntegrator:
    """Integrates the measured body twist into a pose (pure: dt passed in, no clock).

    Its state is one array, `state` (5,): x, y, yaw, path length (m), total |rotation|
    (rad), which the service's compiled cycle advances in place
    (`ppf_driver.core.compiled.odometry_k`, the same arithmetic as `step`).
    """

    def __init__(self, pose: Pose2D | None = None) -> None:
        self.state = np.zeros(5)
        self.reset(pose)

    @property
    def pose(self) -> Pose2D:
        x, y, yaw = self.state[:3].tolist()
        return Pose2D(x, y, yaw)

    @property
    def distance(self) -> float:
        """Path length so far (m)."""
        return float(self.state[3])

    @property
    def turned(self) -> float:
        """Total |rotation| so far (rad)."""
        return float(self.state[4])

    def step(self, twist: ArrayLike, dt: float) -> Pose2D:
        """Advance by dt (s) with the measured twist (3,) (m/s, m/s, rad/s); returns the pose."""
        if type(twist) is np.ndarray and twist.shape == (3,):  # the loop's (fast path)
            vx, vy, wz = twist.tolist()
        else:
            vx, vy, wz = _vec(twist, "twist", 3)
        pose = _pose_step(self.pose, vx, vy, wz, dt)
        state = self.state
        state[0] = pose.x
        state[1] = pose.y
        state[2] = pose.yaw
        state[3] += math.hypot(vx, vy) * dt
        state[4] += abs(wz) * dt
        return pose

    def reset(self, pose: Pose2D | None = None) -> None:
        pose = pose or Pose2D()
        self.state[:] = (pose.x, pose.y, pose.yaw, 0.0, 0.0)


def odom_message(t: float, pose: Pose2D, twist: ArrayLike) -> dict[str, float]:
    """The ``ppf/odom`` JSON: {t (s), x, y (m), yaw (rad), vx, vy (m/s), wz (rad/s)}."""
    vx, vy, wz = _vec(twist, "twist", 3)
    return {"t": float(t), "x": pose.x, "y": pose.y, "yaw": pose.yaw, "vx": vx, "vy": vy, "wz": wz}


def _vec(value: ArrayLike, name: str, n: int | None = None) -> list[float]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 or (n is not None and arr.shape[0] != n):
        want = f"({n},)" if n is not None else "(M,)"
        raise ValueError(f"telemetry {name}: expected shape {want}, got shape {arr.shape}")
    out: list[float] = arr.tolist()
    return out


def _rows(value: ArrayLike, name: str, width: int) -> list[list[float]]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 1 and arr.shape[0] == 0:
        return []
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"telemetry {name}: expected shape (N, {width}), got shape {arr.shape}")
    out: list[list[float]] = arr.tolist()
    return out


def _name(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, Enum):
        return value.name
    return str(value)


def command_section(
    command: FilterOutput, counters: Mapping[str, int] | None = None
) -> dict[str, Any]:
    """The ``command`` part of ppf/state from the filter's output."""
    return {
        "state": command.state.value,
        "age": command.command_age if math.isfinite(command.command_age) else None,
        "source": command.source,
        "estop": command.estop,
        "clamped": command.clamped,
        "target": _vec(command.twist, "command.twist", 3),
        "requested": _vec(command.requested, "command.requested", 3),
        "counters": dict(counters or {}),
    }


@dataclass(frozen=True, slots=True, eq=False)
class StateMessage:
    """The typed ``ppf/state`` message of one cycle; `to_dict()` is its JSON (the wire form).

    The service builds one per telemetry cycle in one place (`DriverService._state_message`)
    and hands it to the publisher thread, which calls `to_dict()`: a message a newer one
    replaced before it was sent is never shaped. The fields hold the cycle's own arrays
    (fresh every cycle, never written afterwards). Units: s, m, rad, m/s, rad/s.

    t: the cycle's time (s, monotonic). cycle: the controller's result (see CycleLike).
    command: the filter's output this cycle; counters: CommandFilter.counters().
    steer_meas (M,) rad, drive_rate_meas (M,) rad/s (rolling rate): measured wheel states.
    measured_twist: (3,) from forward kinematics, or None.
    drive_states / drive_faults: per drive (enum members by name, None as null).
    singular_points: (K, 2) (phi, theta) of the zones; zone_axes: (2,) one (a, b) for all
    zones, or (K, 2); zone_r0: the zones' radius r_0 (the ellipse r_j = r_0), or None.
    timing: loop figures (period, jitter, overruns, ...), passed through.
    drive_chain, bus: DriveChainState / BusHealth values; arbitration: {"input", "source"}
    of the sender that drives, or None; agreement: AgreementMonitor.section(). These four
    are the service's section: present on the wire when drive_chain is given.
    """

    t: float
    cycle: CycleLike
    command: FilterOutput
    steer_meas: ArrayLike
    drive_rate_meas: ArrayLike
    measured_twist: ArrayLike | None = None
    drive_states: Sequence[Any] = ()
    drive_faults: Sequence[Any] = ()
    singular_points: ArrayLike = ()
    zone_axes: ArrayLike = ()
    zone_r0: float | None = None
    timing: Mapping[str, Any] | None = None
    counters: Mapping[str, int] | None = None
    drive_chain: str | None = None
    bus: str | None = None
    arbitration: Mapping[str, str] | None = None
    agreement: Mapping[str, Any] | None = None

    def to_dict(self) -> dict[str, Any]:
        """The ``ppf/state`` JSON (docs/zenoh.md, "ppf/state"). Raises ValueError for an
        array of the wrong shape."""
        cycle = self.cycle
        axes = np.asarray(self.zone_axes, dtype=np.float64)
        zone_axes_out: list[Any] = axes.tolist() if axes.ndim == 1 else _rows(axes, "zone_axes", 2)
        if axes.ndim == 1 and axes.shape[0] not in (0, 2):
            raise ValueError(
                f"telemetry zone_axes: expected shape (2,) or (K, 2), got {axes.shape}"
            )
        steer_cmd = _vec(cycle.steer_target, "steer_target")
        m = len(steer_cmd)
        wheels = {
            "steer_target": steer_cmd,
            "steer_rate_demand": _vec(cycle.steer_rate_demand, "steer_rate_demand", m),
            "steer_rate_cmd": _vec(cycle.steer_rate_cmd, "steer_rate_cmd", m),
            "rolling_cmd": _vec(cycle.rolling_cmd, "rolling_cmd", m),
            "drive_rate_cmd": _vec(cycle.drive_rate_cmd, "drive_rate_cmd", m),
            "steer_meas": _vec(self.steer_meas, "steer_meas", m),
            "drive_rate_meas": _vec(self.drive_rate_meas, "drive_rate_meas", m),
            "desaturation": float(cycle.desaturation),
        }
        zones: dict[str, Any] = {
            "singular_points": _rows(self.singular_points, "singular_points", 2),
            "axes": zone_axes_out,
        }
        if self.zone_r0 is not None:
            zones["r_0"] = float(self.zone_r0)
        measured = self.measured_twist
        out: dict[str, Any] = {
            "t": float(self.t),
            "icm": {
                "target": _vec(cycle.target_icm, "target_icm", 3),
                "state": _vec(cycle.icm, "icm", 3),
                "rate": _vec(cycle.icm_rate, "icm_rate", 3),
                "predicted": _rows(cycle.predicted, "predicted", 2),
            },
            "twist": {
                "commanded": _vec(cycle.twist, "twist", 3),
                "measured": None if measured is None else _vec(measured, "measured", 3),
            },
            "zones": zones,
            "wheels": wheels,
            "drives": [
                {"state": _name(s), "fault": _name(f)}
                for s, f in zip(
                    self.drive_states,
                    _pad(self.drive_faults, len(self.drive_states)),
                    strict=True,
                )
            ],
            "command": command_section(self.command, self.counters),
            "loop": dict(self.timing or {}),
        }
        if self.drive_chain is not None:
            out["drive_chain"] = self.drive_chain
            out["bus"] = self.bus
            out["arbitration"] = None if self.arbitration is None else dict(self.arbitration)
            out["agreement"] = dict(self.agreement or {})
        return out


def state_message(
    *,
    t: float,
    cycle: CycleLike,
    command: FilterOutput,
    steer_meas: ArrayLike,
    drive_rate_meas: ArrayLike,
    measured_twist: ArrayLike | None = None,
    drive_states: Sequence[Any] = (),
    drive_faults: Sequence[Any] = (),
    singular_points: ArrayLike = (),
    zone_axes: ArrayLike = (),
    timing: Mapping[str, Any] | None = None,
    counters: Mapping[str, int] | None = None,
    zone_r0: float | None = None,
) -> dict[str, Any]:
    """The ``ppf/state`` JSON of one cycle: `StateMessage(...).to_dict()` (see there)."""
    return StateMessage(
        t=t,
        cycle=cycle,
        command=command,
        steer_meas=steer_meas,
        drive_rate_meas=drive_rate_meas,
        measured_twist=measured_twist,
        drive_states=drive_states,
        drive_faults=drive_faults,
        singular_points=singular_points,
        zone_axes=zone_axes,
        zone_r0=zone_r0,
        timing=timing,
        counters=counters,
    ).to_dict()


def _pad(values: Sequence[Any], n: int) -> list[Any]:
    out = list(values)[:n]
    return out + [None] * (n - len(out))


class AgreementMonitor:
    """Do the real wheels agree on one rigid motion? (pure: values in, JSON-ready dicts out)

    Each cycle `update` takes the controller's cycle result (`CycleCommand`: icm_measured,
    icm_disagreement, steer_inconsistency, agreement_scale, steer_error) and the measured
    wheel states, and computes the slip residual of the measured wheels
    (`ppf_driver.core.slip.slip_fit`, m/s). `section()` is the ``agreement`` part of
    ppf/state (this cycle); `summary()` the one of ppf/status (last `window` cycles: p99 and
    max of the slip, max disagreement and inconsistency, the share of cycles slowed down).
    """

    def __init__(self, undercarriage: Any, window: int = 500) -> None:
        if window < 1:
            raise ValueError(f"AgreementMonitor window: must be >= 1, got {window!r}")
        self.undercarriage = undercarriage
        # per cycle one row (slip, disagreement, inconsistency, speed scale) of a ring of
        # `window` rows; head: the next row, the rows filled. The service's compiled cycle
        # writes the row itself (`ppf_driver.core.compiled.service_cycle_k`) and sets
        # last_cycle; the columns are taken apart only for summary() (a ppf/status query).
        self.window = np.zeros((window, 4))
        self.head = np.zeros(2, dtype=np.int64)
        #: The controller's result of the cycle of the last row (None before the first).
        self.last_cycle: Any = None

    def update(
        self,
        cycle: Any,
        steer: ArrayLike,
        steer_rate: ArrayLike,
        drive_rate: ArrayLike,
        *,
        slip: float | None = None,
    ) -> None:
        """One cycle: the controller's result and the measured steer angle, steer rate and
        drive rate (M,) each (rad, rad/s at the wheel). slip: the slip residual (m/s) of
        those wheel states when the caller has it already (`service.measured`); by default
        `slip_fit` computes it."""
        if slip is None:
            from ppf_driver.core.slip import slip_fit

            _, rms = slip_fit(self.undercarriage, steer, steer_rate, drive_rate)
            slip = float(rms)
        disagreement = float(getattr(cycle, "icm_disagreement", math.nan))
        inconsistency = float(getattr(cycle, "steer_inconsistency", math.nan))
        scale = float(getattr(cycle, "agreement_scale", 1.0))
        head, rows = self.head, self.window.shape[0]
        row = int(head[0])
        self.window[row] = (slip, disagreement, inconsistency, scale)
        head[0] = (row + 1) % rows
        head[1] = min(int(head[1]) + 1, rows)
        # kept as is; section() shapes it, only for a cycle whose ppf/state is sent
        self.last_cycle = cycle

    def section(self) -> dict[str, Any]:
        """ppf/state ``agreement``: slip_residual (m/s), icm_measured (phi, theta),
        icm_disagreement, steer_inconsistency (rad), steer_error (M,) rad, speed_scale."""
        cycle = self.last_cycle
        if cycle is None:
            return {}
        last = (int(self.head[0]) - 1) % self.window.shape[0]
        slip, disagreement, inconsistency, scale = self.window[last].tolist()
        measured = getattr(cycle, "icm_measured", None)
        error = getattr(cycle, "steer_error", None)
        return {
            "slip_residual": slip,
            "icm_measured": None if measured is None else _vec(measured, "icm_measured", 2),
            "icm_disagreement": disagreement,
            "steer_inconsistency": inconsistency,
            "steer_error": None if error is None else _vec(error, "steer_error"),
            "speed_scale": scale,
        }

    def summary(self) -> dict[str, Any]:
        """ppf/status ``agreement`` over the last cycles (empty before the first)."""
        filled = int(self.head[1])
        if not filled:
            return {"cycles": 0}
        columns = self.window[:filled]
        slip, disagreement, inconsistency = columns[:, 0], columns[:, 1], columns[:, 2]
        return {
            "cycles": int(slip.size),
            "slip_residual_p99": float(np.percentile(slip, 99)),
            "slip_residual_max": float(np.max(slip)),
            "icm_disagreement_max": float(np.nanmax(disagreement))
            if np.any(np.isfinite(disagreement))
            else None,
            "steer_inconsistency_max": float(np.nanmax(inconsistency))
            if np.any(np.isfinite(inconsistency))
            else None,
            "slowed_share": float(np.mean(columns[:, 3] < 1.0)),
        }
