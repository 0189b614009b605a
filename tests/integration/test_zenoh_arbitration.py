"""Arbitration at the Zenoh edge: ZenohIO with an Arbiter against PpfClients (real loopback
sessions), on a hand-driven clock, so that the timeouts pass only when the test says so.

A rejected sender's command never enters the latest-value slot (so it can neither reach the
filter nor refresh its stale timer); rmw_zenoh senders are told apart by their attachment's
GID; one without a readable attachment is the rmw input's anonymous source.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from ppf_driver.service.arbitration import Arbiter
from ppf_driver.service.client import PpfClient
from ppf_driver.service.codecs import twist_to_cdr
from ppf_driver.service.zenoh_config import loopback_config
from ppf_driver.service.zenoh_io import ZenohIO
from testkit.net import free_port
from testkit.wait import wait_for


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock() -> Clock:
    return Clock()


@pytest.fixture
def edge(clock: Clock) -> Iterator[tuple[ZenohIO, int]]:
    port = free_port()
    with ZenohIO(loopback_config(listen_port=port), clock=clock, arbiter=Arbiter()) as io:
        yield io, port


def _received(io: ZenohIO, encoding: str) -> int:
    count: int = io.stats()["received"][encoding]
    return count


MARK = 0.0123


def _wait_in_slot(io: ZenohIO, vx: float, action: Callable[[], None] | None) -> None:
    seen: list[float] = []

    def poll() -> bool:
        batch = io.take_inputs()
        if batch.twist is not None:
            seen.append(batch.twist[0].vx)
        return vx in seen

    wait_for(poll, f"vx = {vx} in the slot", action)


def _slot_until(io: ZenohIO, send: Callable[[float], None], vx: float) -> None:
    """Send `vx` (repeatedly) until it is in the slot, then one marker and wait for it: every
    earlier command of that session (in order on one link) has then arrived; slot empty."""
    _wait_in_slot(io, vx, lambda: send(vx))
    send(MARK)
    _wait_in_slot(io, MARK, None)


def test_a_rejected_sender_never_reaches_the_slot(edge: tuple[ZenohIO, int], clock: Clock) -> None:
    io, port = edge
    with (
        PpfClient(loopback_config(connect=[port]), source="one") as one,
        PpfClient(loopback_config(connect=[port]), source="two") as two,
    ):
        _slot_until(io, lambda v: one.send_twist(v, 0, 0), 0.1)
        start = _received(io, "json")
        for _ in range(20):
            two.send_twist(-0.2, 0, 0)
        wait_for(lambda: _received(io, "json") >= start + 20, "two's 20 commands")
        assert io.take_inputs().twist is None, "a rejected command entered the slot"
        status = io.arbitration()
        assert status["inputs"]["json"]["sources"]["two"]["conflict"] == 20
        assert status["active"] == {"input": "json", "source": "one"}
        clock.now += 0.5  # exactly the timeout: one still holds
        two.send_twist(-0.2, 0, 0)
        wait_for(lambda: _received(io, "json") >= start + 21, "one more")
        assert io.take_inputs().twist is None
        clock.now += 0.01  # one silent past its timeout: the next sender takes over
        _slot_until(io, lambda v: two.send_twist(v, 0, 0), -0.3)
        assert io.arbitration_active() == {"input": "json", "source": "two"}
        assert io.arbitration()["takeovers"] == 1


def test_rmw_senders_are_told_apart_by_their_gid(edge: tuple[ZenohIO, int]) -> None:
    io, port = edge
    with (
        PpfClient(loopback_config(connect=[port]), rmw_gid=b"\x01" * 16) as nav,
        PpfClient(loopback_config(connect=[port]), rmw_gid=b"\x02" * 16) as other,
    ):
        _slot_until(io, lambda v: nav.send_twist(v, 0, 0, encoding="cdr-rmw"), 0.1)
        start = _received(io, "cdr-rmw")
        other.send_twist(0.5, 0, 0, encoding="cdr-rmw")
        # Without an attachment rmw_zenoh drops a sample; so does the service's rmw screening,
        # before the arbitration (counted as bad_attachment, never an anonymous sender).
        other.send_twist(0.5, 0, 0, encoding="cdr-rmw", rmw_attachment=False)
        other.put(nav.keys.cmd_vel_rmw_publish(0), twist_to_cdr(0.5, 0, 0))
        wait_for(lambda: _received(io, "cdr-rmw") >= start + 1, "the other sender's command")
        wait_for(
            lambda: io.stats()["ros"]["rejected"]["bad_attachment"] >= 2,
            "the two samples without an attachment dropped",
        )
        assert io.take_inputs().twist is None
        sources = io.arbitration()["inputs"]["rmw"]["sources"]
        assert sources["01" * 16]["accepted"] >= 1
        assert sources["02" * 16]["conflict"] == 1
        assert "cdr-rmw" not in sources
        assert io.arbitration_active() == {"input": "rmw", "source": "01" * 16}


def test_a_garbage_attachment_never_reaches_the_arbiter(edge: tuple[ZenohIO, int]) -> None:
    io, port = edge
    with PpfClient(loopback_config(connect=[port])) as c:
        key = c.keys.cmd_vel_rmw_publish(0)
        wait_for(
            lambda: io.stats()["ros"]["rejected"]["bad_attachment"] >= 3,
            "garbage attachments dropped",
            lambda: c._session.put(key, twist_to_cdr(0.2, 0, 0), attachment=b"\xff" * 5),
        )
        assert io.take_inputs().twist is None
        assert _received(io, "cdr-rmw") == 0
        assert "rmw" not in (io.arbitration_active() or {}).values()


def test_without_an_arbiter_the_status_says_so() -> None:
    port = free_port()
    with (
        ZenohIO(loopback_config(listen_port=port)) as io,
        PpfClient(loopback_config(connect=[port])) as c,
    ):
        assert c.get_status(timeout=5.0)["arbitration"] == {"enabled": False}
        assert io.arbitration_active() is None
