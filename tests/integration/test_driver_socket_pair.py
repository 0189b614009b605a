"""The driver's send side on a socket pair (the path of the simulator in its own process), seen
from the wire and from a misbehaving caller: one datagram per cycle with exactly the old
frames, bad set points send nothing, a failed send is a fault, not an exception.

The simulator runs in this process on the far end of a relay that records every datagram the
driver sends (`testkit.wire.Relay`); each test steps the loop in lock-step.
"""

from __future__ import annotations

import time
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial

import numpy as np
import pytest

from hw import cia402_codec as c
from hw import driver as driver_module
from hw.config import DEFAULT_CONFIG_PATH, HwConfig, hw_config_from_dict
from hw.driver import UndercarriageDriver
from hw.frame_io import cycle_sender
from hw.protocol import make_protocol
from hw.socket_bus import SocketPairBus
from hw.types import DriveChainState, FaultCause
from sim_backend.link import SimSocketBus
from sim_backend.sim import SimUndercarriage
from testkit.wire import Relay, old_frames, pair_datagram, reference_counts, scaling_of

M = 4


@dataclass
class PairRig:
    cfg: HwConfig
    relay: Relay
    sim: SimUndercarriage
    drv: UndercarriageDriver

    def cycle(self, steer: object, drive: object) -> None:
        self.drv.cycle(steer, drive, time.monotonic())  # type: ignore[arg-type]
        self.drv.wait_for_feedback(0.5)

    def next_sent(self) -> bytes:
        return self.relay.sent.get(timeout=2.0)

    def nothing_sent(self) -> bool:
        time.sleep(0.05)
        return self.relay.drain() == []


@pytest.fixture(params=["compiled", "plain"])
def rig(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> Iterator[PairRig]:
    """Both set point encoders (`hw.setpoint_kernel` where numba runs, plain Python)."""
    compiled = request.param == "compiled"
    if compiled:
        pytest.importorskip("numba")
    monkeypatch.setattr(driver_module, "cycle_sender", partial(cycle_sender, compiled=compiled))
    data = tomllib.loads(DEFAULT_CONFIG_PATH.read_text())
    data["drives"].update(
        {
            "steer_heartbeat_timeout_ms": 1000,
            "drive_heartbeat_timeout_ms": 1000,
            "host_heartbeat_timeout_ms": 600,
            "pdo_max_missed": 3,
        }
    )
    cfg = hw_config_from_dict(data, "test-pair.toml")
    relay = Relay()
    sim = SimUndercarriage(cfg, SimSocketBus(sock=relay.sim), own_bus=True).start()
    bus = SocketPairBus(sock=relay.host)
    drv = UndercarriageDriver(cfg, bus=bus)
    try:
        drv.start()
        assert drv._tx is not None and drv._tx.compiled is compiled
        r = PairRig(cfg, relay, sim, drv)
        r.cycle(np.zeros(M), np.zeros(M))
        relay.drain()
        yield r
    finally:
        drv.shutdown()
        sim.stop()
        relay.close()
        bus.shutdown()  # given to the driver, not owned by it


def quick_stop_datagram(cfg: HwConfig) -> bytes:
    proto = make_protocol(cfg, print, time.monotonic)
    return pair_datagram(old_frames(proto, np.zeros(2 * M, np.int64), False))


def test_each_cycle_is_one_datagram_of_the_old_frames(rig: PairRig) -> None:
    proto = make_protocol(rig.cfg, print, time.monotonic)
    scaling = scaling_of(rig.cfg)
    rng = np.random.default_rng(7)
    tx0 = rig.drv.stats.tx_frames
    for k in range(25):
        steer, drive = rng.normal(0, 0.5, M), rng.normal(0, 5.0, M)
        if k == 3:  # exact ties of counts are rounded half to even, negative zero is 0
            steer = np.array([0.5, -0.5, 2.5, -0.0]) / [s * q for s, q, _ in scaling[:M]]
        rig.cycle(steer, drive)
        counts, _ = reference_counts(np.concatenate([steer, drive]), scaling)
        assert rig.next_sent() == pair_datagram(old_frames(proto, counts, True))
    assert rig.nothing_sent()
    assert rig.drv.stats.tx_frames - tx0 == 25 * 10
    assert rig.drv.faults() == [] and rig.drv.state is DriveChainState.OPERATIONAL


@pytest.mark.parametrize(
    ("steer", "drive"),
    [
        (np.array([0.0, np.nan, 0.0, 0.0]), np.zeros(M)),
        (np.zeros(M), np.array([0.0, 0.0, np.inf, 0.0])),
        (np.zeros(M), np.array([-np.inf, 0.0, 0.0, 0.0])),
        (np.zeros(3), np.zeros(M)),
        (np.zeros(M), np.zeros((2, M))),
        ([0.0, 0.0, 0.0, float("nan")], [0.0] * M),
        (np.zeros(M, dtype=np.float32), np.array([0, 0, 0, np.nan], dtype=np.float32)),
    ],
)
def test_bad_set_points_raise_and_send_nothing(rig: PairRig, steer: object, drive: object) -> None:
    stats = rig.drv.stats
    before = (stats.tx_frames, stats.tx_bits, stats.cycles, stats.clipped_setpoints)
    with pytest.raises(ValueError, match="rate"):
        rig.drv.cycle(steer, drive, time.monotonic())  # type: ignore[arg-type]
    assert rig.nothing_sent()
    assert (stats.tx_frames, stats.tx_bits, stats.cycles, stats.clipped_setpoints) == before
    assert rig.drv.state is DriveChainState.OPERATIONAL
    rig.cycle(np.zeros(M), np.full(M, 1.0))  # the next good cycle goes out as usual
    assert len(rig.relay.drain()) == 1


def test_huge_set_points_are_clipped_to_max_velocity_and_counted(rig: PairRig) -> None:
    proto = make_protocol(rig.cfg, print, time.monotonic)
    vmax = np.array([mc.max_velocity for mc in rig.cfg.drives.motors])
    clipped0 = rig.drv.stats.clipped_setpoints
    for steer, drive in [
        (np.full(M, 1e300), np.full(M, -1e300)),  # the counts overflow a float
        (np.full(M, -1e6), np.array([1e6, 0.0, -1e6, 0.0])),
        ([1e6] * M, (-1e300, 0.0, 0.0, 0.0)),  # not arrays: the checked path
    ]:
        rig.cycle(steer, drive)
        counts, _ = reference_counts(np.concatenate([steer, drive]), scaling_of(rig.cfg))
        assert np.all(np.abs(counts[np.abs(counts) > 0]) == vmax[np.abs(counts) > 0].astype(int))
        assert rig.next_sent() == pair_datagram(old_frames(proto, counts, True))
    assert rig.drv.stats.clipped_setpoints - clipped0 == 8 + 6 + 5


def test_a_send_that_fails_is_a_bus_error_fault_and_the_quick_stop(rig: PairRig) -> None:
    rig.relay.stop_reading_host()  # the peer is gone for the driver's sends
    rig.drv.cycle(np.zeros(M), np.full(M, 1.0), time.monotonic())  # no exception
    assert rig.drv.state is DriveChainState.FAULT
    faults = [f for f in rig.drv.faults() if f.cause is FaultCause.BUS_ERROR]
    assert faults and "send of 10 frames failed" in faults[0].detail
    rig.drv.cycle(np.zeros(M), np.full(M, 1.0), time.monotonic())  # still no exception


def test_not_operational_every_cycle_sends_the_quick_stop(rig: PairRig) -> None:
    quick_stop = quick_stop_datagram(rig.cfg)
    rig.drv.stop_all()
    assert rig.drv.state is DriveChainState.HALTED
    assert rig.next_sent() == quick_stop
    rig.cycle(np.full(M, 0.3), np.full(M, 2.0))  # the set points are checked, not sent
    assert rig.next_sent() == quick_stop
    with pytest.raises(ValueError, match="finite"):
        rig.drv.cycle(np.full(M, np.nan), np.zeros(M), time.monotonic())
    assert rig.nothing_sent()
    rig.drv.reset_faults()
    rig.relay.drain()  # the recovery's SDO traffic
    assert rig.drv.state is DriveChainState.OPERATIONAL
    rig.cycle(np.zeros(M), np.full(M, 2.0))
    sent = rig.next_sent()
    assert sent != quick_stop and len(sent) == len(quick_stop)
    cw = {c.RPDO1.unpack(sent[k * 14 + 6 : k * 14 + 12])[0] for k in range(2 * M)}
    assert cw == {c.Controlword.ENABLE_OPERATION}
