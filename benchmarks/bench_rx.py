"""CPU of the driver's CAN receive thread per control cycle, by read path (hw/frame_io.py).

A child process plays the drives on a SocketPairBus: per cycle (50 Hz by default) the answers
to one SYNC (8 TPDO1 + 8 TPDO2 of the packaged CiA 402 config, `--gap` us apart, as a
simulator in Python sends them), and each drive's heartbeat every 100 ms. This process reads
them into a real `Cia402Protocol` three ways, one after the other in one run:

* notifier: python-can's Notifier and `bus.recv()` (a can.Message per frame), as before;
* raw: the driver's `ReceiveThread` (one recv() per datagram, the cyclic TPDOs by one dict
  lookup to their hooks);
* raw, corked sender: the same, with the child sending each burst in one datagram
  (`SocketPairBus.corked()`, what a simulator can do around its answers to a SYNC).

CPU is the receive thread's own (/proc/.../schedstat, ns), per cycle.

    .venv/bin/python benchmarks/bench_rx.py [--rate 50] [--seconds 5] [--gap 50]
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hw import cia402_codec as c
from hw.cia402 import Cia402Protocol
from hw.config import DEFAULT_CONFIG_PATH, load_hw_config
from hw.frame_io import ReceiveThread
from hw.socket_bus import SocketPairBus, corked, socket_pair


def drives(
    bus: SocketPairBus, nodes: list[int], rate: float, seconds: float, gap_s: float, cork: bool
) -> None:
    """The child: bursts of TPDOs every cycle, heartbeats every 100 ms."""
    period, t0 = 1.0 / rate, time.monotonic()
    next_hb, k = t0, 0
    while time.monotonic() - t0 < seconds:
        k += 1
        with corked(bus) if cork else _nothing():
            for node in nodes:
                for cob, data in (
                    (c.TPDO_BASE[0] + node, c.TPDO1.pack(1000 * k, 50)),
                    (c.TPDO_BASE[1] + node, c.TPDO2.pack(0x0237)),
                ):
                    bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
                    until = time.perf_counter() + gap_s
                    while time.perf_counter() < until:
                        pass
        if time.monotonic() >= next_hb:
            for node in nodes:
                bus.send(
                    can.Message(arbitration_id=0x700 + node, data=b"\x05", is_extended_id=False)
                )
            next_hb += 0.1
        time.sleep(max(0.0, t0 + (k + 1) * period - time.monotonic()))


class _nothing:  # noqa: N801 - a null context, cheaper to read than contextlib's here
    def __enter__(self) -> None:
        return None

    def __exit__(self, *exc: object) -> None:
        return None


def thread_cpu(native_id: int) -> float:
    return int(Path(f"/proc/self/task/{native_id}/schedstat").read_text().split()[0]) / 1e9


def run(path: str, rate: float, seconds: float, gap_s: float) -> dict[str, float]:
    cfg = load_hw_config(DEFAULT_CONFIG_PATH).with_bus("virtual:unused")
    proto = Cia402Protocol(cfg, lambda cob, data: None)
    nodes = [mc.node_id for mc in cfg.drives.motors]
    a, b = socket_pair()
    pid = os.fork()
    if pid == 0:  # the drives
        a.close()
        bus = SocketPairBus(sock=b)
        try:
            time.sleep(0.3)
            drives(bus, nodes, rate, seconds, gap_s, cork=path == "raw, corked sender")
        finally:
            os._exit(0)
    b.close()
    bus = SocketPairBus(sock=a)

    class Stats:
        rx_frames = 0
        rx_bits = 0

    if path == "notifier":

        class Listener(can.Listener):
            def on_message_received(self, msg: can.Message) -> None:
                Stats.rx_frames += 1
                proto.receive(msg)

            def on_error(self, exc: Exception) -> None:
                pass

        notifier = can.Notifier(bus, [Listener()], timeout=0.1)
        time.sleep(0.05)
        thread = next(t for t in threading.enumerate() if "Notifier" in t.name)
        stop = notifier.stop
    else:
        receiver = ReceiveThread(
            bus,
            on_frame=proto.receive_frame,
            on_message=proto.receive,
            on_failure=lambda exc: None,
            on_bug=lambda exc: print("bug:", exc),
            stats=Stats,
        ).start()
        thread = receiver._thread
        stop = receiver.stop
    assert thread.native_id is not None
    time.sleep(0.3 + 1.0)  # the child starts, one second of warm-up
    cpu0, frames0, t0 = thread_cpu(thread.native_id), Stats.rx_frames, time.monotonic()
    time.sleep(seconds - 1.5)
    cpu1, frames1, t1 = thread_cpu(thread.native_id), Stats.rx_frames, time.monotonic()
    os.waitpid(pid, 0)
    stop()
    bus.shutdown()
    cycles = (t1 - t0) * rate
    return {
        "cpu_us_per_cycle": 1e6 * (cpu1 - cpu0) / cycles,
        "frames_per_cycle": (frames1 - frames0) / cycles,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rate", type=float, default=50.0, help="cycles per second")
    parser.add_argument("--seconds", type=float, default=5.0, help="per path")
    parser.add_argument("--gap", type=float, default=50.0, help="us between a burst's frames")
    args = parser.parse_args()
    print(
        f"CAN receive thread, {args.rate:g} Hz, 16 TPDOs per cycle {args.gap:g} us apart "
        f"+ 8 heartbeats per 100 ms, load {os.getloadavg()[0]:.2f}"
    )
    base = None
    for path in ("notifier", "raw", "raw, corked sender"):
        r = run(path, args.rate, args.seconds, args.gap * 1e-6)
        base = base or r["cpu_us_per_cycle"]
        print(
            f"  {path:<20} {r['cpu_us_per_cycle']:7.1f} us/cycle "
            f"({r['frames_per_cycle']:.1f} frames/cycle, {r['cpu_us_per_cycle'] / base:.2f}x)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
