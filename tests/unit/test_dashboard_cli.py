"""`ppf-driver dashboard` as a real subprocess (Zenoh on loopback, http on 127.0.0.1)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

from testkit.net import free_port, zenoh_loopback_file

EXE = [sys.executable, "-m", "ppf_driver.cli"]


def test_dashboard_command_serves_on_loopback_and_exits(tmp_path: Path) -> None:
    import urllib.request

    port = free_port()
    zfile = zenoh_loopback_file(tmp_path, free_port())
    cfg = tmp_path / "dash.toml"
    cfg.write_text("[dashboard]\nupdate_hz = 10.0\n")
    proc = subprocess.Popen(
        [
            *EXE,
            "dashboard",
            "--config",
            str(cfg),
            "--zenoh-config",
            str(zfile),
            "--port",
            str(port),
            "--duration",
            "60",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        end = time.monotonic() + 30
        page = b""
        while time.monotonic() < end and not page:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as r:
                    page = r.read()
            except OSError:
                time.sleep(0.2)
        assert b"<html" in page.lower()
        proc.terminate()  # SIGTERM: a clean stop
        assert proc.wait(20) == 0
        assert f"dashboard: http://127.0.0.1:{port}" in (proc.stderr.read() if proc.stderr else "")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
