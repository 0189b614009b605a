"""Elmo Harmonica drives (Care-O-bot 3): CANopen SDO/NMT set-up, the binary interpreter on PDOs.

Per node n: SDO configures the heartbeat producer (0x1017), TPDO1 0x180+n (position 0x6064 +
velocity 0x6069, on every SYNC) and the watchdog (0x1016 sub 1 = host node << 16 | ms,
0x6007 = 3, 0x1029 sub 1 = 2); NMT start all (``01 00``); then the binary interpreter on RPDO2
0x300+n (replies TPDO2 0x280+n, `hw.elmo_codec`): MO=0, UM=2, PM=1, AC, DC, MO=1 and, if
configured, the steering homing. Each cycle: JV=counts/s and BG per motor, SR (or MF) queries
round-robin (`status_polls_per_cycle`), one SYNC and the host heartbeat.

The CANopen plumbing (canopen SDO client, heartbeats, EMCY, TPDO1 unwrapping, malformed-frame
filter, host keep-alive while blocking) is `hw.cia402.Cia402Protocol`'s; what differs is here.
State: the latest SR decides `MotorState` (drive error or latched failure: FAULT, motor on:
ENABLED, else DISABLED); a latched failure shows as FAULT once MF has been read, so that the
fault report names the failure. Every TPDO1 and every interpreter reply counts as the drive's
status answer (the driver's freshness check needs one per SYNC).
"""

from __future__ import annotations

import functools
import logging
import math
import struct
import time
from collections.abc import Callable

import numpy as np

from hw import cia402_codec as c
from hw import elmo_codec as e
from hw.cia402 import Cia402Protocol
from hw.config import ElmoConfig, HwConfig
from hw.pacing import Deadlines
from hw.protocol import ClockFn, CycleTemplate, IntArray, SendFn
from hw.types import MotorState
from ppf_driver.core import drive_rates_from_rolling
from ppf_driver.errors import BusError, ConfigError, DriveError

logger = logging.getLogger(__name__)

_POLL_S = 0.001
#: Period of the cycles the protocol runs itself (homing), s.
HOMING_PERIOD_S = 0.01
#: How long a homing cycle waits for the TPDO1 answers to its SYNC, s.
HOMING_ANSWER_TIMEOUT_S = 1.0
#: Cycles at zero steering rate before the dead band is checked again to end the homing.
SETTLE_CYCLES = 3
#: Pause after MO=0 and after MO=1 before the next command (s): the reference's 20 ms.
MOTOR_SETTLE_S = 0.02
#: Start-up waits this long (s) for the echo of PX=0, the one set whose reply it requires
#: (the reference: 300 tries 10 ms apart); the other sets' echoes are optional.
PX_ECHO_TIMEOUT_S = 3.0
#: TPDO1 mapping: position actual (i32), velocity sensor actual (i32).
TPDO1_MAPPING = ((c.POSITION_ACTUAL, 0, 32), (e.VELOCITY_SENSOR_ACTUAL, 0, 32))
_BG = e.pack_execute("BG")
_SR_QUERY = e.pack_query("SR")
_MF_QUERY = e.pack_query("MF")
#: JV[0] = value, packed without pack_set's checks (the driver's counts are int32-clipped
#: by max_velocity); the same bytes as e.pack_set("JV", value).
_JV = struct.Struct("<2sHi")
_JV_VALUE_AT = struct.calcsize("<2sH")


class ElmoProtocol(Cia402Protocol):
    """Elmo Harmonica velocity control of all motors; see `hw.protocol.DriveProtocol`."""

    #: TPDO1 (position and velocity) is also the drive's status answer to the SYNC: whether
    #: or not the drive echoes set commands, the answer to every SYNC is supervised.
    TPDO1_ANSWERS_STATUS = True

    def __init__(self, config: HwConfig, send: SendFn, clock: ClockFn = time.monotonic):
        if config.drives.elmo is None:
            raise ConfigError(f"{config.source}: drives.protocol is not 'elmo'")
        super().__init__(config, send, clock)
        self.elmo: ElmoConfig = config.drives.elmo
        n = len(self.motors)
        m = config.num_wheels
        self._cmd_ids = [e.RPDO2_BASE + mc.node_id for mc in self.motors]
        self._sr_polls = [(cob, _SR_QUERY) for cob in self._cmd_ids]  # (no tuple per cycle)
        self._sr: list[e.StatusRegister | None] = [None] * n
        self._mf: list[int | None] = [None] * n
        self._mf_wanted: set[int] = set()
        self._motor_state = [MotorState.UNKNOWN] * n
        self._replies: list[dict[tuple[str, int], tuple[int, bytes]]] = [{} for _ in range(n)]
        self._reply_seq = 0
        self._last_error: list[e.InterpreterFrame | None] = [None] * n
        self._booted = [False] * n
        self._poll_next = 0
        self._decel = self.elmo.steer_deceleration + self.elmo.drive_deceleration
        self._cpr = np.array([mc.counts_per_rad for mc in self.motors])
        self._vmax = np.array([mc.max_velocity for mc in self.motors])
        #: Interpreter replies with the error flag set, total.
        self.interpreter_errors = 0
        #: Steering modules homed since start (W1..WM).
        self.homed = [False] * m
        self.homing_s = 0.0
        self._homing_base = np.zeros(n, dtype=np.int64)
        self._homing_syncs = 0
        self._after_motor_on: dict[int, Callable[[], None]] = {}
        gear = np.concatenate([config.motors.steer_gear, config.motors.drive_gear])
        try:
            self._position_range = [
                e.position_range(mc.counts_per_rev * float(g))
                for mc, g in zip(self.motors, gear, strict=True)
            ]
        except ValueError as err:
            raise ConfigError(f"{config.source}: {err}") from err

    # ------------------------------------------------------------------ receive
    def _on_tpdo2(self, i: int, can_id: int, data: bytes, timestamp: float) -> None:
        data = bytes(data)
        try:
            command, index, value, error = e.split(data)
        except ValueError as err:
            self._count_malformed(can_id, data, str(err))
            return
        # a reply is kept as its bytes (decoded when read, `_reply`): most are echoes of the
        # cycle's JV and BG that nobody reads
        frame: e.InterpreterFrame | None = None
        with self._lock:
            self._reply_seq += 1
            self._replies[i][(command, index)] = (self._reply_seq, data)
            self._status_count_mv[i] += 1
            if error:
                frame = e.InterpreterFrame(command, index, value, error)
                self.interpreter_errors += 1
                self._last_error[i] = frame
            elif command == "SR" and value is not None:
                sr = e.decode_sr(value)
                self._sr[i] = sr
                if sr.failure_latched and self._mf[i] is None:
                    self._mf_wanted.add(i)  # FAULT once MF tells which failure
                else:
                    self._motor_state[i] = e.motor_state(sr)
                if not sr.failure_latched:
                    self._mf[i] = None
            elif command == "MF" and value is not None:
                self._mf[i] = value
                self._mf_wanted.discard(i)
                sr_now = self._sr[i]
                if sr_now is not None:
                    self._motor_state[i] = e.motor_state(sr_now)
        if frame is not None:
            logger.warning("%s: %s", self._who(i), frame)

    def _reply(self, i: int, command: str, index: int) -> tuple[int, e.InterpreterFrame] | None:
        """Motor i's latest reply to (command, index): (reply number, frame); lock held."""
        got = self._replies[i].get((command, index))
        if got is None:
            return None
        return got[0], e.decode(got[1])

    def _on_heartbeat(self, i: int, state: int) -> None:
        super()._on_heartbeat(i, state)
        if state & 0x7F == c.NmtState.BOOT_UP:
            with self._lock:
                self._booted[i] = True

    # ------------------------------------------------------------------ cyclic
    def write_setpoints(self, velocity: IntArray, enable: bool) -> None:
        send = self.send
        values = velocity.tolist() if enable else [0] * len(self._cmd_ids)
        pack_jv = _JV.pack
        for cob, v in zip(self._cmd_ids, values, strict=True):
            try:
                jv = pack_jv(b"JV", 0, v)
            except struct.error:  # not an int32: pack_set says so
                jv = e.pack_set("JV", int(v))
            send(cob, jv)
            send(cob, _BG)
        self._poll_status()

    def _poll_status(self) -> None:
        """SR of the next motor(s) round-robin; MF instead for a motor with a latched failure."""
        for cob, query in self._status_polls():
            self.send(cob, query)

    def _status_polls(self) -> list[tuple[int, bytes]]:
        """The cycle's status_polls_per_cycle queries (round-robin state advanced)."""
        n = len(self.motors)
        polls = []
        for _ in range(self.elmo.status_polls_per_cycle):
            wanted = None
            if self._mf_wanted:  # (read without the lock: a set's truth is atomic)
                with self._lock:
                    wanted = min(self._mf_wanted) if self._mf_wanted else None
                    if wanted is not None:
                        self._mf_wanted.discard(wanted)
            if wanted is not None:
                polls.append((self._cmd_ids[wanted], _MF_QUERY))
            else:
                polls.append(self._sr_polls[self._poll_next])
                self._poll_next = (self._poll_next + 1) % n
        return polls

    def cycle_template(self) -> CycleTemplate:
        """JV (the set point; 0 when disabled) and BG per motor, the status polls (their
        frames from `_status_polls` each cycle), the SYNC, the host heartbeat: what
        `write_setpoints` and `sync` send."""
        if self._template is None:
            frames: list[tuple[int, bytes]] = []
            setpoints = []
            for cob in self._cmd_ids:
                setpoints.append((len(frames), _JV_VALUE_AT))
                frames += [(cob, _JV.pack(b"JV", 0, 0)), (cob, _BG)]
            k = self.elmo.status_polls_per_cycle
            polls = tuple(range(len(frames), len(frames) + k))
            frames += [(self._cmd_ids[0], _SR_QUERY)] * k
            frames += [(c.SYNC_COB_ID, self._sync_frame), (self._hb_id, self._hb_frame)]
            self._template = CycleTemplate(
                enabled=tuple(frames),
                disabled=tuple(frames),
                setpoints=tuple(setpoints),
                polls=polls,
                next_polls=self._status_polls if k else None,
            )
        return self._template

    def _motor_states(self) -> tuple[MotorState, ...]:
        """From the SR polls, not a statusword (called with the lock held)."""
        return tuple(self._motor_state)

    def describe(self, i: int) -> str:
        with self._lock:
            state, sr, mf = self._motor_state[i], self._sr[i], self._mf[i]
            nmt, err = self._nmt[i], self._last_error[i]
        parts = [state.value, "SR not read yet" if sr is None else str(sr)]
        if mf is not None:
            parts.append(e.describe_mf(mf))
        parts.append(f"NMT {nmt.name.lower()}")
        if err is not None:
            parts.append(f"last interpreter error {err}")
        return "; ".join(parts)

    # ------------------------------------------------------------------ interpreter exchange
    def _command(
        self, i: int, command: str, index: int, frame: bytes, timeout_s: float | None = None
    ) -> e.InterpreterFrame:
        """Send one interpreter frame to motor i and wait for its reply (sdo_timeout_s)."""
        with self.receive_hold():  # the reply promptly, also while the loop drains the bus
            return self._exchange(i, command, index, frame, timeout_s)

    def _exchange(
        self, i: int, command: str, index: int, frame: bytes, timeout_s: float | None
    ) -> e.InterpreterFrame:
        with self._lock:
            seq0 = self._reply_seq
        text = str(e.decode(frame))
        self.send(self._cmd_ids[i], frame)
        wait = self.config.drives.sdo_timeout_s if timeout_s is None else timeout_s
        until = self.clock() + wait
        while True:
            with self._lock:
                got = self._reply(i, command, index)
            if got is not None and got[0] > seq0:
                reply = got[1]
                if reply.error:
                    raise DriveError(f"{self._who(i)}: {text} refused: {reply}")
                return reply
            if self.clock() > until:
                raise DriveError(
                    f"{self._who(i)}: no interpreter reply to {text} on TPDO2 "
                    f"0x{e.TPDO2_BASE + self.motors[i].node_id:03X} within {wait} s"
                )
            self._keep_host_alive()
            time.sleep(_POLL_S)

    def set(self, i: int, command: str, value: int, index: int = 0) -> None:
        """``CMD[index] = value`` to motor i; DriveError on no reply or an error reply."""
        self._command(i, command, index, e.pack_set(command, value, index))

    def query(self, i: int, command: str, index: int = 0) -> int:
        """``CMD[index]?`` of motor i -> value."""
        reply = self._command(i, command, index, e.pack_query(command, index))
        if reply.value is None:
            raise DriveError(f"{self._who(i)}: {command}[{index}] reply carries no value")
        return reply.value

    def read_status(self, i: int) -> tuple[e.StatusRegister, int | None]:
        """SR (and MF when a failure is latched) of motor i, now; the state is updated."""
        sr = e.decode_sr(self.query(i, "SR"))
        mf = self.query(i, "MF") if sr.failure_latched else None
        with self._lock:
            self._sr[i], self._mf[i] = sr, mf
            self._mf_wanted.discard(i)
            self._motor_state[i] = e.motor_state(sr)
        return sr, mf

    # ------------------------------------------------------------------ start-up
    def start(self, deadline: float) -> None:
        self._watching = False
        self._keepalive = True
        try:
            n = len(self.motors)
            self._await_drives(deadline)  # the device type is not checked: not a CiA 402 drive
            for i in range(n):
                self._configure(i)
            self._nmt_start(list(range(n)), deadline)
            for i in range(n):
                self._setup_interpreter(i)
            for i in range(n):
                self._check_enabled(i, "after MO=1")
            self.homed = [False] * self.config.num_wheels
            if self.elmo.homing:
                self._home(list(range(self.config.num_wheels)), deadline)
            with self._lock:
                self._booted = [False] * n
            self._watching = True
        except BaseException:
            self._motors_off()  # a failed start leaves no motor powered
            raise
        finally:
            self._keepalive = False

    def _motors_off(self) -> None:
        """Best effort: MO=0 to every motor (no wait for the replies)."""
        for cob in self._cmd_ids:
            try:
                self.send(cob, e.pack_set("MO", 0))
            except BusError as err:
                logger.warning("MO=0: %s", err)

    def _configure(self, i: int) -> None:
        """SDO set-up of one drive: heartbeat producer, TPDO1 mapping, the watchdog."""
        mc, cfg = self.motors[i], self.config
        w = functools.partial(self._write, i)
        w(c.PRODUCER_HEARTBEAT, 0, "<H", mc.heartbeat_period_ms)
        self._map_pdo(i, c.TPDO_COMM, c.TPDO_MAP, e.TPDO1_BASE + mc.node_id, TPDO1_MAPPING)
        w(
            c.CONSUMER_HEARTBEAT,
            1,
            "<I",
            e.consumer_heartbeat_entry(cfg.bus.host_node_id, cfg.drives.host_heartbeat_timeout_ms),
        )
        w(c.ABORT_CONNECTION_OPTION, 0, "<h", e.ABORT_QUICK_STOP)
        w(e.ERROR_BEHAVIOUR, 1, "<B", e.ERROR_BEHAVIOUR_STOPPED)
        # the heartbeat event raises the EMCY (and the abort action): without it a Harmonica
        # may never react to the host's silence (CanDriveHarmonica::startWatchdog)
        w(e.EMERGENCY_EVENTS, 0, "<I", e.EMERGENCY_EVENT_HEARTBEAT)

    def _nmt_start(self, motors: list[int], deadline: float) -> None:
        """NMT start all (``01 00``); wait for each motor's heartbeat in operational."""
        with self._lock:
            seen = {i: int(self._hb_count[i]) for i in motors}
        self.send(c.NMT_COB_ID, e.NMT_START_ALL)
        pending = set(motors)
        while pending:
            with self._lock:
                pending = {
                    i
                    for i in pending
                    if not (self._hb_count[i] > seen[i] and self._nmt[i] is c.NmtState.OPERATIONAL)
                }
                last = {i: self._nmt[i] for i in pending}
            if pending and self.clock() > deadline:
                i = min(pending)
                raise DriveError(
                    f"{self._who(i)}: no heartbeat in NMT operational after NMT start all "
                    f"(last NMT state {last[i].name.lower()})"
                )
            if pending:
                self._keep_host_alive()
                time.sleep(_POLL_S)

    def _setup_interpreter(self, i: int, zero_position: bool = True) -> None:
        """Velocity mode as the reference starts it: MO=0, XM[2], XM[1] (the position
        counter's range), UM=2, PM=1, AC, DC, JV=0, PX=0 (zero_position; a recovery keeps a
        homed counter), then MO=1.

        The sets are not waited for one by one (a Harmonica need not echo them); only the
        echo of PX=0 is required (PX_ECHO_TIMEOUT_S): the interpreter answers in order, so
        once it is in, an error reply to any earlier set is too, and names that set (without
        PX=0 the SR answer of `_check_enabled` plays that part). MOTOR_SETTLE_S after MO=0 and
        MO=1; the caller then checks SR (motor on, no error).
        """
        mc = self.motors[i]
        with self._lock:
            seq0 = self._reply_seq
        self._post(i, "MO", 0)
        self._pause(MOTOR_SETTLE_S)
        high = self._position_range[i]
        posted = [
            self._post(i, "XM", high, e.PositionRange.HIGH),
            self._post(i, "XM", -high, e.PositionRange.LOW),
            self._post(i, "UM", int(e.UnitMode.SPEED)),
            self._post(i, "PM", 1),
            self._post(i, "AC", round(mc.acceleration)),
            self._post(i, "DC", round(self._decel[i])),
            self._post(i, "JV", 0),
        ]
        posted.insert(0, ("MO", 0, 0))
        if zero_position:
            self._command(i, "PX", 0, e.pack_set("PX", 0), timeout_s=PX_ECHO_TIMEOUT_S)
            self._raise_refused(i, posted, seq0)
            posted = []
        with self._lock:
            seq1 = self._reply_seq
        motor_on = self._post(i, "MO", 1)
        self._pause(MOTOR_SETTLE_S)

        def refused() -> None:
            self._raise_refused(i, [motor_on], seq1, detail=True)
            # the reply to MO=1 has replaced the one to MO=0 (same letters and index)
            self._raise_refused(i, [p for p in posted if p[0] != "MO"], seq0)

        self._after_motor_on[i] = refused

    def _post(self, i: int, command: str, value: int, index: int = 0) -> tuple[str, int, int]:
        """``CMD[index] = value`` to motor i, not waiting for an echo -> (command, index, value)."""
        self.send(self._cmd_ids[i], e.pack_set(command, value, index))
        self._keep_host_alive()
        return command, int(index), value

    def _pause(self, seconds: float) -> None:
        until = self.clock() + seconds
        while self.clock() < until:
            self._keep_host_alive()
            time.sleep(_POLL_S)

    def _raise_refused(
        self, i: int, sent: list[tuple[str, int, int]], seq0: int, *, detail: bool = False
    ) -> None:
        """DriveError when motor i answered one of `sent` (after reply number seq0) with an
        error reply (detail: with SR and MF in words)."""
        with self._lock:
            got = [self._reply(i, cmd, idx) for cmd, idx, _ in sent]
        for (cmd, idx, value), reply in zip(sent, got, strict=True):
            if reply is not None and reply[0] > seq0 and reply[1].error:
                what = f"{cmd}[{idx}]={value}" if idx else f"{cmd}={value}"
                text = f"{self._who(i)}: {what} refused: {reply[1]}"
                raise DriveError(f"{text}; {self._status_text(i)}" if detail else text)

    def _status_text(self, i: int) -> str:
        """SR and MF in words, best effort (for error messages)."""
        try:
            sr, mf = self.read_status(i)
        except DriveError as err:
            return f"status unknown ({err})"
        return str(sr) if mf is None else f"{sr}; {e.describe_mf(mf)}"

    def _check_enabled(self, i: int, when: str) -> None:
        sr, mf = self.read_status(i)
        refused = self._after_motor_on.pop(i, None)
        if refused is not None:
            refused()
        if sr.faulted or not sr.motor_on:
            why = str(sr) if mf is None else f"{sr}; {e.describe_mf(mf)}"
            raise DriveError(f"{self._who(i)}: motor not on {when}: {why}")

    # ------------------------------------------------------------------ homing
    def _home(self, wheels: list[int], deadline: float) -> None:
        """Steering homing of `wheels` (indices W1..WM = 0..M-1; the steer motor has index w).

        Set HM up (the per-robot offset on the homing input), turn the steers at homing_rate
        (drives counter-driven by the coupling factor, so the wheels do not roll) for
        homing_escape_s, arm HM, turn on until each drive reports the event (HM[1] back to 0),
        then a P-controller brings each steer's encoder angle to 0: the neutral heading.
        """
        el, m = self.elmo, self.config.num_wheels
        t0 = self.clock()
        until = min(deadline, t0 + el.homing_timeout_s)
        with self._lock:
            seq0 = self._reply_seq
            self._homing_base = self._pos_count.copy()
        self._homing_syncs = 0
        posted: dict[int, list[tuple[str, int, int]]] = {}
        for w in wheels:
            hm = functools.partial(self._post, w, "HM")
            posted[w] = [
                hm(0, e.HomingIndex.ARM),  # a homing left armed by an earlier run: off
                hm(el.homing_offsets[w], e.HomingIndex.ABSOLUTE),
                hm(el.homing_input, e.HomingIndex.EVENT),
                hm(e.HOMING_AFTER_NOTHING, e.HomingIndex.AFTER),
                hm(e.HOMING_MODE_ABSOLUTE, e.HomingIndex.MODE),
            ]
        searching = set(wheels)
        logger.info("homing steers %s at %.2f rad/s", [w + 1 for w in wheels], el.homing_rate)
        # every homing cycle on absolute deadlines of HOMING_PERIOD_S (hw/pacing.py)
        tick = Deadlines(HOMING_PERIOD_S, self.clock).wait
        try:
            # turn first, arm afterwards: a steer that starts on its switch leaves it, so the
            # event is the switch's edge in the search direction (CanCtrlPltfCOb3::initDrives)
            steer = np.zeros(m)
            steer[wheels] = el.homing_rate
            escape_until = self.clock() + el.homing_escape_s
            while self.clock() < escape_until:
                self._homing_cycle(steer)
                tick()
            for w in wheels:
                self._raise_refused(w, posted[w], seq0)
            with self._lock:
                armed_at = self._reply_seq  # replies before the arming do not count
            for w in wheels:
                posted[w] = [self._post(w, "HM", 1, e.HomingIndex.ARM)]
            while searching:
                steer = np.zeros(m)
                steer[sorted(searching)] = el.homing_rate
                self._homing_cycle(steer)
                for w in sorted(searching):
                    self.send(self._cmd_ids[w], e.pack_query("HM", e.HomingIndex.ARM))
                tick()
                for w in sorted(searching):
                    self._raise_refused(w, posted[w], armed_at)
                with self._lock:
                    for w in sorted(searching):
                        got = self._reply(w, "HM", int(e.HomingIndex.ARM))
                        if got and got[0] > armed_at and not got[1].error and got[1].value == 0:
                            searching.discard(w)
                            logger.info("%s: homing event", self._who(w))
                if searching and self.clock() > until:
                    w = min(searching)
                    raise DriveError(
                        f"{self._who(w)}: homing: no event on input HM[3]={el.homing_input} "
                        f"(HM[1] still armed) within {until - t0:.1f} s turning at "
                        f"{el.homing_rate} rad/s; check the homing switch and its wiring"
                    )
            # the TPDOs after the event carry the new position: let two SYNCs pass
            for _ in range(3):
                self._homing_cycle(np.zeros(m))
                tick()
            self._steer_to_zero(wheels, until, t0, tick)
        finally:
            for _ in range(2):
                self._homing_cycle(np.zeros(m))
        for w in wheels:
            self.homed[w] = True
        self.homing_s = self.clock() - t0
        logger.info("homing done in %.2f s", self.homing_s)

    def _steer_to_zero(
        self, wheels: list[int], until: float, t0: float, tick: Callable[[], float]
    ) -> None:
        """P-controller: rate = -gain * angle, but at most a third of the way to zero per cycle
        of the last cycle's duration (on a slow machine or bus the loop stays stable).

        Done only when every steer is in the dead band on answers taken after the steers were
        commanded to stand for SETTLE_CYCLES: a steer that passed through the band still
        turning, or kept turning while the host stalled or waited for a lost answer, is
        brought back instead of being left outside it.
        """
        el, m = self.elmo, self.config.num_wheels
        dt = HOMING_PERIOD_S
        while True:
            angle = self._steer_angles()
            rate = np.zeros(m)
            for w in wheels:
                if abs(angle[w]) >= el.homing_dead_band:
                    rate[w] = -math.copysign(
                        min(el.homing_gain * abs(angle[w]), abs(angle[w]) / (3.0 * dt)), angle[w]
                    )
            if not rate.any():
                for _ in range(SETTLE_CYCLES):
                    self._homing_cycle(np.zeros(m))
                    tick()
                settled = self._steer_angles()
                if all(abs(settled[w]) < el.homing_dead_band for w in wheels):
                    return
                logger.info(
                    "homing: steers %s left the dead band while stopping, correcting",
                    [w + 1 for w in wheels if abs(settled[w]) >= el.homing_dead_band],
                )
                dt = HOMING_PERIOD_S
                continue
            if self.clock() > until:
                w = max(wheels, key=lambda k: abs(angle[k]))
                raise DriveError(
                    f"{self._who(w)}: homing: steer still at {angle[w]:.3f} rad after "
                    f"{until - t0:.1f} s (dead band {el.homing_dead_band} rad)"
                )
            t_cycle = self.clock()
            fresh = self._homing_cycle(rate)
            tick()
            dt = max(HOMING_PERIOD_S, self.clock() - t_cycle)
            while not fresh and self.clock() <= until:  # stale positions: hold the steers
                fresh = self._homing_cycle(np.zeros(m))

    def _steer_angles(self) -> np.ndarray:
        m = self.config.num_wheels
        with self._lock:
            pos = self._pos.astype(np.float64) / self._cpr
        steer, _ = self.config.motors.wheel_from_motor(pos[:m], pos[m:])
        return np.asarray(steer)

    def _homing_cycle(self, steer_rate: np.ndarray) -> bool:
        """One cycle run by the protocol: the steers at `steer_rate` (wheel rad/s), the drives
        counter-driven (no rolling), one SYNC, the host heartbeat."""
        uc = self.config.undercarriage
        drive_rate = drive_rates_from_rolling(uc, np.zeros(len(steer_rate)), steer_rate)
        s, d = self.config.motors.motor_from_wheel(steer_rate, drive_rate)
        counts = np.clip(np.rint(np.concatenate([s, d]) * self._cpr), -self._vmax, self._vmax)
        self.write_setpoints(counts.astype(np.int64), True)
        self.sync()
        # the next step uses the answer to this SYNC (every SYNC of the homing answered, so no
        # backlog of older TPDOs counts): a P-controller acting on positions some cycles old
        # would overshoot on a slow machine (or bus)
        self._homing_syncs += 1
        until = self.clock() + HOMING_ANSWER_TIMEOUT_S
        while True:
            with self._lock:
                answered = self._pos_count - self._homing_base
                if np.all(answered >= self._homing_syncs):
                    return True
                if self.clock() > until:  # answers lost: count from here
                    self._homing_base = self._pos_count - self._homing_syncs
                    logger.warning("homing: TPDO1 answers missing, going on")
                    return False
            time.sleep(_POLL_S)

    # ------------------------------------------------------------------ recovery, shutdown
    # recover() is Cia402Protocol's (supervision off, host heartbeat kept alive, _recover()).
    def _recover(self, deadline: float) -> None:
        n = len(self.motors)
        with self._lock:
            booted = [i for i in range(n) if self._booted[i]]
            restart = [
                i for i in range(n) if self._nmt[i] is not c.NmtState.OPERATIONAL or self._booted[i]
            ]
            self._mf = [None] * n
            self._mf_wanted.clear()
        for i in restart:
            logger.info("%s: NMT %s, configuring it again", self._who(i), self._nmt[i].name)
            self.nodes[i].nmt.send_command(c.NMT_PRE_OPERATIONAL)
            self._configure(i)
        # NMT start all, and a fresh heartbeat in operational from every drive: what the host
        # last heard may be stale (a drive that was silent may have stopped on its watchdog)
        self._nmt_start(list(range(n)), deadline)
        for i in range(n):
            # a homed steer keeps its position counter; a rebooted drive counts from 0 anyway
            self._setup_interpreter(i, zero_position=i in booted)
        for i in range(n):
            self._check_enabled(i, "after the fault reset (MO=0, MO=1)")
        rehome = [i for i in booted if i < self.config.num_wheels]
        if rehome and self.elmo.homing:
            logger.warning("steers %s restarted: homing them again", [w + 1 for w in rehome])
            self._home(rehome, deadline)
        with self._lock:
            self._booted = [False] * n
        self._watching = True

    def shutdown(self, deadline: float) -> None:
        self._watching = False
        for i in range(len(self.motors)):
            try:
                self.send(self._cmd_ids[i], e.pack_set("MO", 0))
                self._write(i, c.CONSUMER_HEARTBEAT, 1, "<I", 0)
                self.nodes[i].nmt.send_command(c.NMT_PRE_OPERATIONAL)
            except (DriveError, BusError) as err:
                logger.warning("shutdown: %s", err)
