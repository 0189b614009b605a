"""Who may drive (issue 16): `ppf-driver certs` output on a running service, real TLS sessions.

One rig: the simulated undercarriage on a python-can virtual channel and the driver service
on DIR/zenoh-robot.json5 from `ppf_driver.commands.certs.generate` (listening on
tls/127.0.0.1:PORT, mutual TLS, ACL by certificate common name). Every client is a real Zenoh
session over TLS on loopback. What is checked is what reached the service (its Zenoh edge's
received counters, the command filter's accepted count, the e-stop state in ppf/status) and
what the simulated base did (its ground truth), never only the absence of an error.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import pytest
import zenoh

from ppf_driver.commands.certs import cert_pem, generate, issue, key_pem, make_ca, write_private
from ppf_driver.service.app import DriverService
from ppf_driver.service.client import PpfClient
from ppf_driver.service.codecs import twist_to_cdr
from ppf_driver.service.zenoh_config import load_config
from sim_backend.sim import SimUndercarriage
from tests.helpers import free_port
from tests.integration.conftest import service_config
from tests.reliability.harness import eventually

DRIVE = (0.2, 0.0, 0.0)
WAIT = 10.0  # s; reached only when a test fails
#: How long a denied client keeps trying (s) and at what period.
TRY_S = 1.0
PERIOD = 0.05


@dataclass
class TlsRig:
    directory: Path
    port: int
    service: DriverService
    sim: SimUndercarriage
    viewer: PpfClient  # the `dashboard` (view) client: reads ppf/status

    def status(self) -> dict[str, Any]:
        return self.viewer.get_status(timeout=5.0)

    def received(self) -> dict[str, int]:
        """What the service's Zenoh edge received, per encoding and e-stop."""
        counts: dict[str, int] = self.status()["zenoh"]["received"]
        return counts

    def accepted(self) -> int:
        return int(self.status()["commands"]["accepted"])

    def estop(self) -> bool:
        value = self.status()["health"]["estop"]
        if isinstance(value, dict):
            return bool(value.get("engaged", value.get("active")))
        return bool(value)

    def speed(self) -> float:
        twist = self.sim.ground_truth().twist
        return float(abs(twist[0]) + abs(twist[1]) + abs(twist[2]))

    def moving(self) -> bool:
        return self.speed() > 0.05

    def standing(self) -> bool:
        return self.speed() < 0.01


def _client(rig: TlsRig, name: str, source: str | None = None) -> PpfClient:
    config = load_config(rig.directory / f"zenoh-{name}.json5")
    return PpfClient(config, source=source or name)


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TlsRig]:
    directory = tmp_path_factory.mktemp("certs")
    port = free_port()
    generate(
        directory,
        f"tls/127.0.0.1:{port}",
        ["op:drive", "guard:estop", "watcher:view"],
    )
    # A certificate of the right CA whose name the ACL does not know.
    ca = (
        _load_cert(directory / "ca.pem"),
        _load_key(directory / "ca.key"),
    )
    stranger = issue(ca, "stranger")
    (directory / "stranger.pem").write_bytes(cert_pem(stranger[0]))
    write_private(directory / "stranger.key", key_pem(stranger[1]))
    _client_file(directory, "stranger", port, "stranger")
    # A certificate named like the drive client, from another CA.
    other = make_ca("another-ca")
    forged = issue(other, "op")
    (directory / "forged.pem").write_bytes(cert_pem(forged[0]))
    write_private(directory / "forged.key", key_pem(forged[1]))
    _client_file(directory, "forged", port, "forged")
    # No certificate at all (the robot's CA only, so it could verify the robot).
    _client_file(directory, "nocert", port, None)

    channel = f"ppf-tls-{time.monotonic_ns()}"
    config = service_config(channel)
    sim = SimUndercarriage(
        config.hw, can.Bus(interface="virtual", channel=channel), own_bus=True
    ).start()
    service = DriverService(config, zenoh_config=load_config(directory / "zenoh-robot.json5"))
    try:
        service.start()
    except BaseException:
        sim.stop()
        raise
    viewer = PpfClient(load_config(directory / "zenoh-dashboard.json5"), source="viewer")
    r = TlsRig(directory, port, service, sim, viewer)
    try:
        assert viewer.wait_alive(WAIT), "the view client never saw the service over TLS"
        assert eventually(lambda: r.status()["health"]["ok"], WAIT), "service not healthy"
        yield r
    finally:
        viewer.close()
        service.stop()
        sim.stop()


def _load_cert(path: Path) -> object:
    from cryptography import x509

    return x509.load_pem_x509_certificate(path.read_bytes())


def _load_key(path: Path) -> object:
    from cryptography.hazmat.primitives import serialization

    return serialization.load_pem_private_key(path.read_bytes(), password=None)


def _client_file(directory: Path, name: str, port: int, cert: str | None) -> None:
    import json

    tls: dict[str, Any] = {"root_ca_certificate": str(directory / "ca.pem")}
    if cert is not None:
        tls["connect_certificate"] = str(directory / f"{cert}.pem")
        tls["connect_private_key"] = str(directory / f"{cert}.key")
        tls["enable_mtls"] = True  # else the client does not present its certificate
    doc = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": []},
        "connect": {"endpoints": [f"tls/127.0.0.1:{port}"]},
        "transport": {"link": {"tls": tls}},
    }
    (directory / f"zenoh-{name}.json5").write_text(json.dumps(doc))


def _linked(client: PpfClient) -> bool:
    """The client's session has a transport to the robot (a TLS link is up)."""
    return bool(list(client._session.info.peers_zid()))


def _engage_as_op(rig: TlsRig) -> None:
    op = _client(rig, "op")
    try:
        assert op.wait_alive(WAIT)
        assert eventually(lambda: (op.estop(True), rig.estop())[1], WAIT), "op's e-stop"
    finally:
        op.close()


def _release_as_op(rig: TlsRig) -> None:
    op = _client(rig, "op")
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
        client = _client(rig, name)
    except zenoh.ZError:
        client = None  # refused at open: nothing can be sent at all
    try:
        connected = client is not None and eventually(lambda: _linked(client), 2.0)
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
        client = _client(rig, name)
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
    op = _client(rig, "op")
    guard = _client(rig, "guard")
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
    guard = _client(rig, "guard")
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
    import json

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
