"""What makes the receding-horizon descent converge for any horizon, loop rate and iteration
count: a step normalised by the horizon, a line search by magnitude, and a monitor that detects
stall and divergence by magnitude.

Step width. The plain descent `u <- u - alpha*g` has a stable alpha that shrinks roughly as
1/N^2 (the largest eigenvalue of dg/du grows so) and with 1/h. Both MPC and PPF here take the
preconditioned step `u <- u - alpha*P^-1 g` instead, with P the Jacobian dg/du of the
direction of the nominal model (no clip, no zones: the attraction k_p and the friction k_v
only), which is constant for a given (N, h, m) and precomputed:

    PPF:  P = r*I + (h/m)*S @ (k_v*Vu + k_p*Pu)        (S: the reversed cumulative sum)
    MPC:  P = r*I + k_p*Pu'Pu + k_v*Vu'Vu               (the Gauss-Newton Hessian of J)

(Vu, Pu: the u-blocks of the prediction matrix, rows 1..N). alpha is then dimensionless:
alpha = 1 is the Newton step of the nominal model (which solves it in one iteration). The
fixed point of the iteration (the controller's decision once converged) is the paper's: any
invertible P has the same zeros of g.

Local curvature. The zones' curvature is far larger than k_p near a singular point, but the
v_max clip bounds the derivative of the equilibrium velocity there (|dv_bar/dp| <=
v_max*|dF/dp|/|F|), so the nominal step stays stable. What remains is handled per
iteration by a line search by magnitude: a step that would take the plan's peak speed above
TRUST_SPEED_FACTOR*v_max, and above where it was, is halved (at most TRUST_HALVINGS times).
MPC instead searches along its step for an Armijo decrease of its true cost. (A step scaled
by the zones' local stiffness, and a preconditioner rebuilt with it, were both tried and
measured worse: the first froze the descent next to a singular point and let the ICM run
through it, the second amplified the plan's high frequencies; docs/controllers.md.)

Monitor (`DescentMonitor`). Divergence: a non-finite value, or a predicted ICM speed above
`DIVERGENCE_SPEED_FACTOR * v_max` (the equilibrium velocity is clipped to v_max, so a plan far
faster has left the model's range long before floats overflow). Stall: the commanded ICM at
rest (|v| < STALL_SPEED_FACTOR*v_max) and not accelerating, while the field at that point asks
for motion (|v_bar| >= STALL_FIELD_FACTOR*v_max) and the target is farther than
STALL_DISTANCE, for STALL_SECONDS (in steps of the prediction period h, at least one). Each
is counted as one event when it
begins. Fallback for both: this step's force is the PF law u = k_v*(v_bar - v) (bounded, it
decelerates to and then follows the clipped field), and the warm start is cleared.
"""

from __future__ import annotations

import enum
import math

import numpy as np

from ppf_driver.core.validation import FloatArray

#: Trust rule of each iteration (a line search by magnitude): a step that takes the plan's
#: peak speed above TRUST_SPEED_FACTOR*v_max, and higher than before the step, is halved,
#: at most TRUST_HALVINGS times (the nominal Newton step knows nothing of a zone the new plan
#: runs into).
TRUST_SPEED_FACTOR = 2.0
TRUST_HALVINGS = 8
#: A predicted ICM speed above this many v_max counts as a divergence.
DIVERGENCE_SPEED_FACTOR = 4.0
#: The commanded ICM counts as at rest below this share of v_max ...
STALL_SPEED_FACTOR = 0.02
#: ... while the clipped field there asks for at least this share of v_max ...
STALL_FIELD_FACTOR = 0.1
#: ... and the target is farther than this (rad, wrapped distance) ...
STALL_DISTANCE = 0.05
#: ... for this long (s; counted in control steps of the period h).
STALL_SECONDS = 0.1


class DescentState(enum.Enum):
    """How the last step's descent went."""

    OK = "ok"
    STALLED = "stalled"
    DIVERGED = "diverged"


def ppf_preconditioner(
    n: int, h: float, m: float, k_p: float, k_v: float, r: float, pu: FloatArray, vu: FloatArray
) -> FloatArray:
    """P^-1 (N, N) of the PPF direction; pu, vu: rows 1..N of the u-blocks (N, N)."""
    k = np.arange(n)[:, None]
    j = np.arange(n)[None, :]
    s = (j >= k).astype(np.float64)  # lam_v[k+1] = sum_{j >= k+1} src[j], rows 1..N
    jac = r * np.eye(n) + (h / m) * s @ (k_v * vu + k_p * pu)
    return np.asarray(np.linalg.inv(jac), dtype=np.float64)


def mpc_preconditioner(
    n: int, k_p: float, k_v: float, r: float, pu: FloatArray, vu: FloatArray
) -> FloatArray:
    """P^-1 (N, N): the inverse Gauss-Newton Hessian of the quadratic part of the MPC cost."""
    hess = r * np.eye(n) + k_p * pu.T @ pu + k_v * vu.T @ vu
    hess += 1e-12 * np.trace(hess) / n * np.eye(n)  # r = 0 with N = 1 is still invertible
    return np.asarray(np.linalg.inv(hess), dtype=np.float64)


def peak_speed(v: FloatArray, weights: FloatArray | None = None) -> float:
    """max_k |v[k]| of velocities (K, 2); weights (2,): squared scales of scaled velocities."""
    sq = v * v
    total = sq @ weights if weights is not None else sq.sum(axis=1)
    return math.sqrt(float(np.max(total, initial=0.0)))


class DescentMonitor:
    """Counts stalls and divergences of one controller and says when to fall back."""

    def __init__(self, v_max: float, period: float) -> None:
        self.v_max = v_max
        #: Consecutive steps at rest that make a stall (STALL_SECONDS at this period).
        self.stall_steps = max(1, math.ceil(STALL_SECONDS / period - 1e-9))
        self.stalls = 0
        self.divergences = 0
        self.state = DescentState.OK
        self._rest_steps = 0

    def reset(self) -> None:
        """Forget the stall streak (the counters are kept: they count since start)."""
        self._rest_steps = 0
        self.state = DescentState.OK

    def diverged(self, force: FloatArray, v_pred: FloatArray) -> bool:
        """A non-finite force or plan, or a plan faster than DIVERGENCE_SPEED_FACTOR*v_max."""
        if not (np.all(np.isfinite(force)) and np.all(np.isfinite(v_pred))):
            return True
        speed2 = np.einsum("kc,kc->k", v_pred, v_pred)
        return bool(np.max(speed2, initial=0.0) > (DIVERGENCE_SPEED_FACTOR * self.v_max) ** 2)

    def judge(
        self,
        *,
        diverged: bool,
        speed: float,
        speed_next: float,
        field_speed: float,
        distance: float,
    ) -> DescentState:
        """This step's state from the magnitudes; counts an event when one begins."""
        at_rest = (
            speed < STALL_SPEED_FACTOR * self.v_max
            and speed_next < STALL_SPEED_FACTOR * self.v_max
            and field_speed >= STALL_FIELD_FACTOR * self.v_max
            and distance > STALL_DISTANCE
        )
        self._rest_steps = self._rest_steps + 1 if at_rest else 0
        if diverged:
            state = DescentState.DIVERGED
            if self.state is not DescentState.DIVERGED:
                self.divergences += 1
        elif self._rest_steps >= self.stall_steps:
            state = DescentState.STALLED
            if self.state is not DescentState.STALLED:
                self.stalls += 1
        else:
            state = DescentState.OK
        self.state = state
        return state

    def counters(self) -> dict[str, int | str]:
        """JSON-ready: stalls, divergences (events since start) and the current state."""
        return {"stalls": self.stalls, "divergences": self.divergences, "state": self.state.value}
