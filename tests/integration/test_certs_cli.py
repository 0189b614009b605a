"""`ppf-driver certs` (issue 16): what it writes, what it refuses, and that `demo` and `run`
come up on its zenoh-robot.json5 (TLS on 127.0.0.1 only) and are driven by its clients."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
from cryptography import x509

from ppf_driver.cli import main
from ppf_driver.service.client import PpfClient
from ppf_driver.service.codecs import OdomMessage
from ppf_driver.service.zenoh_config import load_config
from testkit.net import free_port


def _certs(out: Path, *extra: str) -> int:
    return main(["certs", "--out", str(out), *extra])


def test_writes_certificates_configs_and_private_keys_0600(tmp_path: Path) -> None:
    out = tmp_path / "tls"
    assert (
        _certs(out, "--listen", "tls/127.0.0.1:7999", "--client", "op", "--client", "v:view") == 0
    )
    names = {p.name for p in out.iterdir()}
    for n in ("ca", "robot", "op", "v", "dashboard"):
        assert {f"{n}.pem", f"{n}.key"} <= names
    assert {
        "zenoh-robot.json5",
        "zenoh-op.json5",
        "zenoh-v.json5",
        "zenoh-dashboard.json5",
    } <= names
    for key in out.glob("*.key"):
        assert stat.S_IMODE(key.stat().st_mode) == 0o600, key
    op = x509.load_pem_x509_certificate((out / "op.pem").read_bytes())
    cn = op.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value
    assert cn == "op"
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert op.issuer == ca.subject
    robot = x509.load_pem_x509_certificate((out / "robot.pem").read_bytes())
    san = robot.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "127.0.0.1" in {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}
    config = load_config(out / "zenoh-robot.json5")
    assert json.loads(config.get_json("listen/endpoints")) == ["tls/127.0.0.1:7999"]
    assert json.loads(config.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(config.get_json("transport/link/protocols")) == ["tls"]
    subjects = {
        s["id"]: s["cert_common_names"]
        for s in json.loads(config.get_json("access_control/subjects"))
    }
    assert subjects == {"role-drive": ["op"], "role-estop": ["dashboard"], "role-view": ["v"]}
    client = load_config(out / "zenoh-op.json5")
    assert json.loads(client.get_json("connect/endpoints")) == ["tls/127.0.0.1:7999"]
    assert json.loads(client.get_json("transport/link/tls/connect_certificate")).endswith("op.pem")


def test_a_wildcard_listen_puts_the_host_in_certificate_and_client_files(tmp_path: Path) -> None:
    assert _certs(tmp_path, "--host", "robot1.local", "--client", "op") == 0
    client = load_config(tmp_path / "zenoh-op.json5")
    assert json.loads(client.get_json("connect/endpoints")) == ["tls/robot1.local:7447"]
    robot = x509.load_pem_x509_certificate((tmp_path / "robot.pem").read_bytes())
    san = robot.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "robot1.local" in san.get_values_for_type(x509.DNSName)
    config = load_config(tmp_path / "zenoh-robot.json5")
    assert json.loads(config.get_json("listen/endpoints")) == ["tls/[::]:7447"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--client", "op:admin"], "unknown role 'admin'"),
        (["--client", "op", "--client", "OP:view"], "given twice"),
        (["--client", "bad name"], "NAME must be"),
        (["--client", "robot"], "reserved"),
        (["--listen", "tcp/127.0.0.1:7447"], "expected tls/HOST:PORT"),
        (["--listen", "tls/127.0.0.1:0"], "port must be 1..65535"),
        (["--listen", "tls/[not-v6]:7447"], "expected tls/HOST:PORT"),
        (["--days", "0"], "--days"),
    ],
)
def test_bad_input_names_the_value_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], message: str
) -> None:
    out = tmp_path / "tls"
    assert _certs(out, "--listen", "tls/127.0.0.1:7447", *args) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert not out.exists()


def test_existing_files_are_kept_unless_forced(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _certs(tmp_path, "--listen", "tls/127.0.0.1:7447") == 0
    before = (tmp_path / "ca.pem").read_bytes()
    (tmp_path / "robot.key").chmod(0o644)
    assert _certs(tmp_path, "--listen", "tls/127.0.0.1:7447") == 2
    assert "exist" in capsys.readouterr().err
    assert (tmp_path / "ca.pem").read_bytes() == before
    assert _certs(tmp_path, "--listen", "tls/127.0.0.1:7447", "--force") == 0
    assert (tmp_path / "ca.pem").read_bytes() != before
    assert stat.S_IMODE((tmp_path / "robot.key").stat().st_mode) == 0o600


def _read_lines(proc: subprocess.Popen[str], lines: list[str]) -> None:
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line)


def _drive_and_see_odom(directory: Path, lines: list[str]) -> None:
    odom: list[OdomMessage] = []
    with PpfClient(load_config(directory / "zenoh-op.json5"), source="op") as client:
        client.subscribe_odom(odom.append)
        assert client.wait_alive(60.0), "".join(lines)
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            client.send_twist(0.2, 0.0, 0.0)
            time.sleep(0.05)
        assert any(abs(o.vx - 0.2) < 0.02 for o in odom), "".join(lines)


def _spawn(args: list[str]) -> tuple[subprocess.Popen[str], list[str], threading.Thread]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "ppf_driver.cli", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    lines: list[str] = []
    reader = threading.Thread(target=_read_lines, args=(proc, lines), daemon=True)
    reader.start()
    return proc, lines, reader


@pytest.mark.slow
def test_demo_on_the_robot_file_serves_its_dashboard_and_is_driven(tmp_path: Path) -> None:
    port = free_port()
    assert _certs(tmp_path, "--listen", f"tls/127.0.0.1:{port}", "--client", "op:drive") == 0
    http = free_port()
    proc, lines, reader = _spawn(
        [
            "demo",
            "--duration",
            "30",
            "--port",
            str(http),
            "--zenoh-config",
            str(tmp_path / "zenoh-robot.json5"),
        ]
    )
    try:
        _drive_and_see_odom(tmp_path, lines)
        end = time.monotonic() + 60
        while not any("dashboard at" in line for line in lines) and time.monotonic() < end:
            time.sleep(0.1)
        with urllib.request.urlopen(f"http://127.0.0.1:{http}/", timeout=10) as page:
            assert page.status == 200
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        reader.join(5)
    out = "".join(lines)
    assert "Traceback" not in out, out
    assert "dashboard at" in out, out


@pytest.mark.slow
def test_run_on_the_robot_file_is_driven(tmp_path: Path) -> None:
    port = free_port()
    assert _certs(tmp_path, "--listen", f"tls/127.0.0.1:{port}", "--client", "op") == 0
    proc, lines, reader = _spawn(
        [
            "run",
            "--sim",
            "--bus",
            f"virtual:ppf-certs-{os.getpid()}",
            "--zenoh-config",
            str(tmp_path / "zenoh-robot.json5"),
        ]
    )
    try:
        _drive_and_see_odom(tmp_path, lines)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(timeout=60) == 0, "".join(lines)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        reader.join(5)
    assert "Traceback" not in "".join(lines)


def test_robot_and_client_dirs_set_the_paths_in_the_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["--listen", "tls/10.0.0.5:7447", "--client", "op"]
    assert (
        _certs(
            tmp_path, *args, "--robot-dir", "/etc/ppf-driver/tls", "--client-dir", "/home/op/tls"
        )
        == 0
    )
    robot = load_config(tmp_path / "zenoh-robot.json5")
    key = json.loads(robot.get_json("transport/link/tls/listen_private_key"))
    assert key == "/etc/ppf-driver/tls/robot.key"
    client = load_config(tmp_path / "zenoh-op.json5")
    assert (
        json.loads(client.get_json("transport/link/tls/connect_certificate"))
        == "/home/op/tls/op.pem"
    )
    assert _certs(tmp_path / "x", *args, "--robot-dir", "relative/dir") == 2
    assert "absolute path" in capsys.readouterr().err
