"""Access control and TLS: config/zenoh-acl-tls.json5 on the service's Zenoh edge (issue 9).

The shipped file with only its endpoints and certificate paths replaced for the test (a CA and a
robot certificate for 127.0.0.1, made with openssl in a temporary folder: no key is committed),
listening on tls/127.0.0.1:PORT, multicast scouting off. A client over TLS may send commands
(ppf/cmd_vel, the ROS 2 keys, ppf/estop), read telemetry and query ppf/status; what it
publishes on any other key (e.g. fake ppf/odom) never reaches the service, which it does with
the access control switched off (the control case). A client without the CA does not connect.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from ppf_driver.service.client import PpfClient
from ppf_driver.service.codecs import twist_to_cdr
from ppf_driver.service.zenoh_config import load_config
from ppf_driver.service.zenoh_io import ZenohIO
from testkit.net import free_port

ACL_TLS = Path(__file__).resolve().parents[2] / "config" / "zenoh-acl-tls.json5"
WAIT = 10.0  # s; reached only when a test fails


def make_certs(directory: Path) -> dict[str, Path]:
    """A CA and a robot certificate for 127.0.0.1 / localhost, signed by it (openssl)."""
    d = directory
    steps = [
        "req -x509 -newkey rsa:2048 -nodes -days 2 -subj /CN=ppf-test-ca"
        " -keyout ca-key.pem -out ca.pem",
        "req -newkey rsa:2048 -nodes -subj /CN=localhost -keyout robot-key.pem -out robot.csr",
        "x509 -req -in robot.csr -CA ca.pem -CAkey ca-key.pem -CAcreateserial -days 2"
        " -extfile san.ext -out robot-cert.pem",
    ]
    (d / "san.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\n")
    for step in steps:
        subprocess.run(["openssl", *step.split()], check=True, capture_output=True, cwd=d)
    return {"ca": d / "ca.pem", "cert": d / "robot-cert.pem", "key": d / "robot-key.pem"}


def _set(config: zenoh.Config, key: str, value: Any) -> None:
    config.insert_json5(key, json.dumps(value))


def service_config(certs: dict[str, Path], port: int, acl: bool = True) -> zenoh.Config:
    """The shipped file, endpoints and certificate paths replaced for the test."""
    config = load_config(ACL_TLS)
    _set(config, "listen/endpoints", [f"tls/127.0.0.1:{port}"])
    _set(config, "connect/endpoints", [])
    _set(config, "transport/link/tls/root_ca_certificate", str(certs["ca"]))
    _set(config, "transport/link/tls/listen_certificate", str(certs["cert"]))
    _set(config, "transport/link/tls/listen_private_key", str(certs["key"]))
    if not acl:
        _set(config, "access_control/enabled", False)
    return config


def client_config(port: int, ca: Path | None) -> zenoh.Config:
    config = zenoh.Config()
    _set(config, "mode", "peer")
    _set(config, "scouting/multicast/enabled", False)
    _set(config, "scouting/gossip/enabled", False)
    _set(config, "listen/endpoints", [])
    _set(config, "connect/endpoints", [f"tls/127.0.0.1:{port}"])
    if ca is not None:
        _set(config, "transport/link/tls/root_ca_certificate", str(ca))
    return config


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    return make_certs(tmp_path_factory.mktemp("tls"))


class Edge:
    """The service's Zenoh edge on the ACL/TLS config, with a spy on foreign keys."""

    def __init__(self, certs: dict[str, Path], acl: bool = True) -> None:
        self.port = free_port()
        self.io = ZenohIO(service_config(certs, self.port, acl), status_provider=lambda: {"ok": 1})
        self.io.open()
        self.foreign: list[bytes] = []
        self._lock = threading.Lock()
        self._spy = self.io.session.declare_subscriber("ppf/odom", self._on_foreign)

    def _on_foreign(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.foreign.append(sample.payload.to_bytes())

    def close(self) -> None:
        self._spy.undeclare()
        self.io.close()


@pytest.fixture
def edge(certs: dict[str, Path]) -> Iterator[Edge]:
    e = Edge(certs)
    yield e
    e.close()


def _client(edge: Edge, certs: dict[str, Path]) -> PpfClient:
    client = PpfClient(client_config(edge.port, certs["ca"]), source="acl-test")
    assert client.wait_alive(WAIT), "no liveliness token seen over TLS"
    return client


def _wait_inputs(io: ZenohIO, what: str) -> Any:
    end = time.monotonic() + WAIT
    while time.monotonic() < end:
        batch = io.take_inputs()
        if batch.twist is not None or batch.estop:
            return batch
        time.sleep(0.02)
    raise AssertionError(f"{what} never arrived")


def test_the_shipped_file_loads_with_acl_and_tls() -> None:
    config = load_config(ACL_TLS)
    assert json.loads(config.get_json("access_control/enabled")) is True
    assert json.loads(config.get_json("access_control/default_permission")) == "deny"
    assert all(e.startswith("tls/") for e in json.loads(config.get_json("listen/endpoints")))
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_commands_pass_over_tls(edge: Edge, certs: dict[str, Path]) -> None:
    client = _client(edge, certs)
    try:
        client.send_twist(0.1, 0.0, 0.2)
        batch = _wait_inputs(edge.io, "ppf/cmd_vel over TLS")
        assert batch.twist[0].as_tuple() == (0.1, 0.0, 0.2)
        client.put("cmd_vel", twist_to_cdr(0.3, 0.0, 0.0))
        batch = _wait_inputs(edge.io, "the bridge cmd_vel over TLS")
        assert batch.twist[0].as_tuple() == (0.3, 0.0, 0.0)
        client.send_twist(0.2, 0.0, 0.0, encoding="cdr-rmw")
        batch = _wait_inputs(edge.io, "the rmw cmd_vel over TLS")
        assert batch.twist[0].as_tuple() == (0.2, 0.0, 0.0)
        client.estop(True)
        batch = _wait_inputs(edge.io, "ppf/estop over TLS")
        assert batch.estop[0][0].stop is True
    finally:
        client.close()


def test_telemetry_and_status_are_readable(edge: Edge, certs: dict[str, Path]) -> None:
    client = _client(edge, certs)
    got: list[dict[str, Any]] = []
    try:
        client.subscribe_state(got.append)
        end = time.monotonic() + WAIT
        while not got and time.monotonic() < end:
            edge.io.publish_state({"t": 1.0, "hello": "over tls"})
            time.sleep(0.05)
        assert got and got[-1]["hello"] == "over tls"
        assert client.get_status(timeout=5.0)["ok"] == 1
    finally:
        client.close()


@pytest.mark.parametrize("acl", [True, False], ids=["acl-on", "acl-off-control"])
def test_other_keys_are_read_only_from_outside(certs: dict[str, Path], acl: bool) -> None:
    edge = Edge(certs, acl=acl)
    try:
        client = _client(edge, certs)
        try:
            for _ in range(20):
                client.put("ppf/odom", b'{"fake": true}')
                client.send_twist(0.1, 0.0, 0.0)  # allowed: shows the session is up
                time.sleep(0.05)
            _wait_inputs(edge.io, "an allowed command")
            time.sleep(0.3)
        finally:
            client.close()
        fakes = [p for p in edge.foreign if b"fake" in p]
        if acl:
            assert fakes == [], "a put on ppf/odom from outside reached the service"
        else:
            assert fakes, "control case: without the ACL the put should arrive"
    finally:
        edge.close()


def test_a_client_without_the_ca_gets_nothing_in(edge: Edge) -> None:
    try:
        client = PpfClient(client_config(edge.port, None), source="no-ca")
    except Exception:
        return
    try:
        assert not client.wait_alive(2.0), "a client that cannot verify the robot got through"
        for _ in range(10):
            client.send_twist(0.1, 0.0, 0.0)
            time.sleep(0.05)
        time.sleep(0.3)
        batch = edge.io.take_inputs()
        assert batch.twist is None
    finally:
        client.close()
