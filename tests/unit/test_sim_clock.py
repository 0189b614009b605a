"""The simulator's clock thread work, on a clock passed in: heartbeat producers share the
wake-ups of their period, and the next wake-up is the earliest thing due."""

from __future__ import annotations

import itertools
import uuid

import can
import pytest

from hw.config import DEFAULT_CONFIG_PATH, load_hw_config
from sim_backend.sim import SimUndercarriage


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def rig():
    channel = f"sim-clock-{uuid.uuid4().hex[:8]}"
    cfg = load_hw_config(DEFAULT_CONFIG_PATH).with_bus(f"virtual:{channel}")
    clock = FakeClock()
    sim_bus = can.Bus(interface="virtual", channel=channel)
    spy = can.Bus(interface="virtual", channel=channel)
    sim = SimUndercarriage(cfg, sim_bus, own_bus=True, clock=clock, ground_truth=False)
    yield sim, clock, spy
    sim_bus.shutdown()
    spy.shutdown()


def _frames(spy: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := spy.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def test_producers_of_one_period_share_their_sends_and_no_interval_exceeds_the_period(rig):
    sim, clock, spy = rig
    period = 0.1
    created = {0x701: 100.013, 0x703: 100.057}
    sent: dict[int, list[float]] = {cob: [] for cob in created}
    for _ in range(1000):  # 1 s in 1 ms ticks
        clock.now = round(clock.now + 0.001, 6)
        for cob, at in created.items():
            if abs(clock.now - at) < 1e-9:
                sim._network.send_periodic(cob, b"\x05", period)
        sim._tick(clock.now, full=False)
        for msg in _frames(spy):
            sent[msg.arbitration_id].append(clock.now)
    for cob, times in sent.items():
        assert times[0] == pytest.approx(created[cob])  # the first at once
        gaps = [b - a for a, b in itertools.pairwise(times)]
        assert max(gaps) <= period + 1e-6 and len(times) >= 9
    assert sent[0x701][1:] == sent[0x703][1:]  # then on the same grid


def test_the_next_wake_up_is_the_earliest_thing_due(rig):
    sim, clock, _spy = rig
    sim._next_full = clock.now + 10.0
    assert sim._next_due(clock.now, ticking=False) == pytest.approx(clock.now + sim.idle_s)
    assert sim._next_due(clock.now, ticking=True) == pytest.approx(clock.now + sim.tick_s)
    task = sim._network.send_periodic(0x702, b"\x05", 1.0)
    assert sim._next_due(clock.now, ticking=False) == pytest.approx(task.due)
    sim._tick(clock.now, full=False)  # sent: the next one on the grid, later than idle_s
    assert sim._next_due(clock.now, ticking=False) == pytest.approx(clock.now + sim.idle_s)
    drive = sim.drives[0]
    # the consumer: node 0x7F, 200 ms, armed by a heartbeat
    drive.node.set_data(0x1016, 1, (0x7F << 16 | 200).to_bytes(4, "little"))
    drive.on_heartbeat(0x7F, clock.now)
    assert sim._next_due(clock.now, ticking=False) == pytest.approx(clock.now + 0.2)
