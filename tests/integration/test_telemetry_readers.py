"""Telemetry is built only for a reader: no ppf/state or ppf/odom message (dict building,
JSON) while no subscriber matches, and it flows as soon as one does (real Zenoh sessions on
loopback, the simulated drives in their own process)."""

from __future__ import annotations

import time
import tomllib
from typing import Any

from ppf_driver.service.app import DriverService
from ppf_driver.service.client import PpfClient
from ppf_driver.service.config import DEFAULT_CONFIG, config_from_document
from ppf_driver.service.zenoh_config import loopback_config
from sim_backend.process import SimProcess
from testkit.net import free_port


def _wait(predicate: Any, timeout: float = 10.0) -> bool:
    until = time.monotonic() + timeout
    while time.monotonic() < until:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_no_telemetry_built_without_a_subscriber(tmp_path: Any) -> None:
    doc = tomllib.loads(DEFAULT_CONFIG.read_text(encoding="utf-8"))
    doc["service"]["state_dir"] = str(tmp_path)
    config = config_from_document(doc, "test", DEFAULT_CONFIG.parent)
    sim = SimProcess(doc).start()
    port = free_port()
    service = DriverService(config, bus=sim.bus, zenoh_config=loopback_config(listen_port=port))
    try:
        service.start()
        client = PpfClient(loopback_config(connect=[port]), source="pytest")
        try:
            # a client that only sends and queries status: nobody reads ppf/state or ppf/odom
            assert _wait(lambda: service.zenoh.stats()["telemetry_unread"]["state"] > 20)
            stats = service.zenoh.stats()
            assert stats["published"] == {"odom": 0, "state": 0}
            assert client.get_status()["mode"] == "running"  # the status snapshot still runs
            states: list[dict[str, Any]] = []
            client.subscribe_state(states.append)
            assert _wait(lambda: len(states) >= 5), "no ppf/state after a subscriber came"
            assert states[-1]["drive_chain"] == "operational"
            # the zones' real radius reaches the readers (the dashboard drew a made-up 1.0)
            assert states[-1]["zones"]["r_0"] == config.controller.r_0
            assert service.zenoh.stats()["published"]["odom"] == 0  # still nobody on odom
        finally:
            client.close()
    finally:
        service.request_stop()
        try:
            service.stop()
        finally:
            sim.stop()
