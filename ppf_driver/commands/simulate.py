"""`ppf-driver simulate`: the closed-loop kinematic simulation without CAN (Fig. 5 study)."""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from ppf_driver.config_file import read_toml
from ppf_driver.errors import ConfigError

if TYPE_CHECKING:
    from ppf_driver.core import Undercarriage
    from ppf_driver.core.controllers import ControllerParams

HELP = "closed-loop kinematic simulation without CAN (studies, the paper's Fig. 5)"

SCENARIO_NAMES = ("fig5", "reversal-seam")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", choices=SCENARIO_NAMES, default="fig5")
    parser.add_argument("--controller", choices=["pf", "pf-classic", "mpc", "ppf"], default="ppf")
    parser.add_argument("--trace", type=Path, help="write the trace CSV here")
    parser.add_argument("--plot", type=Path, help="write a PNG of the run here (matplotlib)")
    parser.add_argument(
        "--config",
        type=Path,
        help="TOML file with optional [undercarriage] and [controller] tables",
    )
    parser.add_argument(
        "--targets",
        type=Path,
        help="CSV of your own targets: header duration,vx,vy,wz (twist targets, antipode "
        "choice on) or duration,rho,phi,theta (ICM targets); one target per row",
    )
    parser.add_argument("--hold", type=float, help="fig5: seconds each target is held (3)")
    parser.add_argument(
        "--rate",
        type=float,
        help="loop rate of the closed loop (Hz, 25..500; default 50); the prediction step h "
        "follows it (h = 1/rate)",
    )
    parser.add_argument(
        "--compare",
        action="store_true",
        help="plot all three controllers over each other (the trace stays --controller's)",
    )


def _load(path: Path | None) -> tuple[Undercarriage, ControllerParams]:
    from ppf_driver.core import Undercarriage
    from ppf_driver.core.controllers import ControllerParams

    if path is None:
        return Undercarriage.care_o_bot_3(), ControllerParams()
    data = read_toml(path)
    try:
        uc = (
            Undercarriage.from_toml_table(data["undercarriage"], where=f"{path}: undercarriage")
            if "undercarriage" in data
            else Undercarriage.care_o_bot_3()
        )
        params = ControllerParams.from_toml_table(
            data.get("controller", {}), where=f"{path}: controller"
        )
    except ValueError as err:
        raise ConfigError(str(err)) from err
    return uc, params


def _sets_h(path: Path | None) -> bool:
    if path is None:
        return False
    table = read_toml(path).get("controller", {})
    return isinstance(table, dict) and "h" in table


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ppf_driver.core.controllers import ControllerKind, ZoneField
    from ppf_driver.sim.closed_loop import simulate, trace_header, trace_rows
    from ppf_driver.sim.metrics import section_metrics, total_metrics
    from ppf_driver.sim.plant import PlantParams
    from ppf_driver.sim.scenarios import fig5, scenario_by_name

    if args.plot is not None:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            print(
                "ppf-driver simulate: --plot needs matplotlib: pip install 'ppf-driver[plot]'",
                file=sys.stderr,
            )
            return 2
    try:
        uc, params = _load(args.config)
    except ConfigError as err:
        print(f"ppf-driver simulate: {err}")
        return 2
    if args.hold is not None and not (args.hold > 0):
        print(f"ppf-driver simulate: --hold must be > 0, got {args.hold}")
        return 2
    rate = 50.0 if args.rate is None else args.rate
    if not (25.0 <= rate <= 500.0):
        print(f"ppf-driver simulate: --rate must be in [25, 500] Hz, got {rate}")
        return 2
    dt = 1.0 / rate
    if abs(params.h - dt) > 1e-9 * dt and _sets_h(args.config):
        print(
            f"ppf-driver simulate: {args.config}: controller.h = {params.h!r} differs from "
            f"the control period {dt:g} s (--rate {rate:g}); omit h, it follows the rate"
        )
        return 2
    params = params.replace(h=dt)  # the prediction step follows the rate; in range
    plant = PlantParams.for_period(dt)
    if args.targets is not None:
        from ppf_driver.sim.targets import TargetsError, scenario_from_csv

        try:
            scenario = scenario_from_csv(args.targets)
        except TargetsError as err:
            print(f"ppf-driver simulate: --targets: {err}")
            return 2
    elif args.scenario == "fig5" and args.hold is not None:
        scenario = fig5(hold=args.hold)
    else:
        scenario = scenario_by_name(args.scenario, uc.d_max)
    kind = ControllerKind(args.controller)
    trace = simulate(scenario, kind, params, uc, plant, dt)
    if args.trace is not None:
        with args.trace.open("w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(trace_header(uc.num_wheels))
            writer.writerows(trace_rows(trace).tolist())
    zones = ZoneField.for_undercarriage(uc, params)
    metrics = section_metrics(trace, zones, uc.max_steer_rate)
    skip = ("a",) if scenario.name == "fig5" else ()
    print(f"{scenario.name} / {kind.value}: {scenario.description}")
    slip = trace.slip_residual
    print(
        f"measured wheels: slip residual p99 {1000 * float(np.percentile(slip, 99)):.1f} mm/s, "
        f"max {1000 * float(np.max(slip)):.1f} mm/s; max |steering rate| "
        f"{float(np.max(np.abs(trace.steer_rate_meas))):.2f} rad/s "
        f"(servo max_rate {uc.steer_servo.max_rate})"
    )
    print(
        f"{'section':<12} {'settle_s':>8} {'peak_rate':>9} {'over_lim':>8} {'min_r':>6} {'rev':>4}"
    )
    for m in [*metrics, total_metrics(metrics, skip)]:
        print(
            f"{m.section:<12} {m.settle_time:>8.2f} {m.peak_steer_rate:>9.2f} "
            f"{m.over_limit_share:>8.3f} {m.min_zone_distance:>6.2f} {m.reversals:>4d}"
        )
    if args.plot is not None:
        from ppf_driver.sim.plot import plot_traces

        traces = {kind.value: trace}
        if args.compare:
            traces = {k.value: simulate(scenario, k, params, uc, plant, dt) for k in ControllerKind}
        plot_traces(
            traces,
            zones,
            uc.max_steer_rate,
            args.plot,
            title=f"{scenario.name}: {', '.join(traces)}",
        )
    return 0
