"""systemd/ppf-driver@.service checked by systemd itself, and the service run under its rules.

- `systemd-analyze verify` prints nothing for an instance (ppf-driver@can0.service);
- `systemd-analyze security --offline=yes` rates it at most 4.0;
- the service, run under strace with the simulated drives, makes only system calls that the
  unit's SystemCallFilter= allows, opens only socket families in RestrictAddressFamilies=;
- under SCHED_FIFO with an RT priority limit (what CPUSchedulingPolicy=fifo and LimitRTPRIO=
  give it) the service comes up, every thread is SCHED_FIFO, and the loop feeds the watchdog.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from testkit.net import free_port, zenoh_loopback_file
from tests.system.conftest import require_tool

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "ppf-driver@.service"
INSTALLED_EXEC = "/opt/ppf-driver/.venv/bin/ppf-driver"
SCHED_FIFO = 1
# System calls the running service makes many times a second (left out of the trace).
FREQUENT = frozenset(
    [
        "futex",
        "read",
        "write",
        "recvfrom",
        "sendto",
        "recvmsg",
        "sendmsg",
        "epoll_wait",
        "epoll_pwait",
        "poll",
        "ppoll",
        "select",
        "pselect6",
        "clock_nanosleep",
        "nanosleep",
        "sched_yield",
        "getpid",
        "gettid",
        "clock_gettime",
        "mmap",
        "munmap",
        "madvise",
        "mprotect",
        "brk",
        "getrandom",
        "fstat",
        "newfstatat",
        "lseek",
    ]
)


def unit_settings(key: str) -> list[str]:
    """Every value of `key=` in the unit (in order; comments skipped)."""
    values = []
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line.startswith(f"{key}="):
            values.append(line.split("=", 1)[1])
    return values


@pytest.fixture
def rendered_unit(tmp_path: Path) -> Path:
    """The unit as an instance for can0, with ExecStart pointing at this checkout's script."""
    script = Path(sys.executable).with_name("ppf-driver")
    assert script.exists(), script
    text = UNIT.read_text()
    assert INSTALLED_EXEC in text
    path = tmp_path / "ppf-driver@can0.service"
    path.write_text(text.replace(INSTALLED_EXEC, str(script)))
    return path


def test_verify_prints_nothing(rendered_unit: Path) -> None:
    analyze = require_tool("systemd-analyze")
    result = subprocess.run(
        [analyze, "verify", str(rendered_unit)],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=rendered_unit.parent,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout + result.stderr == ""


def test_verify_catches_a_misplaced_key(rendered_unit: Path) -> None:
    """The check can fail: the old unit's StartLimitIntervalSec in [Service] is reported."""
    analyze = require_tool("systemd-analyze")
    text = rendered_unit.read_text().replace("[Service]\n", "[Service]\nStartLimitIntervalSec=60\n")
    rendered_unit.write_text(text)
    result = subprocess.run(
        [analyze, "verify", str(rendered_unit)], capture_output=True, text=True, timeout=60
    )
    assert "Unknown key 'StartLimitIntervalSec' in section [Service]" in result.stderr


def test_security_exposure_at_most_4(rendered_unit: Path) -> None:
    analyze = require_tool("systemd-analyze")
    result = subprocess.run(
        [analyze, "security", "--offline=yes", "--no-pager", str(rendered_unit)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    match = re.search(r"Overall exposure level for \S+: ([0-9.]+)", result.stdout)
    assert match, result.stdout + result.stderr
    assert float(match.group(1)) <= 4.0, result.stdout


def test_instance_binds_to_its_device_and_overrides_the_bus() -> None:
    assert unit_settings("BindsTo") == ["sys-subsystem-net-devices-%i.device"]
    assert "sys-subsystem-net-devices-%i.device" in unit_settings("After")
    (exec_start,) = unit_settings("ExecStart")
    assert exec_start.endswith("--bus socketcan:%i")
    assert unit_settings("CPUSchedulingPolicy") == ["fifo"]
    assert unit_settings("LimitRTPRIO")


def _expand_filter(analyze: str, item: str, seen: set[str]) -> set[str]:
    """System call names of a filter item (a @group, expanded recursively, or a name)."""
    if not item.startswith("@"):
        return {item}
    if item in seen:
        return set()
    seen.add(item)
    listing = subprocess.run(
        [analyze, "syscall-filter", item], capture_output=True, text=True, timeout=30, check=True
    ).stdout
    names: set[str] = set()
    for line in listing.splitlines()[1:]:
        entry = line.strip()
        if entry and not entry.startswith("#"):
            names |= _expand_filter(analyze, entry, seen)
    return names


def allowed_syscalls(analyze: str) -> set[str]:
    """The set the unit's SystemCallFilter= lines leave allowed (allow list, then ~deny)."""
    allowed: set[str] | None = None
    for value in unit_settings("SystemCallFilter"):
        deny = value.startswith("~")
        items = value.lstrip("~").split()
        names: set[str] = set()
        for item in items:
            names |= _expand_filter(analyze, item, set())
        if deny:
            assert allowed is not None, "a deny list before any allow list"
            allowed -= names
        else:
            allowed = names if allowed is None else allowed | names
    assert allowed, "the unit has no SystemCallFilter allow list"
    return allowed


@pytest.fixture
def notify_socket(tmp_path: Path) -> Iterator[tuple[socket.socket, Path]]:
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.5)
    yield sock, path
    sock.close()


def _service_command(tmp_path: Path, tag: str) -> list[str]:
    zenoh_file = zenoh_loopback_file(tmp_path, free_port())
    return [
        sys.executable,
        "-m",
        "ppf_driver.cli",
        "run",
        "--sim",
        "--bus",
        f"virtual:{tag}-{os.getpid()}",
        "--zenoh-config",
        str(zenoh_file),
    ]


def _run_until_watchdog(
    command: list[str], notify: tuple[socket.socket, Path], timeout_s: float
) -> tuple[subprocess.Popen[str], list[str]]:
    """Start `command` as systemd would (NOTIFY_SOCKET, WATCHDOG_USEC); wait for READY + pings."""
    sock, path = notify
    env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC="2000000")
    proc = subprocess.Popen(
        command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    lines: list[str] = []
    until = time.monotonic() + timeout_s
    while time.monotonic() < until and proc.poll() is None:
        try:
            lines.extend(sock.recv(4096).decode().splitlines())
        except TimeoutError:
            continue
        if "READY=1" in lines and lines[lines.index("READY=1") :].count("WATCHDOG=1") >= 2:
            break
    return proc, lines


def _children(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    try:
        return [int(p) for p in path.read_text().split()]
    except FileNotFoundError:
        return []


def _stop(proc: subprocess.Popen[str], traced: bool = False) -> str:
    """SIGTERM to the service (under strace: to the traced child, as systemd would)."""
    if proc.poll() is None:
        for pid in _children(proc.pid) if traced else [proc.pid]:
            os.kill(pid, signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        for pid in [*_children(proc.pid), proc.pid]:
            os.kill(pid, signal.SIGKILL)
        out, _ = proc.communicate()
    return out


@pytest.mark.slow
def test_service_stays_within_the_syscall_filter_and_address_families(
    tmp_path: Path, notify_socket: tuple[socket.socket, Path]
) -> None:
    analyze = require_tool("systemd-analyze")
    strace = require_tool("strace")
    allowed = allowed_syscalls(analyze)
    assert "mount" not in allowed and "reboot" not in allowed  # the deny list took effect
    # Tracing every call slows the service down by orders of magnitude; the calls it makes all
    # the time are checked against the filter here and left out of the trace (seccomp-bpf
    # then stops only on the others).
    assert allowed >= FREQUENT, sorted(FREQUENT - allowed)
    trace = tmp_path / "strace.txt"
    command = [
        strace,
        "--seccomp-bpf",
        "-f",
        "-qq",
        "-e",
        "signal=none",
        "-e",
        "trace=!" + ",".join(sorted(FREQUENT)),
        "-o",
        str(trace),
        *_service_command(tmp_path, "strace"),
    ]
    proc, lines = _run_until_watchdog(command, notify_socket, timeout_s=240)
    out = _stop(proc, traced=True)
    assert "READY=1" in lines, out[-3000:]
    assert proc.returncode == 0, out[-3000:]
    text = trace.read_text(errors="replace")
    called = set(re.findall(r"^\d+\s+(?:<\.\.\. )?([a-z_0-9]+)\(", text, re.MULTILINE))
    called |= set(re.findall(r"^\d+\s+<\.\.\. ([a-z_0-9]+) resumed>", text, re.MULTILINE))
    assert {"socket", "bind", "listen", "openat"} <= called, sorted(called)
    assert called - allowed == set(), f"not allowed by the unit: {sorted(called - allowed)}"
    families = set(re.findall(r"socket\((AF_[A-Z0-9]+)", text))
    allowed_families = set(" ".join(unit_settings("RestrictAddressFamilies")).split())
    assert families, "no socket() seen in the trace"
    assert families - allowed_families == set(), sorted(families)


@pytest.mark.slow
def test_service_runs_under_sched_fifo(
    tmp_path: Path, notify_socket: tuple[socket.socket, Path]
) -> None:
    chrt = require_tool("chrt")
    prlimit = shutil.which("prlimit") or require_tool("prlimit")
    probe = subprocess.run([chrt, "-f", "10", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        pytest.skip(f"SCHED_FIFO not permitted here: {probe.stderr.strip()}")
    (rtprio,) = unit_settings("LimitRTPRIO")
    command = [chrt, "-f", "10", *_service_command(tmp_path, "rt")]
    # LimitRTPRIO= as systemd sets it, where this container may raise the limit at all.
    limit = [prlimit, f"--rtprio={rtprio}"]
    if subprocess.run([*limit, "true"], capture_output=True).returncode == 0:
        command = limit + command
    proc, lines = _run_until_watchdog(command, notify_socket, timeout_s=120)
    try:
        assert "READY=1" in lines, lines
        assert lines[lines.index("READY=1") :].count("WATCHDOG=1") >= 2, lines
        tasks = list(Path(f"/proc/{proc.pid}/task").iterdir())
        policies = {int(t.name): os.sched_getscheduler(int(t.name)) for t in tasks}
        assert len(policies) > 3  # the loop, CAN, Zenoh threads
        assert set(policies.values()) == {SCHED_FIFO}, policies
        assert os.sched_getparam(proc.pid).sched_priority == 10
    finally:
        out = _stop(proc)
    assert proc.returncode == 0, out[-3000:]
    assert "service stopped" in out
