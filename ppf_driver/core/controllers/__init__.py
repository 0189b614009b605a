"""The ICM controllers PF (today's and the classic), MPC and PPF (pure numpy): forces on
(phi, theta) per step.

`make_controller(kind, zones, params)` builds one; `BaseController`
(`ppf_driver.core.base_controller`) chains it with the rho law and the kinematics.
"""

from ppf_driver.core.controllers.descent import DescentMonitor, DescentState
from ppf_driver.core.controllers.horizon import (
    HorizonController,
    IcmController,
    IcmStep,
    forward_pass,
    reversed_cumsum,
)
from ppf_driver.core.controllers.mpc import MpcController, mpc_cost, mpc_gradient
from ppf_driver.core.controllers.params import (
    ControllerBackend,
    ControllerKind,
    ControllerParams,
)
from ppf_driver.core.controllers.pf import ClassicPfController, PfController
from ppf_driver.core.controllers.ppf import PpfController, ppf_direction
from ppf_driver.core.controllers.rho import RhoLaw
from ppf_driver.core.controllers.zones import ZoneField, clipped_equilibrium_velocity

_CLASSES: dict[ControllerKind, type[IcmController]] = {
    ControllerKind.PF: PfController,
    ControllerKind.PF_CLASSIC: ClassicPfController,
    ControllerKind.MPC: MpcController,
    ControllerKind.PPF: PpfController,
}


def make_controller(
    kind: ControllerKind, zones: ZoneField, params: ControllerParams
) -> IcmController:
    """The controller of `kind` on the zones `zones` with gains `params`."""
    if not isinstance(kind, ControllerKind):
        raise ValueError(f"kind: expected a ControllerKind, got {kind!r}")
    return _CLASSES[kind](zones, params)


__all__ = [
    "ClassicPfController",
    "ControllerBackend",
    "ControllerKind",
    "ControllerParams",
    "DescentMonitor",
    "DescentState",
    "HorizonController",
    "IcmController",
    "IcmStep",
    "MpcController",
    "PfController",
    "PpfController",
    "RhoLaw",
    "ZoneField",
    "clipped_equilibrium_velocity",
    "forward_pass",
    "make_controller",
    "mpc_cost",
    "mpc_gradient",
    "ppf_direction",
    "reversed_cumsum",
]
