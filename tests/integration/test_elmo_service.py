"""What only the Elmo profile does in the service (config/care-o-bot-3-elmo.toml as shipped):
the start-up homes every steer and the cycle speaks the binary interpreter, not CiA 402; and
the demo with that profile, homing from the neutral angles, driven from outside.

Driving, the e-stop, stale commands, garbage, drive faults, status and graceful stop with this
profile are the service suite (test_service_*.py), which runs against both protocols.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from hw.elmo_codec import decode
from ppf_driver.service.client import PpfClient
from ppf_driver.service.codecs import OdomMessage
from ppf_driver.service.zenoh_config import loopback_config
from testkit.configs import ELMO_CONFIG
from testkit.net import free_port, zenoh_loopback_file
from testkit.service_rig import Rig, wait_for

DEMO_DEADLINE = 60.0  # s: homing from the neutral angles, on a loaded machine
STEER_NODES = (1, 3, 5, 7)
NODES = (1, 3, 5, 7, 2, 4, 6, 8)
FORWARD = (0.3, 0.0, 0.0)


def wheel_ground_velocity(rig: Rig) -> np.ndarray:
    """(M, 2) what each wheel does to the ground, from the simulator's physics (not the
    driver's reading): rolling rate * radius along the true heading, m/s in the base frame."""
    gt = rig.truth()
    r = rig.config.hw.undercarriage.wheel_radius
    return np.column_stack([np.cos(gt.steer), np.sin(gt.steer)]) * (gt.rolling * r)[:, None]


def drive_forward(rig: Rig) -> np.ndarray:
    """Send FORWARD for 2.5 s (the wheels steer and the base accelerates); the wheels' ground
    velocities, sampled over the last 0.5 s, median per wheel."""
    rig.drive(FORWARD, 2.0)
    samples = []
    end = time.monotonic() + 0.5
    while time.monotonic() < end:
        rig.send(FORWARD)
        samples.append(wheel_ground_velocity(rig))
        time.sleep(0.05)
    return np.median(np.array(samples), axis=0)


def test_the_elmo_service_drives_forward_with_every_wheel_pointing_and_rolling_forward(
    make_rig: Callable[..., Rig],
) -> None:
    """The cob3-3 profile as shipped, judged by the physics: after homing each wheel stands at
    its neutral heading (W1, W2 at pi); driving forward, every wheel moves the ground forward
    at the commanded speed (W1 and W2 may keep pi and roll in reverse: the same motion)."""
    rig = make_rig("elmo")
    neutral = rig.config.hw.undercarriage.neutral_steer
    gt = rig.truth()
    turned = np.abs(np.remainder(gt.steer - neutral + np.pi, 2 * np.pi) - np.pi)
    assert np.all(turned < 0.04), f"true headings after homing {gt.steer}, neutral {neutral}"
    wheel = drive_forward(rig)
    assert np.all(wheel[:, 0] > 0.25), f"a wheel does not move forward: {wheel.tolist()}"
    assert np.all(np.abs(wheel[:, 1]) < 0.03), f"a wheel moves sideways: {wheel.tolist()}"
    assert rig.reaches(FORWARD, rel=0.1)(), f"true twist {rig.truth().twist}"
    assert float(np.max(rig.truth().slip)) < 0.02  # no wheel fights the others


def test_reading_the_encoder_as_the_heading_is_caught(make_rig: Callable[..., Rig]) -> None:
    """The 180-degree error (heading = encoder angle, steer_zero 0 with the cob3-3 homing
    offsets) drives W1 and W2 backwards against W3 and W4: the check above sees it."""
    rig = make_rig("elmo", motors={"steer_zero": [0.0, 0.0, 0.0, 0.0]})
    wheel = drive_forward(rig)
    assert np.all(wheel[:2, 0] < -0.1), f"W1, W2 should push backwards: {wheel.tolist()}"
    assert np.all(wheel[2:, 0] > 0.1), wheel.tolist()


def sdo_downloads(frames: list, node: int) -> list[tuple[int, int, bytes]]:
    """(index, sub, data) of every expedited SDO download to `node` on the recorded bus."""
    out = []
    for m in frames:
        d = bytes(m.data)
        if m.arbitration_id == 0x600 + node and len(d) == 8 and d[0] & 0xE0 == 0x20:
            size = 4 - ((d[0] >> 2) & 3) if d[0] & 0x01 else 4
            out.append((int.from_bytes(d[1:3], "little"), d[3], d[4 : 4 + size]))
    return out


def test_the_bus_shows_the_watchdog_event_xm_px_and_turn_then_arm_homing(
    make_rig: Callable[..., Rig],
) -> None:
    """Recorded from the first frame: 0x2F21 = 0x08 to every drive beside 0x1016 (host node
    127) and 0x6007; XM[2], XM[1] and PX=0 to every motor before MO=1; per steer the homing set
    up, the steer turning at least 0.45 s, and only then HM[1]=1."""
    rig = make_rig("elmo")
    frames = rig.frames()
    host = rig.config.hw.bus.host_node_id
    for node in NODES:
        sdo = sdo_downloads(frames, node)
        assert (0x2F21, 0, (0x08).to_bytes(4, "little")) in sdo, f"node {node}: {sdo}"
        watch = (host << 16) | rig.config.hw.drives.host_heartbeat_timeout_ms
        assert (0x1016, 1, watch.to_bytes(4, "little")) in sdo, f"node {node}: {sdo}"
        sent = [
            (m.timestamp, decode(bytes(m.data)))
            for m in frames
            if m.arbitration_id == 0x300 + node and len(m.data) in (4, 8)
        ]
        text = [str(f) for _, f in sent]
        on = text.index("MO=1")
        before_on = text[:on]
        assert "PX=0" in before_on, f"node {node}: {before_on}"
        assert any(t.startswith("XM[2]=") for t in before_on), f"node {node}: {before_on}"
        assert any(t.startswith("XM[1]=-") for t in before_on), f"node {node}: {before_on}"
        if node not in STEER_NODES:
            continue
        disarm, setup, arm = text.index("HM[1]=0"), text.index("HM[5]=0"), text.index("HM[1]=1")
        first_turn = next(
            k for k in range(setup, arm) if sent[k][1].command == "JV" and sent[k][1].value
        )
        assert disarm < setup < first_turn < arm, f"node {node}: {text[: arm + 1]}"
        turned_s = sent[arm][0] - sent[first_turn][0]
        assert turned_s >= 0.45, f"node {node}: armed after turning {turned_s:.2f} s"


def test_service_started_the_elmo_drives_and_homed(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig("elmo")
    assert rig.config.hw.drives.protocol.value == "elmo"
    assert rig.service.driver.state.value == "operational"
    for node in (1, 3, 5, 7):
        assert len(rig.sim.drive(node).homing_events) == 1  # type: ignore[attr-defined]
    rig.frames()  # start-up frames
    time.sleep(0.5)
    ids = {m.arbitration_id for m in rig.frames()}
    host = 0x700 + rig.config.hw.bus.host_node_id
    assert {0x301, 0x302, 0x080, host, 0x181, 0x281} <= ids
    assert 0x700 not in ids  # node ID 0: a heartbeat no drive would watch
    assert not ids & {0x201, 0x202}  # no CiA 402 RPDO1


@pytest.mark.slow
def test_demo_with_the_elmo_profile_driven_from_outside(tmp_path: Path) -> None:
    """`ppf-driver demo --config config/care-o-bot-3-elmo.toml --headless` as a subprocess:
    homing from the neutral angles (about 5 s), then an outside client drives it."""
    port = free_port()
    zenoh_file = zenoh_loopback_file(tmp_path, port)
    proc = subprocess.Popen(
        [
            *(sys.executable, "-m", "ppf_driver.cli", "demo", "--headless", "--duration", "25"),
            *("--config", str(ELMO_CONFIG), "--zenoh-config", str(zenoh_file)),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ, PYTHONUNBUFFERED="1"),
    )
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)

    threading.Thread(target=read, daemon=True).start()
    odom: list[OdomMessage] = []
    try:
        with PpfClient(loopback_config(connect=[port]), source="outside") as client:
            client.subscribe_odom(odom.append)
            assert client.wait_alive(DEMO_DEADLINE), "".join(lines)
            wait_for(
                lambda: bool(odom), "the first ppf/odom (after the homing)", deadline=DEMO_DEADLINE
            )
            end = time.monotonic() + 4.0
            while time.monotonic() < end:
                client.send_twist(0.2, 0.0, 0.0)
                time.sleep(0.05)
            assert odom, "no ppf/odom from the demo\n" + "".join(lines)
            cruising = [o for o in odom if abs(o.vx - 0.2) < 0.02]
            assert cruising, f"the demo never drove at 0.2 m/s: {odom[-1]}\n" + "".join(lines)
            assert odom[-1].x > 0.2, f"{odom[-1]}\n" + "".join(lines)
        assert proc.wait(timeout=60) == 0, "".join(lines)
        assert any("homing done" in line for line in lines), "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
