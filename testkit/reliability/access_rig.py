"""A running service on `ppf-driver certs` output, and its clients (tests and the benchmark).

`start_tls_rig(directory)`: the simulated undercarriage on a python-can virtual channel and
the driver service on DIR/zenoh-robot.json5 (tls/127.0.0.1:PORT, mutual TLS, ACL by
certificate common name) with clients op (drive), guard (estop), watcher (view), dashboard
(estop); besides them, client files for a certificate of the CA the ACL does not name
(stranger), a certificate named ``op`` from another CA (forged) and no certificate (nocert).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from ppf_driver.commands.certs import cert_pem, generate, issue, key_pem, make_ca, write_private
from ppf_driver.service.app import DriverService
from ppf_driver.service.client import PpfClient
from ppf_driver.service.zenoh_config import load_config
from sim_backend.sim import SimUndercarriage
from testkit.net import free_port
from testkit.service_rig import service_config
from testkit.wait import eventually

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
    viewer: PpfClient  # the `dashboard` (estop) client: reads ppf/status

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

    def close(self) -> None:
        self.viewer.close()
        self.service.stop()
        self.sim.stop()


def open_client(rig: TlsRig, name: str, source: str | None = None) -> PpfClient:
    config = load_config(rig.directory / f"zenoh-{name}.json5")
    return PpfClient(config, source=source or name)


def start_tls_rig(directory: Path) -> TlsRig:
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
    client_file(directory, "stranger", port, "stranger")
    # A certificate named like the drive client, from another CA.
    other = make_ca("another-ca")
    forged = issue(other, "op")
    (directory / "forged.pem").write_bytes(cert_pem(forged[0]))
    write_private(directory / "forged.key", key_pem(forged[1]))
    client_file(directory, "forged", port, "forged")
    # No certificate at all (the robot's CA only, so it could verify the robot).
    client_file(directory, "nocert", port, None)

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
    except BaseException:
        r.close()
        raise
    return r


def _load_cert(path: Path) -> object:
    from cryptography import x509

    return x509.load_pem_x509_certificate(path.read_bytes())


def _load_key(path: Path) -> object:
    from cryptography.hazmat.primitives import serialization

    return serialization.load_pem_private_key(path.read_bytes(), password=None)


def client_file(directory: Path, name: str, port: int, cert: str | None) -> None:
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


def linked(client: PpfClient) -> bool:
    """The client's session has a transport to the robot (a TLS link is up)."""
    return bool(list(client._session.info.peers_zid()))
