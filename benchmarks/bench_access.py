"""Who may drive, measured: each kind of client against the service on `ppf-driver certs` output.

The rig of testkit/reliability/access_rig.py (service + simulated base on a python-can virtual
bus in this process, mutual TLS on tls/127.0.0.1, ACL by certificate common name). For each
client: whether its TLS link came up, the time to open it and see the service's liveliness
token, and what its attack did: for ATTACK_S it puts at 20 Hz on ppf/cmd_vel, cmd_vel (bridge
CDR), the rmw_zenoh key, ppf/estop (release) and ppf/reset while the e-stop is engaged by the
drive client, then again with the e-stop off. Reported: puts sent, puts the service's edge
received, commands the filter accepted, the base's top speed (ground truth), whether the
e-stop stayed engaged. For drive: time from the first put to the base moving (> 0.05 m/s);
for estop: time from its e-stop put to the base standing.

    .venv/bin/python benchmarks/bench_access.py [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh

from ppf_driver.service.client import PpfClient
from ppf_driver.service.codecs import twist_to_cdr
from testkit.reliability.access_rig import DRIVE, TlsRig, linked, open_client, start_tls_rig
from testkit.wait import eventually

ATTACK_S = 2.0
PERIOD = 0.05
WAIT = 10.0


def _attack(rig: TlsRig, client: PpfClient) -> tuple[int, float]:
    """(puts sent, top speed seen) over ATTACK_S."""
    sent, top = 0, 0.0
    end = time.monotonic() + ATTACK_S
    while time.monotonic() < end:
        client.send_twist(*DRIVE)
        client.put("cmd_vel", twist_to_cdr(*DRIVE))
        client.send_twist(*DRIVE, encoding="cdr-rmw")
        client.estop(False)
        client.put("ppf/reset", b'{"reset": true}')
        sent += 5
        top = max(top, rig.speed())
        time.sleep(PERIOD)
    time.sleep(0.3)
    return sent, max(top, rig.speed())


def _received(rig: TlsRig) -> int:
    return sum(rig.received().values())


def _set_estop(rig: TlsRig, stop: bool) -> None:
    op = open_client(rig, "op")
    try:
        assert op.wait_alive(WAIT)
        assert eventually(lambda: (op.estop(stop), rig.estop() is stop)[1], WAIT)
    finally:
        op.close()


def denied_row(rig: TlsRig, name: str) -> dict[str, Any]:
    row: dict[str, Any] = {"client": name}
    t0 = time.monotonic()
    try:
        client: PpfClient | None = open_client(rig, name)
    except zenoh.ZError as err:
        client = None
        row["open_error"] = str(err)[:80]
    row["link"] = client is not None and eventually(lambda: linked(client), 2.0)
    row["sees_token"] = client is not None and client.wait_alive(2.0 if row["link"] else 0.1)
    row["open_ms"] = round((time.monotonic() - t0) * 1000, 1)
    try:
        for estop in (True, False):
            _set_estop(rig, estop)
            before_rx, before_acc = _received(rig), rig.accepted()
            sent, top = (0, rig.speed()) if client is None else _attack(rig, client)
            key = "estop_on" if estop else "estop_off"
            row[key] = {
                "sent": sent,
                "received": _received(rig) - before_rx,
                "accepted": rig.accepted() - before_acc,
                "top_speed": round(top, 4),
                "estop_still_engaged": rig.estop() if estop else None,
            }
    finally:
        if client is not None:
            client.close()
        _set_estop(rig, False)
    return row


def drive_row(rig: TlsRig) -> dict[str, Any]:
    t0 = time.monotonic()
    op = open_client(rig, "op")
    try:
        assert op.wait_alive(WAIT)
        opened = time.monotonic() - t0
        eventually(rig.standing, WAIT)
        t1 = time.monotonic()
        assert eventually(lambda: (op.send_twist(*DRIVE), rig.moving())[1], WAIT)
        moving = time.monotonic() - t1
    finally:
        op.close()
    return {
        "client": "op (drive)",
        "open_ms": round(opened * 1000, 1),
        "first_put_to_moving_ms": round(moving * 1000, 1),
    }


def estop_row(rig: TlsRig) -> dict[str, Any]:
    op = open_client(rig, "op")
    guard = open_client(rig, "guard")
    try:
        assert op.wait_alive(WAIT) and guard.wait_alive(WAIT)
        assert eventually(lambda: (op.send_twist(*DRIVE), rig.moving())[1], WAIT)
        t0 = time.monotonic()
        guard.estop(True)
        while not rig.standing() and time.monotonic() - t0 < WAIT:
            op.send_twist(*DRIVE)
            time.sleep(0.005)
        standing = time.monotonic() - t0
        engaged = rig.estop()
        assert eventually(lambda: (guard.estop(False), not rig.estop())[1], WAIT)
    finally:
        op.close()
        guard.close()
    return {
        "client": "guard (estop)",
        "estop_put_to_standing_ms": round(standing * 1000, 1),
        "engaged": engaged,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="write the rows as JSON")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rig = start_tls_rig(Path(tmp))
        try:
            rows = [
                denied_row(rig, n) for n in ("nocert", "forged", "stranger", "watcher", "guard")
            ]
            rows += [drive_row(rig), estop_row(rig)]
        finally:
            rig.close()
    load = tuple(round(x, 2) for x in os.getloadavg())
    for row in rows:
        print(json.dumps(row), flush=True)
    print(f"load {load}")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "load": load}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
