"""Tune PF, classic PF, MPC and PPF with the same budget on training sequences; report on
held-out sequences the tuning never saw (fig5 among them). Issue 14's protocol.

Protocol (`testkit/tuning.py` defines the sequences, the score and the slip metric):
- training: TRAIN_COUNT seeded random 4-target sequences (seed TRAIN_SEED), targets outside
  the zones, 3 s holds, closed loop at 50 Hz with the wheel-module plant;
- budget: BUDGET settings per controller (the same for all four), each run on every training
  sequence: the first is the controller's current default, the rest drawn by a seeded random
  search over the controller's own parameters (ranges below, log-uniform where marked);
- choice: the setting with the smallest total training score (a move scores its settle time,
  or the hold if it does not settle, violates the steering-rate limit or comes closer than
  0.5 to a singular point);
- held out: HELDOUT_COUNT sequences of another seed (HELDOUT_SEED) and fig5, each controller
  at its chosen setting; the table is printed (markdown) and written to results/.

Every published gain (k_p, the zones, m, the rho law, horizon 32, 4 iterations) stays fixed
and shared. PF and classic PF have no parameter of their own: they are tuned over their
friction k_v and v_max (copies for their runs only; the shared defaults stay the published
ones, the tuned values are in tune_summary.json and in the table).

    .venv/bin/python benchmarks/tune_controllers.py            # writes benchmarks/results/
    .venv/bin/python benchmarks/tune_controllers.py --budget 4 --train 2 --heldout 2 --quick
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import multiprocessing
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # testkit

from ppf_driver.core import Undercarriage
from ppf_driver.core.controllers import ControllerKind, ControllerParams
from ppf_driver.sim.closed_loop import simulate
from ppf_driver.sim.scenarios import fig5
from testkit.tuning import run_figures, sequences

RESULTS = Path(__file__).resolve().parent / "results"
TRAIN_SEED, HELDOUT_SEED = 1, 2
TRAIN_COUNT, HELDOUT_COUNT, BUDGET = 4, 8, 12
KINDS = ("pf-classic", "pf", "mpc", "ppf")

#: Per controller: key -> (low, high, log-uniform?)
SPACES: dict[str, dict[str, tuple[float, float, bool]]] = {
    "ppf": {"alpha": (0.1, 1.0, True), "r": (0.01, 3.0, True)},
    "mpc": {
        "mpc_alpha": (0.1, 1.0, True),
        "mpc_r": (0.01, 3.0, True),
        "k_v_star": (1.0, 1000.0, True),
    },
    "pf": {"k_v": (2.0, 8.0, True), "v_max": (math.pi / 2, math.pi, False)},
    "pf-classic": {"k_v": (2.0, 8.0, True), "v_max": (math.pi / 2, math.pi, False)},
}


def settings(kind: str, budget: int, seed: int) -> list[dict[str, float]]:
    """The default first, then budget-1 distinct random draws (seeded per controller)."""
    space = SPACES[kind]
    default = ControllerParams().to_toml_table()
    out = [{k: float(default[k]) for k in space}]
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    while len(out) < budget:
        draw = {}
        for key, (lo, hi, log) in space.items():
            x = rng.uniform(math.log(lo), math.log(hi)) if log else rng.uniform(lo, hi)
            draw[key] = float(round(math.exp(x) if log else x, 4))
        if draw not in out:  # the default may be an earlier run's draw: no setting twice
            out.append(draw)
    return out


def evaluate(job: tuple[str, dict[str, float], str, int]) -> dict[str, Any]:
    """One closed-loop run: controller, setting, sequence ("fig5" or seed-index)."""
    kind_name, changes, seq_name, index = job
    np.seterr(all="ignore")
    logging.getLogger("ppf_driver").setLevel(logging.ERROR)
    uc = Undercarriage.care_o_bot_3()
    params = ControllerParams().replace(**changes)
    scenario = fig5() if seq_name == "fig5" else sequences(int(seq_name), index + 1, uc)[index]
    trace = simulate(scenario, ControllerKind(kind_name), params, uc)
    fig = run_figures(trace, uc, params)
    return {
        "controller": kind_name,
        "setting": json.dumps(changes, sort_keys=True),
        "sequence": scenario.name,
        **fig.__dict__,
    }


def fmt(x: Any) -> str:
    return f"{x:.4g}" if isinstance(x, float) else str(x)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=int, default=BUDGET)
    parser.add_argument("--train", type=int, default=TRAIN_COUNT)
    parser.add_argument("--heldout", type=int, default=HELDOUT_COUNT)
    parser.add_argument("--quick", action="store_true", help="write nothing")
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    train_jobs = [
        (kind, s, str(TRAIN_SEED), i)
        for kind in KINDS
        for s in settings(kind, args.budget, TRAIN_SEED)
        for i in range(args.train)
    ]
    with multiprocessing.Pool(args.jobs) as pool:
        train_rows = pool.map(evaluate, train_jobs, chunksize=1)
        chosen: dict[str, dict[str, Any]] = {}
        for kind in KINDS:
            mine = [r for r in train_rows if r["controller"] == kind]
            totals: dict[str, float] = {}
            for r in mine:
                totals[r["setting"]] = totals.get(r["setting"], 0.0) + r["score"]
            best = min(totals, key=lambda k: totals[k])
            chosen[kind] = {**json.loads(best), "train_score": round(totals[best], 3)}
            print(f"{kind}: {len(mine)} training runs, chosen {chosen[kind]}", file=sys.stderr)
        held_jobs = [
            (kind, {k: v for k, v in chosen[kind].items() if k != "train_score"}, seq, i)
            for kind in KINDS
            for seq, i in [("fig5", 0), *((str(HELDOUT_SEED), i) for i in range(args.heldout))]
        ]
        held_rows = pool.map(evaluate, held_jobs, chunksize=1)
    elapsed = time.perf_counter() - start
    table = heldout_table(held_rows)
    print(table)
    print(f"{len(train_rows)} training + {len(held_rows)} held-out runs in {elapsed:.0f} s")
    if not args.quick:
        RESULTS.mkdir(parents=True, exist_ok=True)
        for name, rows in (("tune_train.csv", train_rows), ("tune_heldout.csv", held_rows)):
            with (RESULTS / name).open("w", newline="", encoding="utf-8") as f:
                writer = csv.DictWriter(f, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows({k: fmt(v) for k, v in r.items()} for r in rows)
        summary = {
            "protocol": {
                "train_seed": TRAIN_SEED,
                "train_sequences": args.train,
                "heldout_seed": HELDOUT_SEED,
                "heldout_sequences": args.heldout,
                "budget_settings_per_controller": args.budget,
                "runs_per_controller": args.budget * args.train,
            },
            "runs": len(train_rows) + len(held_rows),
            "seconds": round(elapsed, 1),
            "chosen": chosen,
        }
        (RESULTS / "tune_summary.json").write_text(
            json.dumps(summary, indent=2, sort_keys=True) + "\n", encoding="utf-8"
        )
        (RESULTS / "tune_heldout.md").write_text(table + "\n", encoding="utf-8")
    return 0


def heldout_table(rows: list[dict[str, Any]]) -> str:
    """Markdown: per controller, over all held-out runs and fig5 alone."""
    head = (
        "| controller | set | unsettled targets | settle time sum (s) | peak demand (rad/s) "
        "| moves over limit | moves with r_j < 0.5 | min r_j | reversals "
        "| slip mean / peak (m/s) |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for kind in KINDS:
        mine = [r for r in rows if r["controller"] == kind]
        for label, pick in (
            ("held-out (all)", mine),
            ("fig5", [r for r in mine if r["sequence"] == "fig5"]),
        ):
            moves = sum(r["moves"] for r in pick)
            lines.append(
                f"| {kind} | {label} | {sum(r['unsettled'] for r in pick)} / {moves} "
                f"| {sum(r['settle_sum'] for r in pick):.2f} "
                f"| {max(r['peak_demand'] for r in pick):.1f} "
                f"| {sum(r['violating'] for r in pick)} "
                f"| {sum(r['too_close'] for r in pick)} "
                f"| {min(r['min_zone_distance'] for r in pick):.2f} "
                f"| {sum(r['reversals'] for r in pick)} "
                f"| {np.mean([r['slip_mean'] for r in pick]):.3f} / "
                f"{max(r['slip_peak'] for r in pick):.3f} |"
            )
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
