"""The prediction model shared by MPC and PPF, and the receding-horizon descent.

See docs/controllers.md.

Explicit Euler over N steps of width h with virtual mass m, for p = (phi, theta):

    p[k+1] = p[k] + h*v[k]
    v[k+1] = v[k] + (h/m)*u[k]

so v is v[0] plus a cumulative sum of u, and p is p[0] plus a cumulative sum of v: the forward
pass has no Python loop. The backward (costate) passes are reversed cumulative sums.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from ppf_driver.core.angles import wrap_angle
from ppf_driver.core.controllers.descent import (
    TRUST_HALVINGS,
    TRUST_SPEED_FACTOR,
    DescentMonitor,
    DescentState,
    peak_speed,
)
from ppf_driver.core.controllers.params import ControllerKind, ControllerParams
from ppf_driver.core.controllers.zones import ZoneField, clipped_equilibrium_velocity
from ppf_driver.core.validation import FloatArray


@dataclass(frozen=True)
class IcmStep:
    """What one controller step decided: the force u (2,) for this step and the predicted
    (phi, theta) p[1..N] of the final iterate, shape (N, 2) ((0, 2) for PF); state: how the
    descent went (`DescentState`; not OK: the force is the fallback, see `descent`)."""

    force: FloatArray
    predicted: FloatArray
    state: DescentState = DescentState.OK


def forward_pass(
    p0: FloatArray, v0: FloatArray, u: FloatArray, h: float, m: float
) -> tuple[FloatArray, FloatArray]:
    """Predicted positions and velocities (N+1, 2) for inputs u (N, 2) from (p0, v0) (2,)."""
    n = u.shape[0]
    v = np.empty((n + 1, 2))
    v[0] = v0
    np.cumsum(u, axis=0, out=v[1:])
    v[1:] *= h / m
    v[1:] += v0
    p = np.empty((n + 1, 2))
    p[0] = p0
    np.cumsum(v[:-1], axis=0, out=p[1:])
    p[1:] *= h
    p[1:] += p0
    return p, v


def prediction_matrix(n: int, h: float, m: float) -> FloatArray:
    """(2(N+1), N+2) matrix A with [p; v] = A @ [u; p0; v0]: `forward_pass` as one product.

    v[k] = v0 + (h/m)*sum_{j<k} u[j];  p[k] = p0 + h*k*v0 + (h^2/m)*sum_{j<k} (k-1-j)*u[j].
    """
    k = np.arange(n + 1)[:, None]
    j = np.arange(n)[None, :]
    a = np.zeros((2 * (n + 1), n + 2))
    a[: n + 1, :n] = (h * h / m) * np.maximum(k - 1 - j, 0)
    a[: n + 1, n] = 1.0
    a[: n + 1, n + 1] = h * k[:, 0]
    a[n + 1 :, :n] = (h / m) * (j < k)
    a[n + 1 :, n + 1] = 1.0
    return a


def reversed_cumsum(src: FloatArray) -> FloatArray:
    """out[k] = sum_{j >= k} src[j] along axis 0 (the costate recurrence lam[k] = src[k] +
    lam[k+1] with lam[N] = src[N])."""
    return np.cumsum(src[::-1], axis=0)[::-1]


class IcmController(abc.ABC):
    """One controller of (phi, theta): state in, force out; pure (no clock, dt-free)."""

    kind: ControllerKind

    def __init__(self, zones: ZoneField, params: ControllerParams) -> None:
        self.zones = zones
        self.params = params
        #: Stall and divergence events of the descent (`descent.DescentMonitor`).
        self.monitor = DescentMonitor(params.v_max, params.h)

    def reset(self) -> None:  # noqa: B027 - optional hook, PF has no state
        """Forget any warm start."""

    @abc.abstractmethod
    def step(self, p: FloatArray, v: FloatArray, p_cmd: FloatArray) -> IcmStep:
        """Force for this step from the model state p, v (2,) and the target p_cmd (2,)."""


class HorizonController(IcmController):
    """Receding-horizon preconditioned descent on u (N, 2) with warm start (MPC and PPF).

    Each iteration: u <- u - alpha*P^-1 g with P^-1 from `preconditioner` (the nominal
    model's, see `descent`), halved while it would make the plan's peak speed exceed the
    trust bound; then the monitor judges the result and, on a stall or divergence, the PF law
    replaces the force and the warm start is cleared.
    """

    def __init__(self, zones: ZoneField, params: ControllerParams) -> None:
        super().__init__(zones, params)
        n = params.horizon
        self._u = np.zeros((n, 2))
        self._model = prediction_matrix(n, params.h, params.m)
        #: u-blocks of the prediction, rows 1..N: p[1:] = pu @ u + ..., v[1:] = vu @ u + ...
        self._pu = np.ascontiguousarray(self._model[1 : n + 1, :n])
        self._vu = np.ascontiguousarray(self._model[n + 2 :, :n])
        self._precond = self.preconditioner()

    @property
    def alpha(self) -> float:
        return self.params.alpha

    @property
    def warm_start(self) -> FloatArray:
        """The input sequence the next step starts from (copy), shape (N, 2)."""
        return self._u.copy()

    def reset(self) -> None:
        self._u = np.zeros((self.params.horizon, 2))
        self.monitor.reset()

    @abc.abstractmethod
    def preconditioner(self) -> FloatArray:
        """P^-1 (N, N) of the nominal model (constant; `descent`)."""

    @abc.abstractmethod
    def gradient(
        self, p: FloatArray, v: FloatArray, u: FloatArray, p_cmd: FloatArray
    ) -> FloatArray:
        """The descent direction (N, 2) from the forward pass p, v (N+1, 2) and u (N, 2)."""

    def step(self, p: FloatArray, v: FloatArray, p_cmd: FloatArray) -> IcmStep:
        n = self._u.shape[0]
        alpha = self.alpha
        model = self._model
        # x = [u; p0; v0]: the forward pass is one product with the prediction matrix.
        x = np.empty((n + 2, 2))
        x[:n] = self._u
        x[n] = p
        x[n + 1] = v
        u = x[:n]
        trust = TRUST_SPEED_FACTOR * self.params.v_max
        for _ in range(int(self.params.iterations)):  # iterations, not the horizon
            pv = model @ x
            g = self.gradient(pv[: n + 1], pv[n + 1 :], u, p_cmd)
            before = peak_speed(pv[n + 1 :])
            step = alpha * (self._precond @ g)
            u -= step
            for tries in range(TRUST_HALVINGS + 1):
                top = peak_speed(model[n + 1 :] @ x)
                if top <= trust or top <= before:
                    break
                if tries == TRUST_HALVINGS:
                    u += step  # no step passes: keep the iterate
                else:
                    step *= 0.5
                    u += step
        pv = model @ x
        return self.finish(p, v, p_cmd, u, pv[1 : n + 1], pv[n + 2 :])

    def finish(
        self,
        p: FloatArray,
        v: FloatArray,
        p_cmd: FloatArray,
        u: FloatArray,
        predicted: FloatArray,
        v_pred: FloatArray,
    ) -> IcmStep:
        """Judge the final iterate u (N, 2) (plan p[1..N], v[1..N]); shift or fall back."""
        prm = self.params
        diverged = self.monitor.diverged(u[0], v_pred)
        v_bar = clipped_equilibrium_velocity(
            self.zones.force(p[None, :], p_cmd, prm.k_p), prm.k_v, prm.v_max
        )[0]
        err = wrap_angle(p_cmd[0] - p[0]), p_cmd[1] - p[1]
        nxt = v + (prm.h / prm.m) * u[0] if not diverged else v
        state = self.monitor.judge(
            diverged=diverged,
            speed=float(np.hypot(v[0], v[1])),
            speed_next=float(np.hypot(nxt[0], nxt[1])),
            field_speed=float(np.hypot(v_bar[0], v_bar[1])),
            distance=float(np.hypot(*err)),
        )
        if state is DescentState.OK:
            # Receding horizon: apply u[0]; the next step starts from the shifted sequence.
            self._u[:-1] = u[1:]
            self._u[-1] = u[-1]
            return IcmStep(force=u[0].copy(), predicted=predicted, state=state)
        # Fallback: the PF law (bounded); a fresh descent next step.
        self._u = np.zeros_like(self._u)
        force = prm.k_v * (v_bar - v)
        if not np.all(np.isfinite(force)):
            force = np.zeros(2)
        plan = np.repeat(p[None, :], u.shape[0], axis=0)
        return IcmStep(force=force, predicted=plan, state=state)
