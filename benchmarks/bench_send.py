"""CPU of the driver's encode + send step per control cycle, COLD: a sleep of one loop period
between calls, as the service's loop runs (a tight timeit loop would measure warm caches and
branch predictors, 5-10x cheaper than what the loop pays on this kind of machine).

Per call, the thread CPU time (time.thread_time_ns) of the step that turns the cycle's eight
wheel set points (rad/s) into the frames on a socket-pair datagram (SocketPairBus's wire
format), one variant after the other in each round (so that the machine's load hits them
alike), median over rounds:

* per-frame: main's way before CycleSender: the set points scaled in plain floats into an
  int64 array, the protocol's write_setpoints + sync into a list of (cob_id, data), each
  frame packed (`hw.socket_bus.FRAME`), joined, one send();
* plain: `CycleSender.encode_arrays` in plain Python (lists of floats, struct.pack_into into
  the preallocated buffer), one send() of the buffer;
* compiled: the same with `hw.setpoint_kernel` (numba), one send();
* encode only (plain, compiled): the same without the send() (the system call's share);
* timer: an empty call between the two clock readings (what the measurement itself costs).

The other end of the socket pair is read by a thread of this process.

    .venv/bin/python benchmarks/bench_send.py [--protocol cia402|elmo] [--rate 50]
        [--calls 200] [--rounds 5]
"""

from __future__ import annotations

import argparse
import socket
import statistics
import threading
import time
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hw.config import DEFAULT_CONFIG_PATH, hw_config_from_dict
from hw.frame_io import CycleSender
from hw.protocol import make_protocol
from hw.socket_bus import FRAME, MAX_BATCH, socket_pair

REPO = Path(__file__).resolve().parent.parent
CONFIGS = {"cia402": DEFAULT_CONFIG_PATH, "elmo": REPO / "config" / "care-o-bot-3-elmo.toml"}


class _Stats:
    tx_frames = 0
    tx_bits = 0


def _drain(sock: socket.socket) -> None:
    while True:
        try:
            if not sock.recv(FRAME.size * MAX_BATCH + 1):
                return
        except OSError:
            return


def variants(protocol: str) -> tuple[dict[str, Callable[[], object]], socket.socket]:
    cfg = hw_config_from_dict(tomllib.loads(CONFIGS[protocol].read_text()), "bench.toml")
    motors = cfg.motors
    scale = np.concatenate(
        [motors.steer_sign * motors.steer_gear, motors.drive_sign * motors.drive_gear]
    )
    cpr = [mc.counts_per_rad for mc in cfg.drives.motors]
    vmax = [mc.max_velocity for mc in cfg.drives.motors]
    scaling = list(zip(scale.tolist(), cpr, vmax, strict=True))
    limits = [int(v) for v in vmax]
    m = cfg.num_wheels
    a, b = socket_pair()
    threading.Thread(target=_drain, args=(b,), daemon=True).start()
    steer, drive = np.full(m, 0.3), np.full(m, 2.0)

    # per-frame: main's _counts (plain floats), write_setpoints + sync into a list, packed
    old = make_protocol(cfg, print, time.monotonic)
    frames: list[tuple[int, bytes]] = []
    old.send = lambda cob, data: frames.append((cob, data))
    pack, send = FRAME.pack, a.send

    def per_frame() -> None:
        counts = []
        for w, (s, q, v), limit in zip(
            steer.tolist() + drive.tolist(), scaling, limits, strict=True
        ):
            k = round(w * s * q)
            if k > v or k < -v:
                k = limit if k > 0 else -limit
            counts.append(k)
        old.write_setpoints(np.array(counts, dtype=np.int64), True)
        old.sync()
        send(b"".join([pack(cob, 0, len(data), data) for cob, data in frames]))
        frames.clear()

    out: dict[str, Callable[[], object]] = {"per-frame": per_frame}
    for name, compiled in (("plain", False), ("compiled", True)):
        proto = make_protocol(cfg, print, time.monotonic)
        template = proto.cycle_template()
        assert template is not None
        tx = CycleSender(template, "socketpair", a, scaling, _Stats(), compiled=compiled)

        def both(tx: CycleSender = tx) -> None:
            tx.encode_arrays(steer, drive)
            tx.send(True, 0.0)

        def encode(tx: CycleSender = tx) -> None:
            tx.encode_arrays(steer, drive)

        out[name] = both
        out[f"encode only ({name})"] = encode
    out["timer"] = lambda: None
    return out, a


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--protocol", choices=sorted(CONFIGS), default="cia402")
    parser.add_argument("--rate", type=float, default=50.0, help="Hz: the sleep between calls")
    parser.add_argument("--calls", type=int, default=200, help="per variant and round")
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    steps, sock = variants(args.protocol)
    for f in steps.values():  # compile, fill caches once
        f()
    period = 1.0 / args.rate
    clock = time.thread_time_ns
    per_round: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(args.rounds):
        for name, f in steps.items():
            spent = 0
            for _ in range(args.calls):
                time.sleep(period)
                t0 = clock()
                f()
                spent += clock() - t0
            per_round[name].append(spent / args.calls / 1e3)
    print(
        f"encode + send of one cycle ({args.protocol}), thread CPU per call after a "
        f"{1e3 * period:.0f} ms sleep; median of {args.rounds} rounds x {args.calls} calls"
    )
    base = statistics.median(per_round["per-frame"])
    for name, values in per_round.items():
        med = statistics.median(values)
        spread = f"{min(values):.1f}..{max(values):.1f}"
        print(f"  {name:24s} {med:7.1f} us  ({spread})  {med / base:5.2f}x per-frame")
    sock.close()


if __name__ == "__main__":
    main()
