"""`ppf-driver teleop --joystick FIFO` and `ppf-driver dashboard` as real subprocesses."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from ppf_driver.service.codecs import twist_from_json
from ppf_driver.service.zenoh_config import loopback_config
from ppf_driver.teleop.joystick import JS_EVENT_AXIS, JS_EVENT_BUTTON, encode_event
from tests.helpers import free_port, zenoh_loopback_file

EXE = [sys.executable, "-m", "ppf_driver.cli"]


def test_joystick_teleop_publishes_with_deadman_and_stops_on_exit(tmp_path: Path) -> None:
    port = free_port()
    received: list[tuple[tuple[float, float, float], str]] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        cmd = twist_from_json(sample.payload.to_bytes())
        with lock:
            received.append((cmd.as_tuple(), cmd.source))

    listener = zenoh.open(loopback_config(listen_port=port))
    sub = listener.declare_subscriber("robot/cmd_vel", on_sample)
    fifo = tmp_path / "js0"
    os.mkfifo(fifo)
    zfile = zenoh_loopback_file(tmp_path, free_port(), connect=[port])
    cfg = tmp_path / "teleop.toml"
    cfg.write_text("[teleop]\nmax_linear = 0.5\ndeadman_button = 2\nrate_hz = 20.0\n")
    proc = subprocess.Popen(
        [
            *EXE,
            "teleop",
            "--joystick",
            str(fifo),
            "--config",
            str(cfg),
            "--zenoh-config",
            str(zfile),
            "--prefix",
            "robot",
            "--duration",
            "30",
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        fd = os.open(fifo, os.O_WRONLY)  # blocks until the client opened the device
        os.write(fd, encode_event(0, -32767, JS_EVENT_AXIS, 1))  # full forward, deadman up
        time.sleep(1.5)
        with lock:
            assert received == []  # no deadman: nothing is published
        os.write(fd, encode_event(1, 1, JS_EVENT_BUTTON, 2))  # deadman pressed
        end = time.monotonic() + 10
        while time.monotonic() < end and not any(t[0] > 0.4 for t, _ in received):
            time.sleep(0.05)
        with lock:
            assert ((0.5, 0.0, 0.0), "teleop-joystick") in received
        os.write(fd, encode_event(2, 0, JS_EVENT_BUTTON, 2))  # released
        time.sleep(1.0)
        with lock:
            assert received[-1][0] == (0.0, 0.0, 0.0)
            n = len(received)
        time.sleep(0.5)
        with lock:
            assert len(received) == n  # released: silent after the zeros
        os.close(fd)  # unplugged: the client stops the base and exits with an error
        assert proc.wait(15) == 1
        assert "joystick lost" in (proc.stderr.read() if proc.stderr else "")
        with lock:
            assert received[-1][0] == (0.0, 0.0, 0.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sub.undeclare()
        listener.close()


def test_cli_config_errors_name_key_and_value(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[dashboard]\nport = 99999\n[teleop]\ndeadzone = 2.0\n")
    out = subprocess.run([*EXE, "dashboard", "--config", str(bad)], capture_output=True, text=True)
    assert out.returncode == 2 and "dashboard.port" in out.stderr and "99999" in out.stderr
    out = subprocess.run(
        [*EXE, "teleop", "--keyboard", "--config", str(bad)], capture_output=True, text=True
    )
    assert out.returncode == 2 and "teleop.deadzone" in out.stderr and "2.0" in out.stderr
    out = subprocess.run(
        [
            *EXE,
            "teleop",
            "--joystick",
            str(tmp_path / "nope"),
            "--zenoh-config",
            str(zenoh_loopback_file(tmp_path, free_port())),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 1 and "cannot open" in out.stderr and "nope" in out.stderr


def test_keyboard_teleop_in_a_pty_drives_and_quits_with_zero(tmp_path: Path) -> None:
    import pty

    port = free_port()
    received: list[tuple[float, float, float]] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            received.append(twist_from_json(sample.payload.to_bytes()).as_tuple())

    listener = zenoh.open(loopback_config(listen_port=port))
    sub = listener.declare_subscriber("ppf/cmd_vel", on_sample)
    zfile = zenoh_loopback_file(tmp_path, free_port(), connect=[port])
    cfg = tmp_path / "teleop.toml"
    cfg.write_text("[teleop]\nkey_linear = 0.2\nkey_angular = 0.4\nkey_hold_s = 0.5\n")
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [
            *EXE,
            "teleop",
            "--keyboard",
            "--config",
            str(cfg),
            "--zenoh-config",
            str(zfile),
            "--duration",
            "60",
        ],
        stdin=slave,
        stdout=slave,
        stderr=slave,
        close_fds=True,
    )
    os.close(slave)
    output = bytearray()

    def drain() -> None:
        while True:
            try:
                chunk = os.read(master, 1024)
            except OSError:
                return
            if not chunk:
                return
            output.extend(chunk)

    threading.Thread(target=drain, daemon=True).start()
    try:
        end = time.monotonic() + 20
        while time.monotonic() < end and b"keyboard teleop" not in output:
            time.sleep(0.05)
        end = time.monotonic() + 15
        while time.monotonic() < end and (0.2, 0.0, 0.4) not in received:
            os.write(master, b"wq")  # forward + rotate left, as key repeats do
            time.sleep(0.1)
        with lock:
            assert (0.2, 0.0, 0.4) in received
        os.write(master, b"x")  # quit
        assert proc.wait(15) == 0
        with lock:
            assert received[-1] == (0.0, 0.0, 0.0)
        assert b"zero sent" in output
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)
        sub.undeclare()
        listener.close()
