"""Who may drive (issue 16): `ppf-driver certs` output on a running service, real TLS sessions.

One rig: the simulated undercarriage on a python-can virtual channel and the driver service
on DIR/zenoh-robot.json5 from `ppf_driver.commands.certs.generate` (listening on
tls/127.0.0.1:PORT, mutual TLS, ACL by certificate common name). Every client is a real Zenoh
session over TLS on loopback. What is checked is what reached the service (its Zenoh edge's
received counters, the command filter's accepted count, the e-stop state in ppf/status) and
what the simulated base did (its ground truth), never only the absence of an error.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from ppf_driver.commands.certs import generate
from ppf_driver.service.client import PpfClient
from ppf_driver.service.codecs import twist_to_cdr
from ppf_driver.service.zenoh_config import load_config
from testkit.net import free_port
from testkit.reliability.access_rig import (
    DRIVE,
    PERIOD,
    TRY_S,
    WAIT,
    TlsRig,
    linked,
    open_client,
    start_tls_rig,
)
from testkit.wait import eventually


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TlsRig]:
    r = start_tls_rig(tmp_path_factory.mktemp("certs"))
    yield r
    r.close()


def _engage_as_op(rig: TlsRig) -> None:
    op = open_client(rig, "op")
    try:
        assert op.wait_alive(WAIT)
        assert eventually(lambda: (op.estop(True), rig.estop())[1], WAIT), "op's e-stop"
    finally:
        op.close()


def _release_as_op(rig: TlsRig) -> None:
    op = open_client(rig, "op")
    try:
        assert op.wait_alive(WAIT)
        assert eventually(lambda: (op.estop(False), not rig.estop())[1], WAIT), "op's release"
    finally:
        op.close()


def _attack(client: PpfClient) -> None:
    """Every way to move the base or free it, for TRY_S."""
    end = time.monotonic() + TRY_S
    while time.monotonic() < end:
        client.send_twist(*DRIVE)
        client.put("cmd_vel", twist_to_cdr(*DRIVE))
        client.send_twist(*DRIVE, encoding="cdr-rmw")
        client.estop(False)
        client.put("ppf/reset", b'{"reset": true}')
        time.sleep(PERIOD)


def _wait_standing(rig: TlsRig) -> None:
    assert eventually(rig.standing, WAIT), f"the base still moves: {rig.speed()}"


@pytest.mark.parametrize("name", ["nocert", "forged", "stranger", "watcher"])
def test_a_client_without_write_right_neither_drives_nor_releases(rig: TlsRig, name: str) -> None:
    _wait_standing(rig)
    _engage_as_op(rig)
    before, accepted = rig.received(), rig.accepted()
    try:
        client = open_client(rig, name)
    except zenoh.ZError:
        client = None  # refused at open: nothing can be sent at all
    try:
        connected = client is not None and eventually(lambda: linked(client), 2.0)
        # nocert and forged fail the TLS handshake; stranger and watcher are in, and denied
        # by the ACL (so the test shows the ACL, not a dead link, stops them). The stranger
        # matches no subject: it does not even see the liveliness token.
        assert connected is (name in ("stranger", "watcher")), f"{name}: connected={connected}"
        if name == "watcher":
            assert client is not None and client.wait_alive(WAIT)
        if client is not None:
            _attack(client)
            time.sleep(0.3)
        assert rig.received() == before, f"{name}: a denied put reached the service"
        assert rig.accepted() == accepted
        assert rig.estop(), f"{name} released the e-stop"
        assert rig.standing()
    finally:
        if client is not None:
            client.close()
        _release_as_op(rig)
    # While the e-stop is off, the same client still cannot move the base.
    if client is not None:
        client = open_client(rig, name)
        try:
            before = rig.received()
            _attack(client)
            time.sleep(0.3)
            assert rig.received() == before
            assert rig.standing(), f"{name} moved the base"
        finally:
            client.close()


def test_the_drive_role_drives_and_the_estop_role_stops(rig: TlsRig) -> None:
    _wait_standing(rig)
    op = open_client(rig, "op")
    guard = open_client(rig, "guard")
    try:
        assert op.wait_alive(WAIT) and guard.wait_alive(WAIT)
        accepted = rig.accepted()
        assert eventually(lambda: (op.send_twist(*DRIVE), rig.moving())[1], WAIT), "op drives"
        assert rig.accepted() > accepted
        # The estop role's e-stop stops the base while op keeps driving.
        assert eventually(lambda: (guard.estop(True), rig.estop())[1], WAIT), "guard's e-stop"
        end = time.monotonic() + WAIT
        while not rig.standing() and time.monotonic() < end:
            op.send_twist(*DRIVE)
            time.sleep(PERIOD)
        assert rig.standing(), "the e-stop of the estop role did not stop the base"
        assert eventually(lambda: (guard.estop(False), not rig.estop())[1], WAIT)
    finally:
        op.close()
        guard.close()
    _wait_standing(rig)


def test_the_estop_role_cannot_drive(rig: TlsRig) -> None:
    _wait_standing(rig)
    guard = open_client(rig, "guard")
    try:
        assert guard.wait_alive(WAIT)
        before, accepted = rig.received(), rig.accepted()
        end = time.monotonic() + TRY_S
        while time.monotonic() < end:
            guard.send_twist(*DRIVE)
            guard.put("cmd_vel", twist_to_cdr(*DRIVE))
            guard.send_twist(*DRIVE, encoding="cdr-rmw")
            guard.put("ppf/reset", b'{"reset": true}')
            time.sleep(PERIOD)
        time.sleep(0.3)
        assert rig.received() == before
        assert rig.accepted() == accepted
        assert rig.standing()
        # A stop the drive client engaged is not the estop role's to release.
        _engage_as_op(rig)
        try:
            for _ in range(20):
                guard.estop(False)
                time.sleep(PERIOD)
            time.sleep(0.6)  # past release_quiet_s: the releases were refused, not early
            guard.estop(False)
            time.sleep(0.3)
            assert rig.estop(), "the estop role released the drive client's stop"
        finally:
            _release_as_op(rig)
        # Its e-stop does get in (the control: the session is up and allowed on ppf/estop).
        assert eventually(lambda: (guard.estop(True), rig.estop())[1], WAIT)
        assert rig.received()["estop"] > before["estop"]
        assert eventually(lambda: (guard.estop(False), not rig.estop())[1], WAIT)
    finally:
        guard.close()


def test_plain_tcp_does_not_reach_the_tls_port(rig: TlsRig) -> None:
    from ppf_driver.service.zenoh_config import loopback_config

    before = rig.received()
    try:
        client = PpfClient(loopback_config(connect=[rig.port]), source="plain")
    except zenoh.ZError:
        return
    try:
        assert not client.wait_alive(2.0)
        _attack(client)
        assert rig.received() == before
        assert rig.standing()
    finally:
        client.close()


def test_control_without_the_acl_the_view_role_gets_in(tmp_path: Path) -> None:
    """The control case: the same files with access_control off let the view client's puts
    through to the service's edge, so the denials above are the ACL's doing."""
    from ppf_driver.service.zenoh_io import ZenohIO

    port = free_port()
    generate(tmp_path, f"tls/127.0.0.1:{port}", ["watcher:view"])
    config = load_config(tmp_path / "zenoh-robot.json5")
    config.insert_json5("access_control/enabled", json.dumps(False))
    io = ZenohIO(config, status_provider=lambda: {"ok": 1})
    io.open()
    try:
        client = PpfClient(load_config(tmp_path / "zenoh-watcher.json5"), source="watcher")
        try:
            assert client.wait_alive(WAIT)
            got = []

            def arrived() -> bool:
                client.send_twist(*DRIVE)
                batch = io.take_inputs()
                if batch.twist is not None:
                    got.append(batch.twist)
                return bool(got)

            assert eventually(arrived, WAIT), "without the ACL the view client's put arrives"
        finally:
            client.close()
    finally:
        io.close()
