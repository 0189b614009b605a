"""The convergence matrix of issue 14: fig5 (3 s holds) with the horizon, the iteration count
or the loop rate changed from the defaults, one at a time; settle time per move, peak
steering-rate demand, max |theta|, smallest zone distance, descent stalls/divergences.

    .venv/bin/python benchmarks/bench_convergence.py [--controller ppf]

The same cases are tests (tests/unit/test_convergence.py); this prints them as a table.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # testkit

from ppf_driver.core import Undercarriage
from ppf_driver.core.controllers import ControllerKind
from testkit.convergence import CASES, MOVES, run_case, settled_all


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--controller", default="ppf", choices=[k.value for k in ControllerKind])
    args = parser.parse_args(argv)
    np.seterr(all="ignore")
    logging.getLogger("ppf_driver").setLevel(logging.ERROR)
    uc = Undercarriage.care_o_bot_3()
    kind = ControllerKind(args.controller)
    print(f"fig5, {kind.value}, 3 s holds; settle within 0.05 rad ('-' = not within the hold)")
    print(
        "| case | " + " | ".join(MOVES) + " | all settled | peak demand (rad/s) | max abs theta "
        "| min r_j | stalls | divergences | run (s) |"
    )
    print("|---" * (len(MOVES) + 8) + "|")
    for case in CASES:
        start = time.perf_counter()
        res = run_case(case, uc, kind)
        took = time.perf_counter() - start
        cells = [
            f"{t:.2f}" if np.isfinite(t) and t < res.hold else "-" for t in res.settle.values()
        ]
        print(
            f"| {case.name} | " + " | ".join(cells) + f" | {'yes' if settled_all(res) else 'NO'} "
            f"| {res.peak_steer_rate:.1f} | {res.max_abs_theta:.3f} | {res.min_zone_distance:.2f} "
            f"| {res.counters.get('stalls')} | {res.counters.get('divergences')} | {took:.1f} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
