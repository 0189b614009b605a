"""One emulated CiA 402 drive: object dictionary and SDO server (canopen LocalNode), NMT,
PDOs as mapped in its own OD, the power state machine, EMCY, and its heartbeat consumer.

Not thread-safe by itself: `sim_backend.sim.SimUndercarriage` calls it under one lock. Time
(`now`, s) is passed in. Frames leave only through the LocalNode's network (`send_message`).
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Callable
from dataclasses import dataclass

import canopen
from canopen import objectdictionary as odm
from canopen.sdo import SdoAbortedError

from hw import cia402_codec as c
from hw.cia402_codec import Cia402State
from hw.cia402_codec import Cia402State as S
from sim_backend.od import cia402_object_dictionary

logger = logging.getLogger(__name__)

_FMT = {
    (odm.INTEGER8, 8): "b",
    (odm.UNSIGNED8, 8): "B",
    (odm.INTEGER16, 16): "h",
    (odm.UNSIGNED16, 16): "H",
    (odm.INTEGER32, 32): "i",
    (odm.UNSIGNED32, 32): "I",
}
_LIVE = (
    c.STATUSWORD,
    c.POSITION_ACTUAL,
    c.VELOCITY_ACTUAL,
    c.ERROR_CODE,
    c.ERROR_REGISTER,
    c.MODES_OF_OPERATION_DISPLAY,
)
_SIGNED_TYPES = frozenset((odm.INTEGER8, odm.INTEGER16, odm.INTEGER32))
_SUPPORTED_MODES = (3, 9)
#: Below this |velocity| (counts/s) a quick stop counts as complete.
STANDSTILL_COUNTS = 50.0


@dataclass(frozen=True)
class PdoMap:
    """One PDO as mapped: COB-ID, transmission type, the mapped objects and their codec;
    for a TPDO also `getters`, one per object (what the drive reports for it now)."""

    cob_id: int
    transmission: int
    objects: tuple[tuple[int, int], ...]
    codec: struct.Struct
    getters: tuple[Callable[[], int], ...] = ()


#: A synchronous TPDO as `on_sync` sends it: COB-ID, every n-th SYNC, pack, value getters.
_SyncTpdo = tuple[int, int, Callable[..., bytes], tuple[Callable[[], int], ...]]


@dataclass(frozen=True)
class HeartbeatLoss:
    """The drive's consumer found the host silent: last heartbeat, deadline, detection (s)."""

    last_heartbeat: float
    deadline: float
    detected: float
    reaction: Cia402State


class ConformantLocalNode(canopen.LocalNode):
    """canopen's SDO server, with CiA 301's answer to a sub-index of a plain variable.

    canopen's LocalNode ignores the sub-index of a VAR object (0x6041:5 reads the statusword);
    a drive answers abort 0x06090011 "sub-index does not exist". `on_stored` (if set) is
    called after every value stored by `set_data` (an SDO download, say): the drive's cache
    of its OD values is then out of date.
    """

    on_stored: Callable[[], None] | None = None

    def set_data(
        self, index: int, subindex: int, data: bytes, check_writable: bool = False
    ) -> None:
        try:
            super().set_data(index, subindex, data, check_writable)
        finally:
            if self.on_stored is not None:
                self.on_stored()

    def _find_object(self, index: int, subindex: int) -> object:
        obj = super()._find_object(index, subindex)
        if isinstance(obj, odm.ODVariable) and obj.subindex != subindex:
            raise SdoAbortedError(c.SDO_ABORT_NO_SUBINDEX)
        return obj


@dataclass
class _EventTpdo:
    """What an event-driven TPDO (transmission type 254/255) last sent, and when (s)."""

    data: bytes | None = None
    sent_at: float = float("-inf")


class EmulatedDrive:
    """A CiA 402 drive on `network` with `node_id`; motion is read out by the simulator."""

    def __init__(self, node_id: int, network: canopen.Network):
        self.node_id = node_id
        self.node = ConformantLocalNode(node_id, cia402_object_dictionary(node_id))
        network.add_node(self.node)
        network.unsubscribe(0, self.node.nmt.on_command)  # the simulator routes NMT
        # The stored OD values the drive itself reads (its configuration: modes, limits,
        # heartbeat times, PDO parameters), decoded once: emptied whenever a value is stored.
        self._od_cache: dict[tuple[int, int, bool], int] = {}
        self.node.on_stored = self._od_cache.clear
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self.state = S.SWITCH_ON_DISABLED
        self.controlword = 0
        self.target_velocity = 0
        self.position = 0  # counts (int32), set by the simulator at each SYNC
        self.velocity = 0  # counts/s
        self.velocity_demand = 0  # counts/s: the profile generator's output (0x606B)
        self.error_code = 0
        self.fault_condition = False  # the injected cause persists: fault reset fails
        self._latched: list[tuple[int, int, int]] | None = None
        self._maps_dirty = True
        self._rpdos: list[PdoMap] = []
        self._tpdos: list[PdoMap] = []
        self._sync_tpdos: list[
            tuple[int, int, Callable[..., bytes], tuple[Callable[[], int], ...]]
        ] = []
        self._host_hb_last: float | None = None
        self.heartbeat_losses: list[HeartbeatLoss] = []
        self.sync_count = 0
        self._event_tpdos = [_EventTpdo() for _ in range(4)]

    # ------------------------------------------------------------------ OD access
    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        if index == c.STATUSWORD:
            return self.statusword()
        if index == c.VELOCITY_DEMAND:
            return self.velocity_demand
        if index == c.POSITION_ACTUAL:
            return self.position
        if index == c.VELOCITY_ACTUAL:
            return self.velocity
        if index == c.ERROR_CODE:
            return self.error_code
        if index == c.ERROR_REGISTER:
            return 0x01 if self.state is S.FAULT else 0
        if index == c.MODES_OF_OPERATION_DISPLAY:
            return self.u(c.MODES_OF_OPERATION, signed=True)
        return None

    def _on_write(self, index: int, subindex: int, od: odm.ODVariable, data: bytes) -> None:
        if index == c.CONTROLWORD:
            self.apply_controlword(int(od.decode_raw(data)))
        elif index == c.MODES_OF_OPERATION and int(od.decode_raw(data)) not in _SUPPORTED_MODES:
            raise SdoAbortedError(0x06090030)  # value range exceeded
        elif index == c.TARGET_VELOCITY:
            self.target_velocity = int(od.decode_raw(data))
        elif 0x1400 <= index <= 0x1BFF:
            self._maps_dirty = True
        elif index == c.CONSUMER_HEARTBEAT:
            self._host_hb_last = None  # (re)configured: armed by the next heartbeat

    #: Objects whose value the drive computes when read (`_on_read`): never cached.
    LIVE_OBJECTS: frozenset[int] = frozenset((*_LIVE, c.VELOCITY_DEMAND))

    def u(self, index: int, sub: int = 0, *, signed: bool = False) -> int:
        """An OD value as stored (or its default)."""
        key = (index, sub, signed)
        value = self._od_cache.get(key)
        if value is None:
            raw = self.node.get_data(index, sub)
            value = int.from_bytes(raw, "little", signed=signed)
            if index not in self.LIVE_OBJECTS:
                self._od_cache[key] = value
        return value

    def statusword(self) -> int:
        """0x6041: the state's bits, and bits 10 and 12 of the velocity modes.

        Profile velocity (3): bit 10 target reached (|actual - target| within the velocity
        window 0x606D), bit 12 speed zero (|actual| within the velocity threshold 0x606F).
        Cyclic synchronous velocity (9): bit 12 "drive follows the command value" while
        operation is enabled, bit 10 reserved (0). Window and threshold times are taken as 0.
        """
        word = c.STATUSWORD_OF_STATE.get(self.state, 0)
        mode = self.u(c.MODES_OF_OPERATION, signed=True)
        if mode == 9:
            return word | (c.SW_SPEED_ZERO if self.state is S.OPERATION_ENABLED else 0)
        target = self.target_velocity if self.state is S.OPERATION_ENABLED else 0
        if abs(self.velocity - target) <= self.u(c.VELOCITY_WINDOW):
            word |= c.SW_TARGET_REACHED
        if abs(self.velocity) <= self.u(c.VELOCITY_THRESHOLD):
            word |= c.SW_SPEED_ZERO
        return word

    def emcy(self, code: int, register: int, data: bytes = b"") -> None:
        """Send an EMCY, unless NMT stopped (CiA 301: no EMCY in that state)."""
        if self.node.nmt.state != "STOPPED":
            self.node.emcy.send(code, register, data)

    @property
    def sdo_allowed(self) -> bool:
        """CiA 301: the SDO server is served in pre-operational and operational only."""
        return self.node.nmt.state != "STOPPED"

    # ------------------------------------------------------------------ state machine
    def apply_controlword(self, cw: int) -> None:
        prev, self.controlword = self.controlword, cw
        s = self.state
        if s in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            if cw & 0x80 and not prev & 0x80 and not self.fault_condition:
                self.state = S.SWITCH_ON_DISABLED
                self.error_code = 0
                self.node.emcy.reset()
            return
        shutdown = cw & 0x87 == 0x06
        switch_on = cw & 0x8F == 0x07
        enable = cw & 0x8F == 0x0F
        disable_voltage = cw & 0x82 == 0x00
        quick_stop = cw & 0x86 == 0x02
        if s is S.SWITCH_ON_DISABLED and shutdown:
            self.state = S.READY_TO_SWITCH_ON
        elif s is S.READY_TO_SWITCH_ON:
            if switch_on:
                self.state = S.SWITCHED_ON
            elif disable_voltage or quick_stop:
                self.state = S.SWITCH_ON_DISABLED
        elif s is S.SWITCHED_ON:
            if enable:
                self.state = S.OPERATION_ENABLED
            elif shutdown:
                self.state = S.READY_TO_SWITCH_ON
            elif disable_voltage or quick_stop:
                self.state = S.SWITCH_ON_DISABLED
        elif s is S.OPERATION_ENABLED:
            if switch_on:
                self.state = S.SWITCHED_ON
            elif shutdown:
                self.state = S.READY_TO_SWITCH_ON
            elif quick_stop:
                self.state = S.QUICK_STOP_ACTIVE
            elif disable_voltage:
                self.state = S.SWITCH_ON_DISABLED
        elif s is S.QUICK_STOP_ACTIVE and disable_voltage:
            self.state = S.SWITCH_ON_DISABLED

    def enter_fault(self, code: int, data: bytes = b"") -> None:
        """A drive fault: state FAULT, EMCY with `code`, the motor is switched off."""
        self.fault_condition = True
        self.state = S.FAULT
        self.error_code = code
        self.emcy(code, 0x01, data)

    def motion(self) -> tuple[float, float]:
        """(target velocity counts/s, ramp counts/s^2) the drive demands of its motor now."""
        qs = float(self.u(c.QUICK_STOP_DECELERATION))
        if self.state is S.OPERATION_ENABLED:
            vmax = float(self.u(c.MAX_PROFILE_VELOCITY))
            target = max(-vmax, min(vmax, float(self.target_velocity)))
            if self.u(c.MODES_OF_OPERATION, signed=True) == 9:
                return target, 1e12  # cyclic synchronous: the host ramps
            return target, float(self.u(c.PROFILE_ACCELERATION))
        return 0.0, qs  # quick stop ramp; switched off: braked

    def after_physics(self, velocity: float) -> None:
        """Quick stop complete at standstill (motor `velocity` counts/s): to switch on
        disabled (0x605A = 1..4)."""
        if self.state is S.QUICK_STOP_ACTIVE and abs(velocity) < STANDSTILL_COUNTS:
            option = self.u(c.QUICK_STOP_OPTION, signed=True)
            if option in (1, 2, 3, 4):
                self.state = S.SWITCH_ON_DISABLED

    # ------------------------------------------------------------------ NMT
    @property
    def nmt_operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    def on_nmt(self, data: bytes) -> None:
        if len(data) < 2 or data[1] not in (0, self.node_id):
            return
        cmd = data[0]
        if cmd in (c.NMT_RESET_NODE, c.NMT_RESET_COMMUNICATION):
            self.boot(reset_application=cmd == c.NMT_RESET_NODE)
            return
        self.node.nmt.on_command(0, data, 0.0)

    def boot(self, reset_application: bool = True) -> None:
        """Power-on / reset: defaults back, boot-up message, pre-operational."""
        self.node.nmt.stop_heartbeat()
        keep = {} if reset_application else self.node.data_store
        self.node.data_store = {k: v for k, v in keep.items() if not 0x1000 <= k <= 0x1FFF}
        self._od_cache.clear()
        if reset_application:
            self.state = S.SWITCH_ON_DISABLED
            self.target_velocity = 0
            self.controlword = 0
        self._maps_dirty = True
        self._host_hb_last = None
        self._latched = None
        self.node.nmt._state = 0
        self.node.network.send_message(c.HEARTBEAT_BASE + self.node_id, b"\x00")
        self.node.nmt._state = 127
        hb = self.u(c.PRODUCER_HEARTBEAT)
        if hb:
            self.node.nmt.start_heartbeat(hb)

    # ------------------------------------------------------------------ heartbeat consumer
    def on_heartbeat(self, producer: int, now: float) -> None:
        """A heartbeat of node `producer` (0x700 + producer). CiA 301: a consumer entry with
        node ID 0 (or time 0) is unused, so such an entry watches nothing, as on a real drive
        (a heartbeat on 0x700 arms no watchdog)."""
        entry = self.u(c.CONSUMER_HEARTBEAT, 1)
        node = (entry >> 16) & 0x7F
        if entry & 0xFFFF and node != 0 and node == producer:
            self._host_hb_last = now

    @property
    def host_heartbeat_armed(self) -> bool:
        """Whether the consumer watches the host (armed by its first heartbeat)."""
        return self._host_hb_last is not None

    def host_heartbeat_deadline(self) -> float | None:
        """When the armed consumer finds the host silent (s; None: it watches nothing):
        `check_host_heartbeat` reports the loss at the first call after it."""
        if self._host_hb_last is None:
            return None
        timeout = (self.u(c.CONSUMER_HEARTBEAT, 1) & 0xFFFF) / 1000.0
        return self._host_hb_last + timeout if timeout > 0 else None

    def check_host_heartbeat(self, now: float) -> HeartbeatLoss | None:
        """CiA 301 consumer: armed by the first heartbeat, fires once per silence (EMCY
        0x8130, then the drive's reaction, `_react_to_host_loss`)."""
        if self._host_hb_last is None:
            return None
        timeout = (self.u(c.CONSUMER_HEARTBEAT, 1) & 0xFFFF) / 1000.0
        deadline = self._host_hb_last + timeout
        if timeout <= 0 or now <= deadline:
            return None
        last, self._host_hb_last = self._host_hb_last, None
        if not self._host_loss_event_enabled():
            logger.warning("node %d: host heartbeat lost, no event configured", self.node_id)
            return None
        self.emcy(c.EMCY_HEARTBEAT_LOST, 0x11)
        self._react_to_host_loss()
        loss = HeartbeatLoss(last, deadline, now, self.state)
        self.heartbeat_losses.append(loss)
        logger.warning("node %d: host heartbeat lost, %s", self.node_id, self.state.value)
        return loss

    def _host_loss_event_enabled(self) -> bool:
        """Whether the consumer's timeout raises the EMCY and the reaction (CiA 402: always)."""
        return True

    def _react_to_host_loss(self) -> None:
        """CiA 402: the abort connection option code 0x6007 (1 fault, 2 disable, 3 quick stop)."""
        option = self.u(c.ABORT_CONNECTION_OPTION, signed=True)
        if option == 1:
            self.state = S.FAULT
            self.error_code = c.EMCY_HEARTBEAT_LOST
        elif option == 2:
            self.apply_controlword(c.Controlword.DISABLE_VOLTAGE)
        elif option == 3:
            self.apply_controlword(c.Controlword.QUICK_STOP)

    # ------------------------------------------------------------------ PDOs
    def _parse_maps(self) -> None:
        self._rpdos = [self._parse(c.RPDO_COMM + k, c.RPDO_MAP + k) for k in range(4)]
        self._event_tpdos = [_EventTpdo() for _ in range(4)]
        self._tpdos = [self._parse(c.TPDO_COMM + k, c.TPDO_MAP + k) for k in range(4)]
        # the synchronous TPDOs (valid, type 1..240): COB-ID, every n-th SYNC, pack, getters
        self._sync_tpdos = [
            (p.cob_id & 0x7FF, p.transmission, p.codec.pack, p.getters)
            for p in self._tpdos
            if not p.cob_id & c.COB_ID_INVALID and 1 <= p.transmission <= 240
        ]
        self._maps_dirty = False

    def _parse(self, comm: int, mapping: int) -> PdoMap:
        cob = self.u(comm, 1)
        objects, fmt = [], "<"
        for sub in range(1, self.u(mapping, 0) + 1):
            entry = self.u(mapping, sub)
            index, subindex, bits = entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF
            var = self.node.object_dictionary.get_variable(index, subindex)
            code = _FMT.get((int(var.data_type or 0), bits)) if var is not None else None
            if code is None:
                logger.warning("node %d: cannot map 0x%08X", self.node_id, entry)
                cob |= c.COB_ID_INVALID
                break
            objects.append((index, subindex))
            fmt += code
        getters = tuple(self._getter(i, s) for i, s in objects)
        return PdoMap(cob, self.u(comm, 2), tuple(objects), struct.Struct(fmt), getters)

    def _live_getters(self) -> dict[int, Callable[[], int]]:
        """The live objects' values (what `_on_read` answers), one callable each."""
        return {
            c.STATUSWORD: self.statusword,
            c.VELOCITY_DEMAND: lambda: self.velocity_demand,
            c.POSITION_ACTUAL: lambda: self.position,
            c.VELOCITY_ACTUAL: lambda: self.velocity,
            c.ERROR_CODE: lambda: self.error_code,
            c.ERROR_REGISTER: lambda: 0x01 if self.state is S.FAULT else 0,
            c.MODES_OF_OPERATION_DISPLAY: lambda: self.u(c.MODES_OF_OPERATION, signed=True),
        }

    def _getter(self, index: int, sub: int) -> Callable[[], int]:
        """What `_value(index, sub)` reads, bound once at mapping time."""
        if index in self.LIVE_OBJECTS:
            live = self._live_getters().get(index)
            return live if live is not None else lambda: self._value(index, sub)
        var = self.node.object_dictionary.get_variable(index, sub)
        if var is None:
            return lambda: 0
        signed = var.data_type in _SIGNED_TYPES
        return lambda: self.u(index, sub, signed=signed)

    def rpdo_cob_ids(self) -> dict[int, int]:
        if self._maps_dirty:
            self._parse_maps()
        return {p.cob_id: k for k, p in enumerate(self._rpdos) if not p.cob_id & c.COB_ID_INVALID}

    def rpdo_latched(self, k: int) -> bool:
        """Whether RPDO k's data wait for the next SYNC (synchronous, type 0..240)."""
        if self._maps_dirty:
            self._parse_maps()
        return self._rpdos[k].transmission <= 240

    def wants_ticks(self) -> bool:
        """Whether the drive needs the simulator's periodic tick: its event-driven TPDOs
        (type 254/255) watch their data, or a quick stop runs down to standstill."""
        if self.state is S.QUICK_STOP_ACTIVE:
            return True
        if not self.nmt_operational:
            return False
        if self._maps_dirty:
            self._parse_maps()
        return any(not p.cob_id & c.COB_ID_INVALID and p.transmission >= 254 for p in self._tpdos)

    def on_rpdo(self, k: int, data: bytes) -> None:
        if self._maps_dirty:
            self._parse_maps()
        pdo = self._rpdos[k]
        if len(data) < pdo.codec.size or not self.nmt_operational:
            return
        values = [
            (i, s, v) for (i, s), v in zip(pdo.objects, pdo.codec.unpack_from(data), strict=True)
        ]
        if pdo.transmission <= 240:
            self._latched = (self._latched or []) + values  # applied at the next SYNC
        else:
            self._apply(values)

    def _apply(self, values: list[tuple[int, int, int]]) -> None:
        for index, sub, value in values:
            if index == c.CONTROLWORD:
                self.apply_controlword(value)
            elif index == c.TARGET_VELOCITY:
                self.target_velocity = value
            else:
                var = self.node.object_dictionary.get_variable(index, sub)
                if var is not None:
                    self.node.data_store.setdefault(index, {})[sub] = var.encode_raw(value)
                    self._od_cache.clear()

    def on_sync(self) -> list[tuple[int, bytes]]:
        """SYNC: the TPDO frames (inputs sampled now), then the latched RPDO data applied."""
        if self._maps_dirty:
            self._parse_maps()
        self.sync_count += 1
        count = self.sync_count
        frames = []
        if self.nmt_operational:
            for cob_id, every, pack, getters in self._sync_tpdos:
                if not count % every:
                    frames.append((cob_id, pack(*[get() for get in getters])))
        if self._latched:
            latched, self._latched = self._latched, None
            self._apply(latched)
        return frames

    def event_tpdos(self, now: float) -> list[tuple[int, bytes]]:
        """Event-driven TPDOs (transmission type 254/255) due at `now` (s).

        One goes out when its data changed and its inhibit time (sub 3, 100 us) has passed
        since it last went out, or when its event timer (sub 5, ms, 0 = off) expires.
        """
        if not self.nmt_operational:
            return []
        if self._maps_dirty:
            self._parse_maps()
        frames = []
        for k, pdo in enumerate(self._tpdos):
            if pdo.cob_id & c.COB_ID_INVALID or pdo.transmission < 254:
                continue
            last = self._event_tpdos[k]
            inhibit = self.u(c.TPDO_COMM + k, 3) * 1e-4
            timer = self.u(c.TPDO_COMM + k, 5) * 1e-3
            data = pdo.codec.pack(*[get() for get in pdo.getters])
            changed = data != last.data and now - last.sent_at >= inhibit
            expired = timer > 0 and now - last.sent_at >= timer
            if changed or expired:
                self._event_tpdos[k] = _EventTpdo(data, now)
                frames.append((pdo.cob_id & 0x7FF, data))
        return frames

    def _value(self, index: int, sub: int) -> int:
        if index in _LIVE:
            value = self._on_read(index, sub, None)
            return 0 if value is None else value
        var = self.node.object_dictionary.get_variable(index, sub)
        return int(var.decode_raw(self.node.get_data(index, sub))) if var is not None else 0
