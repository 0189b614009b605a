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
    with pytest.raises(ConfigError, match=r"ICM law \(controller.k_p = 16.0, controller.k_v = 4.0"):
        config_from_document(doc, "scaled.toml")  # the ICM law is not scaled yet
    doc["controller"] |= {"m": 0.25 * s**2, "k_v": 4.0 * s}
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


def test_the_icm_law_needs_a_step_that_does_not_overshoot() -> None:
    """The ICM law (k_p, k_v, m) is advanced by explicit Euler: refused once one step's
    damping overshoots (dt*k_v/m > 1), even where its spectral radius is below 1."""
    icm = (16.0, 4.0, 0.25)
    slow_rho = (16.0, 4.0, 0.2 * 1e4)  # out of the way
    stiff_uc = UC  # the servo is judged too; only the ICM law's verdict is read here
    for hz, stable in ((50.0, True), (16.0, True), (15.0, False), (10.0, False), (2.0, False)):
        names = [law.name for law in unstable_laws(stiff_uc, slow_rho, 1 / hz, icm)]
        assert ("ICM law" not in names) == stable, (hz, names)
    # at 10 Hz the radius is 0.2 (< 1) and yet the law is refused: it overshoots
    assert spring_damper_spectral_radius(*icm, 0.1, explicit=True) < 0.25
    # explicit Euler of a PD law from p = 1 at rest: at 2 Hz it grows without bound
    p, v = 1.0, 0.0
    for _ in range(50):
        p, v = p + 0.5 * v, v + 0.5 * (-16.0 * p - 4.0 * v) / 0.25
    assert abs(p) > 1e6
    # time-scaled (m * s^2, k_v * s with s = 25) the 2 Hz step is stable again
    s = 25.0
    names = [law.name for law in unstable_laws(UC, slow_rho, 0.5, (16.0, 4.0 * s, 0.25 * s**2))]
    assert "ICM law" not in names


def test_config_names_the_icm_law_at_a_low_rate() -> None:
    doc = dict(load_config().document)
    doc["service"] = {**doc["service"], "rate_hz": 2.0}
    s = 25.0
    servo = dict(doc["undercarriage"]["steer_servo"])
    servo.update(virtual_mass=servo["virtual_mass"] * s**2, damping=servo["damping"] * s)
    doc["undercarriage"] = {**doc["undercarriage"], "steer_servo": servo}
    doc["controller"] = {"rho_mass": 0.2 * s**2, "rho_damping": 4.0 * s}
    with pytest.raises(ConfigError, match=r"rate_hz = 2: the ICM law .* needs at least 17 Hz"):
        config_from_document(doc, "slow.toml")
