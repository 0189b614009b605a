"""The simulated undercarriage in a process of its own, on the service's CAN bus.

`SimProcess(document).start()` starts ``python -m sim_backend.process`` with one end of a
`hw.socket_bus.socket_pair()` and returns; its `bus` (the other end, a python-can bus) is
what the service's driver uses instead of a virtual channel. The child builds the HwConfig
from the same TOML document (sent as one JSON line on its stdin), runs `SimUndercarriage` on
its end, prints ``ready`` and runs until its stdin closes: when `stop()` closes it or the
parent dies, the child stops its drives and exits. So the simulator's threads (physics clock,
receive and CANopen emulation) and their GIL are not in the service's process, and the
service's CPU figures are its own; the simulated drives see a host that stops talking as
real ones do (their heartbeat consumer times out) when the service process dies.
"""

from __future__ import annotations

import contextlib
import json
import logging
import subprocess
import sys
from collections.abc import Mapping
from typing import Any

from hw.socket_bus import SocketPairBus, socket_pair
from ppf_driver.errors import PpfError

log = logging.getLogger(__name__)

#: sys.setswitchinterval in the child (Python's default is 5 ms): a thread that waits for the
#: GIL (the receive thread with a SYNC to answer, while the physics clock runs) gets it within
#: 0.5 ms. With 5 ms a SYNC answer could come later than a 200 Hz cycle's answer timeout.
SWITCH_INTERVAL_S = 0.0005


class SimProcess:
    """The simulator child process; `bus` is this process's end of the CAN link.

    document: the parsed TOML configuration (its [undercarriage], [motors], [bus], [drives]
    tables; JSON-serialisable). ready_timeout_s: how long `start` waits for the child.
    """

    def __init__(self, document: Mapping[str, Any], *, ready_timeout_s: float = 30.0) -> None:
        try:
            self._doc_line = json.dumps(dict(document)) + "\n"
        except (TypeError, ValueError) as err:
            raise PpfError(
                f"SimProcess: the configuration is not JSON-serialisable: {err}"
            ) from err
        self._ready_timeout_s = ready_timeout_s
        self._child: subprocess.Popen[str] | None = None
        self.bus: SocketPairBus | None = None

    def start(self) -> SimProcess:
        ours, theirs = socket_pair()
        try:
            self._child = subprocess.Popen(
                [sys.executable, "-m", "sim_backend.process", str(theirs.fileno())],
                pass_fds=[theirs.fileno()],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
            )
        finally:
            theirs.close()
        assert self._child.stdin is not None and self._child.stdout is not None
        self._child.stdin.write(self._doc_line)
        self._child.stdin.flush()
        line = _readline(self._child, self._ready_timeout_s)
        if line.strip() != "ready":
            ours.close()
            self._kill()
            raise PpfError(f"the simulator process did not start (said {line!r})")
        self.bus = SocketPairBus(sock=ours)
        log.info("simulator process %d on a socket-pair bus", self._child.pid)
        return self

    @property
    def pid(self) -> int | None:
        return None if self._child is None else self._child.pid

    def alive(self) -> bool:
        return self._child is not None and self._child.poll() is None

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """Close the child's stdin (it stops its drives and exits), then the bus; its status."""
        child = self._child
        if child is None:
            return None
        if child.stdin is not None and not child.stdin.closed:
            with contextlib.suppress(OSError):
                child.stdin.close()
        try:
            code = child.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("simulator process %d did not stop: killed", child.pid)
            self._kill()
            code = child.wait(timeout_s)
        if self.bus is not None:
            self.bus.shutdown()
        if child.stdout is not None:
            child.stdout.close()
        self._child = None
        return code

    def _kill(self) -> None:
        if self._child is not None and self._child.poll() is None:
            self._child.kill()

    def __enter__(self) -> SimProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _readline(child: subprocess.Popen[str], timeout_s: float) -> str:
    import select

    assert child.stdout is not None
    ready, _, _ = select.select([child.stdout], [], [], timeout_s)
    return child.stdout.readline() if ready else ""


def child_main(fd: int) -> int:
    """The child: the simulator on socket `fd`, the document from stdin; until stdin closes."""
    import can

    from hw.config import hw_config_from_dict
    from sim_backend.link import SimSocketBus
    from sim_backend.sim import SimUndercarriage

    logging.basicConfig(level=logging.WARNING, format="sim: %(levelname)s %(name)s: %(message)s")
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    doc = json.loads(sys.stdin.readline())
    hw = hw_config_from_dict(doc, "sim process")
    # the simulator's own end of the socket pair (its frames read and written directly), no
    # ground truth (nobody in this process can ask for it)
    sim = SimUndercarriage(hw, SimSocketBus(fd=fd), own_bus=True, ground_truth=False).start()
    print("ready", flush=True)
    sys.stdin.read()  # returns at EOF: the parent closed it, or died
    with contextlib.suppress(can.CanOperationError):  # the service's end closed first
        sim.stop()
    return 0


if __name__ == "__main__":
    sys.exit(child_main(int(sys.argv[1])))
