"""The dashboard in a child process: the same start()/stop() as DashboardApp, no shared GIL.

    from dashboard.process import DashboardProcess
    from ppf_driver.service.zenoh_config import loopback_settings

    dash = DashboardProcess(config, loopback_settings(connect=[port])).start()
    print(dash.url)
    ...
    dash.stop()

A process of its own keeps the dashboard's work (JSON decoding, scene shaping, viser's
per-client serialisation and compression) off the control loop's interpreter: only the CPU is
shared, not the GIL. zenoh_settings: a dict of Zenoh key paths -> values (as
``loopback_settings()`` returns) or the path of a JSON5 file; a zenoh.Config cannot cross a
process boundary.

The child stops when the parent says so or goes away: it waits on a pipe from the parent,
whose end of file (the parent closed it, exited, or was killed) means stop as much as the
parent's word does. (A multiprocessing Event would not do: a child killed while it waits on
one, by a SIGTERM to the whole process group say, leaves the Event's condition waiting for
it, and the parent's set() blocks forever.)
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing as mp
import signal
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from dashboard.config import DashboardConfig
from ppf_driver.errors import PpfError

_log = logging.getLogger(__name__)


def _zenoh_config(settings: dict[str, Any] | str | None) -> Any:
    import zenoh

    from ppf_driver.service.zenoh_config import load_config
    from ppf_driver.teleop.session import client_config

    if settings is None:
        return client_config()
    if isinstance(settings, str):
        return load_config(settings)
    config = zenoh.Config()
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    return config


def _child(
    config: DashboardConfig,
    settings: dict[str, Any] | str | None,
    conn: Connection,
    stop: Connection,
    log_level: int,
) -> None:
    # Ctrl-C in a terminal, and the hang-up of a closed terminal, reach the whole process
    # group; the parent decides when this child stops (through `stop`), so the child ignores
    # both instead of dying with a traceback. (SIGTERM keeps its default: whoever sends it to
    # the group means every process.)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    logging.basicConfig(level=log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from dashboard.app import DashboardApp

    try:
        app = DashboardApp(config, _zenoh_config(settings)).start()
    except BaseException as err:  # reported to the parent, which raises it
        conn.send(("error", f"{type(err).__name__}: {err}"))
        return
    conn.send(("ready", (app.port, app.url)))
    try:
        stop.poll(None)  # the parent's word, or the end of file when it is gone
    finally:
        app.stop()


class DashboardProcess:
    """Runs a DashboardApp in a spawned child process (name ``ppf-dashboard``)."""

    def __init__(
        self,
        config: DashboardConfig | None = None,
        zenoh_settings: dict[str, Any] | str | Path | None = None,
    ) -> None:
        self.config = config or DashboardConfig()
        self._settings = str(zenoh_settings) if isinstance(zenoh_settings, Path) else zenoh_settings
        ctx = mp.get_context("spawn")
        self._parent, child = ctx.Pipe(duplex=False)
        self._child_conn = child
        # stop: this end writes (or closes, or dies); the child's end reads
        self._stop_child, self._stop = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=_child,
            args=(self.config, self._settings, child, self._stop_child, logging.getLogger().level),
            name="ppf-dashboard",
            daemon=True,
        )
        self.port = self.config.port
        self._url = ""

    def start(self, timeout: float = 60.0) -> DashboardProcess:
        """Start the child and wait until it serves; raises PpfError if it fails or is late."""
        self._proc.start()
        self._child_conn.close()
        self._stop_child.close()  # the child's end: so that the child sees the end of file
        if not self._parent.poll(timeout):
            self.stop()
            raise PpfError(f"dashboard process: not ready within {timeout} s")
        try:
            kind, value = self._parent.recv()
        except EOFError:
            kind, value = "error", f"the child exited (code {self._proc.exitcode})"
        if kind != "ready":
            self._proc.join(5.0)
            raise PpfError(f"dashboard process failed to start: {value}")
        self.port, self._url = int(value[0]), str(value[1])
        return self

    @property
    def url(self) -> str:
        """The page's address (with ``?token=`` when the child's page needs one)."""
        return self._url or self.config.replace(port=self.port).url

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def stop(self, timeout: float = 10.0) -> None:
        """Ask the child to stop (the dashboard closes cleanly); kill it if it does not.
        Never blocks on a child that is already gone."""
        if not self._stop.closed:
            with contextlib.suppress(OSError):  # a dead child's end: nothing to tell
                self._stop.send("stop")
            self._stop.close()
        if self._proc.pid is None:
            return
        self._proc.join(timeout)
        if self._proc.is_alive():
            _log.warning("dashboard process did not stop in %s s: killing it", timeout)
            self._proc.kill()
            self._proc.join(5.0)

    def __enter__(self) -> DashboardProcess:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.stop()
