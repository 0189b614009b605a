"""The service under a real sd_notify socket: READY once up, WATCHDOG from the loop, clean stop.

Runs `ppf-driver run --sim` (the simulated undercarriage in the same process on a virtual bus)
as a subprocess with NOTIFY_SOCKET and WATCHDOG_USEC set, like systemd does for Type=notify.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from testkit.net import free_port, zenoh_loopback_file


def _recv_all(sock: socket.socket, until: float) -> list[str]:
    out: list[str] = []
    while time.monotonic() < until:
        try:
            data = sock.recv(4096)
        except TimeoutError:
            continue
        out.extend(data.decode().splitlines())
        if any(line.startswith("WATCHDOG=1") for line in out) and any(
            line.startswith("READY=1") for line in out
        ):
            break
    return out


@pytest.mark.slow
def test_ready_watchdog_and_clean_stop(tmp_path: Path) -> None:
    notify_path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(notify_path))
    sock.settimeout(0.5)
    zenoh_file = zenoh_loopback_file(tmp_path, free_port())
    env = dict(os.environ, NOTIFY_SOCKET=str(notify_path), WATCHDOG_USEC="1000000")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ppf_driver.cli",
            "run",
            "--sim",
            "--bus",
            f"virtual:notify-{os.getpid()}",
            "--zenoh-config",
            str(zenoh_file),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        lines = _recv_all(sock, time.monotonic() + 60)
        assert any(line == "READY=1" for line in lines), lines
        ready_at = lines.index("READY=1")
        # Watchdog pings come from the running loop, after READY, repeatedly.
        more = _recv_all(sock, time.monotonic() + 3)
        pings = [line for line in lines[ready_at:] + more if line == "WATCHDOG=1"]
        assert len(pings) >= 2, lines + more
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
        tail = _recv_all(sock, time.monotonic() + 1)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        sock.close()
    assert proc.returncode == 0, out
    assert "STOPPING=1" in lines + more + tail
    assert "service stopped" in out
    assert "Traceback" not in out
