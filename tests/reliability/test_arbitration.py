"""Arbitration between senders on the running service (real Zenoh sessions, simulated base).

Two senders at 50 Hz, each a client with its own Zenoh session: the base must follow one of
them, never flip between them or blend them (issue 12, item 5). Judged by the simulator's
ground truth and the service's ppf/state and ppf/status. Without arbitration (``[arbitration]
enabled = false``, see benchmarks/bench_arbitration.py) the same probes measured 20-30
source flips a second, a base that never holds either command, and 45 degrees off with
perpendicular senders: every assertion below fails there.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from ppf_driver.service.client import PpfClient
from ppf_driver.service.zenoh_config import loopback_config
from testkit.reliability import arbitration_probe as ap
from testkit.service_rig import Rig

TIMEOUT = 0.5  # the packaged timeout of every input (s)


def test_opposite_senders_the_base_follows_the_first_only(rig: Rig) -> None:
    p = ap.probe_opposite(rig)
    assert p.flips_per_s == 0.0, f"the held command changed sender {p.flips_per_s:.1f} times/s"
    assert p.vx_min > 0.28, f"the base slowed to vx = {p.vx_min:.3f} m/s (alpha sends +0.3)"
    assert p.vy_max_abs < 0.02
    # Odometry (the service's own, from the wheels): alpha's 0.3 m/s all the way.
    assert p.odom_dx > 0.95 * 0.3 * p.odom_dt, f"{p.odom_dx:.3f} m in {p.odom_dt:.2f} s"
    alpha, bravo = p.counts("json", "alpha"), p.counts("json", "bravo")
    assert bravo["conflict"] >= 50 and bravo["accepted"] == 0, bravo
    assert alpha["conflict"] == 0 and alpha["accepted"] > 100, alpha
    arb = p.status["arbitration"]
    assert arb["active"] == {"input": "json", "source": "alpha"}
    assert arb["inputs"]["json"]["holder"] == "alpha"
    assert arb["conflicts"] == bravo["conflict"]
    assert p.state["arbitration"] == {"input": "json", "source": "alpha"}  # ppf/state too
    # ppf/status keeps its fields; the configuration shows the inputs.
    assert {"mode", "health", "drives", "commands", "configuration", "zenoh"} <= set(p.status)
    assert p.status["configuration"]["arbitration"]["inputs"]["json"]["priority"] == 50


def test_perpendicular_senders_no_diagonal(rig: Rig) -> None:
    p = ap.probe_perpendicular(rig)
    assert p.direction_error_deg < 3.0, f"{p.direction_error_deg:.1f} deg off alpha's +x"
    assert p.vy_max_abs < 0.02, f"vy = {p.vy_max_abs:.3f} m/s: bravo's +y leaked in"
    heading = math.degrees(math.atan2(p.odom_dy, p.odom_dx))
    assert abs(heading) < 1.0, f"odometry went {heading:.1f} deg off +x"
    assert p.odom_dx > 0.95 * 0.3 * p.odom_dt, f"{p.odom_dx:.3f} m in {p.odom_dt:.2f} s"
    assert p.flips_per_s == 0.0


def test_the_second_sender_takes_over_after_the_first_is_silent(rig: Rig) -> None:
    p, reached = ap.probe_takeover(rig)
    assert reached, "the base never followed bravo after alpha stopped"
    # Not before alpha's input timed out (arrival is after the put, so this is strict) ...
    assert p.takeover_s > TIMEOUT, f"bravo drove {p.takeover_s:.3f} s after alpha's last put"
    # ... and then at once (a generous bound: two cycles past the timeout plus load).
    assert p.takeover_s < TIMEOUT + 0.3, p.takeover_s
    bravo = p.counts("json", "bravo")
    assert bravo["conflict"] >= 25 and bravo["accepted"] > 0, bravo
    assert p.status["arbitration"]["active"] == {"input": "json", "source": "bravo"}
    assert p.status["arbitration"]["takeovers"] == 1


def test_a_higher_input_overrides_a_lower_one_and_releases_it(rig: Rig) -> None:
    p = ap.probe_priority(rig)
    assert p.reached_teleop, "the teleop command (priority 100) never took over from rmw (10)"
    assert p.held_teleop_error < 0.01, f"strayed {p.held_teleop_error:.3f} m/s from teleop"
    assert math.isfinite(p.override_s) and p.override_s < 0.2, p.override_s
    during = p.status_during["arbitration"]
    assert during["active"] == {"input": "teleop", "source": "dashboard-teleop"}
    rmw = during["inputs"]["rmw"]
    assert rmw["holder"] == p.gid, "the rmw sender is named by its attachment's GID"
    assert rmw["sources"][p.gid]["overridden"] >= 25
    assert p.reached_rmw_again, "rmw never drove again after teleop went silent"
    assert TIMEOUT < p.release_s < TIMEOUT + 0.3, p.release_s
    assert p.status_after["arbitration"]["active"] == {"input": "rmw", "source": p.gid}


def test_a_rejected_sender_never_refreshes_the_stale_timer(make_rig: Callable[..., Rig]) -> None:
    """With the json input's timeout (2 s) above the stale timeout (0.5 s): the holder stops,
    bravo streams on; the base must stop on the stale timer and stand until the input is free."""
    rig = make_rig(arbitration={"inputs": {"json": {"timeout_s": 2.0}}})
    first, second = (0.3, 0.0, 0.0), (0.0, 0.3, 0.0)
    a = ap.Sender(rig, "alpha", first)
    b = ap.Sender(rig, "bravo", second)
    try:
        a.start()
        assert ap.eventually(rig.reaches(first))
        b.start()
        time.sleep(0.5)
        a.stop()
        stopped = a.last_put
        rig.wait_standing("the base to stop on the stale timer while bravo streams")
        assert time.monotonic() < stopped + 2.0, "the base did not stop before the takeover"
        state = rig.telemetry.last_state()
        assert state is not None and state["command"]["state"] == "stale"
        assert state["command"]["source"] == "alpha"
        while time.monotonic() < stopped + 1.9:
            assert rig.standing(), "the base moved before bravo could take the input"
            time.sleep(0.02)
        assert ap.eventually(rig.reaches(second)), "bravo never drove after the timeout"
        assert time.monotonic() > stopped + 2.0
    finally:
        a.close()
        b.close()


def test_the_estop_is_not_arbitrated(rig: Rig) -> None:
    """alpha holds the json input; an e-stop from any client (here bravo's) stops the base."""
    a = ap.Sender(rig, "alpha", (0.3, 0.0, 0.0))
    try:
        a.start()
        assert ap.eventually(rig.reaches((0.3, 0.0, 0.0)))
        with PpfClient(loopback_config(connect=[rig.port]), source="bravo") as bravo:
            rig.wait_for(rig.standing, "the base to stop", action=lambda: bravo.estop(True))
            assert rig.status()["arbitration"]["active"] == {"input": "json", "source": "alpha"}
    finally:
        a.close()
