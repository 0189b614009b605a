"""Load: a 10 kHz cmd_vel flood from another process, and 20 telemetry subscribers (issue 9).

Asserted: the newest command wins (after the flood the filter holds exactly the last value
sent, and no older value shows up after a newer one), the loop runs on without a drive fault,
every subscriber gets telemetry. The timing and memory figures are printed by
benchmarks/bench_reliability.py (no timing assertions on two shared cores).
"""

from __future__ import annotations

import itertools

import pytest

from hw.types import DriveChainState
from testkit.reliability import load
from testkit.service_rig import Rig


@pytest.mark.slow
def test_cmd_vel_flood_newest_command_wins_and_the_loop_runs_on(rig: Rig) -> None:
    out = load.row_flood(rig, rate=10_000.0, seconds=2.0)
    assert out["received"] > 0.5 * out["sent"], out  # the flood reached the service
    # Latest wins: the slot replaced (dropped) older commands instead of queueing them.
    assert out["twist_replaced"] > 0.5 * out["received"], out
    last = list(out["last"])
    seen = [r for r in out["requested_seen"] if r is not None]
    assert seen and seen[-1] == pytest.approx(last), (seen[-5:], last)
    # vx only rises during the flood: an older command taking over again would show as a drop.
    vx = [r[0] for r in seen]
    assert all(b >= a - 1e-12 for a, b in itertools.pairwise(vx)), vx
    assert out["state"] is DriveChainState.OPERATIONAL
    assert rig.service.loop.running


def test_twenty_telemetry_subscribers_all_get_state_and_odom(rig: Rig) -> None:
    out = load.row_subscribers(rig, sessions=20, seconds=2.0)
    assert out["every_session_got_both"], out
    assert out["state"] is DriveChainState.OPERATIONAL
    assert out["follows"], out
    assert rig.service.loop.running
