"""One emulated Elmo Harmonica: the binary interpreter on RPDO2/TPDO2 beside CANopen SDO/NMT.

What the host (`hw.elmo`) uses is emulated: SDO (heartbeat producer 0x1017, TPDO1 mapping to
0x6064/0x6069, the watchdog 0x1016/0x6007/0x1029), NMT, TPDO1 on SYNC, and the interpreter
(MO, UM, PM, AC, DC, SD, JV, BG, ST, PX, VX, HM[1..5], XM[1..2], SR, MF, EC) with the replies of
`hw.elmo_codec`. The incremental encoder counts from 0 at power-on; the homing switch sits on
DIN1 at `switch_counts` (motor counts, true frame, once per `counts_per_turn`) and, when HM is
armed on event 9, loads HM[2] into PX at the exact switch position.

Failures: `fail_drive(DriveErrorCode)` (SR bit 0 + code), `fail_motor(MotorFailure)` (SR bit 6,
MF bits); both switch the motor off and persist while `fault_condition` is set (MO=1 is refused
until the simulator clears it). `enter_fault(code)` maps the simulator's CiA 402 style fault
codes onto these (see `FAULT_OF_CODE`), so `--fault fault:N=0x...` works with either protocol.
The host watchdog: when the host heartbeat (0x1016 sub 1, a node ID other than 0) stops and
the heartbeat event is enabled (0x2F21 bit 3), the drive sends EMCY 0x8130, switches the motor
off (0x6007 = 1..3) and goes to NMT stopped (0x1029 sub 1 = 2).

Not thread-safe by itself: `sim_backend.sim.SimUndercarriage` calls it under one lock.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import canopen
from canopen import objectdictionary as odm
from canopen.objectdictionary import ODArray

from hw import cia402_codec as c
from hw import elmo_codec as e
from hw.cia402_codec import Cia402State as S
from hw.elmo_codec import DriveErrorCode, InterpreterError, MotorFailure
from sim_backend.drive import EmulatedDrive
from sim_backend.od import _var

logger = logging.getLogger(__name__)

#: The simulator's fault codes (CiA 402 EMCY style) -> the Harmonica failure they stand for.
FAULT_OF_CODE: dict[int, DriveErrorCode | MotorFailure] = {
    0x3220: DriveErrorCode.UNDER_VOLTAGE,
    0x3210: DriveErrorCode.OVER_VOLTAGE,
    0x2320: DriveErrorCode.SHORT_CIRCUIT,
    0x4310: DriveErrorCode.OVER_TEMPERATURE,
    0x2310: MotorFailure.PEAK_CURRENT,
    0x7300: MotorFailure.FEEDBACK_LOSS,
    0x8400: MotorFailure.SPEED_TRACKING,
    0x8611: MotorFailure.POSITION_TRACKING,
    0x8500: MotorFailure.SPEED_LIMIT,
    0x7121: MotorFailure.MOTOR_STUCK,
}
#: Deceleration (counts/s^2) of a motor switched off (MO=0): the brake.
BRAKE_DECEL = 1e7
_WRAP = 2**32


def _wrap32(value: int) -> int:
    return ((value + 2**31) % _WRAP) - 2**31


class ElmoDrive(EmulatedDrive):
    """An Elmo Harmonica on `network` with `node_id`; motion is read out by the simulator.

    switch_counts: where DIN1 (the homing switch) closes, motor counts in the simulator's
    absolute frame (None: no switch, a drive motor); counts_per_turn: motor counts per
    steering turn (the switch closes once per turn); switch_width: motor counts (signed) over
    which DIN1 stays closed beyond switch_counts, in the search direction. The event is the
    switch passed; armed while DIN1 is already closed, the drive takes the event at once,
    where it stands (the wrong place: why the host turns before it arms).
    """

    def __init__(
        self,
        node_id: int,
        network: canopen.Network,
        *,
        switch_counts: float | None = None,
        counts_per_turn: float = 0.0,
        switch_width: float = 0.0,
    ):
        self._raw: int | None = None
        self._abs = 0
        self._shift = 0
        self._zero_pending = True
        self.drive_error: DriveErrorCode | None = None
        self.mf = 0
        self.switch_counts = switch_counts
        self.counts_per_turn = counts_per_turn
        self.switch_width = switch_width
        super().__init__(node_id, network)
        od = self.node.object_dictionary
        od.add_object(
            _var(
                "Velocity sensor actual value", e.VELOCITY_SENSOR_ACTUAL, 0, odm.INTEGER32, "ro", 0
            )
        )
        arr = ODArray("Error behaviour", e.ERROR_BEHAVIOUR)
        arr.add_member(_var("Number of entries", e.ERROR_BEHAVIOUR, 0, odm.UNSIGNED8, "ro", 1))
        arr.add_member(_var("Communication error", e.ERROR_BEHAVIOUR, 1, odm.UNSIGNED8, "rw", 0))
        od.add_object(arr)
        od.add_object(_var("Emergency events", e.EMERGENCY_EVENTS, 0, odm.UNSIGNED32, "rw", 0))
        self._reset_interpreter()
        self._zero_pending = True
        self.current_limit = False
        self.commands: list[e.InterpreterFrame] = []
        self.homing_events: list[int] = []

    def _reset_interpreter(self) -> None:
        self.mo = 0
        self.um = int(e.UnitMode.SINGLE_POSITION)
        self.pm = 0
        self.ac = 1_000_000
        self.dc = 1_000_000
        self.sd = 10_000_000
        self.jv = 0
        self.target = 0
        self.hm = [0] * 6
        self.xm = [0, 0, 0]
        self.ec = 0
        self._sync_state()

    # ------------------------------------------------------------------ encoder
    @property
    def position(self) -> int:
        """PX: what the drive reports (counts, int32)."""
        return _wrap32(self._abs + self._shift)

    @position.setter
    def position(self, raw: int) -> None:
        """The simulator's encoder reading (absolute frame, int32-wrapped)."""
        raw = int(raw)
        if self._raw is None:
            prev = self._abs = raw
        else:
            prev = self._abs
            self._abs += _wrap32(raw - self._raw)
        self._raw = raw
        if self._zero_pending:  # incremental encoder: 0 at power-on
            self._shift = -self._abs
            self._zero_pending = False
        self._check_switch(prev, self._abs)

    def _check_switch(self, a: int, b: int) -> None:
        """DIN1 between encoder readings a -> b (absolute counts): the homing event."""
        if self.switch_counts is None or self.counts_per_turn <= 0 or a == b:
            return
        if self.hm[e.HomingIndex.ARM] != 1 or self.hm[e.HomingIndex.EVENT] != e.HOMING_EVENT_DIN1:
            return
        s, t = self.switch_counts, self.counts_per_turn
        qa, qb = (a - s) // t, (b - s) // t
        if qa == qb:
            return
        at = s + (qb if b > a else qa) * t  # the switch position passed
        self.hm[e.HomingIndex.ARM] = 0
        if self.hm[e.HomingIndex.MODE] == e.HOMING_MODE_ABSOLUTE:
            self._shift = self.hm[e.HomingIndex.ABSOLUTE] - round(at)
        else:
            self._shift += self.hm[e.HomingIndex.ABSOLUTE]
        if self.hm[e.HomingIndex.AFTER] != e.HOMING_AFTER_NOTHING:
            self.target = 0
        self.homing_events.append(round(at))
        logger.info("node %d: homing event at %d counts", self.node_id, round(at))

    def din1_closed(self) -> bool:
        """Whether the homing switch is closed now (inside its width past the switch)."""
        if self.switch_counts is None or self.counts_per_turn <= 0 or not self.switch_width:
            return False
        t, w = self.counts_per_turn, self.switch_width
        beyond = self._abs - self.switch_counts if w > 0 else self.switch_counts - self._abs
        past = beyond % t
        return 0 < past < abs(w)

    def _arm_homing(self) -> None:
        """HM[1] = 1: on a closed switch the event happens now, at the current position."""
        if self.hm[e.HomingIndex.EVENT] != e.HOMING_EVENT_DIN1 or not self.din1_closed():
            return
        self.hm[e.HomingIndex.ARM] = 0
        if self.hm[e.HomingIndex.MODE] == e.HOMING_MODE_ABSOLUTE:
            self._shift = self.hm[e.HomingIndex.ABSOLUTE] - self._abs
        else:
            self._shift += self.hm[e.HomingIndex.ABSOLUTE]
        self.homing_events.append(self._abs)
        logger.info("node %d: armed on the closed switch: event at %d", self.node_id, self._abs)

    LIVE_OBJECTS = EmulatedDrive.LIVE_OBJECTS | {e.VELOCITY_SENSOR_ACTUAL}

    def _on_read(self, index: int, subindex: int, od: object) -> int | None:
        if index == e.VELOCITY_SENSOR_ACTUAL:
            return self.velocity
        return super()._on_read(index, subindex, od)

    def _live_getters(self) -> dict[int, Callable[[], int]]:
        return {**super()._live_getters(), e.VELOCITY_SENSOR_ACTUAL: lambda: self.velocity}

    def _value(self, index: int, sub: int) -> int:
        if index == e.VELOCITY_SENSOR_ACTUAL:
            return self.velocity
        return super()._value(index, sub)

    # ------------------------------------------------------------------ interpreter
    def rpdo_cob_ids(self) -> dict[int, int]:
        return {e.RPDO2_BASE + self.node_id: 1}

    def rpdo_latched(self, k: int) -> bool:
        """The interpreter executes each command at once (and answers it)."""
        return False

    def on_rpdo(self, k: int, data: bytes) -> None:
        if not self.nmt_operational:
            return
        try:
            frame = e.decode(bytes(data))
        except ValueError as err:
            logger.warning("node %d: ignored interpreter frame: %s", self.node_id, err)
            return
        self.commands.append(frame)
        if len(self.commands) > 4096:
            del self.commands[:2048]
        reply = self.interpret(frame)
        self.node.network.send_message(e.TPDO2_BASE + self.node_id, reply)

    def interpret(self, f: e.InterpreterFrame) -> bytes:
        """One command -> the reply frame (echo, value, or error)."""
        cmd, idx, val = f.command, f.index, f.value

        def fail(code: InterpreterError) -> bytes:
            self.ec = int(code)
            return e.pack_reply(cmd, idx, int(code), error=True)

        if cmd not in e.KNOWN_COMMANDS:
            return fail(InterpreterError.BAD_COMMAND)
        if cmd in e.EXECUTE_COMMANDS:
            if val is not None:
                return fail(InterpreterError.BAD_INDEX)
            if cmd == "BG":
                if not self.mo:
                    return fail(InterpreterError.MOTOR_MUST_BE_ON)
                if self.um != e.UnitMode.SPEED:
                    return fail(InterpreterError.NOT_IN_THIS_UNIT_MODE)
                self.target = self.jv
            else:
                self.target = 0
            return e.pack_reply(cmd, idx, None)
        if val is None:
            value = self._get(cmd, idx)
            return (
                fail(InterpreterError.BAD_INDEX) if value is None else e.pack_reply(cmd, idx, value)
            )
        code = self._set(cmd, idx, val)
        return fail(code) if code is not None else e.pack_reply(cmd, idx, val)

    def _get(self, cmd: str, idx: int) -> int | None:
        if cmd == "HM":
            return self.hm[idx] if 1 <= idx <= 5 else None
        if cmd == "XM":
            return self.xm[idx] if idx in (1, 2) else None
        if idx != 0:
            return None
        values = {
            "MO": self.mo,
            "UM": self.um,
            "PM": self.pm,
            "AC": self.ac,
            "DC": self.dc,
            "SD": self.sd,
            "JV": self.jv,
            "SR": self.sr(),
            "MF": self.mf,
            "PX": self.position,
            "VX": self.velocity,
            "EC": self.ec,
        }
        return values.get(cmd)

    def _set(self, cmd: str, idx: int, val: int) -> InterpreterError | None:
        if cmd == "HM":
            if not 1 <= idx <= 5:
                return InterpreterError.BAD_INDEX
            self.hm[idx] = val
            if idx == e.HomingIndex.ARM and val == 1:
                self._arm_homing()
            return None
        if cmd == "XM":  # stored; the modulo counting itself is not emulated (15000 turns)
            if idx not in (1, 2):
                return InterpreterError.BAD_INDEX
            if self.mo:
                return InterpreterError.MOTOR_MUST_BE_OFF
            self.xm[idx] = val
            return None
        if idx != 0 or cmd in ("SR", "MF", "VX", "EC"):
            return InterpreterError.BAD_INDEX
        if cmd == "MO":
            if val not in (0, 1):
                return InterpreterError.OPERAND_OUT_OF_RANGE
            if val == 1:
                if self.fault_condition:
                    return InterpreterError.MOTOR_COULD_NOT_START
                self.drive_error, self.mf = None, 0  # the cause is gone: MO=1 clears them
            self.mo, self.target = val, 0
        elif cmd == "UM":
            if self.mo:
                return InterpreterError.MOTOR_MUST_BE_OFF
            if val not in [int(u) for u in e.UnitMode]:
                return InterpreterError.BAD_UNIT_MODE
            self.um = val
        elif cmd == "PM":
            self.pm = val
        elif cmd in ("AC", "DC", "SD"):
            if val <= 0:
                return InterpreterError.OPERAND_OUT_OF_RANGE
            setattr(self, cmd.lower(), val)
        elif cmd == "JV":
            self.jv = val
        elif cmd == "PX":
            self._shift = val - self._abs
        self._sync_state()
        return None

    def sr(self) -> int:
        return e.encode_sr(
            motor_on=bool(self.mo),
            drive_error=self.drive_error,
            failure_latched=self.mf != 0,
            current_limit=self.current_limit,
        )

    def _sync_state(self) -> None:
        """The CiA 402 view the simulator's `drive_states()` reports."""
        if self.drive_error is not None or self.mf:
            self.state = S.FAULT
        else:
            self.state = S.OPERATION_ENABLED if self.mo else S.SWITCH_ON_DISABLED

    # ------------------------------------------------------------------ failures
    def fail_drive(self, code: DriveErrorCode) -> None:
        """A drive error (SR bit 0, kind `code`): motor off until the cause is cleared."""
        self.fault_condition = True
        self.drive_error = DriveErrorCode(code)
        self.mo, self.target = 0, 0
        self._sync_state()
        logger.warning("node %d: drive error %s", self.node_id, self.drive_error.name)

    def fail_motor(self, failure: MotorFailure) -> None:
        """A motor failure (MF bits, SR bit 6 latched): motor off until the cause is cleared."""
        self.fault_condition = True
        self.mf |= int(failure)
        self.mo, self.target = 0, 0
        self._sync_state()
        logger.warning("node %d: motor failure %s", self.node_id, e.describe_mf(self.mf))

    def enter_fault(self, code: int, data: bytes = b"") -> None:
        """The simulator's fault injection (`FaultKind.FAULT`): `code` via FAULT_OF_CODE;
        an unknown code counts as "motor stuck"."""
        what = FAULT_OF_CODE.get(int(code), MotorFailure.MOTOR_STUCK)
        if isinstance(what, DriveErrorCode):
            self.fail_drive(what)
        else:
            self.fail_motor(what)

    # ------------------------------------------------------------------ motion
    def motion(self) -> tuple[float, float]:
        """(target velocity counts/s, ramp counts/s^2) the drive demands of its motor now."""
        if not self.mo:
            return 0.0, BRAKE_DECEL
        target = float(self.target)
        accelerating = abs(target) > abs(self.velocity) and target * self.velocity >= 0
        return target, float(self.ac if accelerating else self.dc)

    def after_physics(self, velocity: float) -> None:
        return None

    # ------------------------------------------------------------------ NMT, watchdog
    def boot(self, reset_application: bool = True) -> None:
        super().boot(reset_application)
        if reset_application:
            self._reset_interpreter()
            self.drive_error, self.mf = None, 0
            self._zero_pending = True
            self._sync_state()

    def _host_loss_event_enabled(self) -> bool:
        """0x2F21 bit 3 (the heartbeat event): without it, no EMCY and no reaction (the
        conservative reading of Elmo's emergency-events object)."""
        return bool(self.u(e.EMERGENCY_EVENTS) & e.EMERGENCY_EVENT_HEARTBEAT)

    def _react_to_host_loss(self) -> None:
        """The Harmonica on the host's silence: motor off (0x6007 = 1..3), NMT stopped
        (0x1029:1 = 2); the consumer itself is EmulatedDrive's."""
        if self.u(c.ABORT_CONNECTION_OPTION, signed=True) in (1, 2, 3):
            self.mo, self.target = 0, 0
            self._sync_state()
        if self.u(e.ERROR_BEHAVIOUR, 1) == e.ERROR_BEHAVIOUR_STOPPED:
            self.node.nmt.on_command(0, bytes([c.NMT_STOP, self.node_id]), 0.0)
