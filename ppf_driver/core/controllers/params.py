"""Controller kinds and parameters (every gain of PF, MPC, PPF and the rho law).

Units: rad, rad/s (the (phi, theta) plane), s, m/s (rho). Defaults: the Care-O-bot 3
`[PotFieldCtrl]` gains, the paper's run settings (horizon 32, 4 iterations, v_max = pi rad/s,
h = 20 ms) and, for the unpublished r, alpha and k_v_star, the values chosen by the documented
sweep `benchmarks/tune_controllers.py` (results in `benchmarks/results/`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields
from typing import Any

from ppf_driver.config_tables import Check, check_fields, check_known_keys, integer, number
from ppf_driver.errors import ConfigError


class ControllerKind(enum.Enum):
    """Which ICM controller drives (phi, theta)."""

    PF = "pf"
    PF_CLASSIC = "pf-classic"
    MPC = "mpc"
    PPF = "ppf"


class ControllerBackend(enum.Enum):
    """How the cycle's hot recurrences run: `numpy` (the reference), `compiled` (numba
    twins of the same math, `ppf_driver.core.compiled`; needs numba) or `auto` (compiled
    where numba imports, else numpy). See `ppf_driver.core.backend`."""

    AUTO = "auto"
    NUMPY = "numpy"
    COMPILED = "compiled"


_INT_KEYS = frozenset({"horizon", "iterations"})
_NONNEGATIVE_KEYS = frozenset({"r", "mpc_r", "k_v_star", "eta"})

#: Closed ranges the tests cover (tests/unit/test_convergence.py runs fig5 at their corners:
#: horizon 4..128, iterations 1..64, loop rates 25..500 Hz with h = the control period);
#: alpha and mpc_alpha are fractions of the nominal Newton step (`descent`), (0, 1].
RANGES: dict[str, tuple[float, float]] = {
    "horizon": (4, 128),
    "iterations": (1, 64),
    "h": (0.002, 0.04),
    "alpha": (0.0, 1.0),
    "mpc_alpha": (0.0, 1.0),
    "r": (0.0, 10.0),
    "mpc_r": (0.0, 10.0),
    "k_v_star": (0.0, 1000.0),
    "v_max": (0.0, 2.0 * math.pi),
}

#: Controllers that are study baselines only: `ppf-driver run` refuses them (simulate and
#: the benchmarks run them). MPC: its cost has no bound on the steering rate an arbitrary
#: command sequence demands (docs/controllers.md); classic PF: its unclipped repulsion is
#: the failure the paper shows.
STUDY_ONLY = frozenset({ControllerKind.MPC, ControllerKind.PF_CLASSIC})


@dataclass(frozen=True)
class ControllerParams:
    """Every gain of the three controllers and the rho law (validated on construction).

    Shared by all three: k_p (attraction, 1/s^2 per unit mass), k_v (friction), m (virtual
    mass), v_max (rad/s, the clip of the equilibrium velocity), the zones r_0, eta, a, b
    (elliptic distance with axes a, b in rad; potential eta*(1/r - 1/r_0)^2 inside r_0).
    MPC and PPF: horizon (steps), iterations (descent steps per control step), h (prediction
    step, s). PPF: alpha (step width), r (input weight). MPC: mpc_alpha, mpc_r and k_v_star (the
    penalty on |v| above v_max). rho law: rho_stiffness, rho_damping, rho_mass. backend: how
    the cycle runs (`ControllerBackend`; TOML: "auto", "numpy" or "compiled").
    """

    k_p: float = 16.0
    k_v: float = 4.0
    m: float = 0.25
    v_max: float = math.pi
    r_0: float = 1.0
    eta: float = 8.0
    a: float = 0.75
    b: float = 0.45
    horizon: int = 32
    iterations: int = 4
    h: float = 0.02
    alpha: float = 0.6216
    r: float = 0.636
    mpc_alpha: float = 0.7122
    mpc_r: float = 0.0398
    k_v_star: float = 25.2704
    rho_stiffness: float = 16.0
    rho_damping: float = 4.0
    rho_mass: float = 0.2
    backend: ControllerBackend = ControllerBackend.AUTO

    def __post_init__(self) -> None:
        check_fields(self, "controller", _CHECKS)

    def replace(self, **changes: Any) -> ControllerParams:
        """A copy with some values changed (validated)."""
        table = self.to_toml_table()
        table.update(changes)
        return ControllerParams(**table)

    def to_toml_table(self) -> dict[str, Any]:
        """Plain TOML values: ints for horizon/iterations, the backend's name, floats for the
        rest."""
        table = {f.name: getattr(self, f.name) for f in fields(self)}
        table["backend"] = self.backend.value
        return table

    @classmethod
    def from_toml_table(
        cls, table: dict[str, Any], *, where: str = "controller"
    ) -> ControllerParams:
        """Build from a parsed TOML table; missing keys take the defaults.

        Errors name the key (prefixed by `where`) and the bad value.
        """
        if not isinstance(table, dict):
            raise ValueError(f"{where}: expected a table, got {table!r}")
        check_known_keys(table, {f.name for f in fields(cls)}, where)
        try:
            return cls(**table)
        except ValueError as err:
            raise type(err)(str(err).replace("controller.", f"{where}.", 1)) from err


def _backend(value: Any, where: str) -> ControllerBackend:
    """A ControllerBackend or its name."""
    if isinstance(value, ControllerBackend):
        return value
    try:
        return ControllerBackend(value)
    except ValueError:
        choices = [b.value for b in ControllerBackend]
        raise ConfigError(f"{where}: expected one of {choices}, got {value!r}") from None


def _check(name: str) -> Check:
    """The check of one field: the tested range where there is one (RANGES), else > 0
    (>= 0 for the weights and eta); the backend's name."""
    if name == "backend":
        return _backend
    if name in _INT_KEYS:
        lo, hi = RANGES[name]
        return integer(int(lo), int(hi), unit="(the tested range)")
    lo_open = name not in _NONNEGATIVE_KEYS
    if name in RANGES:
        lo, hi = RANGES[name]
        return number(lo, hi, lo_open=lo_open and lo == 0, unit="(the tested range)")
    return number(0.0, lo_open=lo_open)


_CHECKS: dict[str, Check] = {f.name: _check(f.name) for f in fields(ControllerParams)}
