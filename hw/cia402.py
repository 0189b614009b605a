"""CiA 402 drives over CANopen: start-up by NMT and SDO (canopen), cyclic PDOs (own codec).

The canopen `Network` holds one `RemoteNode` per motor for SDO, NMT, heartbeat and EMCY; its
`send_message` is routed to this protocol's send seam and `receive` feeds its `notify`, so
canopen never touches the bus itself. The cyclic frames (RPDO1 set points, SYNC, host
heartbeat out; TPDO1 position/velocity, TPDO2 statusword in) are packed with `struct` in
`hw.cia402_codec`: a few microseconds per frame at 50-200 Hz.
"""

from __future__ import annotations

import collections
import functools
import logging
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import can
import canopen
import numpy as np
from canopen.emcy import EmcyError

from hw import cia402_codec as c
from hw.config import HwConfig, MotorConfig
from hw.protocol import (
    ClockFn,
    CycleTemplate,
    DriveProtocol,
    Feedback,
    FeedbackLists,
    IntArray,
    SendFn,
)
from hw.types import EmcyRecord, Fault, FaultCause, MotorState
from ppf_driver.errors import BusError, DriveError
from ppf_driver.named_tuples import new_named_tuple

logger = logging.getLogger(__name__)

_MOTOR_STATE = {
    c.Cia402State.OPERATION_ENABLED: MotorState.ENABLED,
    c.Cia402State.QUICK_STOP_ACTIVE: MotorState.QUICK_STOP,
    c.Cia402State.FAULT: MotorState.FAULT,
    c.Cia402State.FAULT_REACTION_ACTIVE: MotorState.FAULT,
    c.Cia402State.UNKNOWN: MotorState.UNKNOWN,
}
_POLL_S = 0.001
#: statusword -> (CiA 402 state, MotorState), filled as statuswords come (at most 65536): the
#: receive thread decodes each statusword once, and feedback() copies a list (no enum hashing).
_DECODED_SW: dict[int, tuple[c.Cia402State, MotorState]] = {}


def _decode_statusword(sw: int) -> tuple[c.Cia402State, MotorState]:
    decoded = _DECODED_SW.get(sw)
    if decoded is None:
        state = c.state_from_statusword(sw)
        decoded = _DECODED_SW[sw] = (state, _MOTOR_STATE.get(state, MotorState.DISABLED))
    return decoded


#: Heartbeat states (toggle bit masked): boot-up, stopped, operational, pre-operational.
_NMT_STATE_BYTES = frozenset({0x00, 0x04, 0x05, 0x7F})
_EMCY_LOG_LEN = 512
#: Start-up: a drive that has not answered yet is asked again this often (s) unless its
#: boot-up message comes sooner; the drives still waited for are logged this often (s).
BOOT_RETRY_S = 0.5
BOOT_LOG_S = 2.0


PdoEntries = tuple[tuple[int, int, int], ...]
#: Where the target velocity sits in an RPDO1 (after the controlword, `cia402_codec.RPDO1`).
RPDO1_VELOCITY_AT = struct.calcsize("<H")


@dataclass(frozen=True)
class PdoLayout:
    """The feedback PDOs of a CiA 402 protocol: the seam a CiA 402 variant overrides.

    tpdo1, tpdo2: the (index, subindex, bits) entries mapped at start-up (SDO) into TPDO1
    (position and velocity actual) and TPDO2 (statusword). tpdo1_size, unpack_tpdo1: the
    shortest TPDO1 payload and its decoder to (position counts, velocity counts/s). The set
    point frame (RPDO1, `cia402_codec.RPDO1`) is the same for every variant.
    """

    tpdo1: PdoEntries = c.TPDO1_MAPPING
    tpdo2: PdoEntries = c.TPDO2_MAPPING
    tpdo1_size: int = c.TPDO1.size
    unpack_tpdo1: Callable[[bytes], tuple[int, int]] = c.unpack_tpdo1


class Cia402Protocol(DriveProtocol):
    """CiA 402 (drive profile) velocity control of all motors; see `hw.protocol.DriveProtocol`.

    A CiA 402 variant with other feedback PDOs subclasses this and sets `layout` only. A
    protocol that shares the CANopen machinery (NMT, SDO, heartbeats, EMCY, the feedback
    arrays) but speaks otherwise, like `hw.elmo.ElmoProtocol`, overrides the public
    `DriveProtocol` methods and at most the `SUBCLASS_HOOKS` below; everything else here is
    not an extension point (tests/unit/test_protocol_seam.py holds every registered subclass
    to this).
    """

    layout: ClassVar[PdoLayout] = PdoLayout()
    #: Whether a TPDO1 also counts as the drive's status answer to the SYNC (Elmo: yes, its
    #: status comes by interpreter polls; CiA 402: no, TPDO2 carries the statusword).
    TPDO1_ANSWERS_STATUS: ClassVar[bool] = False

    #: The private methods a subclass may override, each with its contract:
    #: _configure(i): SDO set-up of motor i (before NMT start);
    #: _on_tpdo1 / _on_tpdo2(i, can_id, data, timestamp): a feedback frame of motor i;
    #: _on_heartbeat(i, state): a heartbeat of motor i (NMT state byte);
    #: _motor_states(): the (N,) MotorState of the latest feedback (lock held);
    #: _recover(deadline): the fault reset behind `recover` (supervision already off).
    SUBCLASS_HOOKS: ClassVar[frozenset[str]] = frozenset(
        {"_configure", "_on_tpdo1", "_on_tpdo2", "_on_heartbeat", "_motor_states", "_recover"}
    )

    def __init__(self, config: HwConfig, send: SendFn, clock: ClockFn = time.monotonic):
        super().__init__(config, send, clock)
        self.motors: tuple[MotorConfig, ...] = config.drives.motors
        n = len(self.motors)
        self.network = canopen.Network()
        self.network.send_message = self._network_send  # type: ignore[method-assign]
        self.nodes: list[canopen.RemoteNode] = []
        self._lock = threading.Lock()
        self._raw_pos = np.zeros(n, dtype=np.int64)
        # The feedback arrays are rows of two blocks, so that a snapshot is two copies:
        # position, velocity, position_count, status_count, heartbeat_count (int64) and
        # position_time, heartbeat_time (float64, -inf before the first frame).
        self._ints = np.zeros((5, n), dtype=np.int64)
        self._times = np.full((2, n), -np.inf)
        self._pos, self._vel, self._pos_count, self._status_count, self._hb_count = self._ints
        self._pos_time, self._hb_time = self._times
        # The receive thread writes single elements through memoryviews of those rows
        # (a fraction of numpy's per-element cost); readers copy the arrays under the lock.
        # (ndarray.data: the array's own buffer as a memoryview; ints, floats for the times)
        self._pos_mv = self._pos.data
        self._vel_mv = self._vel.data
        self._raw_pos_mv = self._raw_pos.data
        self._pos_time_mv: Any = self._pos_time.data  # float items (typeshed: ints only)
        self._pos_count_mv = self._pos_count.data
        self._status_count_mv = self._status_count.data
        self._statusword = [0] * n
        self._state = [c.Cia402State.UNKNOWN] * n
        self._motor_state_of = [MotorState.UNKNOWN] * n  # _MOTOR_STATE of _state, kept along
        self._nmt = [c.NmtState.UNKNOWN] * n
        self._comm_ok = [False] * n  # _nmt[i] is OPERATIONAL, kept along
        self._faults: list[Fault] = []
        self._emcy: collections.deque[EmcyRecord] = collections.deque(maxlen=_EMCY_LOG_LEN)
        self._watching = False
        self._index_of = {mc.node_id: i for i, mc in enumerate(self.motors)}
        #: Frames dropped at the receive seam as malformed (see `_malformed`), total and per COB.
        self.malformed_frames = 0
        self._malformed_by_cob: dict[int, int] = {}
        self._rpdo_ids = [c.RPDO_BASE[0] + mc.node_id for mc in self.motors]
        self._tpdo1_size = self.layout.tpdo1_size  # bound once: the receive path is hot
        self._unpack_tpdo1 = self.layout.unpack_tpdo1
        self._sync_frame = b""
        self._hb_frame = bytes([c.NmtState.OPERATIONAL])
        self._hb_id = c.HEARTBEAT_BASE + config.bus.host_node_id
        # while `recover` blocks the service loop, the host heartbeat goes on from here
        self._keepalive = False
        self._keepalive_s = config.drives.host_heartbeat_timeout_ms / 1000.0 / 4.0
        self._hb_sent = -float("inf")
        self._template: CycleTemplate | None = None
        for i, mc in enumerate(self.motors):
            node = canopen.RemoteNode(mc.node_id, canopen.ObjectDictionary())
            node.sdo.RESPONSE_TIMEOUT = config.drives.sdo_timeout_s
            self.network.add_node(node)
            node.nmt.add_heartbeat_callback(functools.partial(self._on_heartbeat, i))
            node.emcy.add_callback(functools.partial(self._on_emcy, i))
            self.nodes.append(node)
        #: The cyclic feedback COB-IDs -> (hook, motor index): `receive_frame` hands these
        #: frames to `_on_tpdo1` / `_on_tpdo2` with one dict lookup, not through canopen
        #: (`_malformed` has nothing to check in a TPDO; the hooks check the length).
        self._cyclic: dict[int, tuple[Callable[[int, int, bytes, float], None], int]] = {}
        for i, mc in enumerate(self.motors):
            self._cyclic[c.TPDO_BASE[0] + mc.node_id] = (self._on_tpdo1, i)
            self._cyclic[c.TPDO_BASE[1] + mc.node_id] = (self._on_tpdo2, i)
        #: `receive_frames`' bulk path: the cyclic COB-IDs -> motor index, for the hooks that
        #: are this class's own (a subclass's hook gets its frames through `receive_frame`)
        cls = type(self)
        self._bulk_tpdo1: dict[int, int] = {}
        self._bulk_tpdo2: dict[int, int] = {}
        if cls._on_tpdo1 is Cia402Protocol._on_tpdo1:
            self._bulk_tpdo1 = {c.TPDO_BASE[0] + mc.node_id: i for i, mc in enumerate(self.motors)}
        if cls._on_tpdo2 is Cia402Protocol._on_tpdo2:
            self._bulk_tpdo2 = {c.TPDO_BASE[1] + mc.node_id: i for i, mc in enumerate(self.motors)}
        #: heartbeats of our drives -> motor index: to the `_on_heartbeat` hook directly (the
        #: host reads no NMT state of canopen's RemoteNode, only the hook's)
        self._bulk_heartbeat = {
            c.HEARTBEAT_BASE + mc.node_id: i for i, mc in enumerate(self.motors)
        }
        default_layout = self.layout.unpack_tpdo1 is c.unpack_tpdo1
        self._bulk_unpack_tpdo1 = c.TPDO1.unpack_from if default_layout else self._unpack_tpdo1

    # ------------------------------------------------------------------ seams
    def _network_send(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self.send(can_id, bytes(data))

    def receive(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return
        cob, data = msg.arbitration_id, bytes(msg.data)
        if not msg.is_extended_id:
            self.receive_frame(cob, data, msg.timestamp)
            return
        why = self._malformed(cob, True, data)
        if why is not None:
            self._count_malformed(cob, data, why)
            return
        self.network.notify(cob, bytearray(data), msg.timestamp)

    def receive_frame(self, cob_id: int, data: bytes, timestamp: float) -> None:
        """A plain data frame: the cyclic TPDOs straight to their hook, everything else
        (SDO, EMCY, heartbeat, NMT, frames of other nodes) checked, then to canopen."""
        hit = self._cyclic.get(cob_id)
        if hit is not None:
            hit[0](hit[1], cob_id, data, timestamp)
            return
        why = self._malformed(cob_id, False, data)
        if why is not None:
            self._count_malformed(cob_id, data, why)
            return
        self.network.notify(cob_id, bytearray(data), timestamp)

    def receive_frames(self, frames: list[tuple[int, bytes]], timestamp: float) -> None:
        """A batch of plain data frames (`DriveProtocol.receive_frames`): the cyclic TPDOs
        decoded in one pass under one lock and one clock reading, as `_on_tpdo1` and
        `_on_tpdo2` decode them; then the other frames in order: a well-formed heartbeat of
        a drive straight to `_on_heartbeat`, the rest (and a TPDO too short, which the hook
        reports) through `receive_frame`."""
        tpdo1, tpdo2 = self._bulk_tpdo1, self._bulk_tpdo2
        rest: list[tuple[int, bytes]] = []
        size1, unpack1 = self._tpdo1_size, self._bulk_unpack_tpdo1
        answers_status = self.TPDO1_ANSWERS_STATUS
        now = self.clock()
        with self._lock:
            pos_mv, raw_mv, vel_mv = self._pos_mv, self._raw_pos_mv, self._vel_mv
            time_mv, count_mv = self._pos_time_mv, self._pos_count_mv
            status_mv = self._status_count_mv
            for cob, data in frames:
                i = tpdo1.get(cob)
                if i is not None and len(data) >= size1:
                    pos, vel = unpack1(data)
                    count = count_mv[i]
                    if count == 0:
                        pos_mv[i] = pos
                    else:  # unwrap int32 overflow
                        pos_mv[i] += ((pos - raw_mv[i] + 2**31) % 2**32) - 2**31
                    raw_mv[i] = pos
                    vel_mv[i] = vel
                    time_mv[i] = now
                    count_mv[i] = count + 1
                    if answers_status:
                        status_mv[i] += 1
                    continue
                i = tpdo2.get(cob)
                if i is not None and len(data) >= 2:
                    sw = data[0] | data[1] << 8  # TPDO2: the statusword, u16 little-endian
                    self._statusword[i] = sw
                    decoded = _DECODED_SW.get(sw) or _decode_statusword(sw)
                    self._state[i], self._motor_state_of[i] = decoded
                    status_mv[i] += 1
                    continue
                rest.append((cob, data))
        if not rest:
            return
        beats = self._bulk_heartbeat
        first: Exception | None = None
        for cob, data in rest:
            try:
                i = beats.get(cob)
                if i is not None and data and data[0] & 0x7F in _NMT_STATE_BYTES:
                    self._on_heartbeat(i, data[0] & 0x7F)  # as canopen's NmtMaster calls it
                else:
                    self.receive_frame(cob, data, timestamp)
            except Exception as exc:  # every frame is handed on; the first error raised after
                if first is None:
                    first = exc
        if first is not None:
            raise first

    def _malformed(self, cob: int, extended: bool, data: bytes) -> str | None:
        """Why a frame may not reach canopen's handlers (None: it may).

        CANopen uses 11-bit identifiers; canopen would unpack a short EMCY, heartbeat, SDO
        response or NMT command with `struct` (or look an unknown NMT state up) and raise in
        the receive thread, and it queues every SDO response without bound, so those are
        checked here. The host is the NMT master: NMT commands of another master on the bus
        are not taken as the drives' state (their heartbeats say what they do).
        """
        if extended:
            return "29-bit identifier"
        length = len(data)
        if cob == c.NMT_COB_ID:
            return "NMT command from another master"
        node = cob & 0x7F
        if node not in self._index_of:
            return None  # not one of our drives: canopen ignores it
        base = cob - node
        if base == c.EMCY_BASE and length != 8:
            return f"EMCY of {length} bytes (expected 8)"
        if base == c.HEARTBEAT_BASE:
            if length < 1:
                return "empty heartbeat"
            if data[0] & 0x7F not in _NMT_STATE_BYTES:
                return f"heartbeat state 0x{data[0]:02X} is no NMT state"
        if base == c.SDO_TX_BASE:
            if length != 8:
                return f"SDO response of {length} bytes (expected 8)"
            if self._watching:
                return "SDO response while no SDO transfer runs"
        return None

    def _count_malformed(self, cob: int, data: bytes, why: str) -> None:
        """Count a dropped frame; a malformed EMCY from a drive is still a fault (safe stop)."""
        with self._lock:
            self.malformed_frames += 1
            n = self._malformed_by_cob.get(cob, 0) + 1
            self._malformed_by_cob[cob] = n
            i = self._index_of.get(cob & 0x7F)
            if i is not None and cob - (cob & 0x7F) == c.EMCY_BASE and self._watching:
                mc = self.motors[i]
                self._faults.append(
                    Fault(
                        mc.node_id,
                        mc.name,
                        FaultCause.EMCY,
                        f"malformed EMCY frame 0x{cob:03X} {data.hex()}: {why}",
                        self.clock(),
                    )
                )
        if n in (1, 10, 100, 1000) or n % 10000 == 0:
            logger.warning("dropped frame 0x%03X %s: %s (%d so far)", cob, data.hex(), why, n)

    # ------------------------------------------------------------------ receive callbacks
    def _on_tpdo1(self, i: int, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) < self._tpdo1_size:
            logger.warning("%s: TPDO1 0x%03X too short: %s", self._who(i), can_id, data.hex())
            return
        pos, vel = self._unpack_tpdo1(data)
        now = self.clock()
        with self._lock:
            count = self._pos_count_mv[i]
            if count == 0:
                self._pos_mv[i] = pos
            else:  # unwrap int32 overflow
                self._pos_mv[i] += ((pos - self._raw_pos_mv[i] + 2**31) % 2**32) - 2**31
            self._raw_pos_mv[i] = pos
            self._vel_mv[i] = vel
            self._pos_time_mv[i] = now
            self._pos_count_mv[i] = count + 1
            if self.TPDO1_ANSWERS_STATUS:
                self._status_count_mv[i] += 1

    def _on_tpdo2(self, i: int, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) < c.TPDO2.size:
            logger.warning("%s: TPDO2 0x%03X too short: %s", self._who(i), can_id, data.hex())
            return
        (sw,) = c.TPDO2.unpack_from(data)
        with self._lock:
            self._statusword[i] = sw
            self._state[i], self._motor_state_of[i] = _decode_statusword(sw)
            self._status_count_mv[i] += 1

    def _on_heartbeat(self, i: int, state: int) -> None:
        nmt = c.nmt_state_from_byte(state)
        now = self.clock()
        with self._lock:
            self._hb_time[i] = now
            self._hb_count[i] += 1
            self._nmt[i] = nmt
            self._comm_ok[i] = nmt is c.NmtState.OPERATIONAL
            if nmt is c.NmtState.BOOT_UP and self._watching:
                self._faults.append(
                    Fault(
                        self.motors[i].node_id,
                        self.motors[i].name,
                        FaultCause.NMT_STATE,
                        "boot-up message: the drive restarted",
                        now,
                    )
                )

    def _on_emcy(self, i: int, err: EmcyError) -> None:
        mc = self.motors[i]
        now = self.clock()
        desc = err.get_desc() or "unknown"
        if err.code == c.EMCY_HEARTBEAT_LOST:
            desc = "heartbeat consumer timeout (host heartbeat lost)"
        rec = EmcyRecord(mc.node_id, mc.name, err.code, err.register, bytes(err.data), desc, now)
        logger.warning("%s", rec)
        with self._lock:
            self._emcy.append(rec)
            if err.code & 0xFF00:  # 0x00xx: error reset / no error
                self._faults.append(Fault(mc.node_id, mc.name, FaultCause.EMCY, str(rec), now))

    # ------------------------------------------------------------------ cyclic
    def write_setpoints(self, velocity: IntArray, enable: bool) -> None:
        cw = c.Controlword.ENABLE_OPERATION if enable else c.Controlword.QUICK_STOP
        pack = c.RPDO1.pack
        send = self.send
        if enable:
            for cob, v in zip(self._rpdo_ids, velocity.tolist(), strict=True):
                send(cob, pack(cw, v))
        else:
            frame = pack(cw, 0)
            for cob in self._rpdo_ids:
                send(cob, frame)

    def sync(self) -> None:
        self.send(c.SYNC_COB_ID, self._sync_frame)
        self.send(self._hb_id, self._hb_frame)
        self._hb_sent = self.clock()

    def cycle_template(self) -> CycleTemplate | None:
        """RPDO1 per motor (enabled: ENABLE_OPERATION and the set point; disabled: QUICK_STOP
        and 0), the SYNC, the host heartbeat: what `write_setpoints` and `sync` send. None
        for a subclass that overrides either of them but not this (its own frames then go
        out one by one, as it sends them)."""
        cls = type(self)
        if cls.write_setpoints is not Cia402Protocol.write_setpoints or (
            cls.sync is not Cia402Protocol.sync
        ):
            return None
        if self._template is None:
            pack = c.RPDO1.pack
            tail = [(c.SYNC_COB_ID, self._sync_frame), (self._hb_id, self._hb_frame)]
            enabled = [(cob, pack(c.Controlword.ENABLE_OPERATION, 0)) for cob in self._rpdo_ids]
            disabled = [(cob, pack(c.Controlword.QUICK_STOP, 0)) for cob in self._rpdo_ids]
            self._template = CycleTemplate(
                enabled=tuple(enabled + tail),
                disabled=tuple(disabled + tail),
                setpoints=tuple((k, RPDO1_VELOCITY_AT) for k in range(len(self._rpdo_ids))),
            )
        return self._template

    def _keep_host_alive(self) -> None:
        """During a blocking recovery: the host heartbeat, so that no drive's watchdog fires."""
        if self._keepalive:
            now = self.clock()
            if self._template is not None and self._template.last_sent > self._hb_sent:
                self._hb_sent = self._template.last_sent  # the driver's last cycle
            if now - self._hb_sent >= self._keepalive_s:
                self.send(self._hb_id, self._hb_frame)
                self._hb_sent = now

    def _motor_states(self) -> tuple[MotorState, ...]:
        """Each motor's state as the protocol decodes it (called with the lock held)."""
        return tuple(self._motor_state_of)

    def feedback(self) -> Feedback:
        with self._lock:
            ints, times = self._ints.copy(), self._times.copy()
            states = self._motor_states()
            comm_ok = tuple([n is c.NmtState.OPERATIONAL for n in self._nmt])
        pos, vel, pos_count, status_count, hb_count = ints
        return Feedback(
            position=pos,
            velocity=vel,
            position_time=times[0],
            position_count=pos_count,
            status_count=status_count,
            heartbeat_time=times[1],
            heartbeat_count=hb_count,
            motor_state=states,
            comm_ok=comm_ok,
        )

    def feedback_lists(self) -> FeedbackLists:
        with self._lock:
            ints, times = self._ints.tolist(), self._times.tolist()
            states = self._motor_states()
            comm_ok = tuple(self._comm_ok)
        return new_named_tuple(FeedbackLists, (ints, times, states, comm_ok))

    def answer_counts(self) -> tuple[IntArray, IntArray]:
        with self._lock:
            counts = self._ints[2:4].copy()
        return counts[0], counts[1]

    def describe(self, i: int) -> str:
        with self._lock:
            state, sw, nmt = self._state[i], self._statusword[i], self._nmt[i]
        return f"{state.value} (statusword 0x{sw:04X}), NMT {nmt.name.lower()}"

    def drain_faults(self) -> list[Fault]:
        with self._lock:
            out, self._faults = self._faults, []
        return out

    def emcy_log(self) -> list[EmcyRecord]:
        with self._lock:
            return list(self._emcy)

    # ------------------------------------------------------------------ start-up
    def start(self, deadline: float) -> None:
        self._watching = False
        for node in self.nodes:
            node.nmt.send_command(c.NMT_PRE_OPERATIONAL)
        device_types = self._await_drives(deadline)
        for i in range(len(self.motors)):
            self._check_device_type(i, device_types[i])
            self._configure(i)
        self._nmt_start_all(range(len(self.motors)), deadline)
        for i in range(len(self.motors)):
            self._enable(i, deadline)
        with self._lock:
            self._state = [c.Cia402State.UNKNOWN] * len(self.motors)
            self._motor_state_of = [MotorState.UNKNOWN] * len(self.motors)
        self._watching = True

    def recover(self, deadline: float) -> None:
        self._watching = False
        self._keepalive = True
        try:
            self._recover(deadline)
        finally:
            self._keepalive = False

    def _recover(self, deadline: float) -> None:
        restart = []
        for i in range(len(self.motors)):
            self._read_statusword(i)  # raises if the node does not answer
            with self._lock:
                nmt = self._nmt[i]
            if nmt is not c.NmtState.OPERATIONAL:
                logger.info("%s: NMT %s, configuring it again", self._who(i), nmt.name)
                self.nodes[i].nmt.send_command(c.NMT_PRE_OPERATIONAL)
                self._configure(i)
                restart.append(i)
        if restart:
            self._nmt_start_all(restart, deadline)
        for i in range(len(self.motors)):
            self._enable(i, deadline)
        with self._lock:
            self._state = [c.Cia402State.UNKNOWN] * len(self.motors)
            self._motor_state_of = [MotorState.UNKNOWN] * len(self.motors)
        self._watching = True

    def shutdown(self, deadline: float) -> None:
        self._watching = False
        for i in range(len(self.motors)):
            try:
                self._write(i, c.CONTROLWORD, 0, "<H", c.Controlword.DISABLE_VOLTAGE)
                self._write(i, c.CONSUMER_HEARTBEAT, 1, "<I", 0)
                self.nodes[i].nmt.send_command(c.NMT_PRE_OPERATIONAL)
            except (DriveError, BusError) as err:
                logger.warning("shutdown: %s", err)

    def _configure(self, i: int) -> None:
        """SDO configuration of one drive: heartbeats, watchdog, mode, ramps, PDO mapping."""
        mc, cfg = self.motors[i], self.config
        n = mc.node_id
        w = functools.partial(self._write, i)
        w(c.PRODUCER_HEARTBEAT, 0, "<H", mc.heartbeat_period_ms)
        w(
            c.CONSUMER_HEARTBEAT,
            1,
            "<I",
            c.consumer_heartbeat_entry(cfg.bus.host_node_id, cfg.drives.host_heartbeat_timeout_ms),
        )
        w(c.ABORT_CONNECTION_OPTION, 0, "<h", c.ABORT_QUICK_STOP)
        w(c.QUICK_STOP_OPTION, 0, "<h", c.QUICK_STOP_RAMP_THEN_DISABLE)
        w(c.MODES_OF_OPERATION, 0, "<b", int(cfg.drives.mode))
        w(c.MAX_PROFILE_VELOCITY, 0, "<I", round(mc.max_velocity))
        w(c.PROFILE_ACCELERATION, 0, "<I", round(mc.acceleration))
        w(c.PROFILE_DECELERATION, 0, "<I", round(mc.acceleration))
        w(c.QUICK_STOP_DECELERATION, 0, "<I", round(mc.quick_stop_decel))
        w(c.TARGET_VELOCITY, 0, "<i", 0)
        self._map_pdo(i, c.RPDO_COMM, c.RPDO_MAP, c.RPDO_BASE[0] + n, c.RPDO1_MAPPING)
        self._map_pdo(i, c.TPDO_COMM, c.TPDO_MAP, c.TPDO_BASE[0] + n, self.layout.tpdo1)
        self._map_pdo(i, c.TPDO_COMM + 1, c.TPDO_MAP + 1, c.TPDO_BASE[1] + n, self.layout.tpdo2)
        for k in (1, 2, 3):  # RPDO2..4 and TPDO3..4 off: no stray frames
            w(c.RPDO_COMM + k, 1, "<I", c.COB_ID_INVALID | (c.RPDO_BASE[k] + n))
        for k in (2, 3):
            w(c.TPDO_COMM + k, 1, "<I", c.COB_ID_INVALID | (c.TPDO_BASE[k] + n))

    def _map_pdo(
        self,
        i: int,
        comm: int,
        mapping: int,
        cob_id: int,
        entries: tuple[tuple[int, int, int], ...],
    ) -> None:
        w = functools.partial(self._write, i)
        w(comm, 1, "<I", c.COB_ID_INVALID | cob_id)
        w(comm, 2, "<B", c.SYNC_EVERY_CYCLE)
        w(mapping, 0, "<B", 0)
        for sub, (index, subindex, bits) in enumerate(entries, start=1):
            w(mapping, sub, "<I", c.pdo_map_entry(index, subindex, bits))
        w(mapping, 0, "<B", len(entries))
        w(comm, 1, "<I", cob_id)

    def _await_drives(self, deadline: float) -> list[int]:
        """Wait until every drive answers an SDO read of its device type (0x1000), up to
        `deadline` (the start timeout): drives may still be booting when the host starts.

        A drive's boot-up message (0x700 + n, 0x00), or any heartbeat, makes the host ask it
        again at once, otherwise every BOOT_RETRY_S; the drives still waited for are logged
        every BOOT_LOG_S. Returns the device types (motor order); DriveError naming every
        drive that never answered.
        """
        n = len(self.motors)
        found: list[int | None] = [None] * n
        t0 = self.clock()
        next_try = [t0] * n
        with self._lock:
            heard = [int(k) for k in self._hb_count]
        last_err: dict[int, DriveError] = {}
        next_log = t0 + BOOT_LOG_S
        while True:
            for i in range(n):
                if found[i] is not None:
                    continue
                with self._lock:
                    beats = int(self._hb_count[i])
                if beats == heard[i] and self.clock() < next_try[i]:
                    continue
                heard[i] = beats
                try:
                    raw = self._read(i, c.DEVICE_TYPE, 0)
                except DriveError as err:
                    last_err[i] = err
                    next_try[i] = self.clock() + BOOT_RETRY_S
                    continue
                (found[i],) = struct.unpack("<I", raw[:4].ljust(4, b"\0"))
                if i in last_err:
                    logger.info("%s: answers after %.1f s", self._who(i), self.clock() - t0)
            pending = [i for i in range(n) if found[i] is None]
            if not pending:
                return [int(dt) for dt in found if dt is not None]
            now = self.clock()
            names = ", ".join(self._who(i) for i in pending)
            if now > deadline:
                raise DriveError(
                    f"{names}: not booted: no boot-up message (0x700 + node ID) and no answer "
                    f"to SDO reads of 0x1000 within {now - t0:.1f} s (the start timeout); "
                    f"last: {last_err[pending[0]]}"
                )
            if now >= next_log:
                logger.warning(
                    "start-up: still waiting for %d drive(s) to boot after %.1f s: %s",
                    len(pending),
                    now - t0,
                    names,
                )
                next_log = now + BOOT_LOG_S
            self._keep_host_alive()
            time.sleep(0.01)

    def _check_device_type(self, i: int, dt: int) -> None:
        if dt & 0xFFFF != c.CIA402_PROFILE:
            raise DriveError(
                f"{self._who(i)}: device type 0x{dt:08X} is not a CiA 402 drive "
                f"(profile {dt & 0xFFFF}, expected {c.CIA402_PROFILE})"
            )
        self._log_identity(i)
        self._check_mode_support(i)

    def _read_u32_or_none(self, i: int, index: int, sub: int) -> int | None:
        """An UNSIGNED32 by SDO; None if the drive aborts (the object does not exist)."""
        try:
            data = self._read(i, index, sub)
        except DriveError as err:
            if isinstance(err.__cause__, canopen.SdoAbortedError):
                return None
            raise
        return int.from_bytes(data[:4].ljust(4, b"\0"), "little")

    def _log_identity(self, i: int) -> None:
        """Vendor, product and revision from 0x1018 (mandatory in CiA 301), logged once."""
        vendor, product, revision = (
            self._read_u32_or_none(i, c.IDENTITY, sub) for sub in (1, 2, 3)
        )
        if vendor is None:
            logger.warning("%s: no identity object 0x1018 (CiA 301 requires it)", self._who(i))
            return
        parts = [f"vendor 0x{vendor:08X}"]
        parts += [
            f"{n} 0x{v:08X}"
            for n, v in (("product", product), ("revision", revision))
            if v is not None
        ]
        logger.info("%s: %s", self._who(i), ", ".join(parts))

    def _check_mode_support(self, i: int) -> None:
        """The configured mode must be among the drive's supported modes (0x6502), if listed."""
        mode = int(self.config.drives.mode)
        supported = self._read_u32_or_none(i, c.SUPPORTED_DRIVE_MODES, 0)
        if supported is None:
            logger.warning(
                "%s: no supported drive modes 0x6502; trusting mode %d", self._who(i), mode
            )
            return
        bit = c.SUPPORTED_MODE_BIT.get(mode)
        if bit is not None and not supported & bit:
            raise DriveError(
                f"{self._who(i)}: the drive does not support mode {mode} "
                f"({self.config.drives.mode.name.lower()}): 0x6502 = 0x{supported:08X}; "
                "set [drives].mode to one it supports"
            )

    def _nmt_start_all(self, motors: range | list[int], deadline: float) -> None:
        with self._lock:
            seen = {i: int(self._hb_count[i]) for i in motors}
        for i in motors:
            self.nodes[i].nmt.send_command(c.NMT_START)
        pending = set(motors)
        while pending:
            with self._lock:
                done = {
                    i
                    for i in pending
                    if self._hb_count[i] > seen[i] and self._nmt[i] is c.NmtState.OPERATIONAL
                }
            pending -= done
            if pending and self.clock() > deadline:
                i = min(pending)
                with self._lock:
                    nmt = self._nmt[i]
                raise DriveError(
                    f"{self._who(i)}: no heartbeat in NMT operational after NMT start "
                    f"(last NMT state {nmt.name.lower()})"
                )
            if pending:
                self._keep_host_alive()
                time.sleep(_POLL_S)

    def _enable(self, i: int, deadline: float) -> None:
        """CiA 402 state machine to operation enabled by SDO (fault reset first if needed)."""
        state = c.state_from_statusword(self._read_statusword(i))
        if state in (c.Cia402State.FAULT, c.Cia402State.FAULT_REACTION_ACTIVE):
            self._write(i, c.CONTROLWORD, 0, "<H", 0)
            self._write(i, c.CONTROLWORD, 0, "<H", c.Controlword.FAULT_RESET)
            state = self._wait_state(
                i, {c.Cia402State.SWITCH_ON_DISABLED}, "fault reset (0x0080)", deadline
            )
        if state in (c.Cia402State.QUICK_STOP_ACTIVE, c.Cia402State.NOT_READY_TO_SWITCH_ON):
            self._write(i, c.CONTROLWORD, 0, "<H", c.Controlword.DISABLE_VOLTAGE)
            state = self._wait_state(
                i, {c.Cia402State.SWITCH_ON_DISABLED}, "disable voltage (0x0000)", deadline
            )
        steps = (
            (
                c.Cia402State.SWITCH_ON_DISABLED,
                c.Controlword.SHUTDOWN,
                c.Cia402State.READY_TO_SWITCH_ON,
            ),
            (c.Cia402State.READY_TO_SWITCH_ON, c.Controlword.SWITCH_ON, c.Cia402State.SWITCHED_ON),
            (
                c.Cia402State.SWITCHED_ON,
                c.Controlword.ENABLE_OPERATION,
                c.Cia402State.OPERATION_ENABLED,
            ),
        )
        for before, cw, after in steps:
            if state is before:
                self._write(i, c.CONTROLWORD, 0, "<H", cw)
                state = self._wait_state(i, {after}, f"{cw.name.lower()} (0x{cw:04X})", deadline)
        if state is not c.Cia402State.OPERATION_ENABLED:
            raise DriveError(f"{self._who(i)}: cannot enable operation from state {state.value}")

    def _wait_state(
        self, i: int, want: set[c.Cia402State], after: str, deadline: float
    ) -> c.Cia402State:
        until = min(deadline, self.clock() + self.config.drives.state_timeout_s)
        while True:
            sw = self._read_statusword(i)
            state = c.state_from_statusword(sw)
            if state in want:
                return state
            if self.clock() > until:
                last = [r for r in self.emcy_log() if r.node == self.motors[i].node_id][-1:]
                why = f"; last EMCY: {last[0]}" if last else ""
                raise DriveError(
                    f"{self._who(i)}: still {state.value} (statusword 0x{sw:04X}) after {after}, "
                    f"expected {' or '.join(s.value for s in want)}{why}"
                )
            time.sleep(_POLL_S)

    # ------------------------------------------------------------------ SDO
    def _who(self, i: int) -> str:
        return f"node {self.motors[i].node_id} ({self.motors[i].name})"

    def _read_statusword(self, i: int) -> int:
        data = self._read(i, c.STATUSWORD, 0)
        if len(data) < 2:
            raise DriveError(f"{self._who(i)}: statusword 0x6041 reply too short: {data.hex()}")
        (sw,) = struct.unpack_from("<H", data)
        return int(sw)

    def _read(self, i: int, index: int, sub: int) -> bytes:
        self._keep_host_alive()
        try:
            with self.receive_hold():
                return bytes(self.nodes[i].sdo.upload(index, sub))
        except canopen.SdoAbortedError as err:
            raise DriveError(
                f"{self._who(i)}: SDO read 0x{index:04X}:{sub} aborted: {err}"
            ) from err
        except canopen.SdoCommunicationError as err:
            raise DriveError(
                f"{self._who(i)}: SDO read 0x{index:04X}:{sub} failed, the drive does not "
                f"answer: {err}"
            ) from err

    def _write(self, i: int, index: int, sub: int, fmt: str, value: int) -> None:
        self._keep_host_alive()
        try:
            with self.receive_hold():
                self.nodes[i].sdo.download(index, sub, struct.pack(fmt, value))
        except canopen.SdoAbortedError as err:
            raise DriveError(
                f"{self._who(i)}: SDO write 0x{index:04X}:{sub} = {value} aborted: {err}"
            ) from err
        except canopen.SdoCommunicationError as err:
            raise DriveError(
                f"{self._who(i)}: SDO write 0x{index:04X}:{sub} = {value} failed, the drive "
                f"does not answer: {err}"
            ) from err
