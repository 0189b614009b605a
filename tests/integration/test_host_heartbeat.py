"""The host heartbeat and the start-up against booting drives, both protocols, on a virtual bus.

CiA 301: a heartbeat consumer entry (0x1016) with node ID 0 is unused. The host therefore
heartbeats on 0x700 + `[bus] host_node_id` (127 by default) and writes that ID into every
drive's consumer entry; the emulated drives ignore node-ID-0 entries as a conformant drive does,
so the host-loss stop is tested as it works on a real robot. Start-up waits up to the start
timeout for drives that are still booting and names the ones that never answer.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterator

import can
import pytest

from hw import cia402_codec as c
from hw.types import DriveChainState
from ppf_driver.errors import DriveError
from testkit.driver_rig import WATCHDOG_MS, close_rig, open_rig
from testkit.driver_rig import DriverRig as Rig

NODES = [1, 3, 5, 7, 2, 4, 6, 8]


@pytest.fixture(params=["cia402", "elmo"])
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    r = open_rig(request.param)
    try:
        r.drv.start(timeout_s=20.0)
        r.step(n=3)
        yield r
    finally:
        close_rig(r)


def emcy_codes(frames: list[can.Message], node: int) -> list[int]:
    return [
        int.from_bytes(bytes(m.data[:2]), "little")
        for m in frames
        if m.arbitration_id == c.EMCY_BASE + node and len(m.data) == 8
    ]


def motor_runs(rig: Rig, node: int) -> bool:
    """Whether the emulated drive would still drive its motor (CiA 402 operation enabled, or
    an Elmo with MO=1)."""
    drive = rig.sim.drive(node)
    if hasattr(drive, "mo"):
        return bool(drive.mo)
    return drive.state is c.Cia402State.OPERATION_ENABLED


def test_every_drive_watches_the_host_node_id_the_host_heartbeats_on(rig: Rig) -> None:
    host = rig.cfg.bus.host_node_id
    assert host == 127
    rig.frames()
    rig.step(n=5)
    ids = [m.arbitration_id for m in rig.frames()]
    assert ids.count(0x700 + host) == 5 and 0x700 not in ids
    for node in NODES:
        entry = rig.sim.drive(node).u(c.CONSUMER_HEARTBEAT, 1)
        assert entry == (host << 16) | WATCHDOG_MS, f"node {node}: 0x1016:1 = 0x{entry:08X}"


def test_a_silent_host_stops_every_drive_with_an_emcy(rig: Rig) -> None:
    """The host dies (no more cycles, no heartbeat): every drive's own watchdog stops it."""
    rig.step(drive=[1.0] * 4, n=10)
    rig.frames()
    assert all(motor_runs(rig, n) for n in NODES)
    time.sleep(WATCHDOG_MS / 1000.0 * 2 + 0.3)
    frames = rig.frames()
    for node in NODES:
        assert c.EMCY_HEARTBEAT_LOST in emcy_codes(frames, node), f"node {node}: no EMCY 0x8130"
        assert not motor_runs(rig, node), f"node {node} still drives its motor"
        assert rig.sim.heartbeat_losses()[node], f"node {node}: no heartbeat loss recorded"
    assert rig.wait_all_still(timeout=5.0)


def test_a_consumer_entry_with_node_id_0_watches_nothing(rig: Rig) -> None:
    """What the service wrote before (0x1016:1 = 0 << 16 | time, heartbeat on 0x700): a
    conformant drive ignores that entry, so a dead host leaves the motors running."""
    entry = ((0 << 16) | WATCHDOG_MS).to_bytes(4, "little")
    with rig.sim._lock:  # the drives' OD as the old host's SDO writes left it
        for node in NODES:
            rig.sim.drive(node).node.set_data(c.CONSUMER_HEARTBEAT, 1, entry)
    for _ in range(5):
        rig.spy.send(can.Message(arbitration_id=0x700, data=b"\x05", is_extended_id=False))
        rig.step(drive=[1.0] * 4)
    rig.frames()
    time.sleep(WATCHDOG_MS / 1000.0 * 3)
    frames = rig.frames()
    for node in NODES:
        assert c.EMCY_HEARTBEAT_LOST not in emcy_codes(frames, node), f"node {node}"
        assert motor_runs(rig, node), f"node {node} stopped on an unused consumer entry"
        assert not rig.sim.heartbeat_losses()[node]
    assert abs(rig.sim.ground_truth().rolling).max() > 0.5  # the wheels still roll


@pytest.mark.parametrize("protocol", ["cia402", "elmo"])
def test_start_up_waits_for_drives_that_boot_late(
    protocol: str, caplog: pytest.LogCaptureFixture
) -> None:
    """Drives powering up 5 s after the host starts: the start-up waits (it used to fail
    within 3 s with "SDO read 0x1000:0 failed") and logs which drives it waits for."""
    r = open_rig(protocol, boot_delay={3: 5.0, 6: 5.0})
    try:
        t0 = time.monotonic()
        with caplog.at_level(logging.WARNING, logger="hw.cia402"):
            r.drv.start(timeout_s=25.0)
        assert time.monotonic() - t0 >= 4.5
        assert r.drv.state is DriveChainState.OPERATIONAL
        waiting = [rec.getMessage() for rec in caplog.records if "waiting" in rec.getMessage()]
        assert waiting, "the start-up did not say what it waits for"
        assert "node 3 (steer2)" in waiting[0] and "node 6 (drive3)" in waiting[0]
        assert "node 1 " not in waiting[0]
        r.step(n=3)
        assert r.drv.faults() == []
    finally:
        close_rig(r)


@pytest.mark.parametrize("protocol", ["cia402", "elmo"])
def test_a_drive_that_never_boots_is_named_after_the_start_timeout(protocol: str) -> None:
    r = open_rig(protocol, boot_delay={5: math.inf})
    try:
        t0 = time.monotonic()
        with pytest.raises(DriveError, match=r"node 5 \(steer3\): not booted") as err:
            r.drv.start(timeout_s=2.0)
        assert time.monotonic() - t0 >= 2.0
        assert "node 1 " not in str(err.value) and "start timeout" in str(err.value)
        assert r.drv.state is DriveChainState.STOPPED
    finally:
        close_rig(r)
