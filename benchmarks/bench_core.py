"""Profile of one BaseController cycle (the pure control core), numpy and compiled backends.

A seeded twist sequence (a slow circle with turning, plus reversals and turns on the spot
every few seconds, so the ICM crosses the plane and passes zones) runs through
`BaseController.step` at the loop rate, the measured steering angles following the
servo's command one cycle late (an ideal servo with a one-cycle transport delay). CPU time
is time.thread_time_ns of this thread, per call.

1. Breakdown: every part the cycle calls is wrapped in the module namespace of
   base_controller (and the PPF controller and rho law on the instance; on the compiled
   backend the cycle is one kernel call, `compiled.service_cycle_k`, wrapped in its module), and
   its exclusive time per cycle is printed; "cycle glue" is what step_icm (compiled: step)
   spends outside them. Each wrapped call adds about 0.3-0.6 us (the timer line estimates it).
2. PPF step: the (p, v, p_cmd) inputs of the numpy run replayed on a fresh numpy
   PpfController, a fresh CompiledPpfController, and the compiled floor: the kernel of the
   recurrences (`compiled.ppf_iterate`) called directly on prepared arrays. Ratios to the
   floor are from this one run.
3. Whole cycle per backend (no wrappers), and the start-up of a compiled BaseController in
   a fresh interpreter: with an empty numba cache (the first start after an install) and
   again with the cache it left.

    .venv/bin/python benchmarks/bench_core.py [--rate 200] [--cycles 3000] [--no-startup]
"""

from __future__ import annotations

import argparse
import functools
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ppf_driver.core.base_controller import BaseController
from ppf_driver.core.controllers import ControllerBackend, ControllerParams
from ppf_driver.core.undercarriage import Undercarriage


def twist_sequence(rate: float, cycles: int, seed: int = 7) -> np.ndarray:
    """(cycles, 3) target twists: a circle with turning, reversals and turns on the spot."""
    rng = np.random.default_rng(seed)
    t = np.arange(cycles) / rate
    out = np.stack([0.4 * np.cos(0.5 * t), 0.4 * np.sin(0.5 * t), 0.3 * np.sin(0.2 * t)], -1)
    section = (t // 3.0).astype(int)
    kinds = rng.integers(0, 3, size=section.max() + 1)
    for s, kind in enumerate(kinds):
        rows = section == s
        if kind == 1:
            out[rows] *= -1.0  # a reversal
        elif kind == 2:
            out[rows] = [0.0, 0.0, 0.8]  # on the spot
    return out


class Timer:
    """Exclusive thread CPU (ns) per named part, summed per cycle."""

    def __init__(self) -> None:
        self.stack: list[list[int]] = []
        self.current: dict[str, int] = {}
        self.cycles: list[dict[str, int]] = []
        self.calls = 0

    def wrap(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        clock = time.thread_time_ns

        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            frame = [clock(), 0]
            self.stack.append(frame)
            try:
                return fn(*args, **kwargs)
            finally:
                total = clock() - frame[0]
                self.stack.pop()
                self.current[name] = self.current.get(name, 0) + total - frame[1]
                if self.stack:
                    self.stack[-1][1] += total
                self.calls += 1

        return timed


#: (module attribute in base_controller, part) wrapped for the breakdown.
PARTS = [
    ("icm_from_twist", "kinematics: icm_from_twist"),
    ("nearer_antipode", "kinematics: nearer_antipode"),
    ("twist_from_icm", "kinematics: twist_from_icm"),
    ("steer_rate_jacobian", "kinematics: steer_rate_jacobian"),
    ("mid_step_jacobian", "limits: mid_step_jacobian"),
    ("wheel_states_from_twist", "kinematics: wheel_states_from_twist"),
    ("steer_servo_step", "wheel modules: steer_servo_step"),
    ("servo_feedback_change", "wheel modules: servo_feedback_change"),
    ("lateral_slip", "wheel modules: lateral_slip"),
    ("rolling_for_headings", "wheel modules: rolling_for_headings"),
    ("desaturation_scale", "wheel modules: desaturation_scale"),
    ("drive_rates_from_rolling", "wheel modules: drive_rates_from_rolling"),
    ("rho_rate_limit", "limits: rho_rate_limit"),
    ("icm_velocity_bounds", "limits: icm_velocity_bounds"),
    ("curvature_speed_cap", "limits: curvature_speed_cap"),
    ("project_velocity", "limits: project_velocity"),
    ("icm_fit", "agreement: icm_fit"),
    ("icm_disagreement", "agreement: icm_disagreement"),
    ("wrap_angle", "angles: wrap_angle"),
    ("as_finite_array", "validation: as_finite_array"),
]


#: (attribute of ppf_driver.core.compiled, part): the compiled cycle's kernels.
KERNELS = [
    ("service_cycle_k", "compiled cycle (PPF, limits, wheels, fit)"),
    ("cycle_tail_k", "compiled cycle after a Python controller"),
]


def make_controller(uc: Undercarriage, rate: float, backend: ControllerBackend) -> BaseController:
    return BaseController(uc, ControllerParams(h=1.0 / rate, backend=backend))


def run_cycles(
    ctl: BaseController, twists: np.ndarray, rate: float, record: list[Any] | None = None
) -> np.ndarray:
    """Run the sequence; returns the CPU ns of each step call."""
    dt = 1.0 / rate
    uc = ctl.undercarriage
    meas = uc.neutral_steer.copy()
    ctl.reset(meas)
    cmd_rate = np.zeros(uc.num_wheels)
    out = np.empty(len(twists))
    clock = time.thread_time_ns
    if record is not None:
        inner = ctl.controller.step

        def recording(p: np.ndarray, v: np.ndarray, p_cmd: np.ndarray) -> Any:
            record.append((p.copy(), v.copy(), np.array(p_cmd)))
            return inner(p, v, p_cmd)

        ctl.controller.step = recording  # type: ignore[method-assign]
    for i, twist in enumerate(twists):
        t0 = clock()
        cmd = ctl.step(twist, meas, dt)
        out[i] = clock() - t0
        meas = meas + dt * cmd_rate  # the last command, one cycle late
        cmd_rate = cmd.steer_rate_cmd
    return out


def breakdown(
    uc: Undercarriage, rate: float, twists: np.ndarray, backend: ControllerBackend
) -> dict:
    import ppf_driver.core.base_controller as bc

    ctl = make_controller(uc, rate, backend)
    saved_kernels: dict[str, Any] = {}
    if backend is ControllerBackend.COMPILED:
        from ppf_driver.core import compiled
    timer = Timer()
    saved = {name: getattr(bc, name) for name, _ in PARTS if hasattr(bc, name)}
    try:
        for name, part in PARTS:
            if name in saved:
                setattr(bc, name, timer.wrap(part, saved[name]))
        ctl.controller.step = timer.wrap("controller: PPF step", ctl.controller.step)  # type: ignore[method-assign]
        ctl.rho_law.step = timer.wrap("controller: rho law", ctl.rho_law.step)  # type: ignore[method-assign]
        if backend is ControllerBackend.COMPILED:
            # one kernel call per cycle: the PPF step and everything after it
            for name, part in KERNELS:
                saved_kernels[name] = getattr(compiled, name)
                setattr(compiled, name, timer.wrap(part, saved_kernels[name]))
            glue = timer.wrap("cycle glue", ctl.step)
            ctl.step = glue  # type: ignore[method-assign]
        else:
            glue = timer.wrap("cycle glue", ctl.step_icm)
            ctl.step_icm = glue  # type: ignore[method-assign]
        dt = 1.0 / rate
        meas = uc.neutral_steer.copy()
        ctl.reset(meas)
        cmd_rate = np.zeros(uc.num_wheels)
        for twist in twists:
            cmd = ctl.step(twist, meas, dt)
            meas = meas + dt * cmd_rate
            cmd_rate = cmd.steer_rate_cmd
            timer.cycles.append(timer.current)
            timer.current = {}
    finally:
        for name, fn in saved.items():
            setattr(bc, name, fn)
        for name, fn in saved_kernels.items():
            setattr(compiled, name, fn)
    skip = len(twists) // 10
    cycles = timer.cycles[skip:]
    names = sorted({k for c in cycles for k in c})
    parts = {n: np.array([c.get(n, 0) for c in cycles], dtype=np.float64) / 1e3 for n in names}
    total = np.sum(list(parts.values()), axis=0)
    return {"parts": parts, "total": total, "calls": timer.calls / len(timer.cycles)}


def timer_overhead_ns(n: int = 20000) -> float:
    t = Timer()
    noop = t.wrap("x", lambda: None)
    plain: Callable[[], None] = lambda: None  # noqa: E731
    c0 = time.thread_time_ns()
    for _ in range(n):
        plain()
    c1 = time.thread_time_ns()
    for _ in range(n):
        noop()
    c2 = time.thread_time_ns()
    return ((c2 - c1) - (c1 - c0)) / n


def ppf_replay(uc: Undercarriage, rate: float, inputs: list[Any]) -> dict[str, np.ndarray]:
    """CPU us per call of the numpy step, the compiled step and the compiled floor."""
    from ppf_driver.core import compiled
    from ppf_driver.core.controllers import PpfController, ZoneField

    params = ControllerParams(h=1.0 / rate)
    zones = ZoneField.for_undercarriage(uc, params)
    numpy_ctl = PpfController(zones, params)
    comp_ctl = compiled.CompiledPpfController(zones, params)
    floor_ctl = compiled.CompiledPpfController(zones, params)
    c = floor_ctl
    n = params.horizon
    out_u, out_z, out_w = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    fixed = (
        c._tracking,
        c._p1,
        c._p2,
        c._v_all,
        zones.s_images_m2t,
        zones.s_images_sq,
        zones.s_images_one,
        zones.s_force_scale,
        zones.s_inv_ab,
        zones.s_ab,
        zones.s_ab2,
        float(c._period[0]),
        float(c._period[-1]),
        1.0 / zones.r_0,
        params.v_max * params.k_v,
        compiled.TRUST_SPEED_FACTOR * params.v_max,
        int(params.iterations),
        compiled.TRUST_HALVINGS,
    )
    kernel = compiled.ppf_iterate
    clock = time.thread_time_ns
    res: dict[str, list[float]] = {"numpy": [], "compiled": [], "floor": []}
    for p, v, p_cmd in inputs:
        t0 = clock()
        numpy_ctl.step(p, v, p_cmd)
        t1 = clock()
        comp_ctl.step(p, v, p_cmd)
        t2 = clock()
        # the floor: the recurrences alone, on the warm start the compiled step left
        kernel(comp_ctl._u, p, v, p_cmd, *fixed, out_u, out_z, out_w)
        t3 = clock()
        res["numpy"].append((t1 - t0) / 1e3)
        res["compiled"].append((t2 - t1) / 1e3)
        res["floor"].append((t3 - t2) / 1e3)
    return {k: np.array(v) for k, v in res.items()}


_STARTUP = """
import time
t0 = time.perf_counter()
from ppf_driver.core.base_controller import BaseController
from ppf_driver.core.controllers import ControllerBackend, ControllerParams
from ppf_driver.core.undercarriage import Undercarriage
t1 = time.perf_counter()
params = ControllerParams(h=0.005, backend=ControllerBackend.{b})
c = BaseController(Undercarriage.care_o_bot_3(), params)
t2 = time.perf_counter()
print(t1 - t0, t2 - t1, c.startup_compile_s)
"""


def startup(cache_dir: str) -> dict[str, tuple[float, float, float]]:
    """(import s, construct s, of which compile/load s): numpy, compiled with an empty
    cache, compiled again with that cache."""
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = {}
    for label, b in (
        ("numpy", "NUMPY"),
        ("compiled, empty cache", "COMPILED"),
        ("compiled, cached", "COMPILED"),
    ):
        proc = subprocess.run(
            [sys.executable, "-c", _STARTUP.format(b=b)],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        a, c, k = (float(x) for x in proc.stdout.split())
        out[label] = (a, c, k)
    return out


def stats(x: np.ndarray) -> str:
    return f"{x.mean():8.1f} {np.percentile(x, 50):8.1f} {np.percentile(x, 99):8.1f}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate", type=float, default=200.0, help="loop rate (Hz)")
    parser.add_argument("--cycles", type=int, default=3000)
    parser.add_argument("--no-startup", action="store_true", help="skip the start-up runs")
    args = parser.parse_args()
    uc = Undercarriage.care_o_bot_3()
    twists = twist_sequence(args.rate, args.cycles)
    skip = args.cycles // 10
    print(
        f"BaseController cycle at {args.rate:g} Hz, {args.cycles} cycles (first {skip} "
        f"left out), load {os.getloadavg()[0]:.2f}; thread CPU per cycle, us"
    )
    over = timer_overhead_ns()
    for backend in (ControllerBackend.NUMPY, ControllerBackend.COMPILED):
        b = breakdown(uc, args.rate, twists, backend)
        print(f"\n[{backend.value}] breakdown, exclusive per part")
        print(f"{'part':<40} {'mean':>8} {'p50':>8} {'p99':>8} {'share':>6}")
        total = b["total"].mean()
        for name, v in sorted(b["parts"].items(), key=lambda kv: -kv[1].mean()):
            print(f"{name:<40} {stats(v)} {100 * v.mean() / total:5.1f}%")
        print(f"{'whole cycle (wrapped)':<40} {stats(b['total'])}")
        print(
            f"{'  of which timer overhead (est.)':<40} {b['calls'] * over / 1e3:8.1f}"
            f"   ({b['calls']:.0f} timed calls x {over:.0f} ns)"
        )
    # whole cycles, no wrappers; the numpy run records the PPF inputs
    inputs: list[Any] = []
    whole = {}
    for backend in (ControllerBackend.NUMPY, ControllerBackend.COMPILED):
        ctl = make_controller(uc, args.rate, backend)
        rec = inputs if backend is ControllerBackend.NUMPY else None
        whole[backend.value] = run_cycles(ctl, twists, args.rate, rec)[skip:] / 1e3
    ppf = {k: v[skip:] for k, v in ppf_replay(uc, args.rate, inputs).items()}
    floor = ppf["floor"].mean()
    print(
        f"\nPPF step and whole cycle, us per call: {'mean':>8} {'p50':>8} {'p99':>8}"
        "  x floor (mean)"
    )
    rows = [
        ("PPF step, numpy", ppf["numpy"]),
        ("PPF step, compiled", ppf["compiled"]),
        ("compiled floor (ppf_iterate alone)", ppf["floor"]),
        ("BaseController cycle, numpy", whole["numpy"]),
        ("BaseController cycle, compiled", whole["compiled"]),
    ]
    for name, v in rows:
        print(f"{name:<38} {stats(v)}  {v.mean() / floor:6.2f}")
    print(f"cycle speed-up compiled/numpy: {whole['numpy'].mean() / whole['compiled'].mean():.2f}x")
    # the wheel-agreement monitor's slip residual (the service calls it once per cycle)
    rng = np.random.default_rng(3)
    states = rng.uniform(-3.0, 3.0, size=(2000, 3, uc.num_wheels))
    for backend in (ControllerBackend.NUMPY, ControllerBackend.COMPILED):
        ctl = make_controller(uc, args.rate, backend)
        times = np.empty(len(states))
        for i, (s, sr, dr) in enumerate(states):
            t0 = time.thread_time_ns()
            ctl.slip_residual(s, sr, dr)
            times[i] = (time.thread_time_ns() - t0) / 1e3
        print(f"{'slip residual, ' + backend.value:<38} {stats(times[200:])}")
    if not args.no_startup:
        with tempfile.TemporaryDirectory() as cache:
            s = startup(cache)
        print(
            "\nstart-up in a fresh interpreter (s): import core, construct BaseController "
            "(of which numba compile/load)"
        )
        for label, (a, c, k) in s.items():
            print(f"  {label:<24} {a:6.2f} {c:6.2f} ({k:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
