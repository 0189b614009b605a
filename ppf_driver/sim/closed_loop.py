"""The closed loop without CAN: BaseController -> wheel-module plant -> delayed measurement.

Control period dt (20 ms); the commands of step k are computed from the measurement taken
`delay` (10 ms) earlier and held over the step.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ppf_driver.core import Undercarriage, icm_from_twist
from ppf_driver.core.base_controller import BaseController
from ppf_driver.core.controllers import ControllerKind, ControllerParams
from ppf_driver.core.controllers.limits import MotionLimits
from ppf_driver.core.slip import slip_fit
from ppf_driver.core.validation import FloatArray
from ppf_driver.sim.plant import PlantParams, WheelModulePlant
from ppf_driver.sim.scenarios import Scenario, TargetKind

CONTROL_PERIOD = 0.02


@dataclass(frozen=True)
class Trace:
    """One row per control step (T rows; M wheels). Angles rad, rates rad/s, speeds m/s.

    target (T, 3): rho, phi, theta of the section's target as given (ICM scenarios) or as
    icm_from_twist of it (twist scenarios, before the antipode choice); target_used (T, 3):
    after the antipode choice; icm, icm_rate, twist (T, 3): commanded; steer_target,
    steer_rate_demand, steer_rate_servo, drive_rate_cmd, steer_meas, steer_rate_meas,
    drive_rate_meas (T, M); section (T,) index into `sections`. `slip_residual` (T,) m/s:
    the RMS residual of the measured wheels' no-slip equations (`ppf_driver.core.slip`).
    """

    t: FloatArray
    target: FloatArray
    target_used: FloatArray
    icm: FloatArray
    icm_rate: FloatArray
    twist: FloatArray
    steer_target: FloatArray
    steer_rate_demand: FloatArray
    steer_rate_servo: FloatArray
    drive_rate_cmd: FloatArray
    steer_meas: FloatArray
    steer_rate_meas: FloatArray
    drive_rate_meas: FloatArray
    desaturation: FloatArray
    section: np.ndarray
    sections: tuple[str, ...]
    predicted: list[FloatArray]
    undercarriage: Undercarriage

    @property
    def slip_residual(self) -> FloatArray:
        """(T,) m/s: RMS residual of the 2M no-slip equations of the measured wheels."""
        _, rms = slip_fit(
            self.undercarriage, self.steer_meas, self.steer_rate_meas, self.drive_rate_meas
        )
        return rms


def simulate(
    scenario: Scenario,
    kind: ControllerKind = ControllerKind.PPF,
    params: ControllerParams | None = None,
    undercarriage: Undercarriage | None = None,
    plant_params: PlantParams | None = None,
    dt: float = CONTROL_PERIOD,
    keep_predictions: bool = False,
    unlimited: bool = False,
    on_finish: Callable[[BaseController], None] | None = None,
) -> Trace:
    """Run `scenario` in closed loop and return the trace.

    The controller plans within the servo and drive limits (`MotionLimits`, measurement lead
    = the plant's delay); `unlimited` runs it as before those limits (for comparison only).
    `on_finish` is called with the controller after the run, e.g. to read its descent
    counters."""
    uc = undercarriage or Undercarriage.care_o_bot_3()
    prm = params or ControllerParams()
    plant_prm = plant_params or PlantParams()
    limits = MotionLimits.from_undercarriage(uc, measurement_lead=plant_prm.delay)
    plant = WheelModulePlant(uc, plant_prm, np.full(uc.num_wheels, scenario.start_steer))
    ctl = BaseController(uc, prm, kind, limits, unlimited=unlimited)
    ctl.reset(plant.measure().steer)
    rows: dict[str, list[FloatArray]] = {}
    predicted: list[FloatArray] = []
    t = 0.0
    step_index = 0
    for index, section in enumerate(scenario.sections):
        n_steps = round(section.duration / dt)
        given = np.asarray(section.target, dtype=np.float64)
        twist_target = scenario.kind is TargetKind.TWIST
        shown = icm_from_twist(given, uc.d_max) if twist_target else given
        for _ in range(n_steps):
            meas = plant.measure()
            if twist_target:
                cmd = ctl.step(given, meas.steer, dt)
            else:
                cmd = ctl.step_icm(given, meas.steer, dt, choose_antipode=scenario.choose_antipode)
            for key, value in (
                ("t", np.array(t)),
                ("target", shown),
                ("target_used", cmd.target_icm),
                ("icm", cmd.icm),
                ("icm_rate", cmd.icm_rate),
                ("twist", cmd.twist),
                ("steer_target", cmd.steer_target),
                ("steer_rate_demand", cmd.steer_rate_demand),
                ("steer_rate_servo", cmd.steer_rate_cmd),
                ("drive_rate_cmd", cmd.drive_rate_cmd),
                ("steer_meas", meas.steer),
                ("steer_rate_meas", meas.steer_rate),
                ("drive_rate_meas", meas.drive_rate),
                ("desaturation", np.array(cmd.desaturation)),
                ("section", np.array(index)),
            ):
                rows.setdefault(key, []).append(value)
            if keep_predictions:
                predicted.append(cmd.predicted)
            plant.advance(cmd.steer_rate_cmd, cmd.drive_rate_cmd, dt)
            step_index += 1
            t = step_index * dt
    if on_finish is not None:
        on_finish(ctl)
    arrays = {k: np.array(v) for k, v in rows.items()}
    arrays["section"] = arrays["section"].astype(int)
    return Trace(
        **arrays,
        sections=tuple(s.name for s in scenario.sections),
        predicted=predicted,
        undercarriage=uc,
    )


def trace_header(num_wheels: int) -> list[str]:
    """The CSV header of architecture.md, exactly, then the added columns:
    steer_rate_servo_i (what the servo commanded), steer_rate_meas_i (measured steering rate),
    slip_residual (m/s)."""
    head = ["t", "target_phi", "target_theta", "target_rho", "phi", "theta", "rho"]
    head += ["vx", "vy", "wz"]
    for i in range(1, num_wheels + 1):
        head += [
            f"steer_cmd_{i}",
            f"steer_rate_cmd_{i}",
            f"drive_rate_cmd_{i}",
            f"steer_meas_{i}",
            f"drive_rate_meas_{i}",
        ]
    head += [f"steer_rate_servo_{i}" for i in range(1, num_wheels + 1)]
    head += [f"steer_rate_meas_{i}" for i in range(1, num_wheels + 1)]
    head += ["slip_residual"]
    return head


def trace_rows(trace: Trace) -> FloatArray:
    """(T, 11 + 7M) table in `trace_header` order (target: after the antipode choice)."""
    m = trace.steer_target.shape[1]
    tgt = trace.target_used
    cols = [trace.t[:, None], tgt[:, 1:2], tgt[:, 2:3], tgt[:, 0:1]]
    cols += [trace.icm[:, 1:2], trace.icm[:, 2:3], trace.icm[:, 0:1], trace.twist]
    for i in range(m):
        cols += [
            trace.steer_target[:, i : i + 1],
            trace.steer_rate_demand[:, i : i + 1],
            trace.drive_rate_cmd[:, i : i + 1],
            trace.steer_meas[:, i : i + 1],
            trace.drive_rate_meas[:, i : i + 1],
        ]
    cols += [trace.steer_rate_servo, trace.steer_rate_meas, trace.slip_residual[:, None]]
    table = np.concatenate(cols, axis=1)
    if not math.isfinite(float(np.sum(np.abs(table)))):
        raise ValueError("trace: non-finite values in the simulated trace")
    return table
