"""Fixtures of the reliability suite: the integration rig (service + sim + client), reused.

`make_rig` comes from tests/integration/conftest.py (`testkit.service_rig.start_rig`): the
packaged Care-O-bot 3 config on a python-can virtual channel of its own, the SimUndercarriage
in this process, a loopback Zenoh client. Its supervision tolerances (RIG_DRIVES there) are relaxed
for two shared cores; benchmarks/bench_reliability.py measures with the packaged ones
(`testkit.reliability.drive.PACKAGED_DRIVES`).
"""

from __future__ import annotations

from collections.abc import Callable

import pytest

# The same fixtures as the integration suite, not a copy of them.
from testkit.service_rig import Rig, start_rig
from tests.integration.conftest import make_rig

__all__ = ["Rig", "make_rig", "rig", "start_rig"]


@pytest.fixture
def rig(make_rig: Callable[..., Rig]) -> Rig:
    """The CiA 402 rig: the fault rows inject CiA 402 faults (EMCY, frames of its PDOs)."""
    return make_rig()
