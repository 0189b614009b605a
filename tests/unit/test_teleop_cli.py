"""`ppf-driver teleop --joystick FIFO` / `--keyboard` and `ppf-driver dashboard` as real
subprocesses, publishing on a loopback Zenoh session the tests listen on."""

from __future__ import annotations

import os
import pty
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from ppf_driver.service.codecs import twist_from_json
from ppf_driver.service.zenoh_config import loopback_config
from ppf_driver.teleop.joystick import JS_EVENT_AXIS, JS_EVENT_BUTTON, encode_event
from testkit.net import free_port, zenoh_loopback_file

EXE = [sys.executable, "-m", "ppf_driver.cli"]
Twist = tuple[float, float, float]
ZERO = (0.0, 0.0, 0.0)


@dataclass
class Received:
    """The (twist, source) pairs a Zenoh subscriber got on a cmd_vel key."""

    items: list[tuple[Twist, str]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample: zenoh.Sample) -> None:
        cmd = twist_from_json(sample.payload.to_bytes())
        with self.lock:
            self.items.append((cmd.as_tuple(), cmd.source))

    def all(self) -> list[tuple[Twist, str]]:
        with self.lock:
            return list(self.items)

    def twists(self) -> list[Twist]:
        return [t for t, _ in self.all()]

    def wait(self, predicate: Callable[[list[Twist]], bool], seconds: float) -> None:
        """Poll until `predicate(twists)` or `seconds` pass (the caller asserts after)."""
        end = time.monotonic() + seconds
        while time.monotonic() < end and not predicate(self.twists()):
            time.sleep(0.05)


@pytest.fixture
def listen(tmp_path: Path) -> Iterator[Callable[[str], tuple[Received, Path]]]:
    """listen(key) -> (what arrives on `key`, a Zenoh config file that connects to it)."""
    sessions: list[tuple[zenoh.Session, Any]] = []

    def make(key: str) -> tuple[Received, Path]:
        port = free_port()
        received = Received()
        session = zenoh.open(loopback_config(listen_port=port))
        sessions.append((session, session.declare_subscriber(key, received.on_sample)))
        return received, zenoh_loopback_file(tmp_path, free_port(), connect=[port])

    yield make
    for session, sub in sessions:
        sub.undeclare()
        session.close()


def _stop(proc: subprocess.Popen[str] | subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@dataclass
class Joystick:
    """A `teleop --joystick FIFO` process (max_linear 0.5, deadman button 2) and the FIFO's
    write end (opened once the client opened the device)."""

    proc: subprocess.Popen[str]
    fd: int
    received: Received

    def event(self, t_ms: int, value: int, kind: int, number: int) -> None:
        os.write(self.fd, encode_event(t_ms, value, kind, number))

    def forward_with_deadman(self) -> None:
        self.event(0, -32767, JS_EVENT_AXIS, 1)  # full forward
        self.event(1, 1, JS_EVENT_BUTTON, 2)  # deadman pressed
        self.received.wait(lambda ts: any(t[0] > 0.4 for t in ts), 10.0)


@pytest.fixture
def joystick(tmp_path: Path, listen: Callable[[str], tuple[Received, Path]]) -> Iterator[Joystick]:
    received, zfile = listen("robot/cmd_vel")
    fifo = tmp_path / "js0"
    os.mkfifo(fifo)
    cfg = tmp_path / "teleop.toml"
    cfg.write_text("[teleop]\nmax_linear = 0.5\ndeadman_button = 2\nrate_hz = 20.0\n")
    args = ["--joystick", str(fifo), "--config", str(cfg), "--zenoh-config", str(zfile)]
    proc = subprocess.Popen(
        [*EXE, "teleop", *args, "--prefix", "robot", "--duration", "30"],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        fd = os.open(fifo, os.O_WRONLY)  # blocks until the client opened the device
        js = Joystick(proc, fd, received)
        yield js
        if js.fd >= 0:
            os.close(js.fd)
    finally:
        _stop(proc)


def test_joystick_teleop_publishes_nothing_without_the_deadman(joystick: Joystick) -> None:
    joystick.event(0, -32767, JS_EVENT_AXIS, 1)  # full forward, deadman up
    time.sleep(1.5)
    assert joystick.received.all() == []


def test_joystick_teleop_with_the_deadman_publishes_then_zero_and_silence_on_release(
    joystick: Joystick,
) -> None:
    joystick.forward_with_deadman()
    assert ((0.5, 0.0, 0.0), "teleop-joystick") in joystick.received.all()
    joystick.event(2, 0, JS_EVENT_BUTTON, 2)  # released
    time.sleep(1.0)
    twists = joystick.received.twists()
    assert twists[-1] == ZERO
    time.sleep(0.5)
    assert len(joystick.received.twists()) == len(twists)  # released: silent after the zeros


def test_an_unplugged_joystick_stops_the_base_and_the_teleop_exits_with_an_error(
    joystick: Joystick,
) -> None:
    joystick.forward_with_deadman()
    os.close(joystick.fd)  # unplugged: the client stops the base and exits with an error
    joystick.fd = -1
    assert joystick.proc.wait(15) == 1
    assert "joystick lost" in (joystick.proc.stderr.read() if joystick.proc.stderr else "")
    assert joystick.received.twists()[-1] == ZERO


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


@dataclass
class Keyboard:
    """A `teleop --keyboard` process on a pty (key_linear 0.2, key_angular 0.4) and what it
    printed (drained by a thread)."""

    proc: subprocess.Popen[bytes]
    master: int
    output: bytearray
    received: Received

    def drive(self) -> None:
        """Wait for the banner, then press w and q (forward + rotate left, as key repeats do)
        until (0.2, 0.0, 0.4) arrives (or 15 s pass)."""
        end = time.monotonic() + 20
        while time.monotonic() < end and b"keyboard teleop" not in self.output:
            time.sleep(0.05)
        end = time.monotonic() + 15
        while time.monotonic() < end and (0.2, 0.0, 0.4) not in self.received.twists():
            os.write(self.master, b"wq")
            time.sleep(0.1)


def _drain(fd: int, output: bytearray) -> None:
    while True:
        try:
            chunk = os.read(fd, 1024)
        except OSError:
            return
        if not chunk:
            return
        output.extend(chunk)


@pytest.fixture
def keyboard(tmp_path: Path, listen: Callable[[str], tuple[Received, Path]]) -> Iterator[Keyboard]:
    received, zfile = listen("ppf/cmd_vel")
    cfg = tmp_path / "teleop.toml"
    cfg.write_text("[teleop]\nkey_linear = 0.2\nkey_angular = 0.4\nkey_hold_s = 0.5\n")
    master, slave = pty.openpty()
    args = ["--keyboard", "--config", str(cfg), "--zenoh-config", str(zfile), "--duration", "60"]
    proc = subprocess.Popen(
        [*EXE, "teleop", *args], stdin=slave, stdout=slave, stderr=slave, close_fds=True
    )
    os.close(slave)
    output = bytearray()
    threading.Thread(target=_drain, args=(master, output), daemon=True).start()
    try:
        yield Keyboard(proc, master, output, received)
    finally:
        _stop(proc)
        os.close(master)


def test_keyboard_teleop_in_a_pty_drives(keyboard: Keyboard) -> None:
    keyboard.drive()
    assert (0.2, 0.0, 0.4) in keyboard.received.twists()


def test_keyboard_teleop_quits_with_zero(keyboard: Keyboard) -> None:
    keyboard.drive()
    os.write(keyboard.master, b"x")  # quit
    assert keyboard.proc.wait(15) == 0
    assert keyboard.received.twists()[-1] == ZERO
    assert b"zero sent" in keyboard.output
