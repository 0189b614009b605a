"""Do the measured wheels agree on one rigid motion? PF, MPC and PPF side by side.

Runs fig5, reversal-seam and ten seeded random twist sequences (`random_twists(seed)`,
seeds 1..10) in closed loop and computes from the trace's measured columns (steer_meas_i,
steer_rate_meas_i, drive_rate_meas_i; see `ppf_driver.core.slip`): the slip residual p99 and
share of steps above 20 mm/s, the steering inconsistency p99, the largest measured steering
rate against the servo's max_rate, and the settle time against the lower bound (great-circle
distance between consecutive targets / v_max, per section, summed).

    .venv/bin/python benchmarks/bench_wheel_agreement.py              # prints the tables
    .venv/bin/python benchmarks/bench_wheel_agreement.py --json FILE  # also raw figures
    .venv/bin/python benchmarks/bench_wheel_agreement.py --seeds 3    # fewer random runs
    .venv/bin/python benchmarks/bench_wheel_agreement.py --backend numpy  # ([controller] backend)
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from ppf_driver.core import Undercarriage
from ppf_driver.core.backend import resolve_backend
from ppf_driver.core.controllers import (
    ControllerBackend,
    ControllerKind,
    ControllerParams,
    ZoneField,
)
from ppf_driver.core.slip import INCONSISTENCY_CRITERION, SLIP_CRITERION
from ppf_driver.sim.closed_loop import simulate
from ppf_driver.sim.metrics import AgreementMetrics, agreement_metrics, section_metrics
from ppf_driver.sim.scenarios import Scenario, TargetKind, fig5, random_twists, reversal_seam

KINDS = (ControllerKind.PF, ControllerKind.MPC, ControllerKind.PPF)


def scenarios(seeds: int, uc: Undercarriage, params: ControllerParams) -> list[Scenario]:
    out = [fig5(), reversal_seam(d_max=uc.d_max)]
    out += [random_twists(seed, undercarriage=uc, params=params) for seed in range(1, seeds + 1)]
    return out


def run_one(
    scenario: Scenario, kind: ControllerKind, uc: Undercarriage, params: ControllerParams
) -> AgreementMetrics:
    trace = simulate(scenario, kind, params, uc)
    zones = ZoneField.for_undercarriage(uc, params)
    sections = section_metrics(trace, zones, uc.max_steer_rate)
    skip = ("a",) if scenario.name == "fig5" else ()
    return agreement_metrics(
        trace,
        scenario.name,
        sections,
        params.v_max,
        projective=scenario.kind is TargetKind.TWIST and scenario.choose_antipode,
        skip=skip,
    )


def _ms(x: float) -> str:
    return f"{1000 * x:.1f}"


def _s(x: float) -> str:
    return "-" if not math.isfinite(x) else f"{x:.2f}"


def table(results: dict[str, dict[str, AgreementMetrics]], limit: float) -> list[str]:
    """Markdown: one row per run, each cell PF / MPC / PPF."""
    names = [k.value for k in KINDS]
    head = [
        "run",
        "slip p99 mm/s",
        "steps > 20 mm/s",
        "incons. p99 rad",
        "max meas. rate rad/s",
        "settle s (commanded)",
        "settle s (measured)",
        "bound s",
    ]
    lines = [
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
        f"| (each cell: {' / '.join(n.upper() for n in names)}) |" + " |" * (len(head) - 1),
    ]
    runs = list(next(iter(results.values())))
    for run in runs:
        ms = [results[n][run] for n in names]
        cells = [
            run,
            " / ".join(_ms(m.slip_p99) for m in ms),
            " / ".join(f"{100 * m.slip_over_share:.0f} %" for m in ms),
            " / ".join(f"{m.inconsistency_p99:.3f}" for m in ms),
            " / ".join(
                f"{m.max_steer_rate_meas:.2f}" + ("!" if m.max_steer_rate_meas > limit else "")
                for m in ms
            ),
            " / ".join(_s(m.settle_time) for m in ms),
            " / ".join(_s(m.settle_measured) for m in ms),
            f"{ms[-1].lower_bound:.2f}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def summary(results: dict[str, dict[str, AgreementMetrics]], limit: float) -> list[str]:
    """Markdown: per controller, worst case over all runs and the criteria met."""
    lines = [
        "| controller | worst slip p99 mm/s | worst incons. p99 rad | max meas rate rad/s "
        "| fig5 settle s (commanded / measured) | time cost over its settled runs: settle - "
        "bound s (commanded / measured) | settled runs (meas.) | criteria met |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, per_run in results.items():
        ms = list(per_run.values())
        slip = max(m.slip_p99 for m in ms)
        inc = max(m.inconsistency_p99 for m in ms)
        rate = max(m.max_steer_rate_meas for m in ms)
        done = [m for m in ms if math.isfinite(m.settle_measured)]
        cost = sum(m.settle_time - m.lower_bound for m in done)
        cost_meas = sum(m.settle_measured - m.lower_bound for m in done)
        bound = sum(m.lower_bound for m in done)
        settled = len(done)
        ok = slip <= SLIP_CRITERION and inc <= INCONSISTENCY_CRITERION and rate <= limit + 1e-9
        fig = per_run["fig5"]
        lines.append(
            f"| {name.upper()} | {_ms(slip)} | {inc:.3f} | {rate:.2f} | "
            f"{_s(fig.settle_time)} / {_s(fig.settle_measured)} | {_s(cost)} / {_s(cost_meas)} "
            f"(bound {bound:.2f}) "
            f"| {settled} / {len(ms)} | {'yes' if ok else 'no'} |"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="random twist sequences (10)")
    parser.add_argument("--json", type=Path, help="write the raw figures here")
    parser.add_argument(
        "--backend",
        choices=[b.value for b in ControllerBackend],
        default=ControllerBackend.AUTO.value,
        help="the control core's backend, as [controller] backend (auto)",
    )
    args = parser.parse_args(argv)
    uc = Undercarriage.care_o_bot_3()
    params = ControllerParams(backend=ControllerBackend(args.backend))
    limit = min(uc.steer_servo.max_rate, uc.max_steer_rate)
    runs = scenarios(args.seeds, uc, params)
    results: dict[str, dict[str, AgreementMetrics]] = {}
    for kind in KINDS:
        results[kind.value] = {s.name: run_one(s, kind, uc, params) for s in runs}
    print(
        f"Wheel agreement, measured wheels ({len(runs)} runs; servo max_rate {limit} rad/s; "
        f"criteria: slip p99 <= {_ms(SLIP_CRITERION)} mm/s, inconsistency p99 <= "
        f"{INCONSISTENCY_CRITERION} rad, no measured rate over max_rate; backend "
        f"{args.backend} -> {resolve_backend(params.backend).value})\n"
    )
    print("\n".join(summary(results, limit)))
    print()
    print("\n".join(table(results, limit)))
    if args.json is not None:
        raw = {k: {r: m.as_dict() for r, m in v.items()} for k, v in results.items()}
        args.json.write_text(json.dumps(raw, indent=1, default=float), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
