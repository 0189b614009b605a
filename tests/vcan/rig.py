"""Helpers of the vcan service tests: an independent bus observer, processes, configs, analysis.

`BusObserver` listens on vcan0 with its own python-can socketcan bus (it sees every frame of
every process on the bus), keeps them with their kernel timestamps and writes a candump-style
log (``can.Logger`` on a ``.log`` path: can-utils' ``candump -l`` format, readable by
``canplayer``/``log2asc`` and ``can.LogReader``). `Proc` runs one process with its output in a
file and in memory. The analysis functions are pure (frames in, figures out).

Wire facts used (CiA 301/402, the layout of `hw.cia402_codec`): SYNC 0x080; RPDO1 0x200+node
(controlword u16, target velocity i32 counts/s); TPDO1 0x180+node (position i32, velocity i32);
TPDO2 0x280+node (statusword u16); EMCY 0x080+node; heartbeats 0x700+node, the host's
0x700 + host_node_id (0x77F: node 127).
"""

from __future__ import annotations

import bisect
import contextlib
import itertools
import json
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import can

from hw import cia402_codec as c
from hw.elmo_codec import RPDO2_BASE as ELMO_RPDO2_BASE
from ppf_driver.service.config import DEFAULT_CONFIG
from ppf_driver.service.zenoh_config import loopback_settings
from testkit.candump import CandumpWriter

#: True inside the QEMU guest of tests/vm (software emulation: everything ~20-250x slower).
EMULATED = os.environ.get("PPF_IN_VM") == "1"


# ------------------------------------------------------------------------------ frames
@dataclass(frozen=True)
class Frame:
    """One frame seen on the bus. t: kernel receive time (s, epoch); own: sent by the observer."""

    t: float
    can_id: int
    data: bytes
    own: bool = False


class BusObserver:
    """Every frame on `channel`, recorded by a thread of its own, and logged to `log_path`.

    Frames the observer sends itself (`send`) are recorded and logged as they leave, with
    own=True (on vcan every frame is local, so the kernel's "own message" flag cannot tell).
    """

    def __init__(self, channel: str, log_path: Path, poll_s: float = 0.05):
        self.channel = channel
        self.log_path = log_path
        self.poll_s = poll_s
        self._bus = can.Bus(interface="socketcan", channel=channel, receive_own_messages=False)
        # candump -l format; error frames keep their class (python-can's writer loses it)
        self._writer: can.Listener | None = CandumpWriter(str(log_path), channel=channel)
        self._frames: list[Frame] = []
        self._times: list[float] = []
        self._lock = threading.Lock()
        self._running = threading.Event()
        self._running.set()
        self.logged = 0
        self._thread = threading.Thread(target=self._run, name="vcan-observer", daemon=True)
        self._thread.start()

    def _record(self, msg: can.Message, own: bool) -> None:
        with self._lock:
            self._frames.append(Frame(msg.timestamp, msg.arbitration_id, bytes(msg.data), own))
            self._times.append(msg.timestamp)
            if self._writer is not None:
                self._writer(msg)
                self.logged += 1

    def _run(self) -> None:
        while self._running.is_set():
            msg = self._bus.recv(timeout=0.1)
            if msg is not None and msg.is_error_frame:
                with self._lock:  # logged (bus-off shows in the log), not a data frame
                    if self._writer is not None:
                        self._writer(msg)
            elif msg is not None:
                # on vcan every frame is local (python-can marks them all sent, "T" in the
                # log); for the observer they are received
                msg.is_rx = True
                self._record(msg, own=False)

    def frames(self, since: float | None = None, until: float | None = None) -> list[Frame]:
        """Frames received in [since, until) (epoch seconds), in order."""
        with self._lock:
            lo = 0 if since is None else bisect.bisect_left(self._times, since)
            hi = len(self._times) if until is None else bisect.bisect_left(self._times, until)
            return self._frames[lo:hi]

    def send(self, can_id: int, data: bytes = b"") -> None:
        msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=False, is_rx=False)
        self._bus.send(msg)
        msg.timestamp = time.time()
        msg.channel = self.channel
        self._record(msg, own=True)

    def wait_until(
        self,
        predicate: Callable[[list[Frame]], bool],
        timeout_s: float,
        since: float | None = None,
        every: Callable[[], None] | None = None,
    ) -> bool:
        """Poll `predicate(frames since)` (calling `every` first) until it is true."""
        deadline = time.monotonic() + timeout_s
        while True:
            if every is not None:
                every()
            if predicate(self.frames(since)):
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(self.poll_s)

    def stop_log(self) -> int:
        """Close the log file; returns the number of frames written to it."""
        with self._lock:
            if self._writer is not None:
                self._writer.stop()
                self._writer = None
            return self.logged

    def close(self) -> None:
        self._running.clear()
        self._thread.join(timeout=2.0)
        self.stop_log()
        self._bus.shutdown()


# ------------------------------------------------------------------------------ processes
class Proc:
    """A child process whose stdout+stderr go line by line to `log_path` and to `lines`."""

    def __init__(
        self,
        name: str,
        argv: Sequence[str],
        log_path: Path,
        *,
        env: Mapping[str, str] | None = None,
        stdin: bool = False,
    ):
        self.name = name
        self.argv = list(argv)
        self.lines: list[str] = []
        self._log: IO[str] = open(log_path, "w", encoding="utf-8")  # noqa: SIM115
        self._log.write(f"$ {' '.join(self.argv)}\n")
        self._cond = threading.Condition()
        self.popen = subprocess.Popen(
            self.argv,
            stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            env={**os.environ, **(env or {})},
        )
        self._reader = threading.Thread(target=self._read, name=f"{name}-out", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            with self._cond:
                self.lines.append(line.rstrip("\n"))
                self._log.write(line)
                self._log.flush()
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def wait_line(self, pattern: str, timeout_s: float) -> str | None:
        """The first output line matching `pattern` (regex), waiting up to timeout_s."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.lines:
                    if rx.search(line):
                        return line
                left = deadline - time.monotonic()
                if left <= 0 or (self.popen.poll() is not None and not self._reader.is_alive()):
                    return None
                self._cond.wait(min(left, 0.5))

    def command(self, line: str) -> None:
        assert self.popen.stdin is not None
        self.popen.stdin.write(line + "\n")
        self.popen.stdin.flush()

    def tail(self, n: int = 25) -> str:
        with self._cond:
            return "\n".join(f"  [{self.name}] {x}" for x in self.lines[-n:])

    @property
    def alive(self) -> bool:
        return self.popen.poll() is None

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.alive:
            self.popen.send_signal(sig)

    def stop(self, timeout_s: float = 30.0) -> int | None:
        """SIGTERM (or EOF on stdin), wait, SIGKILL if needed; the exit status."""
        if self.alive:
            if self.popen.stdin is not None:
                with contextlib.suppress(OSError):
                    self.popen.stdin.close()
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(10)
        self._reader.join(timeout=5.0)
        with self._cond:
            self._log.close()
        return self.popen.returncode


def ppf_driver_command() -> list[str]:
    """argv prefix of the ``ppf-driver`` console script of this interpreter's environment."""
    script = Path(sys.executable).with_name("ppf-driver")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "import sys; from ppf_driver.cli import main; sys.exit(main())"]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# ------------------------------------------------------------------------------ configs
def write_zenoh_config(path: Path, listen_port: int) -> Path:
    """A standard Zenoh JSON5 file: loopback only, scouting off, listening on listen_port."""
    nested: dict[str, Any] = {}
    for key, value in loopback_settings(listen_port=listen_port).items():
        node = nested
        *parents, leaf = key.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = value
    path.write_text(json.dumps(nested, indent=2) + "\n")
    return path


def write_service_config(
    path: Path, overrides: Mapping[str, Mapping[str, object]], base: Path = DEFAULT_CONFIG
) -> Path:
    """The configuration `base` (default the packaged Care-O-bot 3 one) with `overrides`
    ({table: {key: value}}), written to `path`; includes are resolved from base's folder."""
    text = base.read_text()
    for table, values in overrides.items():
        m = re.search(rf"^\[{re.escape(table)}\][^\n]*\n", text, re.M)
        if m is None:
            raise ValueError(f"{base}: no [{table}] table")
        nxt = re.search(r"^\[", text[m.end() :], re.M)
        stop = m.end() + nxt.start() if nxt else len(text)
        body = text[m.end() : stop]
        for key, value in values.items():
            line = re.compile(rf"^{re.escape(key)}\s*=.*$", re.M)
            literal = f"{key} = {json.dumps(value)}"
            body = line.sub(literal, body, count=1) if line.search(body) else literal + "\n" + body
        text = text[: m.end()] + body + text[stop:]
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------ analysis
def node_of(can_id: int, base: int) -> int | None:
    """The node ID if can_id is base + node (node 1..127), else None."""
    node = can_id - base
    return node if 1 <= node <= 0x7F else None


@dataclass(frozen=True)
class Cycle:
    """The frames of one control cycle, ending with its SYNC at sync_t.

    setpoints: node -> the (controlword, target velocity) RPDO1 frames sent since the
    previous SYNC (one per drive and cycle is right).
    """

    sync_t: float
    setpoints: dict[int, list[tuple[int, int]]]


def _split_cycles(
    frames: Sequence[Frame], add: Callable[[Frame, dict[int, list[tuple[int, int]]]], None]
) -> list[Cycle]:
    """Split the frames not sent by the observer into cycles, one per SYNC; `add` files each
    other frame into the set points of its cycle. Frames before the first SYNC are dropped
    (their cycle is incomplete)."""
    out: list[Cycle] = []
    current: dict[int, list[tuple[int, int]]] = {}
    started = False
    for f in frames:
        if f.own:
            continue
        if f.can_id == c.SYNC_COB_ID and not f.data:
            if started:
                out.append(Cycle(f.t, current))
            started = True
            current = {}
        else:
            add(f, current)
    return out


def _add_rpdo1(f: Frame, setpoints: dict[int, list[tuple[int, int]]]) -> None:
    if (n := node_of(f.can_id, c.RPDO_BASE[0])) is not None and len(f.data) >= 6:
        cw, vel = c.RPDO1.unpack_from(f.data)
        setpoints.setdefault(n, []).append((int(cw), int(vel)))


def _add_interpreter(f: Frame, setpoints: dict[int, list[tuple[int, int]]]) -> None:
    n = node_of(f.can_id, ELMO_RPDO2_BASE)
    if n is None:
        return
    if f.data[:2] == b"JV" and len(f.data) == 8:
        setpoints.setdefault(n, []).append((0, int.from_bytes(f.data[4:8], "little", signed=True)))
    elif f.data[:2] == b"BG" and setpoints.get(n):
        setpoints[n][-1] = (1, setpoints[n][-1][1])


def cycles(frames: Sequence[Frame]) -> list[Cycle]:
    """CiA 402: the RPDO1 set points (controlword, target velocity) per SYNC."""
    return _split_cycles(frames, _add_rpdo1)


def interpreter_cycles(frames: Sequence[Frame]) -> list[Cycle]:
    """Elmo: the binary-interpreter set points per SYNC, like `cycles` for CiA 402.

    setpoints: node -> [(bg, v)] per ``JV[0] = v`` frame (RPDO2 0x300 + node, 8 bytes) since
    the previous SYNC; bg is 1 if a ``BG`` (begin motion) to that node followed it in the same
    cycle, else 0.
    """
    return _split_cycles(frames, _add_interpreter)


@dataclass(frozen=True)
class PeriodStats:
    """SYNC-to-SYNC intervals (s): count, median, 99th percentile, max, mean."""

    n: int
    median: float
    p99: float
    max: float
    mean: float

    def describe(self, period_s: float) -> str:
        ms = 1e3
        return (
            f"{self.n} intervals: median {self.median * ms:.2f} ms, p99 {self.p99 * ms:.2f} ms, "
            f"max {self.max * ms:.2f} ms, mean {self.mean * ms:.2f} ms "
            f"(configured {period_s * ms:.2f} ms)"
        )


def period_stats(times: Sequence[float]) -> PeriodStats:
    """Statistics of the intervals between consecutive times (needs at least 3 times)."""
    if len(times) < 3:
        raise ValueError(f"period_stats: need at least 3 times, got {len(times)}")
    d = sorted(b - a for a, b in itertools.pairwise(times))
    p99 = d[min(len(d) - 1, round(0.99 * (len(d) - 1)))]
    return PeriodStats(len(d), statistics.median(d), p99, d[-1], statistics.fmean(d))


def sync_times(frames: Sequence[Frame]) -> list[float]:
    return [f.t for f in frames if f.can_id == c.SYNC_COB_ID and not f.data and not f.own]


@dataclass(frozen=True)
class Answers:
    """TPDO answers to the SYNCs of a stretch of frames.

    syncs: SYNCs judged (all but the last). tpdo1/tpdo2: per node, frames received between the
    first and the last SYNC (one per SYNC is right; an answer may straddle either end, so
    +-1). most_in_window: per node, the most TPDO1 frames between two consecutive SYNCs.
    complete_before_next_sync: SYNCs that every node answered (TPDO1 and TPDO2) before the
    next SYNC; latency: for those, when the last TPDO1 came (s after the SYNC).
    """

    syncs: int
    tpdo1: dict[int, int]
    tpdo2: dict[int, int]
    most_in_window: dict[int, int]
    complete_before_next_sync: int
    latency: list[float]

    def missing(self) -> dict[int, str]:
        """Nodes whose answer count is off by more than one, with what was counted."""
        out = {}
        for n in self.tpdo1:
            if abs(self.tpdo1[n] - self.syncs) > 1 or abs(self.tpdo2[n] - self.syncs) > 1:
                out[n] = f"TPDO1 {self.tpdo1[n]}, TPDO2 {self.tpdo2[n]} for {self.syncs} SYNCs"
            elif self.most_in_window[n] > 2:
                out[n] = f"{self.most_in_window[n]} TPDO1 between two SYNCs"
        return out


def answers(frames: Sequence[Frame], nodes: Sequence[int]) -> Answers:
    """Count the TPDO1/TPDO2 answers of `nodes` to the SYNCs in `frames`."""
    syncs = [f.t for f in frames if f.can_id == c.SYNC_COB_ID and not f.data]
    if len(syncs) < 2:
        raise ValueError(f"answers: need at least 2 SYNCs, got {len(syncs)}")
    tp1 = {n: 0 for n in nodes}
    tp2 = {n: 0 for n in nodes}
    most = {n: 0 for n in nodes}
    complete = 0
    latency: list[float] = []
    body = [f for f in frames if syncs[0] < f.t <= syncs[-1]]
    i = 0
    for a, b in itertools.pairwise(syncs):
        first1: dict[int, float] = {}
        n1 = {n: 0 for n in nodes}
        seen2: set[int] = set()
        while i < len(body) and body[i].t <= b:
            f = body[i]
            i += 1
            n = node_of(f.can_id, c.TPDO_BASE[0])
            if n is not None and n in tp1:
                tp1[n] += 1
                n1[n] += 1
                first1.setdefault(n, f.t - a)
                continue
            n = node_of(f.can_id, c.TPDO_BASE[1])
            if n is not None and n in tp2:
                tp2[n] += 1
                seen2.add(n)
        for n, k in n1.items():
            most[n] = max(most[n], k)
        if len(first1) == len(nodes) and len(seen2) == len(nodes):
            complete += 1
            latency.append(max(first1.values()))
    return Answers(len(syncs) - 1, tp1, tp2, most, complete, latency)


def latest_tpdos(
    frames: Sequence[Frame], nodes: Sequence[int]
) -> tuple[dict[int, tuple[int, int]], dict[int, c.Cia402State]]:
    """The last TPDO1 (position, velocity) and TPDO2 state of each node in `frames`."""
    tp1: dict[int, tuple[int, int]] = {}
    st: dict[int, c.Cia402State] = {}
    for f in frames:
        n1 = node_of(f.can_id, c.TPDO_BASE[0])
        n2 = node_of(f.can_id, c.TPDO_BASE[1])
        if n1 is not None and n1 in nodes and len(f.data) >= 8:
            tp1[n1] = c.unpack_tpdo1(f.data)
        elif n2 is not None and n2 in nodes and len(f.data) >= 2:
            (sw,) = c.TPDO2.unpack_from(f.data)
            st[n2] = c.state_from_statusword(int(sw))
    return tp1, st


def emcy_codes(frames: Sequence[Frame], nodes: Sequence[int]) -> dict[int, list[int]]:
    """EMCY error codes (u16) sent by each node in `frames`."""
    out: dict[int, list[int]] = {n: [] for n in nodes}
    for f in frames:
        n = node_of(f.can_id, c.EMCY_BASE)
        if n in out and n is not None and len(f.data) >= 2:
            out[n].append(int.from_bytes(f.data[:2], "little"))
    return out
