"""`ppf-driver certs --out DIR [--listen ENDPOINT] [--host NAME] [--client NAME[:ROLE]]...`
[--robot-dir PATH] [--client-dir PATH] [--prefix P] [--ros-topic T] [--days N] [--force]

Writes into DIR: ``ca.pem`` (the CA certificate; its key ``ca.key`` too, to sign more later),
``robot.pem``/``robot.key``, ``NAME.pem``/``NAME.key`` per client, ``zenoh-robot.json5`` (the
service: listens on ENDPOINT over mutual TLS only, ACL by certificate common name) and
``zenoh-NAME.json5`` per client (connects to the robot with its certificate). Private keys are
written 0600. A client ``dashboard`` (role estop: its E-STOP button works, it cannot drive) is
added unless one is named: the dashboard of ``ppf-driver demo`` finds its file beside
zenoh-robot.json5. Nothing is written when any
input is bad, or when a file exists (unless --force). Roles: ppf_driver/service/acl.py.
The JSON5 files name the certificates by absolute path: DIR, or --robot-dir / --client-dir
when the files are copied elsewhere (e.g. /etc/ppf-driver/tls on the robot).
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import logging
import os
import socket
import sys
from collections.abc import Sequence
from pathlib import Path

HELP = "CA, robot and client certificates and the Zenoh configs of mutual TLS + ACL"

log = logging.getLogger(__name__)

DEFAULT_DAYS = 825


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ppf_driver.service.acl import DEFAULT_LISTEN

    parser.add_argument("--out", required=True, type=Path, help="directory to write into")
    parser.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        help=f"the service's TLS endpoint, tls/HOST:PORT (default {DEFAULT_LISTEN})",
    )
    parser.add_argument(
        "--host",
        default=None,
        help="the robot's name or address for clients (default: this machine's host name "
        "when --listen is a wildcard); put in the robot certificate",
    )
    parser.add_argument(
        "--client",
        action="append",
        default=[],
        metavar="NAME[:ROLE]",
        help="a client certificate; ROLE drive (default), estop or view",
    )
    parser.add_argument(
        "--robot-dir",
        default=None,
        help="where the robot's files will be (the paths in zenoh-robot.json5; default: --out)",
    )
    parser.add_argument(
        "--client-dir",
        default=None,
        help="where each client's files will be (the paths in zenoh-NAME.json5; default: --out)",
    )
    parser.add_argument("--prefix", default="ppf", help="the service's key prefix (default ppf)")
    parser.add_argument(
        "--ros-topic", default="cmd_vel", help="the ROS 2 velocity topic (default cmd_vel)"
    )
    parser.add_argument(
        "--days", type=int, default=DEFAULT_DAYS, help=f"validity (default {DEFAULT_DAYS})"
    )
    parser.add_argument("--force", action="store_true", help="overwrite existing files")


def _name(common_name: str) -> object:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def make_ca(common_name: str = "ppf-driver-ca", days: int = 3650) -> tuple[object, object]:
    """A self-signed CA: (certificate, private key), EC P-256."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec

    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    name = _name(common_name)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)  # type: ignore[arg-type]
        .issuer_name(name)  # type: ignore[arg-type]
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                key_cert_sign=True,
                crl_sign=True,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return cert, key


def issue(
    ca: tuple[object, object],
    common_name: str,
    hosts: Sequence[str] = (),
    days: int = DEFAULT_DAYS,
) -> tuple[object, object]:
    """A certificate for `common_name` signed by `ca`; `hosts` (names, IPs) go in its SAN."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    ca_cert, ca_key = ca
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name))  # type: ignore[arg-type]
        .issuer_name(ca_cert.subject)  # type: ignore[attr-defined]
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
    )
    if hosts:
        names: list[x509.GeneralName] = []
        for h in hosts:
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(h)))
            except ValueError:
                names.append(x509.DNSName(h))
        builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
    cert = builder.sign(ca_key, hashes.SHA256())  # type: ignore[arg-type]
    return cert, key


def cert_pem(cert: object) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)  # type: ignore[attr-defined]


def key_pem(key: object) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(  # type: ignore[attr-defined]
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )


def write_private(path: Path, data: bytes) -> None:
    """Write `data` readable by the owner only (0600), also when `path` existed wider."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)


def _json5(header: str, document: dict[str, object]) -> str:
    lines = "".join(f"// {line}\n" for line in header.splitlines())
    return lines + json.dumps(document, indent=2) + "\n"


def generate(
    out: Path,
    listen: str,
    client_specs: Sequence[str],
    host: str | None = None,
    prefix: str = "ppf",
    ros_topic: str = "cmd_vel",
    days: int = DEFAULT_DAYS,
    force: bool = False,
    robot_dir: str | None = None,
    client_dir: str | None = None,
) -> list[Path]:
    """Everything `ppf-driver certs` writes; returns the paths. Raises ConfigError (nothing
    written) for bad input or existing files without `force`."""
    from ppf_driver.errors import ConfigError
    from ppf_driver.service import acl
    from ppf_driver.service.zenoh_io import ZenohKeys

    endpoint = acl.parse_endpoint(listen)
    clients = acl.parse_clients(client_specs)
    if not any(c.name.lower() == "dashboard" for c in clients):
        clients.append(acl.ClientSpec("dashboard", acl.Role.ESTOP))
    try:
        ZenohKeys(prefix=prefix, ros_topic=ros_topic)
    except ConfigError as err:
        raise ConfigError(f"--prefix/--ros-topic: {err}") from err
    if isinstance(days, bool) or not 1 <= days <= 36500:
        raise ConfigError(f"--days: expected 1..36500, got {days!r}")
    if endpoint.wildcard and host is None:
        host = socket.gethostname()
    connect = acl.connect_endpoint(endpoint, host)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {str(out)!r}: exists and is not a directory")
    directory = out.resolve()
    for flag, value in (("--robot-dir", robot_dir), ("--client-dir", client_dir)):
        if value is not None and not Path(value).is_absolute():
            raise ConfigError(f"{flag}: expected an absolute path, got {value!r}")
    robot_at = str(Path(robot_dir)) if robot_dir else str(directory)
    client_at = str(Path(client_dir)) if client_dir else str(directory)
    names = ["ca", "robot", *(c.name for c in clients)]
    files = [directory / f"{n}.{ext}" for n in names for ext in ("pem", "key")]
    files += [directory / f"zenoh-{n}.json5" for n in names[1:]]
    existing = [str(p) for p in files if p.exists()]
    if existing and not force:
        raise ConfigError(
            f"--out {str(out)!r}: {len(existing)} file(s) exist, e.g. {existing[0]!r} "
            "(--force overwrites them; clients of the old CA then no longer connect)"
        )
    directory.mkdir(parents=True, exist_ok=True)
    ca = make_ca(days=max(days, 3650))
    robot = issue(ca, acl.ROBOT_NAME, acl.robot_hosts(endpoint, host), days)
    written: list[Path] = []

    def put(name: str, pair: tuple[object, object]) -> None:
        (directory / f"{name}.pem").write_bytes(cert_pem(pair[0]))
        write_private(directory / f"{name}.key", key_pem(pair[1]))
        written.extend([directory / f"{name}.pem", directory / f"{name}.key"])

    put("ca", ca)
    put("robot", robot)
    role_lines = ", ".join(f"{c.name}: {c.role.value}" for c in clients)
    robot_doc = acl.robot_config(robot_at, endpoint, clients, prefix, ros_topic)
    path = directory / "zenoh-robot.json5"
    path.write_text(
        _json5(
            "ppf-driver service, written by `ppf-driver certs`: mutual TLS on "
            f"{endpoint.text()} only,\naccess control by certificate common name "
            f"({role_lines}).\nUse: ppf-driver run --zenoh-config {robot_at}/{path.name}",
            robot_doc,
        )
    )
    written.append(path)
    for client in clients:
        put(client.name, issue(ca, client.name, days=days))
        path = directory / f"zenoh-{client.name}.json5"
        path.write_text(
            _json5(
                f"Client {client.name!r} (role {client.role.value}) of the ppf-driver service "
                f"at {connect},\nwritten by `ppf-driver certs`. Use e.g.: ppf-driver teleop "
                f"--zenoh-config {client_at}/{path.name}",
                acl.client_config(client_at, connect, client),
            )
        )
        written.append(path)
    log.info("certs: wrote %d files into %s", len(written), directory)
    return written


def run(args: argparse.Namespace) -> int:
    from ppf_driver.errors import ConfigError

    try:
        written = generate(
            args.out,
            args.listen,
            args.client,
            host=args.host,
            prefix=args.prefix,
            ros_topic=args.ros_topic,
            days=args.days,
            force=args.force,
            robot_dir=args.robot_dir,
            client_dir=args.client_dir,
        )
    except (ConfigError, OSError) as err:
        print(f"ppf-driver certs: {err}", file=sys.stderr)
        return 2
    for path in written:
        print(path)
    return 0
