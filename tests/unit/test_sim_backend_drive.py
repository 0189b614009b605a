"""The emulated CiA 402 drive on scripted frames: SDO bytes in, frames out, time passed in."""

from __future__ import annotations

import canopen
import pytest

from hw.cia402_codec import Cia402State as S
from sim_backend.drive import EmulatedDrive


class Net(canopen.Network):
    def __init__(self) -> None:
        super().__init__(None)
        self.out: list[tuple[int, bytes]] = []

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self.out.append((can_id, bytes(data)))

    def send_periodic(self, can_id, data, period, remote=False):  # heartbeat producer
        net = self

        class Task:
            def stop(self):
                pass

            def update(self, data):
                net.out.append(("hb-update", bytes(data)))

        self.out.append(("hb-start", (can_id, period)))
        return Task()


@pytest.fixture
def drive():
    net = Net()
    d = EmulatedDrive(5, net)
    d.boot()
    return d, net


def sdo(d: EmulatedDrive, net: Net, hexbytes: str) -> bytes:
    net.out.clear()
    net.notify(0x605, bytes.fromhex(hexbytes), 0.0)
    cob, data = net.out[-1]
    assert cob == 0x585
    return data


def test_boot_up_message_and_defaults(drive):
    d, net = drive
    assert net.out[0] == (0x705, b"\x00")
    assert sdo(d, net, "4000100000000000") == bytes.fromhex("4300100092010200")  # device type
    # switch on disabled, at rest: bits 10 (target reached) and 12 (speed zero) set
    assert sdo(d, net, "4041600000000000")[:6] == bytes.fromhex("4b4160004016")
    assert sdo(d, net, "4000140100000000") == bytes.fromhex("4300140105020000")  # RPDO1 0x205


def test_state_machine_by_sdo_controlword(drive):
    d, net = drive
    for cw, state in [
        ("0600", S.READY_TO_SWITCH_ON),
        ("0f00", S.READY_TO_SWITCH_ON),  # enable from ready is not a transition
        ("0700", S.SWITCHED_ON),
        ("0f00", S.OPERATION_ENABLED),
        ("0200", S.QUICK_STOP_ACTIVE),
        ("0f00", S.QUICK_STOP_ACTIVE),  # option 2: no way back but via disable
        ("0000", S.SWITCH_ON_DISABLED),
    ]:
        assert sdo(d, net, f"2b406000{cw}0000") == bytes.fromhex("6040600000000000")
        assert d.state is state, cw


def test_unsupported_mode_is_aborted(drive):
    d, net = drive
    reply = sdo(d, net, "2f60600004000000")  # 0x6060 = 4 (torque): not supported
    assert reply == bytes.fromhex("8060600030000906")


def test_fault_reset_needs_the_cause_gone_and_a_rising_edge(drive):
    d, net = drive
    net.out.clear()
    d.enter_fault(0x2310)
    assert net.out == [(0x085, bytes.fromhex("1023010000000000"))]
    d.apply_controlword(0x80)
    assert d.state is S.FAULT  # cause persists
    d.fault_condition = False
    d.apply_controlword(0x80)
    assert d.state is S.FAULT  # no rising edge
    d.apply_controlword(0x00)
    net.out.clear()
    d.apply_controlword(0x80)
    assert d.state is S.SWITCH_ON_DISABLED
    assert net.out == [(0x085, bytes(8))]  # EMCY error reset


def enable(d: EmulatedDrive) -> None:
    for cw in (0x06, 0x07, 0x0F):
        d.apply_controlword(cw)


def test_host_heartbeat_consumer(drive):
    d, net = drive
    assert sdo(d, net, "23161001fa000000")[0] == 0x60  # 0x1016:1 = node 0, 250 ms
    assert sdo(d, net, "2b07600003000000")[0] == 0x60  # 0x6007 = 3: quick stop
    d.node.nmt.on_command(0, b"\x01\x05", 0.0)
    enable(d)
    d.on_heartbeat(producer=0, now=10.0)  # CiA 301: a node-ID-0 entry is unused
    assert d.check_host_heartbeat(11.0) is None and d.heartbeat_losses == []
    assert sdo(d, net, "23161001fa007f00")[0] == 0x60  # 0x1016:1 = node 127, 250 ms
    assert d.check_host_heartbeat(10.0) is None  # not armed before the first heartbeat
    d.on_heartbeat(producer=9, now=10.0)  # another producer: ignored
    assert d.check_host_heartbeat(11.0) is None
    d.on_heartbeat(producer=127, now=10.0)
    assert d.check_host_heartbeat(10.25) is None
    net.out.clear()
    loss = d.check_host_heartbeat(10.2501)
    assert loss is not None and loss.deadline == pytest.approx(10.25)
    assert loss.reaction is S.QUICK_STOP_ACTIVE and d.state is S.QUICK_STOP_ACTIVE
    assert net.out == [(0x085, bytes.fromhex("3081110000000000"))]
    assert d.check_host_heartbeat(20.0) is None  # fires once per silence


def test_pdos_follow_the_mapping_the_host_writes(drive):
    d, net = drive
    for req in [
        "2300180183020080",  # TPDO1 off
        "2f00180201000000",  # synchronous
        "2f001a0000000000",
        "23001a0120006460",  # 0x6064 position, 32 bit
        "23001a0210004160",  # 0x6041 statusword, 16 bit
        "2f001a0002000000",
        "2300180185010000",  # TPDO1 on 0x185
        "2300140105020080",  # RPDO1 off
        "2f00140201000000",
        "2f00160000000000",
        "2300160110004060",
        "23001602200_ff60".replace("_", "0"),  # 0x60FF target velocity, 32 bit
        "2f00160002000000",
        "2300140105020000",
    ]:
        assert sdo(d, net, req)[0] == 0x60, req
    d.position = -2
    assert d.on_sync() == []  # pre-operational: no PDOs
    d.node.nmt.on_command(0, b"\x01\x00", 0.0)
    assert d.on_sync() == [(0x185, bytes.fromhex("feffffff4016"))]  # at rest: bits 10, 12
    cobs = d.rpdo_cob_ids()
    assert cobs == {0x205: 0}
    d.on_rpdo(0, bytes.fromhex("0600e8030000"))
    assert d.state is S.SWITCH_ON_DISABLED  # synchronous RPDO: applied at the SYNC
    d.on_sync()
    assert d.state is S.READY_TO_SWITCH_ON and d.target_velocity == 1000
