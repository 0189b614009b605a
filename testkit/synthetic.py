"""A kinematic stand-in of the driver service, for the dashboard's tests and benchmark.

Real parts: the service's Zenoh edge (`ZenohIO`: cmd_vel, e-stop, state, odom, status,
liveliness), its `CommandFilter`, the control core's `BaseController` (PPF) and the service's
own telemetry shaping (`state_message`, `odom_message`). Only the CAN drive chain is replaced
by ideal wheel modules (measured = commanded). It runs on a `FixedRateLoop` like the service.
It lives in testkit, not in the dashboard package: only tests and benchmarks/bench_dashboard.py
use it (``ppf-driver demo`` runs the real service on the simulator instead).
"""

from __future__ import annotations

import logging
from functools import partial
from typing import Any

import numpy as np
import zenoh

from ppf_driver.core import singular_points
from ppf_driver.core.base_controller import BaseController
from ppf_driver.core.controllers import ControllerParams
from ppf_driver.core.undercarriage import Undercarriage
from ppf_driver.service.command_filter import CommandFilter, screen_twist
from ppf_driver.service.loop import FixedRateLoop
from ppf_driver.service.telemetry import OdometryIntegrator, odom_message, state_message
from ppf_driver.service.zenoh_io import ZenohIO, ZenohKeys

_log = logging.getLogger(__name__)


class KinematicService:
    """Command filter + PPF base controller + ideal wheels, on the real Zenoh edge.

    zenoh_config: the session (tests: loopback_config(listen_port=P)). rate_hz: control rate;
    every `telemetry_divisor`-th cycle publishes ppf/state and ppf/odom.
    """

    def __init__(
        self,
        zenoh_config: zenoh.Config,
        *,
        keys: ZenohKeys | None = None,
        rate_hz: float = 50.0,
        telemetry_divisor: int = 1,
        undercarriage: Undercarriage | None = None,
    ) -> None:
        self.undercarriage = undercarriage or Undercarriage.care_o_bot_3()
        self.params = ControllerParams()
        self.controller = BaseController(self.undercarriage, self.params)
        self.filter = CommandFilter()
        self.odometry = OdometryIntegrator()
        self.zenoh = ZenohIO(
            zenoh_config,
            keys=keys,
            status_provider=self._status,
            twist_screen=partial(screen_twist, self.filter.config),
        )
        self.period = 1.0 / rate_hz
        self.divisor = telemetry_divisor
        self._steer = self.undercarriage.neutral_steer.copy()
        self._zones = singular_points(self.undercarriage)
        self._zone_axes = np.array([self.params.a, self.params.b])
        self.cycles = 0
        self.loop = FixedRateLoop(self.period, self._cycle, name="ppf-kinematic-service")
        self.last_twist = np.zeros(3)
        self._timing_cache: dict[str, Any] | None = None

    def start(self) -> KinematicService:
        self.zenoh.open()
        self.controller.reset(self._steer)
        self.loop.start()
        return self

    def stop(self) -> None:
        self.loop.stop()
        self.zenoh.close()

    def __enter__(self) -> KinematicService:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    def _status(self) -> dict[str, Any]:
        return {
            "mode": "running",
            "configuration": {
                "undercarriage": self.undercarriage.to_toml_table(),
                "controller": self.params.to_toml_table(),
            },
            "emcy": [],
        }

    def _timing(self) -> dict[str, Any]:
        # Percentiles over the loop's window cost ~1 ms: refresh them once a second only.
        if self._timing_cache is None or self.cycles % 50 == 0:
            self._timing_cache = self.loop.summary().to_dict() | {"period": self.period}
        return self._timing_cache

    def _cycle(self, now: float, dt: float) -> None:
        self.zenoh.check()
        self.zenoh.feed(self.filter, now)
        command = self.filter.step(now, self.period)
        cycle = self.controller.step(command.twist, self._steer, self.period)
        self._steer = np.asarray(cycle.steer_target, dtype=np.float64)
        measured = np.asarray(cycle.twist, dtype=np.float64)
        self.last_twist = measured
        pose = self.odometry.step(measured, dt)
        self.cycles += 1
        if self.cycles % self.divisor:
            return
        m = self.undercarriage.num_wheels
        self.zenoh.publish_odom(odom_message(now, pose, measured))
        self.zenoh.publish_state(
            state_message(
                t=now,
                cycle=cycle,
                command=command,
                steer_meas=self._steer,
                drive_rate_meas=cycle.rolling_cmd,
                measured_twist=measured,
                drive_states=["OPERATION_ENABLED"] * m,
                drive_faults=[None] * m,
                singular_points=self._zones,
                zone_axes=self._zone_axes,
                timing=self._timing(),
                counters=self.filter.counters(),
            )
            | {"drive_chain": "operational", "bus": "active"}
        )
