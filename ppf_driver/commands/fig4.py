"""`ppf-driver fig4`: the steering rate an ICM motion demands over the (phi, theta) plane.

The paper's Fig. 4: at every ICM direction (phi, theta), the largest steering rate any wheel
needs when the ICM moves at `--speed` rad/s in the (phi, theta) plane (worst direction), on a
log colour scale, with the contour where it reaches the wheel modules' steering-rate limit and
the singular points (the ICM on a steering axis) marked. matplotlib is imported only here.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ppf_driver.core import Undercarriage, required_steer_rate, singular_points
from ppf_driver.core.validation import FloatArray

HELP = "plot the steering rate an ICM motion demands over the (phi, theta) plane (paper Fig. 4)"

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Fig4Field:
    """The plotted field. phi: (n_phi,) rad, theta: (n_theta,) rad, rate: (n_theta, n_phi)
    rad/s (inf exactly on a singular point), limits: contour levels (rad/s)."""

    phi: FloatArray
    theta: FloatArray
    rate: FloatArray
    limits: tuple[float, ...]
    speed: float

    def share_above(self, limit: float) -> float:
        """Share of the grid cells (uniform in phi and theta) where rate > limit."""
        return float(np.mean(self.rate > limit))


def compute_field(
    undercarriage: Undercarriage,
    speed: float,
    *,
    n_phi: int = 721,
    n_theta: int = 361,
    limits: tuple[float, ...] | None = None,
) -> Fig4Field:
    """Required steering rate (rad/s) on a regular (phi, theta) grid for ICM speed `speed`."""
    if n_phi < 2 or n_theta < 2:
        raise ValueError(f"n_phi, n_theta: need at least 2 each, got {n_phi}, {n_theta}")
    phi = np.linspace(-math.pi, math.pi, n_phi)
    theta = np.linspace(-math.pi / 2, math.pi / 2, n_theta)
    rate = required_steer_rate(undercarriage, phi[None, :], theta[:, None], speed)
    chosen = (undercarriage.max_steer_rate,) if limits is None else tuple(limits)
    return Fig4Field(phi=phi, theta=theta, rate=rate, limits=chosen, speed=float(speed))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--out", required=True, type=Path, metavar="FILE.png", help="PNG file to write"
    )
    parser.add_argument(
        "--speed",
        type=float,
        default=math.pi,
        metavar="RAD_S",
        help="ICM speed in the (phi, theta) plane, rad/s (default: pi, the paper's v_max)",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="FILE",
        help="TOML file with an [undercarriage] table (default: Care-O-bot 3)",
    )
    parser.add_argument(
        "--limit",
        type=float,
        action="append",
        default=None,
        metavar="RAD_S",
        help="steering-rate limit contour(s), repeatable (default: the base's max_steer_rate)",
    )
    parser.add_argument(
        "--resolution",
        type=int,
        default=721,
        metavar="N",
        help="grid points along phi (theta gets N//2 + 1); default 721",
    )
    parser.add_argument("--dpi", type=int, default=150)


def run(args: argparse.Namespace) -> int:
    try:
        from matplotlib.colors import LogNorm
        from matplotlib.figure import Figure
    except ImportError:
        print("ppf-driver fig4: needs matplotlib: pip install 'ppf-driver[plot]'", file=sys.stderr)
        return 2
    from ppf_driver.config_file import load_undercarriage

    try:
        base = (
            Undercarriage.care_o_bot_3() if args.config is None else load_undercarriage(args.config)
        )
        if not (math.isfinite(args.speed) and args.speed > 0):
            raise ValueError(f"--speed: must be a finite number > 0, got {args.speed!r}")
        limits = None if args.limit is None else tuple(args.limit)
        if limits is not None and not all(math.isfinite(v) and v > 0 for v in limits):
            raise ValueError(f"--limit: every limit must be a finite number > 0, got {limits}")
        field = compute_field(
            base,
            args.speed,
            n_phi=args.resolution,
            n_theta=args.resolution // 2 + 1,
            limits=limits,
        )
    except (ValueError, OSError) as err:
        print(f"ppf-driver fig4: {err}", file=sys.stderr)
        return 2

    points = singular_points(base)
    finite = field.rate[np.isfinite(field.rate)]
    vmin = max(float(np.min(finite)), 1e-3)
    vmax = max(10.0 * max(field.limits), float(vmin) * 10.0)
    shown = np.clip(np.where(np.isfinite(field.rate), field.rate, vmax), vmin, vmax)

    fig = Figure(figsize=(8.0, 4.6), layout="constrained")
    ax = fig.add_subplot()
    mesh = ax.pcolormesh(
        field.phi,
        field.theta,
        shown,
        norm=LogNorm(vmin=vmin, vmax=vmax),
        cmap="viridis",
        shading="auto",
        rasterized=True,
    )
    colours = ("white", "orange", "magenta", "cyan")
    styles = ("solid", "dashed", "dotted", "dashdot")
    for k, level in enumerate(sorted(field.limits)):
        ax.contour(
            field.phi,
            field.theta,
            shown,
            levels=[level],
            colors=colours[k % len(colours)],
            linestyles=styles[k % len(styles)],
            linewidths=1.2,
        )
        ax.plot(
            [],
            [],
            color=colours[k % len(colours)],
            linestyle=styles[k % len(styles)],
            label=f"limit {level:.4g} rad/s",
        )
    ax.plot(
        points[:, 0], points[:, 1], "x", color="red", markersize=8, mew=2, label="singular points"
    )
    for i, (p, t) in enumerate(points):
        ax.annotate(
            f"W{i // 2 + 1}",
            (p, t),
            textcoords="offset points",
            xytext=(5, 5),
            color="red",
            fontsize=8,
        )
    ax.set_xlim(-math.pi, math.pi)
    ax.set_ylim(-math.pi / 2, math.pi / 2)
    ax.set_xlabel("phi (rad)")
    ax.set_ylabel("theta (rad)")
    ax.set_title(
        f"Required steering rate, ICM speed {field.speed:.3g} rad/s ({base.name})", fontsize=10
    )
    ax.legend(loc="lower left", fontsize=8, framealpha=0.8)
    fig.colorbar(mesh, ax=ax, label="max steering rate over wheels and directions (rad/s)")

    out = Path(args.out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=args.dpi)
    except OSError as err:
        print(f"ppf-driver fig4: cannot write {out}: {err}", file=sys.stderr)
        return 2
    for level in field.limits:
        print(
            f"share of the (phi, theta) grid above {level:.4g} rad/s: "
            f"{100.0 * field.share_above(level):.2f} %"
        )
    print(f"wrote {out}")
    return 0
