"""hw.frame_io.CycleSender: the cycle's frames from one preallocated buffer are exactly the
bytes of the protocol's own write_setpoints + sync packed frame by frame (SocketPairBus
datagram, SocketCAN struct can_frame), for random, tied, huge and signed-zero set points."""

from __future__ import annotations

import socket
import struct
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame

from hw import cia402_codec as c
from hw.config import DEFAULT_CONFIG_PATH, HwConfig, hw_config_from_dict
from hw.frame_io import CAN_FRAME, CycleSender, cycle_sender, encode_socketcan
from hw.protocol import CycleTemplate, make_protocol
from hw.socket_bus import FRAME as PAIR_FRAME
from hw.socket_bus import SocketPairBus, socket_pair
from testkit.configs import ELMO_CONFIG
from testkit.wire import old_frames, pair_datagram, reference_counts, scaling_of

PROTOCOLS = {"cia402": DEFAULT_CONFIG_PATH, "elmo": ELMO_CONFIG}


class Stats:
    tx_frames = 0
    tx_bits = 0


def load(protocol: str) -> HwConfig:
    return hw_config_from_dict(tomllib.loads(Path(PROTOCOLS[protocol]).read_text()), "t.toml")


@pytest.fixture
def link() -> Iterator[tuple[socket.socket, socket.socket]]:
    a, b = socket_pair()
    b.settimeout(2.0)
    yield a, b
    a.close()
    b.close()


def wheel_cases(rng: np.random.Generator, n: int, scaling: list) -> Iterator[np.ndarray]:
    """Random set points, exact ties (x.5 counts), huge values, signed zeros, limits."""
    scale, cpr, vmax = (np.array(col) for col in zip(*scaling, strict=True))
    per_count = 1.0 / (scale * cpr)
    yield np.zeros(n)
    yield np.full(n, -0.0)
    for _ in range(300):
        yield rng.normal(0.0, 3.0, n) * rng.choice([1e-6, 1e-3, 1.0, 10.0, 1e3])
    for _ in range(100):  # counts near k + 0.5 (ties where the product is exact)
        k = rng.integers(-20000, 20000, n) + 0.5
        yield k * per_count
    for _ in range(50):  # at and beyond the limits, huge (the product overflows: OverflowError)
        yield (
            rng.choice([-1.0, 1.0], n)
            * rng.choice([0.999, 1.0, 1.001, 1e6, 1e300], n)
            * (vmax * per_count)
        )


@pytest.mark.parametrize("protocol", sorted(PROTOCOLS))
@pytest.mark.parametrize("kind", ["socketpair", "socketcan"])
@pytest.mark.parametrize("compiled", [False, True], ids=["plain", "compiled"])
def test_the_buffer_holds_the_old_frames_bytes(
    protocol: str, kind: str, compiled: bool, link: tuple[socket.socket, socket.socket]
) -> None:
    if compiled:
        pytest.importorskip("numba")
    a, b = link
    cfg = load(protocol)
    scaling = scaling_of(cfg)
    scale, cpr = (np.array(col) for col in list(zip(*scaling, strict=True))[:2])
    old, new = make_protocol(cfg, print, time.monotonic), make_protocol(cfg, print, time.monotonic)
    template = new.cycle_template()
    assert template is not None and new.cycle_template() is template
    stats = Stats()
    tx = CycleSender(template, kind, a, scaling, stats, compiled=compiled)
    n = len(scaling)
    assert tx.compiled is compiled
    rng = np.random.default_rng(18)
    ties = 0
    for k, wheel in enumerate(wheel_cases(rng, len(scaling), scaling)):
        counts, want_clipped = reference_counts(wheel, scaling)
        with np.errstate(over="ignore"):
            products = wheel * scale * cpr  # the driver's order of operations
        ties += int(np.sum(np.abs(products) % 1.0 == 0.5))
        m = n // 2
        if compiled or k % 2:  # (the kernel clips an overflowing product itself)
            clipped = tx.encode_arrays(wheel[:m].copy(), wheel[m:].copy())
        else:  # the driver's checked path: a list
            try:
                clipped = tx.encode(wheel.tolist())
            except OverflowError:
                clipped = -1
        if clipped == -1:  # plain: the product overflowed; the driver encodes checked counts
            assert not compiled
            assert not np.isfinite(products).all()
            tx.encode_counts(counts.tolist())
            clipped = want_clipped
        assert clipped == want_clipped
        enable = k % 7 != 3
        frames = old_frames(old, counts, enable)
        frames0, bits0 = stats.tx_frames, stats.tx_bits
        tx.send(enable, float(k))
        assert template.last_sent == float(k)
        if kind == "socketpair":
            assert b.recv(4096) == pair_datagram(frames)
        else:
            for cob, data in frames:
                raw = b.recv(4096)
                assert raw == encode_socketcan(cob, data)
                msg = can.Message(arbitration_id=cob, data=data, is_extended_id=False)
                assert raw == build_can_frame(msg)  # python-can's own struct can_frame
                assert len(raw) == CAN_FRAME.size
        assert stats.tx_frames - frames0 == len(frames) == tx.frames
        assert stats.tx_bits - bits0 == sum(c.frame_bits(len(d)) for _, d in frames)
    assert n == 8 and ties > 100  # the tie cases did hit exact halves


def test_not_finite_set_points_raise_and_the_disabled_frames_stay(
    link: tuple[socket.socket, socket.socket],
) -> None:
    a, b = link
    cfg = load("cia402")
    proto = make_protocol(cfg, print, time.monotonic)
    template = proto.cycle_template()
    assert template is not None
    tx = CycleSender(template, "socketpair", a, scaling_of(cfg), Stats())
    for bad in (np.nan, np.inf, -np.inf):
        wheel = np.zeros(8)
        wheel[5] = bad
        with pytest.raises((ValueError, OverflowError)):
            tx.encode(wheel.tolist())
    with pytest.raises(ValueError):
        tx.encode([0.0] * 7)  # one short
    tx.send(False, 0.0)  # the quick stop: whatever encode wrote is not in it
    want = [
        (0x200 + mc.node_id, c.RPDO1.pack(c.Controlword.QUICK_STOP, 0)) for mc in cfg.drives.motors
    ]
    want += [(c.SYNC_COB_ID, b""), (0x700 + cfg.bus.host_node_id, b"\x05")]
    assert b.recv(4096) == pair_datagram(want)


@pytest.mark.parametrize("compiled", [False, True], ids=["plain", "compiled"])
def test_encode_arrays_refuses_what_the_driver_then_checks(
    compiled: bool, link: tuple[socket.socket, socket.socket]
) -> None:
    if compiled:
        pytest.importorskip("numba")
    a, _ = link
    cfg = load("cia402")
    template = make_protocol(cfg, print, time.monotonic).cycle_template()
    assert template is not None
    tx = CycleSender(template, "socketpair", a, scaling_of(cfg), Stats(), compiled=compiled)
    z = np.zeros(4)
    assert tx.encode_arrays(z, z) == 0
    for bad in (np.nan, np.inf, -np.inf):
        assert tx.encode_arrays(z, np.array([0.0, 0.0, bad, 0.0])) == -1
        assert tx.encode_arrays(np.array([bad, 0.0, 0.0, 0.0]), z) == -1
    assert tx.encode_arrays(np.zeros(3), z) == -2
    assert tx.encode_arrays(z, np.zeros(5)) == -2
    readonly = np.zeros(4)
    readonly.flags.writeable = False
    # not C-contiguous writable float64 (M,) arrays: compiled, TypeError; plain, -2 where the
    # values would not be what the checked path converts (other dtype, shape), else encoded
    others = {"float32": -2, "strided": 0, "readonly": 0, "2-d": -2}
    arrays = [np.zeros(4, np.float32), np.zeros(8)[::2], readonly, np.zeros((1, 4))]
    for (name, plain), other in zip(others.items(), arrays, strict=True):
        if compiled:
            with pytest.raises(TypeError):
                tx.encode_arrays(other, z)
        else:
            assert tx.encode_arrays(other, z) == plain, name


def test_a_long_template_goes_in_datagrams_of_max_batch(
    link: tuple[socket.socket, socket.socket],
) -> None:
    a, b = link
    frames = tuple((0x200 + k % 100, struct.pack("<Hi", 15, 0)) for k in range(70))
    template = CycleTemplate(frames, frames, setpoints=((69, 2),))
    stats = Stats()
    tx = CycleSender(template, "socketpair", a, [(1.0, 1.0, 1e9)], stats)
    assert tx.encode([-2.5]) == 0  # half to even: -2
    tx.send(True, 0.0)
    first, second = b.recv(4096), b.recv(4096)
    assert len(first) == 64 * PAIR_FRAME.size and len(second) == 6 * PAIR_FRAME.size
    assert second[-PAIR_FRAME.size :] == PAIR_FRAME.pack(
        0x200 + 69, 0, 6, struct.pack("<Hi", 15, -2)
    )
    assert stats.tx_frames == 70


def test_a_closed_peer_is_an_oserror_and_only_sent_frames_count(
    link: tuple[socket.socket, socket.socket],
) -> None:
    a, b = link
    cfg = load("cia402")
    proto = make_protocol(cfg, print, time.monotonic)
    template = proto.cycle_template()
    assert template is not None
    for kind in ("socketpair", "socketcan"):
        stats = Stats()
        tx = CycleSender(template, kind, a, scaling_of(cfg), stats)
        b.close()
        with pytest.raises(OSError):
            tx.send(True, 0.0)
        assert (stats.tx_frames, stats.tx_bits) == (0, 0)


def test_a_bus_without_a_raw_socket_or_int32_set_points_gets_no_sender() -> None:
    cfg = load("cia402")
    proto = make_protocol(cfg, print, time.monotonic)
    template = proto.cycle_template()
    virtual = can.Bus(interface="virtual", channel="cycle-sender-none")
    x, y = socket_pair()
    pair = SocketPairBus(sock=x)
    try:
        assert cycle_sender(virtual, template, scaling_of(cfg), Stats()) is None
        assert cycle_sender(pair, None, scaling_of(cfg), Stats()) is None
        too_fast = [(s, q, 2.0**31) for s, q, _ in scaling_of(cfg)]
        assert cycle_sender(pair, template, too_fast, Stats()) is None
        assert isinstance(cycle_sender(pair, template, scaling_of(cfg), Stats()), CycleSender)
    finally:
        virtual.shutdown()
        pair.shutdown()
        y.close()


def test_a_template_that_does_not_hold_together_is_refused() -> None:
    frames = ((0x201, bytes(6)), (0x080, b""))
    with pytest.raises(ValueError, match="disabled"):
        CycleTemplate(frames, frames[:1], setpoints=())
    with pytest.raises(ValueError, match="byte 3"):
        CycleTemplate(frames, frames, setpoints=((0, 3),))
    with pytest.raises(ValueError, match="polls"):
        CycleTemplate(frames, frames, setpoints=(), polls=(1,))


def test_a_subclass_that_sends_other_cyclic_frames_gets_no_template() -> None:
    from hw.cia402 import Cia402Protocol

    class Other(Cia402Protocol):
        def write_setpoints(self, velocity: np.ndarray, enable: bool) -> None:
            super().write_setpoints(velocity, enable)
            self.send(0x123, b"extra")

    cfg = load("cia402")
    assert Other(cfg, print, time.monotonic).cycle_template() is None
    assert Cia402Protocol(cfg, print, time.monotonic).cycle_template() is not None
