"""Fault table rows on the python-can virtual bus, in-process (issue 9).

Each row drives the base with a sweeping command (all eight motors turning), injects the fault,
checks that every motor stands, that the quick stop reached every live motor in one cycle, and
that the base drives again after the operator's recovery. The measured times are printed by
benchmarks/bench_reliability.py; the only timing bound asserted is the issue's "fault detected
within two cycles", counted in SYNC frames on the bus, not in seconds.
"""

from __future__ import annotations

import numpy as np
import pytest

from hw.types import DriveChainState, FaultCause
from testkit import wait
from testkit.reliability import drive, faults, load, stops
from testkit.service_rig import Rig

MOTORS = 8


@pytest.mark.parametrize("index", range(MOTORS))
def test_each_drive_dropping_out_stops_every_motor_and_reset_recovers(rig: Rig, index: int) -> None:
    mc = rig.config.hw.drives.motors[index]
    row = faults.row_drive_dropout(rig, index)
    m: stops.StopMeasurement = row.extra["measurement"]
    assert m.all_stopped, m.t_stop
    assert m.moving.all(), f"not every motor was turning at the injection: {m.moving}"
    # The host found the lost drive by its silence (TPDO answers or heartbeat), by node.
    causes = {(f.node, f.cause) for f in row.extra["faults"]}
    assert causes & {
        (mc.node_id, FaultCause.PDO_TIMEOUT),
        (mc.node_id, FaultCause.HEARTBEAT_LOST),
    }, causes
    # Every other motor got quick stop in the same cycle (one SYNC).
    qs = row.extra["quick_stop"]
    live = {x.node_id for x in rig.config.hw.drives.motors} - {mc.node_id}
    assert qs is not None and live <= qs.nodes_in_first_cycle, qs
    # The lost drive, cut off from the host, stopped on its own heartbeat consumer.
    losses = rig.sim.heartbeat_losses()[mc.node_id]
    assert losses, "the silent drive never noticed the host's heartbeat was gone"
    # Recovered: the reset_and_drive of the row saw every motor turning again.
    assert chain_ok(rig)


def chain_ok(rig: Rig) -> bool:
    return rig.service.driver.state is DriveChainState.OPERATIONAL and not np.isnan(
        float(rig.truth().twist[0])
    )


def test_emcy_is_detected_within_two_cycles_and_stops_every_motor_together(rig: Rig) -> None:
    node = 4
    row = faults.row_emcy(rig, node, 0x2310)
    m: stops.StopMeasurement = row.extra["measurement"]
    assert m.all_stopped and m.moving.all(), (m.t_stop, m.moving)
    causes = {(f.node, f.cause) for f in row.extra["faults"]}
    assert (node, FaultCause.EMCY) in causes, causes
    qs: stops.QuickStopCycle = row.extra["quick_stop"]
    # Issue bound: detected within two cycles, counted in SYNCs after the EMCY frame.
    assert qs is not None and qs.syncs_to_quick_stop <= 2, qs
    assert qs.nodes_in_first_cycle == {mc.node_id for mc in rig.config.hw.drives.motors}, qs
    assert chain_ok(rig)


@pytest.mark.parametrize("stale", [False, True], ids=["duplicated", "stale-copies"])
def test_duplicated_and_stale_copies_of_tpdos_and_heartbeats_do_not_confuse_supervision(
    rig: Rig, stale: bool
) -> None:
    out = faults.row_duplicates(rig, seconds=3.0, stale=stale)
    assert out["copies"] > 500, out  # 8 drives x 2 TPDOs x 50 Hz x 3 s, plus heartbeats
    assert out["state"] is DriveChainState.OPERATIONAL, out["new_faults"]
    assert out["new_faults"] == [], out["new_faults"]
    assert out["still_turning"], out


def test_late_answers_are_a_pdo_timeout_and_the_late_frames_do_not_undo_it(rig: Rig) -> None:
    node = 6
    missed = rig.config.hw.drives.pdo_max_missed
    # Late by seconds, many answers in a row: however many cycles a loaded machine skips or
    # runs as catch-up (not judged), more than pdo_max_missed pass without an answer.
    row = faults.row_late_answers(rig, node, delay=4.0, answers=3 * missed + 10)
    m: stops.StopMeasurement = row.extra["measurement"]
    assert m.all_stopped, m.t_stop
    assert (node, FaultCause.PDO_TIMEOUT) in {(f.node, f.cause) for f in row.extra["faults"]}
    assert row.extra["held"] is DriveChainState.FAULT
    qs = row.extra["quick_stop"]
    assert qs is not None
    assert qs.nodes_in_first_cycle == {mc.node_id for mc in rig.config.hw.drives.motors}, qs
    assert chain_ok(rig)


@pytest.mark.xfail(
    strict=True,
    reason="open: freshness counts answers, not their age; a drive answering every SYNC a few "
    "cycles late (a steady stream of stale TPDOs) is taken as fresh",
)
def test_a_steady_stream_of_late_answers_is_detected(rig: Rig) -> None:
    node = 6
    period = rig.config.service.period_s
    if rig.config.hw.drives.pdo_max_missed < 6:
        pytest.skip("needs pdo_max_missed > 5: a 5-cycle delay is caught by the count")
    with drive.commanding(rig):
        wait.wait_for(lambda: drive.all_motors_turning(rig), "every motor turning")
        for _ in range(3 * rig.config.hw.drives.pdo_max_missed + 50):
            rig.sim.inject_delay(node, 5 * period)  # every answer 5 cycles old on arrival
        try:
            wait.wait_for(
                lambda: drive.chain(rig) is DriveChainState.FAULT, "a fault", deadline=5.0
            )
        finally:
            rig.sim.clear(node)
    assert (node, FaultCause.PDO_TIMEOUT) in {
        (f.node, f.cause) for f in rig.service.driver.faults()
    }


def test_bus_off_stops_every_drive_on_its_own_watchdog_and_restart_recovers(rig: Rig) -> None:
    row = faults.row_bus_off(rig)
    m: stops.StopMeasurement = row.extra["measurement"]
    assert m.all_stopped, m.t_stop
    assert FaultCause.BUS_OFF in {f.cause for f in row.extra["faults"]}
    assert row.extra["bus"].value == "bus off"
    # Cut off from the host, every drive found its heartbeat gone by itself.
    assert all(n >= 1 for n in row.extra["losses"].values()), row.extra["losses"]
    assert rig.service.driver.bus_state.value == "error active"
    assert chain_ok(rig)


def test_frozen_service_every_drive_quick_stops_by_itself_and_a_restart_recovers(
    rig: Rig,
) -> None:
    row = faults.row_frozen_service(rig)
    m: stops.StopMeasurement = row.extra["measurement"]
    assert m.all_stopped and m.moving.all(), (m.t_stop, m.moving)
    consumer = row.extra["consumer"]
    for node, losses in row.extra["losses"].items():
        assert len(losses) == 1, (node, losses)
        assert losses[0].deadline - losses[0].last_heartbeat == pytest.approx(consumer)
        assert losses[0].reaction.value == "quick stop active", (node, losses[0])


def test_stalled_loop_stops_feeding_the_watchdog_and_the_drives_stop_by_themselves(
    make_rig: object, tmp_path: object, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = str(tmp_path / "notify.sock")  # type: ignore[operator]
    notify = faults.NotifyListener(path)
    notify.start()
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")  # the unit's WatchdogSec=2
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    try:
        rig = make_rig()  # type: ignore[operator]
        wait.wait_for(lambda: len(notify.pings()) >= 2, "watchdog pings from the loop")
        row = faults.row_stalled_loop(rig, notify)
    finally:
        notify.stop()
    m: stops.StopMeasurement = row.extra["measurement"]
    assert row.extra["pings_before"] >= 2
    assert row.extra["pings_during"] == 0, "a watchdog ping came from a stalled loop"
    assert m.all_stopped and m.moving.all(), (m.t_stop, m.moving)
    assert all(len(v) >= 1 for v in row.extra["losses"].values()), row.extra["losses"]
    assert row.extra["held"] is DriveChainState.FAULT  # the base does not run off afterwards
    assert chain_ok(rig)


def test_zenoh_peers_coming_and_going_leave_the_loop_and_liveliness_alone(rig: Rig) -> None:
    out = load.row_peers(rig, rounds=15, per_round=4)
    assert out["telemetry_received_by_peers"] > 0, out
    assert out["liveliness_lost"] == [], out
    assert out["new_faults"] == [], out["new_faults"]
    assert out["still_turning"], out
    assert rig.service.loop.running


def test_cpu_load_on_both_cores_the_base_still_follows(rig: Rig) -> None:
    out = load.row_cpu_load(rig, seconds=3.0)
    assert out["busy_procs_alive"], "the load processes died: the row measured nothing"
    assert out["follows"], out
    assert out["state"] is DriveChainState.OPERATIONAL, out["new_faults"]
    assert rig.service.loop.running
