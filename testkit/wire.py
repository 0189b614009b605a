"""The driver's cycle on the wire, computed the old way: set point arithmetic in numpy and the
protocol's own write_setpoints + sync packed frame by frame (the reference for
`hw.frame_io.CycleSender`'s buffer); and a relay that records what the driver sends on a
socket pair (`Relay`)."""

from __future__ import annotations

import contextlib
import queue
import select
import socket
import threading

import numpy as np

from hw.config import HwConfig
from hw.protocol import DriveProtocol
from hw.socket_bus import FRAME as PAIR_FRAME
from hw.socket_bus import MAX_BATCH, socket_pair


def scaling_of(cfg: HwConfig) -> list[tuple[float, float, float]]:
    """(sign * gear, counts/rad, max_velocity) per motor, steer then drive (as the driver)."""
    motors = cfg.motors
    scale = np.concatenate(
        [motors.steer_sign * motors.steer_gear, motors.drive_sign * motors.drive_gear]
    )
    return [
        (float(s), mc.counts_per_rad, mc.max_velocity)
        for s, mc in zip(scale, cfg.drives.motors, strict=True)
    ]


def reference_counts(
    wheel: np.ndarray, scaling: list[tuple[float, float, float]]
) -> tuple[np.ndarray, int]:
    """counts = rint(wheel * scale * cpr) (half to even), clipped to +-max_velocity, in numpy
    -> (int64 counts, how many were clipped)."""
    scale, cpr, vmax = (np.array(col) for col in zip(*scaling, strict=True))
    with np.errstate(over="ignore"):
        counts = np.rint(wheel * scale * cpr)
    clipped = int((np.abs(counts) > vmax).sum())
    return np.clip(counts, -vmax, vmax).astype(np.int64), clipped


def old_frames(proto: DriveProtocol, counts: np.ndarray, enable: bool) -> list[tuple[int, bytes]]:
    """What `proto`'s own write_setpoints + sync send, frame by frame (its send replaced)."""
    sent: list[tuple[int, bytes]] = []
    proto.send = lambda cob, data: sent.append((cob, bytes(data)))
    proto.write_setpoints(counts, enable)
    proto.sync()
    return sent


def pair_datagram(frames: list[tuple[int, bytes]]) -> bytes:
    """The frames as one SocketPairBus datagram (`hw.socket_bus.FRAME` each)."""
    return b"".join(PAIR_FRAME.pack(cob, 0, len(data), data) for cob, data in frames)


class Relay:
    """Two socket pairs joined by a thread: the driver's end (`host`), the simulator's end
    (`sim`); every datagram is passed on unchanged, and those of the host are recorded in
    `sent` (one queue item per datagram)."""

    def __init__(self) -> None:
        self.host, self._host_peer = socket_pair()
        self._sim_peer, self.sim = socket_pair()
        self.sent: queue.Queue[bytes] = queue.Queue()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="relay", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        size = PAIR_FRAME.size * MAX_BATCH + 1
        pairs = {self._host_peer: self._sim_peer, self._sim_peer: self._host_peer}
        while not self._stop:
            ready, _, _ = select.select(list(pairs), [], [], 0.05)
            for sock in ready:
                try:
                    raw = sock.recv(size)
                    if not raw:
                        return
                    if sock is self._host_peer:
                        self.sent.put(raw)
                    pairs[sock].send(raw)
                except OSError:
                    return

    def drain(self) -> list[bytes]:
        out = []
        while True:
            try:
                out.append(self.sent.get_nowait())
            except queue.Empty:
                return out

    def stop_reading_host(self) -> None:
        """The driver's sends fail from now on (EPIPE); what it receives still comes."""
        self._host_peer.shutdown(socket.SHUT_RD)

    def close(self) -> None:
        self._stop = True
        self._thread.join(2.0)
        for sock in (self._host_peer, self._sim_peer):
            with contextlib.suppress(OSError):
                sock.close()
