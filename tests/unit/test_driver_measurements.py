"""UndercarriageDriver.measurements() in plain floats is numpy's wheel_from_motor to the bit,
and every call gives new arrays (a reader may keep them across cycles)."""

from __future__ import annotations

import time

import numpy as np

from hw import cia402_codec as c
from hw.config import DEFAULT_CONFIG_PATH, load_hw_config
from hw.driver import UndercarriageDriver
from hw.types import DriveChainState


def _reference(drv: UndercarriageDriver, t: float) -> dict[str, np.ndarray]:
    """The numpy formulas measurements() used before (MotorScaling's rounding)."""
    fb = drv._protocol.feedback()
    m = drv.config.num_wheels
    angle = fb.position / drv._cpr / drv._scale
    rate = fb.velocity / drv._cpr / drv._scale
    age = t - fb.position_time
    return {
        "steer_angle": drv._heading_zero + angle[:m],
        "steer_rate": rate[:m],
        "drive_angle": angle[m:],
        "drive_rate": rate[m:],
        "steer_age": age[:m],
        "drive_age": age[m:],
    }


def test_measurements_match_the_numpy_formulas_bit_for_bit() -> None:
    cfg = load_hw_config(DEFAULT_CONFIG_PATH).with_bus("virtual:unused")
    drv = UndercarriageDriver(cfg)
    rng = np.random.default_rng(7)
    frames = [
        (c.TPDO_BASE[0] + mc.node_id, c.TPDO1.pack(int(p), int(v)))
        for mc, p, v in zip(
            cfg.drives.motors,
            rng.integers(-(2**31), 2**31, 8),
            rng.integers(-(10**6), 10**6, 8),
            strict=True,
        )
    ]
    before = drv.measurements(5.0)
    assert np.all(np.isinf(before.steer_age))  # nothing received yet
    drv._protocol.receive_frames(frames[:6], 1.0)  # two motors still silent
    t = time.monotonic() + 5.0
    meas = drv.measurements(t)
    for name, want in _reference(drv, t).items():
        got = getattr(meas, name)
        assert got.dtype == np.float64 and got.shape == want.shape, name
        assert np.array_equal(got, want), (name, got, want)
    again = drv.measurements(t)
    assert again.steer_angle is not meas.steer_angle
    assert not np.shares_memory(again.steer_angle, meas.steer_angle)
    assert not meas.fresh  # never synced
    # frames stamped after the measurement's time (the loop reads the bus after taking `now`)
    early = drv.measurements(0.0)
    ages = np.concatenate([early.steer_age, early.drive_age])
    assert ages[:6].tolist() == [0.0] * 6 and np.all(np.isinf(ages[6:]))


def test_the_cyclic_states_tested_by_identity_are_the_cyclic_set() -> None:
    from hw import driver

    by_identity = {
        s
        for s in DriveChainState
        if s is driver._OPERATIONAL or s is driver._HALTED or s is driver._FAULT_CHAIN
    }
    assert by_identity == driver._CYCLIC
