"""The dashboard's GUI panels: e-stop, ICM, status, EMCY log, live plots (uPlot).

Text panels are markdown rendered from a `Frame` by the pure ``*_markdown`` functions (unit
tested); `Panels.draw` only assigns content that changed, so an idle dashboard sends nothing.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import viser
import viser.uplot as uplot

from dashboard.model import Frame
from dashboard.shaping import IcmView, PlotSeries, StatusView

ICM_PANEL_TITLE = "ICM (instantaneous centre of motion)"
NO_TELEMETRY = "**NO TELEMETRY** from the service"
WAITING = "waiting for the service's telemetry (ppf/state)"

_COLOURS = ("#1f5fd6", "#7fa8f0", "#d62f1f", "#f09a8f", "#1a9a3a", "#8fd6a0")
_WHEEL_COLOURS = ("#1f5fd6", "#d62f1f", "#1a9a3a", "#b05fd6", "#d6a01f", "#1fb0d6")


def _fmt(value: float, unit: str = "", digits: int = 3) -> str:
    if not math.isfinite(value):
        return "n/a"
    return f"{value:+.{digits}f}{unit}"


def icm_markdown(icm: IcmView) -> str:
    """The ICM panel's text: state, target, horizon length, nearest zone."""
    rho, phi, theta = icm.state
    lines = [
        f"**{ICM_PANEL_TITLE}**",
        "",
        f"state: rho {_fmt(rho, ' m/s')}, phi {_fmt(phi, ' rad')}, theta {_fmt(theta, ' rad')}",
        "",
        f"target: rho {_fmt(icm.target[0], ' m/s')}, phi {_fmt(icm.target[1], ' rad')}, "
        f"theta {_fmt(icm.target[2], ' rad')}",
        "",
        f"predicted horizon: {icm.predicted.shape[0]} steps",
    ]
    z = icm.nearest_zone
    if z is not None:
        where = "INSIDE" if z.inside else "outside"
        lines += [
            "",
            f"nearest zone: {z.index + 1} (wheel {z.index // 2 + 1}), "
            f"r = {z.distance:.2f} ({where})",
        ]
    return "\n".join(lines)


#: The CAN controller states (hw.types.BusHealth values) in plain words.
BUS_WORDS = {
    "error active": "OK: the normal state of a healthy bus (CAN calls it 'error active')",
    "error warning": (
        "WARNING: the controller counts transmission errors but still sends "
        "('error warning'); check cabling if it stays"
    ),
    "error passive": (
        "DEGRADED: many errors, the controller may no longer signal them ('error passive'); "
        "check termination (120 ohm at both ends) and wiring"
    ),
    "bus off": (
        "OFF: the controller left the bus after too many errors ('bus off'); every motor is stopped"
    ),
    "unknown": "unknown: no state from the service yet",
}


def bus_words(bus: str) -> str:
    """The CAN bus state in plain words (the raw state if it is not a known one)."""
    return BUS_WORDS.get(bus, bus)


def _drives_summary(status: StatusView) -> str:
    if not status.drives:
        return "drives: no report yet"
    states = [row.state for row in status.drives]
    faults = [row for row in status.drives if row.fault]
    common = max(set(states), key=states.count)
    text = f"drives: {states.count(common)} of {len(states)} {common}"
    others = [f"{row.index + 1} {row.state}" for row in status.drives if row.state != common]
    if others:
        text += "; " + ", ".join(others)
    if faults:
        text += "; **FAULT** " + ", ".join(f"{row.index + 1}: {row.fault}" for row in faults)
    return text


def status_markdown(status: StatusView, telemetry_age: float, service_alive: bool | None) -> str:
    """The status panel's text (compact): service, e-stop, command, CAN bus, drives."""
    alive = {True: "alive", False: "GONE", None: "unknown"}[service_alive]
    estop = "**ENGAGED**" if status.estop else "released"
    age = "n/a" if not math.isfinite(status.command_age) else f"{status.command_age:.2f} s"
    lines = [
        f"service: {alive}; telemetry age {telemetry_age:.2f} s"
        if math.isfinite(telemetry_age)
        else f"service: {alive}; {NO_TELEMETRY}",
        "",
        f"e-stop: {estop}",
        "",
        f"command: {status.command_state}, age {age}, source {status.command_source or 'none'}"
        + (" (clamped)" if status.clamped else ""),
        "",
        f"CAN bus: {bus_words(status.bus)}",
        "",
        _drives_summary(status) + f"; desaturation {_fmt(status.desaturation, digits=2)}",
    ]
    return "\n".join(lines)


def drives_markdown(status: StatusView) -> str:
    """The drives panel: one row per drive, then the loop figures."""
    if not status.drives:
        return "no drive states yet (waiting for ppf/state)"
    lines = ["| drive | state | fault |", "|---|---|---|"]
    for row in status.drives:
        lines.append(f"| {row.index + 1} | {row.state} | {row.fault or '-'} |")
    loop = status.loop
    if loop:
        figures = ", ".join(
            f"{k} {v * 1e3:.2f} ms" if isinstance(v, float) else f"{k} {v}"
            for k, v in sorted(loop.items())
            if isinstance(v, int | float)
        )
        lines += ["", f"loop: {figures}"]
    return "\n".join(lines)


def emcy_markdown(lines: Sequence[str], shown: int = 12) -> str:
    if not lines:
        return "EMCY log: no faults"
    return "EMCY log (newest last):\n\n" + "\n\n".join(f"`{line}`" for line in lines[-shown:])


def _series(labels: Sequence[str], colours: Sequence[str]) -> tuple[uplot.Series, ...]:
    out: list[uplot.Series] = [uplot.Series(label="t (s)")]
    for i, label in enumerate(labels):
        dash = (6.0, 4.0) if ("meas" in label or "limit" in label) else None
        s = uplot.Series(label=label, stroke=colours[i % len(colours)], width=1.5)
        if dash is not None:
            s["dash"] = dash
        if "limit" in label:
            s["stroke"] = "#888888"
        out.append(s)
    return tuple(out)


class Panels:
    """GUI elements; e-stop callbacks run on viser's threads and publish at once."""

    def __init__(
        self,
        server: viser.ViserServer,
        plots: dict[str, PlotSeries],
        on_estop: Callable[[bool], None],
    ) -> None:
        gui = server.gui
        self._gui = gui
        self._on_estop = on_estop
        self.estop_button = gui.add_button("E-STOP", color="red", hint="stop the base and hold")
        self.release_button = gui.add_button("Release e-stop", color="gray")
        self.estop_button.on_click(lambda _e: self._on_estop(True))
        # A release may wait for the service's quiet window: off viser's callback thread.
        self.release_button.on_click(
            lambda _e: threading.Thread(
                target=self._on_estop, args=(False,), name="ppf-dashboard-release", daemon=True
            ).start()
        )
        self.estop_state = gui.add_markdown(f"e-stop: {WAITING}")
        self.release_note = gui.add_markdown("")
        # Order: what an operator needs first fits a 1400x900 window without scrolling (the
        # status lines, then the twist and steering plots); the details follow, folded.
        with gui.add_folder("Status"):
            self.status = gui.add_markdown(status_markdown(_EMPTY, math.inf, None))
        self.plots: dict[str, Any] = {}
        titles = {
            "twist": "Twist: commanded vs measured (m/s, rad/s)",
            "steer": "Steering rates vs limit (rad/s)",
            "jitter": "Loop jitter (ms)",
        }
        with gui.add_folder("Plots"):
            for key, series in plots.items():
                if key == "jitter":
                    continue
                self.plots[key] = self._add_plot(gui, key, series, titles.get(key, key))
        with gui.add_folder(ICM_PANEL_TITLE):
            self.icm = gui.add_markdown(f"**{ICM_PANEL_TITLE}**\n\n{WAITING}")
        with gui.add_folder("Drives and loop", expand_by_default=False):
            self.drives = gui.add_markdown(drives_markdown(_EMPTY))
            if "jitter" in plots:
                self.plots["jitter"] = self._add_plot(
                    gui, "jitter", plots["jitter"], titles["jitter"]
                )
        with gui.add_folder("EMCY log", expand_by_default=False):
            self.emcy = gui.add_markdown(emcy_markdown([]))
        self._content: dict[str, str] = {}

    @staticmethod
    def _add_plot(gui: Any, key: str, series: PlotSeries, title: str) -> Any:
        colours = _WHEEL_COLOURS if key == "steer" else _COLOURS
        return gui.add_uplot(
            data=tuple(np.zeros(1) for _ in range(len(series.labels) + 1)),
            series=_series(series.labels, colours),
            title=title,
            scales={"x": uplot.Scale(time=False, auto=True), "y": uplot.Scale(auto=True)},
            legend=uplot.Legend(show=True),
            aspect=2.2,
        )

    def _set(self, name: str, handle: Any, text: str) -> None:
        if self._content.get(name) != text:
            self._content[name] = text
            handle.content = text

    def draw_text(
        self,
        frame: Frame | None,
        telemetry_age: float,
        service_alive: bool | None,
        emcy_lines: Sequence[str],
    ) -> None:
        if frame is None:
            self._set("status", self.status, status_markdown(_EMPTY, math.inf, service_alive))
            return
        self._set("drives", self.drives, drives_markdown(frame.status))
        self._set("icm", self.icm, icm_markdown(frame.icm))
        self._set(
            "status", self.status, status_markdown(frame.status, telemetry_age, service_alive)
        )
        self._set("emcy", self.emcy, emcy_markdown(emcy_lines))
        estop = "**E-STOP ENGAGED**" if frame.status.estop else "e-stop released"
        self._set("estop", self.estop_state, estop)

    def draw_plots(self, plots: dict[str, PlotSeries]) -> None:
        for key, series in plots.items():
            data = series.data()
            if data[0].shape[0] < 2:
                continue
            handle = self.plots.get(key)
            if handle is not None and len(handle.data) == len(data):
                handle.data = data


_EMPTY = StatusView(
    t=math.nan,
    command_state="unknown",
    command_age=math.nan,
    command_source=None,
    estop=False,
    clamped=False,
    drives=(),
    bus="unknown",
    desaturation=math.nan,
)
