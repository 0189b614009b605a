"""PF: the earlier potential-field controllers (the paper's eqs. 26-27; docs/controllers.md).

PF (`pf`): attraction and repulsion clipped together,

    v_eq = F(p)/k_v;  v_bar = min(1, v_max/|v_eq|)*v_eq;  u = k_v*(v_bar - v)

Classic PF (`pf-classic`, the paper's eqs. 26-27, Khatib's scheme): only the attraction is
clipped, the repulsion adds on top unclipped (clipping both is the paper's own contribution),

    v_a = k_p*dp/k_v;  v_bar = min(1, v_max/|v_a|)*v_a - grad U(p)/k_v;  u = k_v*(v_bar - v)
"""

from __future__ import annotations

import numpy as np

from ppf_driver.core.controllers.horizon import IcmController, IcmStep
from ppf_driver.core.controllers.params import ControllerKind
from ppf_driver.core.controllers.zones import clipped_equilibrium_velocity
from ppf_driver.core.validation import FloatArray

_NO_PREDICTION = np.zeros((0, 2))


class PfController(IcmController):
    """No horizon: servo the velocity to the clipped equilibrium velocity of the field."""

    kind = ControllerKind.PF

    def step(self, p: FloatArray, v: FloatArray, p_cmd: FloatArray) -> IcmStep:
        prm = self.params
        force = self.zones.force(p[None, :], p_cmd, prm.k_p)
        v_bar = clipped_equilibrium_velocity(force, prm.k_v, prm.v_max)[0]
        return IcmStep(force=prm.k_v * (v_bar - v), predicted=_NO_PREDICTION.copy())


class ClassicPfController(IcmController):
    """The paper's classic PF (eqs. 26-27): attraction clipped to v_max, repulsion not."""

    kind = ControllerKind.PF_CLASSIC

    def step(self, p: FloatArray, v: FloatArray, p_cmd: FloatArray) -> IcmStep:
        prm = self.params
        dp, grad = self.zones.terms(p[None, :].copy(), p_cmd)
        v_att = clipped_equilibrium_velocity(prm.k_p * dp, prm.k_v, prm.v_max)[0]
        v_bar = v_att - grad[0] / prm.k_v
        return IcmStep(force=prm.k_v * (v_bar - v), predicted=_NO_PREDICTION.copy())
