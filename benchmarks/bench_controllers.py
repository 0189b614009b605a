"""Step timing: the vectorised PPF against a straightforward Python loop, in one run.

Both step on the same sequence of states (a closed-loop PPF Fig. 5 run, so the zones are
active) at horizon 32 with 4 iterations; the two are timed in alternating blocks so that load
from other processes hits both alike. Also: PF, MPC, and one whole BaseController cycle.

    .venv/bin/python benchmarks/bench_controllers.py            # prints the table
    .venv/bin/python benchmarks/bench_controllers.py --write    # also benchmarks/results/
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # testkit

from ppf_driver.core import Undercarriage
from ppf_driver.core.base_controller import BaseController
from ppf_driver.core.controllers import (
    ControllerKind,
    ControllerParams,
    IcmController,
    ZoneField,
    make_controller,
)
from ppf_driver.sim.timing import fig5_states, summarise, time_calls
from testkit.reference import LoopPpfController

RESULTS = Path(__file__).resolve().parent / "results" / "bench_controllers.json"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=4000, help="timed vectorised steps")
    parser.add_argument("--blocks", type=int, default=8, help="alternating blocks")
    parser.add_argument("--write", action="store_true", help=f"write {RESULTS.name}")
    args = parser.parse_args(argv)

    uc = Undercarriage.care_o_bot_3()
    params = ControllerParams().replace(horizon=32, iterations=4)
    zones = ZoneField.for_undercarriage(uc, params)
    p, v, target = fig5_states(params, uc)
    count = p.shape[0]

    fast = make_controller(ControllerKind.PPF, zones, params)
    loop = LoopPpfController(zones, params)
    fast_times: list[np.ndarray] = []
    loop_times: list[np.ndarray] = []
    per_block = max(args.samples // args.blocks, 10)
    for _ in range(args.blocks):
        fast_times.append(
            time_calls(
                lambda i: fast.step(p[i % count], v[i % count], target[i % count]), per_block, 10
            )
        )
        loop_times.append(
            time_calls(
                lambda i: loop.step(p[i % count], v[i % count], target[i % count]),
                max(per_block // 10, 10),
                2,
            )
        )
    rows = [
        summarise("ppf (vectorised)", 32, 4, np.concatenate(fast_times)),
        summarise("ppf (python loop)", 32, 4, np.concatenate(loop_times)),
    ]
    for kind in (ControllerKind.PF, ControllerKind.MPC):
        ctl = make_controller(kind, zones, params)

        def call(i: int, c: IcmController = ctl) -> object:
            return c.step(p[i % count], v[i % count], target[i % count])

        rows.append(summarise(kind.value, 32, 4, time_calls(call, args.samples)))
    base = BaseController(uc, params, ControllerKind.PPF)
    base.reset(np.zeros(uc.num_wheels))
    icm_targets = np.concatenate([np.full((count, 1), 0.5), target], axis=1)
    steer = np.zeros(uc.num_wheels)

    def cycle(i: int) -> object:
        return base.step_icm(icm_targets[i % count], steer, 0.02, choose_antipode=False)

    rows.append(
        summarise("ppf whole cycle (BaseController)", 32, 4, time_calls(cycle, args.samples))
    )

    ratio = rows[1].median_us / rows[0].median_us
    print(f"{'step':<34} {'N':>3} {'it':>3} {'samples':>7} {'median_us':>10} {'p99_us':>9}")
    for row in rows:
        print(
            f"{row.name:<34} {row.horizon:>3} {row.iterations:>3} {row.samples:>7} "
            f"{row.median_us:>10.1f} {row.p99_us:>9.1f}"
        )
    print(f"python loop / vectorised (median): {ratio:.1f}x")
    if args.write:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "rows": [r.as_dict() for r in rows],
            "loop_over_vectorised": round(ratio, 2),
        }
        RESULTS.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
