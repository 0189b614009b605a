"""Where the service keeps state across restarts (the latched e-stop), and how it writes it.

The directory: ``[service].state_dir``, else ``$STATE_DIRECTORY`` (set by systemd from the
unit's ``StateDirectory=``; the first entry if it lists several), else
``$XDG_STATE_HOME/ppf-driver``, else ``~/.local/state/ppf-driver``.

The e-stop file (``estop.json``) is written by a background thread (``ppf-state-writer``,
latest wins) with write, fsync and rename, so the loop never waits on the disk and a reader
never sees half a file. A file that cannot be read or parsed at start-up engages the stop
(fail safe); a missing one is a first start (released).
"""

from __future__ import annotations

import json
import logging
import os
import threading
from collections.abc import Mapping
from pathlib import Path

from ppf_driver.errors import PpfError
from ppf_driver.service.codecs import ANONYMOUS_ESTOP, log_safe
from ppf_driver.service.estop import EstopState

_log = logging.getLogger(__name__)

ESTOP_FILE = "estop.json"
#: A state file longer than this is not ours: it engages the stop, unread.
MAX_STATE_BYTES = 16384


def resolve_state_dir(configured: str | None, environ: Mapping[str, str] | None = None) -> Path:
    """The state directory (see the module docstring); not created here."""
    env = os.environ if environ is None else environ
    if configured:
        return Path(configured).expanduser()
    systemd = env.get("STATE_DIRECTORY", "")
    if systemd:
        return Path(systemd.split(":")[0])
    xdg = env.get("XDG_STATE_HOME", "")
    base = Path(xdg) if xdg else Path(env.get("HOME", str(Path.home()))) / ".local" / "state"
    return base / "ppf-driver"


def load_estop_state(path: Path) -> EstopState:
    """The persisted e-stop; missing file: released; unreadable or damaged: engaged."""
    try:
        size = path.stat().st_size
        if size > MAX_STATE_BYTES:
            raise ValueError(f"{size} bytes, more than {MAX_STATE_BYTES}")
        state = EstopState.from_dict(json.loads(path.read_text(encoding="utf-8")))
    except FileNotFoundError:
        return EstopState()
    except (OSError, ValueError, RecursionError) as err:
        _log.error("e-stop state %s unreadable (%s): the stop is engaged", path, log_safe(err))
        return EstopState(((ANONYMOUS_ESTOP, f"state file {path.name} unreadable"),))
    if state.engaged:
        _log.warning(
            "e-stop latched from %s: held by %s", path, log_safe([h[0] for h in state.holders])
        )
    return state


def write_atomically(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file, fsync, rename (and fsync the dir)."""
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


class StateWriter(threading.Thread):
    """Writes the newest e-stop state off the loop thread (latest wins)."""

    def __init__(self, path: Path) -> None:
        super().__init__(name="ppf-state-writer", daemon=True)
        self.path = path
        self._lock = threading.Lock()
        self._pending: EstopState | None = None
        self._wake = threading.Event()
        self._stopping = False
        self.written = 0
        self.failures = 0

    def prepare(self, state: EstopState) -> None:
        """Create the directory and write `state` now (start-up: fails loudly, PpfError)."""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            write_atomically(self.path, self._encode(state))
        except OSError as err:
            raise PpfError(
                f"cannot write the e-stop state file {self.path}: {err.strerror or err}; set "
                "[service].state_dir to a writable directory (under systemd: StateDirectory=)"
            ) from err
        self.written += 1

    def submit(self, state: EstopState) -> None:
        with self._lock:
            self._pending = state
        self._wake.set()

    def stop(self, timeout: float = 2.0) -> None:
        """Write what is pending, then end."""
        self._stopping = True
        self._wake.set()
        if self.is_alive():
            self.join(timeout)

    def run(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            with self._lock:
                state, self._pending = self._pending, None
            if state is not None:
                try:
                    write_atomically(self.path, self._encode(state))
                    self.written += 1
                except OSError as err:  # the stop holds in memory; said loudly, counted
                    self.failures += 1
                    _log.error("e-stop state %s not written: %s", self.path, err)
            if self._stopping:
                return

    @staticmethod
    def _encode(state: EstopState) -> bytes:
        return json.dumps(state.to_dict(), indent=1).encode()
