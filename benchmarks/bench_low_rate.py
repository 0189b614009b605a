"""Does rho reach the commanded speed at low loop rates? (the vcan VM tests run at 1-5 Hz)

The closed loop of `ppf_driver.sim` (BaseController -> wheel-module plant) driven with the twist
(0.2, 0, 0) m/s for `--seconds`, at each loop rate, with the configuration the vcan tests use
under emulation: the prediction step h held at 0.04 s below 25 Hz (as the service's
`_prediction_step` does) and the steering servo and rho law time-scaled by s = period / 20 ms
(virtual_mass and rho_mass x s^2, damping and rho_damping x s; tests/vcan/test_service_vcan.py),
and the ICM law (m x s^2, k_v x s) as the vcan tests do since 2026-12-20 (each rate runs with and
without that, column "ICM law scaled": without it the ICM rings below ~17 Hz, which the service
now refuses at start, `ppf_driver.core.stability`).
The wheels start at `--start` rad (0: already on the target ICM). Printed per rate: rho and the
mean rolling speed at the end, when rho first reached 90 % of the command, the largest |phi'|
of the commanded ICM and the smallest agreement speed scale (1.0: the slow-down never fired).

    .venv/bin/python benchmarks/bench_low_rate.py                 # wheels start at 0.3 rad
    .venv/bin/python benchmarks/bench_low_rate.py --start 0 --seconds 30
"""

from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from ppf_driver.core import Undercarriage
from ppf_driver.core.base_controller import BaseController
from ppf_driver.core.controllers import ControllerKind, ControllerParams
from ppf_driver.core.controllers.limits import MotionLimits
from ppf_driver.sim.plant import PlantParams, WheelModulePlant

RATES = (50.0, 25.0, 10.0, 5.0, 2.0, 1.0)
H_MAX = 0.04  # the longest tested prediction step (params RANGES["h"])
VX = 0.2


def scaled_setup(rate: float, icm_law: bool = True) -> tuple[Undercarriage, ControllerParams]:
    """The undercarriage and gains of the vcan tests at `rate` (Hz); icm_law=False leaves the
    ICM law unscaled, as the vcan tests did before 2026-12-20."""
    dt = 1.0 / rate
    s = max(1.0, dt / 0.02)
    table = Undercarriage.care_o_bot_3().to_toml_table()
    servo = dict(table["steer_servo"])
    servo["virtual_mass"] *= s**2
    servo["damping"] *= s
    table["steer_servo"] = servo
    uc = Undercarriage.from_toml_table(table)
    prm = ControllerParams()
    prm = prm.replace(
        h=min(dt, H_MAX), rho_mass=prm.rho_mass * s**2, rho_damping=prm.rho_damping * s
    )
    if icm_law:
        prm = prm.replace(m=prm.m * s**2, k_v=prm.k_v * s)
    return uc, prm


def run(rate: float, start: float, seconds: float, icm_law: bool = True) -> dict[str, float]:
    uc, prm = scaled_setup(rate, icm_law)
    dt = 1.0 / rate
    plant = WheelModulePlant(uc, PlantParams.for_period(dt), np.full(uc.num_wheels, start))
    ctl = BaseController(uc, prm, ControllerKind.PPF, MotionLimits.from_undercarriage(uc))
    ctl.reset(plant.measure().steer)
    reached, max_phi_rate, min_scale = math.nan, 0.0, 1.0
    rho = speed = 0.0
    for k in range(round(seconds / dt)):
        meas = plant.measure()
        cmd = ctl.step(np.array([VX, 0.0, 0.0]), meas.steer, dt)
        plant.advance(cmd.steer_rate_cmd, cmd.drive_rate_cmd, dt)
        rho = float(cmd.icm[0])
        speed = float(np.mean(cmd.rolling_cmd)) * uc.wheel_radius
        if math.isnan(reached) and rho >= 0.9 * VX:
            reached = k * dt
        max_phi_rate = max(max_phi_rate, abs(float(cmd.icm_rate[1])))
        min_scale = min(min_scale, cmd.agreement_scale)
    return {
        "rho": rho,
        "speed": speed,
        "reached": reached,
        "max_phi_rate": max_phi_rate,
        "min_scale": min_scale,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--start", type=float, default=0.3, help="start steering angle (rad)")
    parser.add_argument("--seconds", type=float, default=20.0, help="run time (s)")
    args = parser.parse_args(argv)
    print(
        f"twist ({VX}, 0, 0) m/s for {args.seconds:g} s, wheels from {args.start:g} rad, PPF, "
        "vcan-test scaling\n"
    )
    print(
        "| rate Hz | ICM law scaled | h s | rho end m/s | rolling end m/s | rho >= 90 % at s "
        "| max abs phi' rad/s | min agreement scale |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for rate in RATES:
        for icm_law in (False, True) if rate < 25 else (True,):
            r = run(rate, args.start, args.seconds, icm_law)
            reached = "-" if math.isnan(r["reached"]) else f"{r['reached']:.2f}"
            print(
                f"| {rate:g} | {'yes' if icm_law else 'no'} | {min(1.0 / rate, H_MAX):g} | "
                f"{r['rho']:.3f} | {r['speed']:.3f} | {reached} | {r['max_phi_rate']:.2f} | "
                f"{r['min_scale']:.3f} |"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
