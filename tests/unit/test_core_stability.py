"""The discrete stability check of the spring-damper laws and the config's rate validation."""

from __future__ import annotations

import numpy as np
import pytest

from ppf_driver.core import Undercarriage
from ppf_driver.core.stability import spring_damper_spectral_radius, unstable_laws
from ppf_driver.errors import ConfigError
from ppf_driver.service.config import config_from_document, load_config

UC = Undercarriage.care_o_bot_3()
RHO = (16.0, 4.0, 0.2)


def simulate(k: float, c: float, m: float, dt: float, steps: int = 400) -> float:
    """The semi-implicit Euler update itself, from x = 1 at rest: |x| at the end."""
    x, v = 1.0, 0.0
    for _ in range(steps):
        if not abs(x) < 1e100:
            return float("inf")
        v += dt * (-k * x - c * v) / m
        x += dt * v
    return abs(x)


@pytest.mark.parametrize("hz", [5.0, 10.0, 15.0, 20.0, 50.0, 200.0])
def test_spectral_radius_predicts_the_update(hz: float) -> None:
    k, c, m = UC.steer_servo.spring, UC.steer_servo.damping, UC.steer_servo.virtual_mass
    radius = spring_damper_spectral_radius(k, c, m, 1.0 / hz)
    end = simulate(k, c, m, 1.0 / hz)
    if radius < 0.99:
        assert end < 1e-3
    elif radius > 1.01:
        assert not end < 1e3  # grows without bound (may overflow to inf or nan)


def test_care_o_bot_gains_are_stable_from_about_17_hz() -> None:
    assert unstable_laws(UC, RHO, 1 / 50) == []
    assert unstable_laws(UC, RHO, 1 / 200) == []
    slow = unstable_laws(UC, RHO, 1 / 10)
    assert [law.name for law in slow] == ["steering servo", "rho law"]
    servo = slow[0]
    assert 15 <= servo.min_rate_hz <= 18
    assert spring_damper_spectral_radius(15, 2.75, 0.1, 1 / servo.min_rate_hz) < 1.0


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="mass"):
        spring_damper_spectral_radius(1.0, 1.0, 0.0, 0.02)
    with pytest.raises(ValueError, match="dt"):
        spring_damper_spectral_radius(1.0, 1.0, 1.0, -0.02)


def test_config_rejects_a_rate_too_low_for_the_gains() -> None:
    doc = dict(load_config().document)
    doc["service"] = {**doc["service"], "rate_hz": 10.0}
    with pytest.raises(ConfigError, match=r"service.rate_hz = 10.*steering servo.*17 Hz"):
        config_from_document(doc, "low.toml")
    # Time-scaled gains (mass * s^2, damping * s) make the same law stable at the slow rate.
    s = 5.0
    servo = dict(doc["undercarriage"]["steer_servo"])
    servo.update(virtual_mass=servo["virtual_mass"] * s**2, damping=servo["damping"] * s)
    doc["undercarriage"] = {**doc["undercarriage"], "steer_servo": servo}
    doc["controller"] = {"rho_mass": 0.2 * s**2, "rho_damping": 4.0 * s}
    # ... the stability check passes; below the tested rates (25 Hz and up) the prediction
    # step is held at the longest tested one instead of the period.
    assert config_from_document(doc, "scaled.toml").controller.h == pytest.approx(0.04)
    doc["service"]["rate_hz"] = 25.0
    s = 2.0
    doc["undercarriage"]["steer_servo"] = {
        **servo,
        "virtual_mass": servo["virtual_mass"] / 25.0 * s**2,
        "damping": servo["damping"] / 5.0 * s,
    }
    doc["controller"] = {"rho_mass": 0.2 * s**2, "rho_damping": 4.0 * s}
    config = config_from_document(doc, "scaled.toml")
    assert np.isclose(config.service.rate_hz, 25.0)
    assert np.isclose(config.controller.h, 0.04)
