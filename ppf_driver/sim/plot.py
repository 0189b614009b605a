"""Plots of closed-loop traces in the style of the paper's Fig. 5 (matplotlib, imported lazily).

Panels: the ICM paths in the (phi, theta) plane over the repulsive zones (r_0 and r = 0.5
contours, the singular points, the targets); phi and theta against their set points; rho
against its set point; the steering-rate demand (eq. 4) and the measured steering rate of the
fastest wheel against the servo's max_rate and the undercarriage's max_steer_rate; the slip
residual of the measured wheels against the 10 mm/s criterion. Nothing is clipped: the
axes take the largest value, the limits are drawn as lines.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ppf_driver.core.controllers import ZoneField
from ppf_driver.sim.closed_loop import Trace

#: The slip criterion drawn in the slip panel (mm/s).
SLIP_LINE_MM_S = 10.0
_COLOURS = {"pf": "tab:red", "pf-classic": "tab:purple", "mpc": "tab:blue", "ppf": "tab:green"}


def _split_at_seam(phi: np.ndarray, theta: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    jumps = np.flatnonzero(np.abs(np.diff(phi)) > math.pi) + 1
    return list(zip(np.split(phi, jumps), np.split(theta, jumps), strict=True))


def plot_traces(
    traces: Mapping[str, Trace],
    zones: ZoneField,
    steer_rate_limit: float,
    path: str | Path,
    title: str = "",
) -> None:
    """Write one PNG with the four panels for one or more traces (name -> trace)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(13, 11), constrained_layout=True)
    grid = fig.add_gridspec(4, 2, width_ratios=(1.15, 1.0))
    ax_plane = fig.add_subplot(grid[:, 0])
    ax_angles = fig.add_subplot(grid[0, 1])
    ax_rho = fig.add_subplot(grid[1, 1], sharex=ax_angles)
    ax_rate = fig.add_subplot(grid[2, 1], sharex=ax_angles)
    ax_slip = fig.add_subplot(grid[3, 1], sharex=ax_angles)

    phi_grid, theta_grid = np.meshgrid(
        np.linspace(-math.pi, math.pi, 361), np.linspace(-math.pi / 2, math.pi / 2, 181)
    )
    flat = np.stack([phi_grid.ravel(), theta_grid.ravel()], axis=-1)
    r_min = np.min(zones.distances(flat), axis=1).reshape(phi_grid.shape)
    ax_plane.contourf(
        phi_grid, theta_grid, r_min, levels=[0, 0.5, zones.r_0], colors=["#f4b6b6", "#fbe3e3"]
    )
    ax_plane.contour(
        phi_grid,
        theta_grid,
        r_min,
        levels=[0.5, zones.r_0],
        colors=["#c44", "#d99"],
        linewidths=0.8,
    )
    ax_plane.plot(zones.points[:, 0], zones.points[:, 1], "kx", ms=7, label="singular points")

    first = next(iter(traces.values()))
    changes = np.flatnonzero(np.any(np.diff(first.target_used, axis=0) != 0, axis=1)) + 1
    starts = np.concatenate([[0], changes])
    for k, i in enumerate(starts):
        tp = first.target_used[i]
        ax_plane.plot(tp[1], tp[2], "ko", mfc="none", ms=9)
        ax_plane.annotate(
            chr(ord("a") + k), (tp[1], tp[2]), xytext=(6, 6), textcoords="offset points"
        )

    top, slip_top = 0.0, 0.0
    for name, trace in traces.items():
        colour = _COLOURS.get(name)
        for n, (ph, th) in enumerate(_split_at_seam(trace.icm[:, 1], trace.icm[:, 2])):
            ax_plane.plot(ph, th, color=colour, lw=1.6, label=name if n == 0 else None)
        t = trace.t
        ax_angles.plot(t, trace.icm[:, 1], color=colour, lw=1.2, label=f"{name} phi")
        ax_angles.plot(t, trace.icm[:, 2], color=colour, lw=1.2, ls="--", label=f"{name} theta")
        ax_rho.plot(t, trace.icm[:, 0], color=colour, lw=1.2, label=name)
        peak = np.max(np.abs(trace.steer_rate_demand), axis=1)
        ax_rate.plot(t, peak, color=colour, lw=1.0, label=f"{name} demand")
        measured = np.max(np.abs(trace.steer_rate_meas), axis=1)
        ax_rate.plot(t, measured, color=colour, lw=0.8, ls=":", label=f"{name} measured")
        top = max(top, float(np.max(peak)), float(np.max(measured)))
        slip = 1000.0 * trace.slip_residual
        ax_slip.plot(t, slip, color=colour, lw=1.0, label=name)
        slip_top = max(slip_top, float(np.max(slip)))
    t = first.t
    ax_angles.step(t, first.target_used[:, 1], "k", lw=0.8, where="post", label="set points")
    ax_angles.step(t, first.target_used[:, 2], "k--", lw=0.8, where="post")
    ax_rho.step(t, first.target_used[:, 0], "k", lw=0.8, where="post", label="set point")
    servo_limit = first.undercarriage.steer_servo.max_rate
    ax_rate.axhline(steer_rate_limit, color="k", lw=0.8, ls="--", label="max_steer_rate")
    ax_rate.axhline(servo_limit, color="tab:orange", lw=0.9, ls="-.", label="servo max_rate")
    ax_slip.axhline(SLIP_LINE_MM_S, color="k", lw=0.8, ls="--", label="10 mm/s")

    ax_plane.set(xlim=(-math.pi, math.pi), ylim=(-math.pi / 2, math.pi / 2))
    ax_plane.set(xlabel="phi [rad]", ylabel="theta [rad]", title="ICM paths over the zones")
    ax_plane.legend(loc="lower left", fontsize=8)
    ax_angles.set(ylabel="phi, theta [rad]")
    ax_angles.legend(fontsize=7, ncol=2, loc="best")
    ax_rho.set(ylabel="rho [m/s]")
    ax_rho.legend(fontsize=7)
    ax_rate.set(ylabel="|steering rate| [rad/s]")
    ax_rate.set_ylim(0, 1.08 * max(top, steer_rate_limit, servo_limit, 1.0))
    ax_rate.legend(fontsize=7, ncol=2)
    ax_slip.set(xlabel="t [s]", ylabel="slip residual [mm/s]")
    ax_slip.set_ylim(0, 1.08 * max(slip_top, SLIP_LINE_MM_S))
    ax_slip.legend(fontsize=7)
    for ax in (ax_angles, ax_rho, ax_rate, ax_slip):
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    kwargs: dict[str, Any] = {"dpi": 110}
    fig.savefig(str(path), **kwargs)
    plt.close(fig)
