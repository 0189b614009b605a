"""Scenarios for the closed-loop simulation: a list of held targets.

`fig5`: the paper's Fig. 5 study (spec section 6): (phi, theta) targets a) (0, 0), b) (0, 0.8),
c) (3, 1.23), d) (0, -1.4), each held 3 s, at rho = 0.5 m/s, steered directly in the ICM
space as the paper does (no antipode choice, so the last section is the long way round).

`reversal-seam`: twist targets through the whole chain with the antipode choice: forward, a
reversal (must move no wheel), a turn to the left, a pass across the phi = +-pi seam near the
zones there, a reversal of that, and a stop (the ICM is kept).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from ppf_driver.core import Undercarriage, twist_from_icm
from ppf_driver.core.controllers import ControllerParams, ZoneField


class TargetKind(enum.Enum):
    """How a scenario gives its targets."""

    ICM = "icm"  # (rho, phi, theta), fed to BaseController.step_icm
    TWIST = "twist"  # (vx, vy, wz), fed to BaseController.step


@dataclass(frozen=True)
class Section:
    """One held target: name, duration (s), target (3,) of the scenario's kind."""

    name: str
    duration: float
    target: tuple[float, float, float]


@dataclass(frozen=True)
class Scenario:
    """Sections in order, from start_steer (rad, all wheels) with zero motion."""

    name: str
    kind: TargetKind
    sections: tuple[Section, ...]
    choose_antipode: bool
    start_steer: float = 0.0
    description: str = ""

    @property
    def duration(self) -> float:
        return sum(s.duration for s in self.sections)


FIG5_RHO = 0.5
FIG5_HOLD = 3.0


def _twist(rho: float, phi: float, theta: float, d_max: float) -> tuple[float, float, float]:
    vx, vy, wz = (float(x) for x in twist_from_icm([rho, phi, theta], d_max))
    return (vx, vy, wz)


def fig5(hold: float = FIG5_HOLD, rho: float = FIG5_RHO) -> Scenario:
    """The paper's Fig. 5 targets (sections named after the move that ends in them)."""
    return Scenario(
        name="fig5",
        kind=TargetKind.ICM,
        sections=(
            Section("a", hold, (rho, 0.0, 0.0)),
            Section("a->b", hold, (rho, 0.0, 0.8)),
            Section("b->c", hold, (rho, 3.0, 1.23)),
            Section("c->d", hold, (rho, 0.0, -1.4)),
        ),
        choose_antipode=False,
        description="paper Fig. 5: a)(0,0) b)(0,0.8) c)(3,1.23) d)(0,-1.4), rho 0.5 m/s",
    )


def reversal_seam(hold: float = 2.5, rho: float = 0.4, d_max: float = 0.299) -> Scenario:
    """Reversal of direction and a pass across the phi = +-pi seam (twist targets)."""
    sections = (
        Section("forward", hold, _twist(rho, 0.0, 0.0, d_max)),
        Section("reverse", hold, _twist(-rho, 0.0, 0.0, d_max)),
        Section("left", hold, _twist(rho, 1.3, 0.0, d_max)),
        Section("to-seam", hold, _twist(rho, 2.75, 0.45, d_max)),
        Section("across-seam", hold, _twist(rho, -2.75, 0.45, d_max)),
        Section("reverse-2", hold, _twist(-rho, -2.75, 0.45, d_max)),
        Section("stop", hold, (0.0, 0.0, 0.0)),
    )
    return Scenario(
        name="reversal-seam",
        kind=TargetKind.TWIST,
        sections=sections,
        choose_antipode=True,
        description="forward, reverse, left, (2.75, 0.45) -> (-2.75, 0.45) across the seam, "
        "reverse, stop; rho 0.4 m/s",
    )


def random_twists(
    seed: int,
    sections: int = 6,
    hold: float = 2.5,
    undercarriage: Undercarriage | None = None,
    params: ControllerParams | None = None,
) -> Scenario:
    """A seeded random twist sequence (antipode choice on): per section a new direction
    (phi uniform, theta in [-1.3, 1.3], outside the repulsive zones, where a target can be
    reached) at rho 0.15-0.6 m/s, or a reversal of the previous one (15 %), or a stop (10 %);
    |wz| <= 1.5 rad/s."""
    uc = undercarriage or Undercarriage.care_o_bot_3()
    zones = ZoneField.for_undercarriage(uc, params or ControllerParams())
    d_max = uc.d_max
    rng = np.random.default_rng(seed)
    out: list[Section] = []
    prev: tuple[float, float, float] = (0.0, 0.0, 0.0)
    for k in range(sections):
        draw = rng.random()
        if k > 0 and draw < 0.10:
            name, target = "stop", (0.0, 0.0, 0.0)
        elif k > 0 and draw < 0.25 and any(prev):
            name, target = "reverse", (-prev[0], -prev[1], -prev[2])
        else:
            while True:
                phi = float(rng.uniform(-math.pi, math.pi))
                theta = float(rng.uniform(-1.3, 1.3))
                if np.min(zones.distances(np.array([[phi, theta]]))) >= zones.r_0:
                    break
            rho = float(rng.uniform(0.15, 0.6))
            rho = min(rho, 1.5 * d_max / max(abs(math.sin(theta)), 1e-9))
            name, target = f"({phi:.2f},{theta:.2f})", _twist(rho, phi, theta, d_max)
        out.append(Section(f"{k}:{name}", hold, target))
        prev = target
    return Scenario(
        name=f"random-{seed}",
        kind=TargetKind.TWIST,
        sections=tuple(out),
        choose_antipode=True,
        description=f"seeded random twist sequence {seed}: {sections} sections of {hold} s",
    )


SCENARIOS = ("fig5", "reversal-seam")


def scenario_by_name(name: str, d_max: float = 0.299) -> Scenario:
    """The scenario `name` (twist targets for an undercarriage with norming length d_max)."""
    if name == "fig5":
        return fig5()
    if name == "reversal-seam":
        return reversal_seam(d_max=d_max)
    raise ValueError(f"scenario: unknown {name!r}; known: {list(SCENARIOS)}")
