"""Fixtures of the service integration tests: `rig` (once per drive protocol) and `make_rig`,
built by `testkit.service_rig.start_rig` (the service, the simulator, a Zenoh client)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest

from testkit.service_rig import PROTOCOLS, Protocol, Rig, start_rig


@pytest.fixture
def make_rig() -> Iterator[Callable[..., Rig]]:
    rigs: list[Rig] = []

    def make(protocol: Protocol = "cia402", **overrides: dict[str, Any]) -> Rig:
        rig = start_rig(protocol, **overrides)
        rigs.append(rig)
        return rig

    yield make
    first: BaseException | None = None
    for rig in reversed(rigs):
        try:
            rig.close()
        except BaseException as err:
            first = first or err
    if first is not None:
        raise first


@pytest.fixture(params=PROTOCOLS)
def protocol(request: pytest.FixtureRequest) -> Protocol:
    """Each drive protocol in turn: the service tests run against both."""
    value: Protocol = request.param
    return value


@pytest.fixture
def rig(make_rig: Callable[..., Rig], protocol: Protocol) -> Rig:
    return make_rig(protocol)
