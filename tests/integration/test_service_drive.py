"""An outside Zenoh client drives the service; the simulator's ground truth is the judge.

Each encoding of the contract (JSON on ppf/cmd_vel, CDR on the bridge key ``cmd_vel`` and on
the rmw_zenoh key) moves the base: the true twist reaches the command, the service's ppf/odom
twist matches it, and once the base stands again the odometry pose agrees with the simulated
pose within 2 % of the distance travelled (and of the angle turned).
"""

from __future__ import annotations

import math
import sys
from typing import TYPE_CHECKING

import numpy as np
import pytest

if TYPE_CHECKING:
    from ppf_driver.service.client import Encoding
    from testkit.service_rig import Rig

# A curve: forward, sideways and turning, so that all three components and the steering count.
COMMAND = (0.3, 0.1, 0.25)


def _wrap(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


@pytest.mark.parametrize("encoding", ["json", "cdr-bridge", "cdr-rmw"])
def test_each_encoding_moves_the_base_as_commanded(rig: Rig, encoding: Encoding) -> None:
    assert rig.standing()
    want = np.array(COMMAND)
    rig.drive_until(COMMAND, rig.reaches(COMMAND), f"the true twist to reach {COMMAND}", encoding)
    # Steady state: 2 s more; sample the true and the odometry twist as we go.
    true_twists, odom_twists = [], []
    for _ in range(8):
        rig.drive(COMMAND, 0.25, encoding)
        true_twists.append(rig.truth().twist)
        o = rig.telemetry.last_odom()
        assert o is not None
        odom_twists.append((o.vx, o.vy, o.wz))
    tol = 0.02 * rig.speed(want) + 0.005
    for name, twists in (("true", true_twists), ("odom", odom_twists)):
        worst = max(rig.speed(np.asarray(t) - want) for t in twists)
        assert worst < tol, f"{name} twist strays {worst:.4f} from {COMMAND} (tol {tol:.4f})"

    state = rig.telemetry.last_state()
    assert state is not None
    assert state["command"]["source"] == ("pytest" if encoding == "json" else encoding)
    received = rig.status()["zenoh"]["received"]
    assert received[encoding] > 0
    assert sum(received[e] for e in ("json", "cdr-bridge", "cdr-rmw")) == received[encoding]

    # Stop sending: the base ramps down; then the odometry must match the truth.
    rig.wait_standing()
    rig.wait_for(
        lambda: (
            (o := rig.telemetry.last_odom()) is not None and rig.speed((o.vx, o.vy, o.wz)) < 1e-3
        ),
        "ppf/odom to report standing",
    )
    odom = rig.telemetry.last_odom()
    assert odom is not None
    gt = rig.truth()
    distance, turned = rig.telemetry.path_length(), rig.telemetry.turned()
    assert distance > 0.5, f"only {distance:.3f} m travelled"
    err_xy = math.hypot(odom.x - gt.pose[0], odom.y - gt.pose[1])
    err_yaw = abs(_wrap(odom.yaw - gt.pose[2]))
    assert err_xy <= 0.02 * distance, (
        f"odometry ({odom.x:.4f}, {odom.y:.4f}) vs truth ({gt.pose[0]:.4f}, {gt.pose[1]:.4f}): "
        f"{err_xy:.4f} m after {distance:.3f} m"
    )
    assert err_yaw <= 0.02 * turned + 1e-3, f"yaw error {err_yaw:.4f} rad after {turned:.3f} rad"


def test_latest_command_wins_across_encodings(rig: Rig) -> None:
    """A JSON sender, then a CDR one: the base follows the CDR one once the JSON input has
    been silent for its timeout (arbitration: json's priority 50 is above the bridge's 10)."""
    first, second = (0.25, 0.0, 0.0), (0.0, 0.2, 0.0)
    rig.drive_until(first, rig.reaches(first), "the JSON command", "json")
    rig.drive_until(second, rig.reaches(second), "the CDR command", "cdr-bridge")
    state = rig.telemetry.last_state()
    assert state is not None and state["command"]["source"] == "cdr-bridge"


def test_the_running_service_hands_the_gil_over_within_half_a_millisecond(rig: Rig) -> None:
    """A loop thread woken for its deadline waits at most the switch interval for the GIL
    while another thread runs Python: the service sets 0.5 ms (Python's default is 5 ms, a
    whole 200 Hz period)."""
    from ppf_driver.service.app import SWITCH_INTERVAL_S

    assert rig.service.loop.running
    assert sys.getswitchinterval() == pytest.approx(SWITCH_INTERVAL_S)
    assert SWITCH_INTERVAL_S <= 0.0005
