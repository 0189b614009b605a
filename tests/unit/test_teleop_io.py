"""Teleop I/O edges: js_event decoding from a real pipe, the publisher over real Zenoh."""

from __future__ import annotations

import os
import threading
import time

import pytest
import zenoh

from ppf_driver.service.client import PpfClient
from ppf_driver.service.codecs import twist_from_json
from ppf_driver.service.zenoh_config import loopback_config
from ppf_driver.teleop.config import TeleopConfig
from ppf_driver.teleop.joystick import (
    JS_EVENT_AXIS,
    JS_EVENT_BUTTON,
    JS_EVENT_INIT,
    JoystickReader,
    decode_events,
    encode_event,
)
from ppf_driver.teleop.mapping import JoystickState, joystick_twist
from ppf_driver.teleop.publisher import TeleopPublisher
from testkit.net import free_port


def test_decode_js_events() -> None:
    data = encode_event(10, -32767, JS_EVENT_AXIS | JS_EVENT_INIT, 1) + encode_event(
        20, 1, JS_EVENT_BUTTON, 4
    )
    events = list(decode_events(data))
    assert [(e.time_ms, e.value, e.type, e.number, e.init) for e in events] == [
        (10, -32767, JS_EVENT_AXIS, 1, True),
        (20, 1, JS_EVENT_BUTTON, 4, False),
    ]
    with pytest.raises(ValueError, match="multiple of 8"):
        list(decode_events(data[:-1]))


def _wait(cond, timeout: float = 5.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return False


def test_joystick_reader_on_a_fifo(tmp_path) -> None:  # type: ignore[no-untyped-def]
    path = tmp_path / "js0"
    os.mkfifo(path)
    writer_fd: list[int] = []
    opener = threading.Thread(target=lambda: writer_fd.append(os.open(path, os.O_WRONLY)))
    opener.start()
    reader = JoystickReader(str(path)).start()
    opener.join(5)
    fd = writer_fd[0]
    # A record split over two writes is reassembled.
    rec = encode_event(1, -32767, JS_EVENT_AXIS, 1)
    os.write(fd, rec[:3])
    os.write(fd, rec[3:] + encode_event(2, 1, JS_EVENT_BUTTON, 4))
    assert _wait(lambda: reader.events == 2)
    snap = reader.snapshot()
    assert snap == JoystickState(axes={1: -32767}, buttons={4: True})
    (vx, _, _), held = joystick_twist(snap, TeleopConfig())
    assert held and vx == pytest.approx(TeleopConfig().max_linear)
    os.close(fd)  # unplugged: end of file ends the reader with an error
    assert _wait(lambda: not reader.alive)
    assert reader.error is not None and "end of file" in str(reader.error)
    reader.close()


def test_publisher_sends_while_held_and_zero_on_release_and_stop() -> None:
    port = free_port()
    received: list[tuple[float, float, float]] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            received.append(twist_from_json(sample.payload.to_bytes()).as_tuple())

    listener = zenoh.open(loopback_config(listen_port=port))
    sub = listener.declare_subscriber("ppf/cmd_vel", on_sample)
    client = PpfClient(loopback_config(connect=[port]), source="teleop-test")
    held = threading.Event()
    held.set()

    def source(_now: float) -> tuple[tuple[float, float, float], bool]:
        return ((0.2, 0.0, 0.1), True) if held.is_set() else ((0.0, 0.0, 0.0), False)

    pub = TeleopPublisher(client, source, rate_hz=50.0, stop_repeats=3)
    try:
        time.sleep(0.5)  # let the sessions connect
        pub.start()
        assert _wait(lambda: len(received) >= 5)
        held.clear()
        # three zeros arrive; the gate turned idle as it handed out the last of them
        assert _wait(lambda: received[-3:] == [(0.0, 0.0, 0.0)] * 3)
        assert pub.gate.state.value == "idle"
        n = len(received)
        with lock:
            assert (0.2, 0.0, 0.1) in received[: n - 3]
        time.sleep(0.2)
        assert len(received) == n == pub.sent  # idle: nothing more is sent
        held.set()
        assert _wait(lambda: received[-1] == (0.2, 0.0, 0.1))
        pub.stop()
        assert _wait(lambda: len(received) == pub.sent)
        assert received[-3:] == [(0.0, 0.0, 0.0)] * 3  # closing stops the base
        pub.raise_if_failed()
    finally:
        pub.stop()
        client.close()
        sub.undeclare()
        listener.close()
