"""canopen's own master against the simulated drives (an implementation that is not ours).

canopen's NMT master, SDO client, PDO configuration and CiA 402 master (`BaseNode402`), with
the node described by the shipped EDS, talk to `SimUndercarriage` over python-can's virtual
bus. What is checked is what CiA 301/402 say a drive does, where a driver tested only against
a lenient simulator would break on real drives: identity 0x1018, no SDO in NMT stopped,
sub-index aborts, event-driven TPDOs with inhibit time and event timer, statusword bits 10 and
12, the option codes and velocity objects, EMCY and fault reset.
"""

from __future__ import annotations

import itertools
import threading
import time
import tomllib
import uuid
from collections.abc import Iterator

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hw import cia402_codec as c
from hw.config import DEFAULT_CONFIG_PATH, hw_config_from_dict
from sim_backend.eds_export import EDS_PATH
from sim_backend.od import PRODUCT_CODE, REVISION_NUMBER, VENDOR_ID
from sim_backend.sim import SimUndercarriage

NODE = 2  # a wheel drive of the packaged profile


@pytest.fixture
def master() -> Iterator[tuple[canopen.Network, BaseNode402, SimUndercarriage]]:
    channel = f"ppf-canopen-{uuid.uuid4().hex[:12]}"
    data = tomllib.loads(DEFAULT_CONFIG_PATH.read_text())
    data["bus"]["channel"] = f"virtual:{channel}"
    config = hw_config_from_dict(data, "test.toml")
    sim = SimUndercarriage(config, can.Bus(interface="virtual", channel=channel), own_bus=True)
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    node = BaseNode402(NODE, str(EDS_PATH))
    network.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    sim.start()
    try:
        yield network, node, sim
    finally:
        network.disconnect()
        sim.stop()


def test_identity_and_device_type_by_sdo(master) -> None:
    _network, node, _sim = master
    assert node.sdo[0x1018][1].raw == VENDOR_ID
    assert node.sdo[0x1018][2].raw == PRODUCT_CODE
    assert node.sdo[0x1018][3].raw == REVISION_NUMBER
    assert node.sdo[0x1018][4].raw == NODE
    assert node.sdo[0x1000].raw & 0xFFFF == 402


def test_a_sub_index_of_a_plain_variable_is_aborted(master) -> None:
    _network, node, _sim = master
    with pytest.raises(SdoAbortedError) as err:
        node.sdo.upload(c.STATUSWORD, 5)
    assert err.value.code == c.SDO_ABORT_NO_SUBINDEX
    with pytest.raises(SdoAbortedError) as err:
        node.sdo.upload(0x1018, 9)
    assert err.value.code == c.SDO_ABORT_NO_SUBINDEX
    assert node.sdo.upload(c.STATUSWORD, 0)  # sub 0 still answers


def test_no_sdo_in_nmt_stopped(master) -> None:
    _network, node, _sim = master
    node.nmt.state = "STOPPED"
    with pytest.raises(SdoCommunicationError):
        node.sdo.upload(c.DEVICE_TYPE, 0)
    node.nmt.state = "PRE-OPERATIONAL"
    time.sleep(0.05)
    assert int.from_bytes(node.sdo.upload(c.DEVICE_TYPE, 0), "little") & 0xFFFF == 402


def test_option_codes_and_velocity_objects(master) -> None:
    _network, node, _sim = master
    assert node.sdo[c.SHUTDOWN_OPTION].raw == 0
    assert node.sdo[c.DISABLE_OPERATION_OPTION].raw == 1
    assert node.sdo[c.HALT_OPTION].raw == 1
    assert node.sdo[c.FAULT_REACTION_OPTION].raw == 2
    assert node.sdo[c.VELOCITY_DEMAND].raw == 0
    node.sdo[c.VELOCITY_WINDOW].raw = 500
    assert node.sdo[c.VELOCITY_WINDOW].raw == 500
    with pytest.raises(SdoAbortedError):  # read only
        node.sdo[c.VELOCITY_DEMAND].raw = 5


def _capture(network: canopen.Network, cob_id: int) -> list[tuple[float, bytes]]:
    frames: list[tuple[float, bytes]] = []
    lock = threading.Lock()

    def on_frame(can_id: int, data: bytearray, timestamp: float) -> None:
        with lock:
            frames.append((time.monotonic(), bytes(data)))

    network.subscribe(cob_id, on_frame)
    return frames


def test_event_driven_tpdo_with_inhibit_time_and_event_timer(master) -> None:
    network, node, _sim = master
    node.tpdo.read()
    tpdo = node.tpdo[3]
    tpdo.clear()
    tpdo.add_variable(c.STATUSWORD)
    tpdo.trans_type = 255
    tpdo.inhibit_time = 100  # 10 ms
    tpdo.event_timer = 100  # ms
    tpdo.enabled = True
    tpdo.save()
    cob = tpdo.cob_id
    frames = _capture(network, cob)
    node.nmt.state = "OPERATIONAL"
    time.sleep(1.05)
    timer_frames = len(frames)
    # Unchanged data: the event timer alone sends it, every 100 ms (about 10 in 1 s).
    assert 6 <= timer_frames <= 13, frames
    # A change (the state machine) is sent at once, not on the next timer tick.
    before = len(frames)
    node.sdo[c.CONTROLWORD].raw = c.Controlword.SHUTDOWN
    deadline = time.monotonic() + 0.08
    while time.monotonic() < deadline and not any(
        int.from_bytes(d, "little") & 0x6F == 0x21 for _, d in frames[before:]
    ):
        time.sleep(0.005)
    assert any(int.from_bytes(d, "little") & 0x6F == 0x21 for _, d in frames[before:])
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(frames)]
    assert min(gaps) >= 0.009  # the inhibit time holds (10 ms, a little timing slack)


def test_event_tpdo_respects_inhibit_time_under_changing_data(master) -> None:
    """Velocity actual changes every physics tick; the inhibit time caps the rate."""
    network, node, _sim = master
    node.tpdo.read()
    tpdo = node.tpdo[4]
    tpdo.clear()
    tpdo.add_variable(c.POSITION_ACTUAL)
    tpdo.trans_type = 254
    tpdo.inhibit_time = 500  # 50 ms
    tpdo.event_timer = 0
    tpdo.enabled = True
    tpdo.save()
    frames = _capture(network, tpdo.cob_id)
    node.nmt.state = "OPERATIONAL"
    node.setup_402_state_machine(read_pdos=False)
    node.op_mode = "PROFILED VELOCITY"
    node.state = "OPERATION ENABLED"
    node.sdo[c.TARGET_VELOCITY].raw = 20_000
    time.sleep(1.0)
    values = [int.from_bytes(d, "little", signed=True) for _, d in frames]
    assert len(set(values)) >= 5  # it moves, and each change went out
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(frames)]
    assert gaps and min(gaps) >= 0.045, gaps
    assert len(frames) <= 23  # at most one per 50 ms (+ slack), not one per 5 ms tick


def test_base_node_402_drives_and_reads_bits_10_and_12(master) -> None:
    _network, node, _sim = master
    node.nmt.state = "OPERATIONAL"
    node.setup_402_state_machine(read_pdos=False)
    sw = node.sdo[c.STATUSWORD].raw
    assert sw & c.SW_SPEED_ZERO and sw & c.SW_TARGET_REACHED  # at rest, target 0
    node.op_mode = "PROFILED VELOCITY"
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"
    node.sdo[c.TARGET_VELOCITY].raw = 30_000
    time.sleep(0.05)
    sw = node.sdo[c.STATUSWORD].raw
    assert not sw & c.SW_TARGET_REACHED  # accelerating
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not node.sdo[c.STATUSWORD].raw & c.SW_TARGET_REACHED:
        time.sleep(0.02)
    sw = node.sdo[c.STATUSWORD].raw
    assert sw & c.SW_TARGET_REACHED and not sw & c.SW_SPEED_ZERO
    assert abs(node.sdo[c.VELOCITY_ACTUAL].raw - 30_000) <= node.sdo[c.VELOCITY_WINDOW].raw
    assert node.sdo[c.VELOCITY_DEMAND].raw == pytest.approx(30_000, abs=50)
    node.sdo[c.TARGET_VELOCITY].raw = 0
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not node.sdo[c.STATUSWORD].raw & c.SW_SPEED_ZERO:
        time.sleep(0.02)
    assert node.sdo[c.STATUSWORD].raw & c.SW_SPEED_ZERO


def test_emcy_and_reset_from_fault_with_base_node_402(master) -> None:
    _network, node, sim = master
    node.nmt.state = "OPERATIONAL"
    node.setup_402_state_machine(read_pdos=False)
    node.op_mode = "PROFILED VELOCITY"
    node.state = "OPERATION ENABLED"
    sim.inject_fault(NODE, 0x2310)
    deadline = time.monotonic() + 2
    while time.monotonic() < deadline and not node.emcy.active:
        time.sleep(0.01)
    assert node.emcy.active and node.emcy.active[-1].code == 0x2310
    assert node.state == "FAULT"
    sim.clear(NODE)
    node.state = "SWITCH ON DISABLED"  # BaseNode402 does the fault reset
    assert node.state == "SWITCH ON DISABLED"
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"


def test_no_emcy_in_nmt_stopped(master) -> None:
    _network, node, sim = master
    node.nmt.state = "STOPPED"
    time.sleep(0.05)
    sim.inject_fault(NODE, 0x2310)
    time.sleep(0.3)
    assert node.emcy.log == []
