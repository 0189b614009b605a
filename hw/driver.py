"""The undercarriage driver: all 2M motor controllers of the base as one drive chain.

The service calls, each cycle of its own loop::

    meas = driver.measurements(now)               # reads the bus, latest wheel states
    driver.cycle(steer_rate, drive_rate, now)     # eight set points, one SYNC, host heartbeat

`measurements` starts the cycle (`poll`): on the loop thread (the one that calls `cycle`), in
cyclic operation, on a raw bus (SocketPairBus, SocketCAN), it handles what the socket holds
itself, with the receive thread parked (`hw.frame_io`: no thread wake-up per cycle; the
thread reads during start-up, SDO transfers, recovery, shutdown, and when the loop stalls for
`hw.frame_io.TAKEOVER_S`), and takes the cycle's one feedback snapshot, which the supervision
of the following `cycle` reuses. On python-can's other buses the receive thread reads, as
before.

Supervision runs at the top of every `cycle`: each drive's heartbeat (its configured timeout),
TPDO freshness (the answer to the previous SYNC must be in), EMCY frames, the drives' state,
error frames and bus-off. Any fault puts the chain into FAULT, where every motor gets the quick
stop command in the same cycle (RPDOs applied together at the one SYNC), until
`reset_faults()` brings it back. Time: `now` and every age are on `clock` (time.monotonic).
"""

from __future__ import annotations

import contextlib
import logging
import operator
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import can
import numpy as np
from numpy.typing import ArrayLike

from hw import cia402_codec
from hw.bus import describe_error_frame, health_from_error_frame, open_bus
from hw.config import HwConfig, MotorKind
from hw.frame_io import CycleSender, ReceiveThread, RxMode, cycle_sender, raw_sender
from hw.protocol import ClockFn, DriveProtocol, Feedback, FeedbackLists, make_protocol
from hw.types import (
    BusHealth,
    DriveChainState,
    EmcyRecord,
    Fault,
    FaultCause,
    MotorState,
    MotorStatus,
    WheelMeasurements,
)
from ppf_driver.errors import BusError, DriveError

logger = logging.getLogger(__name__)

_FAULT_LOG_LEN = 256
_FRAME_BITS = [cia402_codec.frame_bits(dlc) for dlc in range(9)]
#: When answers to the last SYNC are missing, wait at most this long (s) before judging.
_STALL_GRACE_S = 0.002
_STOPPED, _STARTING = DriveChainState.STOPPED, DriveChainState.STARTING
_OPERATIONAL, _HALTED = DriveChainState.OPERATIONAL, DriveChainState.HALTED
_FAULT_CHAIN = DriveChainState.FAULT
#: The states in which the service's loop cycles: the loop reads the bus itself (`poll`,
#: which tests the three by identity).
_CYCLIC = frozenset({_OPERATIONAL, _HALTED, _FAULT_CHAIN})
#: python-can's own BusABC.state (ACTIVE, always): a bus class that keeps it has no state
_ALWAYS_ACTIVE = can.BusABC.state
_ENABLED, _FAULT = MotorState.ENABLED, MotorState.FAULT
_gt = operator.gt


def _setpoints(steer_rate: ArrayLike, drive_rate: ArrayLike, m: int) -> np.ndarray:
    """(2M,) finite float64 set points, steer then drive, or ValueError naming the bad one
    (and nothing is sent)."""
    steer = np.asarray(steer_rate, dtype=np.float64)
    drive = np.asarray(drive_rate, dtype=np.float64)
    for name, arr in (("steer_rate", steer), ("drive_rate", drive)):
        if arr.shape != (m,):
            raise ValueError(f"cycle(): {name} must have shape ({m},), got {arr.shape}")
    both = np.concatenate([steer, drive])
    if not np.isfinite(both).all():
        name = "steer_rate" if not np.isfinite(steer).all() else "drive_rate"
        bad = steer if name == "steer_rate" else drive
        raise ValueError(f"cycle(): {name} must be finite, got {bad.tolist()!r}")
    return both


@dataclass
class TrafficStats:
    """Frames and bits this host sent and received (bits without stuffing, 47 + 8*DLC each)."""

    cycles: int = 0
    tx_frames: int = 0
    tx_bits: int = 0
    rx_frames: int = 0
    rx_bits: int = 0
    error_frames: int = 0
    clipped_setpoints: int = 0


class UndercarriageDriver:
    """The drive chain of the undercarriage on one CAN bus (protocol from the configuration).

    Parameters
    ----------
    config : HwConfig
        From `hw.config.load_hw_config`.
    bus : can.BusABC, optional
        An open bus to use (not closed by `shutdown`); by default the configured one is
        opened in `start`.
    clock : callable
        Seconds, monotonic; `now` in `cycle` must be on the same clock.
    """

    def __init__(
        self, config: HwConfig, bus: can.BusABC | None = None, *, clock: ClockFn = time.monotonic
    ):
        self.config = config
        self._bus = bus
        self._own_bus = bus is None
        self._clock = clock
        self._lock = threading.RLock()  # the service side: cycle, start, reset, stop
        self._rx_lock = threading.Lock()  # what the receive thread hands over (never waits long)
        self._receiver: ReceiveThread | None = None
        self._raw_send: Callable[[int, bytes], None] | None = None
        # SocketPairBus and SocketCAN: the cycle's frames (set points, SYNC, heartbeat) from
        # one preallocated buffer, encoded and sent by `cycle` (`hw.frame_io.CycleSender`)
        self._tx: CycleSender | None = None
        self._state = DriveChainState.STOPPED
        self._protocol: DriveProtocol = make_protocol(config, self._send, clock)
        self._protocol.receive_hold = self._receive_hold
        self._motors = config.drives.motors
        n = len(self._motors)
        self._m = config.num_wheels
        self._cpr = np.array([mc.counts_per_rad for mc in self._motors])
        # Once, not every cycle: motor scale (sign * gear) of the 2M motors, steer then drive,
        # and a reusable python-can frame per COB-ID of the cyclic traffic (no per-frame churn).
        motors = config.motors
        self._scale = np.concatenate(
            [motors.steer_sign * motors.steer_gear, motors.drive_sign * motors.drive_gear]
        )
        self._heading_zero = np.asarray(motors.steer_zero, dtype=np.float64)
        self._frames: dict[int, can.Message] = {}
        self._loop_thread: int | None = None
        self._vmax = np.array([mc.max_velocity for mc in self._motors])
        # the set point scaling in plain floats (8 values: cheaper than numpy's calls)
        self._scale_cpr = list(
            zip(self._scale.tolist(), self._cpr.tolist(), self._vmax.tolist(), strict=True)
        )
        self._setpoint_limits = [int(v) for v in self._vmax.tolist()]
        self._tx_scaling = [(scale, cpr, vmax) for scale, cpr, vmax in self._scale_cpr]
        self._any_missed = False
        self._hb_timeout = np.array([mc.heartbeat_timeout_ms / 1000.0 for mc in self._motors])
        self._hb_timeout_list = self._hb_timeout.tolist()
        # the wheel measurements in plain floats (as `measurements` computes them)
        self._cpr_list = self._cpr.tolist()
        self._scale_list = self._scale.tolist()
        self._heading_zero_list = self._heading_zero.tolist()
        # this cycle's feedback (`poll`): taken once, read by measurements() and _supervise()
        self._snap: FeedbackLists | None = None
        self._snap_cycle = -1  # stats.cycles when it was taken
        self._snap_epoch = (-1, -1)  # the receiver's (drains, mode_changes) then
        self._active: dict[tuple[int | None, FaultCause], Fault] = {}
        self._fault_log: deque[Fault] = deque(maxlen=_FAULT_LOG_LEN)
        self._pending: list[Fault] = []  # from the receive thread (bus errors)
        self._bus_health = BusHealth.ACTIVE
        self._bg_error: BaseException | None = None
        self._watch_since = -np.inf
        self._synced = False
        self._pos_count_at_sync: list[int] = [0] * n
        self._status_count_at_sync: list[int] = [0] * n
        self._status_count_at_arm = np.zeros(n, dtype=np.int64)
        self._hb_count_at_arm = np.zeros(n, dtype=np.int64)
        self._missed = np.zeros(n, dtype=np.int64)
        self._sync_time = -np.inf
        self._answer_timeout = config.drives.pdo_answer_timeout_ms / 1000.0
        self.stats = TrafficStats()

    # ------------------------------------------------------------------ the send seam
    def _send(self, cob_id: int, data: bytes) -> None:
        bus = self._bus
        if bus is None:
            raise BusError(f"{self.config.bus.spec}: not open")
        raw = self._raw_send
        if raw is not None:  # SocketPairBus / SocketCAN: the frame's bytes onto the socket
            try:
                raw(cob_id, data)
            except OSError as err:
                raise BusError(
                    f"{self.config.bus.spec}: send of 0x{cob_id:03X} failed: {err}"
                ) from err
            self.stats.tx_frames += 1
            self.stats.tx_bits += _FRAME_BITS[len(data)]
            return
        if threading.get_ident() == self._loop_thread:
            # The cycle's frames (set points, SYNC, heartbeat) reuse one Message per COB-ID:
            # python-can buses serialise (or copy, the virtual bus) a frame inside send().
            msg = self._frames.get(cob_id)
            if msg is None:
                msg = self._frames[cob_id] = can.Message(
                    arbitration_id=cob_id, is_extended_id=False
                )
            msg.data = bytearray(data)
            msg.dlc = len(data)
        else:
            msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
        try:
            bus.send(msg)
        except can.CanError as err:
            raise BusError(f"{self.config.bus.spec}: send of 0x{cob_id:03X} failed: {err}") from err
        self.stats.tx_frames += 1
        self.stats.tx_bits += _FRAME_BITS[len(data)]

    # ------------------------------------------------------------------ the receive seam
    def _on_message(self, msg: can.Message) -> None:
        """A frame as a can.Message (the receive thread counted it in `stats`)."""
        try:
            if msg.is_error_frame:
                self._on_error_frame(msg)
                return
            self._protocol.receive(msg)
        except Exception as exc:  # stored, re-raised by the next cycle()
            self._store_background_error(exc)

    def _store_background_error(self, exc: BaseException) -> None:
        logger.error("CAN receive thread: %r", exc)
        if self._bg_error is None:
            self._bg_error = exc

    def _on_receive_failure(self, exc: BaseException) -> None:
        with self._rx_lock:
            if not any(f.cause is FaultCause.BUS_ERROR for f in self._pending):
                text = f"{self.config.bus.spec}: receive failed: {exc}"
                self._pending.append(Fault(None, None, FaultCause.BUS_ERROR, text, self._clock()))

    def _on_error_frame(self, msg: can.Message) -> None:
        self.stats.error_frames += 1
        health = health_from_error_frame(msg)
        text = describe_error_frame(msg)
        logger.warning("%s: %s", self.config.bus.spec, text)
        with self._rx_lock:
            if health is not None:
                self._bus_health = health
            if health is BusHealth.BUS_OFF:
                self._pending.append(Fault(None, None, FaultCause.BUS_OFF, text, self._clock()))

    def _receive_hold(self) -> contextlib.AbstractContextManager[None]:
        """The receive thread reads the bus for the block (`ReceiveThread.hold`): SDO
        transfers, recovery and shutdown need answers without the loop's drain."""
        if self._receiver is None:
            return contextlib.nullcontext()
        return self._receiver.hold()

    def _new_loop_thread(self) -> None:
        """cycle() from another thread than before: the receive thread reads until that
        thread's first `poll` parks it."""
        self._loop_thread = threading.get_ident()
        self._snap = None
        if self._receiver is not None:
            self._receiver.unpark()

    def poll(self, now: float | None = None) -> FeedbackLists:
        """The start of a control cycle: read the bus and take the cycle's feedback snapshot.

        On the loop thread (the one that calls `cycle`), in cyclic operation, on a raw bus
        (SocketPairBus, SocketCAN): what the socket holds is handled here, on this thread
        (`ReceiveThread.drain`), and the receive thread is parked, so it does not wake up for
        every cycle's answers (docs/can.md). The snapshot (one copy under the protocol's lock)
        is what `measurements` and the next `cycle`'s supervision read. Other threads get a
        copy of the latest feedback and change nothing. `measurements` calls this.
        """
        if threading.get_ident() != self._loop_thread:
            return self._protocol.feedback_lists()
        rx, state = self._receiver, self._state
        # `in _CYCLIC` by identity: a set test calls Enum.__hash__, Python code
        cyclic = state is _OPERATIONAL or state is _HALTED or state is _FAULT_CHAIN
        if rx is not None and cyclic and not rx.drain():
            rx.request_park()
        snap = self._snap = self._protocol.feedback_lists()
        self._snap_cycle = self.stats.cycles
        if rx is not None:
            self._snap_epoch = (rx.drains, rx.mode_changes)
        return snap

    def _counts_at_sync(self) -> tuple[list[int], list[int]]:
        """(position_count, status_count) as the SYNC about to be sent finds them: the
        cycle's snapshot when nothing can have been received since (the loop reads the bus
        itself and has not read it since), else a copy now."""
        snap, rx = self._snap, self._receiver
        if (
            snap is not None
            and rx is not None
            and rx.mode is RxMode.LOOP
            and self._snap_cycle == self.stats.cycles
            and self._snap_epoch == (rx.drains, rx.mode_changes)
            and threading.get_ident() == self._loop_thread
        ):
            return snap.ints[2], snap.ints[3]
        pos_count, status_count = self._protocol.answer_counts()
        return pos_count.tolist(), status_count.tolist()

    # ------------------------------------------------------------------ life cycle
    def start(self, timeout_s: float = 10.0) -> None:
        """Open the bus, configure every drive, bring all to operation enabled.

        Raises
        ------
        DriveError
            naming the node and the cause (no SDO answer, wrong device, stuck state, ...).
        BusError
            when the bus cannot be opened or a frame cannot be sent.
        """
        with self._lock:
            if self._state is not DriveChainState.STOPPED:
                raise DriveError(f"start(): the drive chain is {self._state.value}, not stopped")
            self._state = DriveChainState.STARTING
            try:
                if self._bus is None:
                    self._bus = open_bus(self.config.bus)
                if self._receiver is None:
                    self._receiver = ReceiveThread(
                        self._bus,
                        on_frame=self._protocol.receive_frame,
                        on_frames=self._protocol.receive_frames,
                        on_message=self._on_message,
                        on_failure=self._on_receive_failure,
                        on_bug=self._store_background_error,
                        stats=self.stats,
                        clock=self._clock,
                    ).start()
                self._raw_send = raw_sender(self._bus)
                self._tx = cycle_sender(
                    self._bus, self._protocol.cycle_template(), self._tx_scaling, self.stats
                )
                self._protocol.start(self._clock() + timeout_s)
            except BaseException:
                self._state = DriveChainState.STOPPED
                self._close_bus()
                raise
            self._arm()
            self._state = DriveChainState.OPERATIONAL
            logger.info(
                "%s: %d drives operational on %s",
                self.config.source,
                len(self._motors),
                self.config.bus.spec,
            )

    def _arm(self) -> None:
        """(Re)start supervision: ages count from now, stale state is forgotten."""
        fb = self._protocol.feedback()
        self._snap = None  # taken before: the next cycle takes its own
        self._watch_since = self._clock()
        self._synced = False
        self._missed[:] = 0
        self._any_missed = False
        self._status_count_at_arm = fb.status_count.copy()
        self._hb_count_at_arm = fb.heartbeat_count.copy()
        self._protocol.drain_faults()
        with self._rx_lock:
            self._active.clear()
            self._bus_health = BusHealth.ACTIVE
            self._pending.clear()

    def cycle(self, steer_rate: ArrayLike, drive_rate: ArrayLike, now: float) -> None:
        """One control cycle: supervise, then send the set points, one SYNC, the heartbeat.

        steer_rate, drive_rate: (M,) wheel-level rad/s (drive rate includes the coupling
        compensation, `ppf_driver.core.drive_rates_from_rolling`). Outside OPERATIONAL every
        motor gets the quick stop command instead. Faults never raise here; they show in
        `state` and `faults()`. Raises ValueError for bad set points (nothing sent),
        DriveError before `start()`, and re-raises an exception from the receive thread.
        """
        with self._lock:  # against reset_faults, stop_all and shutdown of other threads
            if self._loop_thread != threading.get_ident():
                self._new_loop_thread()
            tx = self._tx
            velocity = None
            if tx is None:  # python-can's send (or not started): set points as an array
                velocity = self._counts(steer_rate, drive_rate)
            else:
                # the loop's arrays: scaled, rounded, clipped into the cycle's frames at once
                clipped = -2
                if type(steer_rate) is np.ndarray and type(drive_rate) is np.ndarray:
                    try:
                        clipped = tx.encode_arrays(steer_rate, drive_rate)
                    except TypeError:  # compiled: not C-contiguous writable float64 arrays
                        clipped = -2
                if clipped < 0:  # not finite (named), huge, or not the loop's arrays
                    clipped = self._encode_checked(tx, steer_rate, drive_rate)
                if clipped:
                    self.stats.clipped_setpoints += clipped
            if self._bg_error is not None:
                self._raise_background_error()
            state = self._state
            if state is _STOPPED or state is _STARTING:
                raise DriveError(f"cycle(): the drive chain is {state.value}; call start()")
            self._supervise(now)
            enable = self._state is _OPERATIONAL
            if tx is None:
                self._send_cycle(velocity, enable, now)
                return
            # `_send_cycle` with the CycleSender, inline (the loop's every cycle)
            self._pos_count_at_sync, self._status_count_at_sync = self._counts_at_sync()
            self._sync_time = now
            try:
                tx.send(enable, now)
            except OSError as err:
                self._send_failed(tx, err, now)
            self._synced = True
            self.stats.cycles += 1

    def _encode_checked(self, tx: CycleSender, steer_rate: ArrayLike, drive_rate: ArrayLike) -> int:
        """`tx.encode` of set points that are not the loop's (M,) float64 arrays, or that it
        refused: ValueError (nothing sent) for a wrong shape or a value that is not finite;
        a finite value whose counts overflow a float is clipped (`_counts_numpy`) -> how many
        set points `tx.encode` clipped (`_counts_numpy` counts its own)."""
        wheel = _setpoints(steer_rate, drive_rate, self._m)
        try:
            return tx.encode(wheel.tolist())
        except OverflowError:
            tx.encode_counts(self._counts_numpy(wheel).tolist())
            return 0

    def _counts(self, steer_rate: ArrayLike, drive_rate: ArrayLike) -> np.ndarray:
        """(2M,) int64 set points (counts/s) of the motors, clipped to max_velocity; a
        ValueError (nothing sent) for a wrong shape or a value that is not finite.

        motor = wheel * (sign * gear), counts = rint(motor * cpr) as MotorScaling rounds it,
        in plain floats: the same IEEE operations as numpy's, and Python's round() is also
        round-half-even; it raises for NaN and inf, so the finite check costs nothing.
        """
        m = self._m
        if (
            type(steer_rate) is np.ndarray
            and type(drive_rate) is np.ndarray
            and steer_rate.shape == (m,)
            and drive_rate.shape == (m,)
            and steer_rate.dtype == np.float64
            and drive_rate.dtype == np.float64
        ):
            wheel = steer_rate.tolist() + drive_rate.tolist()
        else:
            wheel = _setpoints(steer_rate, drive_rate, m).tolist()
        counts = []
        clipped = 0
        try:
            for w, (scale, cpr, vmax), limit in zip(
                wheel, self._scale_cpr, self._setpoint_limits, strict=True
            ):
                k = round(w * scale * cpr)
                if k > vmax or k < -vmax:
                    clipped += 1
                    k = limit if k > 0 else -limit
                counts.append(k)
        except (ValueError, OverflowError):  # NaN or inf (the check names it), or a huge value
            return self._counts_numpy(_setpoints(steer_rate, drive_rate, m))
        if clipped:
            self.stats.clipped_setpoints += clipped
        return np.array(counts, dtype=np.int64)

    def _counts_numpy(self, wheel: np.ndarray) -> np.ndarray:
        """`_counts` for finite set points whose counts overflow a float (then clipped)."""
        counts = np.rint(wheel * self._scale * self._cpr)
        clipped = np.abs(counts) > self._vmax
        if clipped.any():
            self.stats.clipped_setpoints += int(clipped.sum())
            counts = np.clip(counts, -self._vmax, self._vmax)
        return counts.astype(np.int64)

    def _send_cycle(self, velocity: np.ndarray | None, enable: bool, now: float) -> None:
        """The cycle's frames: with a `CycleSender` its buffer (the set points `cycle`
        encoded, or the quick stop), else the protocol's `write_setpoints(velocity)` and
        `sync`. A failed send is a BUS_ERROR fault, not an exception."""
        self._pos_count_at_sync, self._status_count_at_sync = self._counts_at_sync()
        self._sync_time = now
        tx = self._tx
        try:
            if tx is not None:
                try:
                    tx.send(enable, now)
                except OSError as err:
                    self._send_failed(tx, err, now)
            else:
                if velocity is None:
                    raise BusError(f"{self.config.bus.spec}: not open")
                self._protocol.write_setpoints(velocity, enable)
                self._protocol.sync()
        except BusError as err:
            self._add_faults([Fault(None, None, FaultCause.BUS_ERROR, str(err), now)])
        self._synced = True
        self.stats.cycles += 1

    def _send_failed(self, tx: CycleSender, err: OSError, now: float) -> None:
        """The CycleSender's send failed: a BUS_ERROR fault (the chain goes to FAULT)."""
        text = f"{self.config.bus.spec}: send of {tx.frames} frames failed: {err}"
        self._add_faults([Fault(None, None, FaultCause.BUS_ERROR, text, now)])

    def stop_all(self) -> None:
        """Command every motor to stop together (quick stop), now; stays HALTED until
        `reset_faults()`. In FAULT it stays FAULT."""
        with self._lock:
            if self._state is DriveChainState.OPERATIONAL:
                self._state = DriveChainState.HALTED
                logger.warning("stop_all: every motor commanded to quick stop")
            if self._state in (DriveChainState.HALTED, DriveChainState.FAULT):
                self._send_cycle(np.zeros(len(self._motors), np.int64), False, self._clock())

    def reset_faults(self, timeout_s: float = 5.0) -> None:
        """Recover by command: fault-reset and re-enable every drive, back to OPERATIONAL.

        Also resumes from HALTED. Raises DriveError (or BusError) naming the node that does not
        recover; the chain then stays in FAULT with that fault listed.
        """
        with self._lock:
            if self._state not in (
                DriveChainState.FAULT,
                DriveChainState.HALTED,
                DriveChainState.OPERATIONAL,
            ):
                raise DriveError(f"reset_faults(): the drive chain is {self._state.value}")
            try:
                with self._receive_hold():  # the loop is blocked meanwhile: the thread reads
                    self._protocol.recover(self._clock() + timeout_s)
            except (DriveError, BusError) as err:
                self._state = DriveChainState.FAULT
                cause = FaultCause.BUS_ERROR if isinstance(err, BusError) else FaultCause.INTERNAL
                self._add_faults(
                    [Fault(None, None, cause, f"recovery failed: {err}", self._clock())]
                )
                raise
            self._arm()
            self._state = DriveChainState.OPERATIONAL
            logger.info("reset_faults: all drives operational again")

    def shutdown(self) -> None:
        """Zero every set point, quick stop, disable the drives, close the bus we opened."""
        with self._lock:
            if self._state is DriveChainState.STOPPED and self._bus is None:
                return
            if self._bus is not None and self._state is not DriveChainState.STOPPED:
                with self._receive_hold():  # the loop cycles no more: the thread reads
                    try:
                        self._protocol.write_setpoints(np.zeros(len(self._motors), np.int64), False)
                        self._protocol.sync()
                    except BusError as err:
                        logger.warning("shutdown: %s", err)
                    self._protocol.shutdown(self._clock() + 2.0)
            self._state = DriveChainState.STOPPED
            self._close_bus()

    def _close_bus(self) -> None:
        self._raw_send = self._tx = None
        if self._receiver is not None:
            self._receiver.stop()
            self._receiver = None
        if self._own_bus and self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    # ------------------------------------------------------------------ supervision
    def _raise_background_error(self) -> None:
        if self._bg_error is not None:
            err, self._bg_error = self._bg_error, None
            raise DriveError(f"the CAN receive thread failed: {err!r}") from err

    def _supervise(self, now: float) -> None:
        snap = self._snap
        if snap is None or self._snap_cycle != self.stats.cycles:
            snap = self.poll(now)  # measurements() was not called this cycle
        found = self._protocol.drain_faults()
        if self._pending:  # (read without the lock: a list's truth is atomic)
            with self._rx_lock:
                found += self._pending
                self._pending = []
        pdo_max = self.config.drives.pdo_max_missed
        if self._synced:
            # an answer is missing once pdo_answer_timeout_ms passed since its SYNC; a cycle
            # that comes sooner (a loop catching up) judges nothing
            if self._all_answered(snap):  # the healthy cycle: nothing missed
                if self._any_missed:
                    self._missed[:] = 0
                    self._any_missed = False
            else:
                late = now - self._sync_time >= self._answer_timeout
                # Answers missing: before calling it a fault, yield briefly once; on a loaded
                # machine this process' receive thread (or an in-process simulator) may
                # simply not have run since the SYNC (wait_for_feedback reads the bus when
                # the loop does).
                if (
                    late
                    and self._state is not DriveChainState.FAULT
                    and self.wait_for_feedback(_STALL_GRACE_S)
                ):
                    snap = self.poll(now)
                answered = self._answered(snap)
                self._missed = np.where(answered, 0, np.where(late, self._missed + 1, self._missed))
                self._any_missed = bool(self._missed.any())
        operational = self._state is DriveChainState.OPERATIONAL
        if not self._all_well(snap, now, pdo_max, operational):
            fb = snap.feedback()
            hb_age = now - np.maximum(fb.heartbeat_time, self._watch_since)
            self._find_motor_faults(fb, hb_age, pdo_max, operational, now, found)
        bus = self._bus
        # a bus class that keeps BusABC's `state` (SocketPairBus, SocketCAN, virtual) always
        # says ACTIVE: its Python-level property is not asked every cycle
        if bus is not None and type(bus).state is not _ALWAYS_ACTIVE:
            try:
                bus_state = bus.state
            except NotImplementedError:
                bus_state = can.BusState.ACTIVE
            if bus_state is can.BusState.ERROR:
                found.append(Fault(None, None, FaultCause.BUS_OFF, "bus.state is ERROR", now))
        if found:
            self._add_faults(found)

    def _all_well(self, snap: FeedbackLists, now: float, pdo_max: int, operational: bool) -> bool:
        """Nothing for `_find_motor_faults` to report (the healthy cycle's test, in plain
        floats): no missed answers or heartbeats over the limits (a heartbeat's age counts
        from `_watch_since` at the latest), every drive in NMT operational, every drive that
        reported a state in ENABLED (or, outside operation, none in FAULT)."""
        if self._any_missed and (self._missed >= pdo_max).any():  # pdo_max >= 1
            return False
        since = self._watch_since
        for beat, limit in zip(snap.times[1], self._hb_timeout_list, strict=True):
            if now - (beat if beat > since else since) > limit:
                return False
        if False in snap.comm_ok:
            return False
        states = snap.motor_state
        if operational:
            return states.count(_ENABLED) == len(states)
        return _FAULT not in states

    def _find_motor_faults(
        self,
        fb: Feedback,
        hb_age: np.ndarray,
        pdo_max: int,
        operational: bool,
        now: float,
        found: list[Fault],
    ) -> None:
        """Append each motor's faults to `found`."""
        for i, mc in enumerate(self._motors):
            who = (mc.node_id, mc.name)
            if self._missed[i] >= pdo_max:
                found.append(
                    Fault(
                        *who,
                        FaultCause.PDO_TIMEOUT,
                        f"no TPDO answer to the last {self._missed[i]} SYNC(s)",
                        now,
                    )
                )
            if hb_age[i] > self._hb_timeout[i]:
                found.append(
                    Fault(
                        *who,
                        FaultCause.HEARTBEAT_LOST,
                        f"no heartbeat for {hb_age[i]:.3f} s (timeout {self._hb_timeout[i]:.3f} s)",
                        now,
                    )
                )
            if fb.heartbeat_count[i] > self._hb_count_at_arm[i] and not fb.comm_ok[i]:
                found.append(Fault(*who, FaultCause.NMT_STATE, self._protocol.describe(i), now))
            if fb.status_count[i] > self._status_count_at_arm[i]:
                st = fb.motor_state[i]
                if st is MotorState.FAULT:
                    found.append(
                        Fault(*who, FaultCause.DRIVE_FAULT, self._protocol.describe(i), now)
                    )
                elif operational and st is not MotorState.ENABLED:
                    found.append(
                        Fault(*who, FaultCause.DRIVE_STATE, self._protocol.describe(i), now)
                    )

    def _all_answered(self, snap: FeedbackLists) -> bool:
        """Every motor answered the last SYNC (a position and a status since it)."""
        ints = snap.ints
        return all(map(_gt, ints[2], self._pos_count_at_sync)) and all(
            map(_gt, ints[3], self._status_count_at_sync)
        )

    def _answered(self, snap: FeedbackLists) -> np.ndarray:
        """(N,) bool: which motors answered the last SYNC."""
        ints = snap.ints
        return np.array(
            [
                p > p0 and st > st0
                for p, p0, st, st0 in zip(
                    ints[2],
                    self._pos_count_at_sync,
                    ints[3],
                    self._status_count_at_sync,
                    strict=True,
                )
            ],
            dtype=bool,
        )

    def _add_faults(self, found: list[Fault]) -> None:
        with self._rx_lock:
            new = [f for f in found if (f.node, f.cause) not in self._active]
            for f in new:
                self._active[(f.node, f.cause)] = f
                self._fault_log.append(f)
        for f in new:
            logger.error("FAULT %s", f)
        if new and self._state is not DriveChainState.FAULT:
            self._state = DriveChainState.FAULT
            logger.error("drive chain FAULT: every motor commanded to quick stop")

    # ------------------------------------------------------------------ queries
    @property
    def state(self) -> DriveChainState:
        return self._state

    @property
    def bus_state(self) -> BusHealth:
        return self._bus_health

    def faults(self) -> list[Fault]:
        """The faults active since the last successful `reset_faults()` (or start)."""
        with self._rx_lock:
            return list(self._active.values())

    def fault_log(self) -> list[Fault]:
        """Every fault detected (bounded, oldest first)."""
        with self._rx_lock:
            return list(self._fault_log)

    def emcy_log(self) -> list[EmcyRecord]:
        """Every EMCY frame received, decoded (bounded, oldest first)."""
        return self._protocol.emcy_log()

    def motor_status(self, now: float | None = None) -> list[MotorStatus]:
        """Per motor: state, detail, heartbeat and feedback ages (s) as of `now`.

        The ages are never negative: a frame the receive thread took after `now` (the loop
        passes its cycle's time, and the answers to this cycle's SYNC come later) has age 0.
        """
        t = self._clock() if now is None else now
        fb = self._protocol.feedback()
        return [
            MotorStatus(
                name=mc.name,
                node=mc.node_id,
                state=fb.motor_state[i],
                detail=self._protocol.describe(i),
                heartbeat_age=max(0.0, float(t - fb.heartbeat_time[i])),
                feedback_age=max(0.0, float(t - fb.position_time[i])),
            )
            for i, mc in enumerate(self._motors)
        ]

    def motor_states(self) -> tuple[MotorState, ...]:
        """Per motor: the state only (what `motor_status` reports without its details);
        cheap enough for every control cycle's telemetry."""
        snap = self._snap
        if snap is not None and threading.get_ident() == self._loop_thread:
            return snap.motor_state  # this cycle's (the loop's telemetry)
        return self._protocol.feedback_lists().motor_state

    def wait_for_feedback(self, timeout_s: float) -> bool:
        """Block until every motor answered the last SYNC (True) or timeout_s passed (False).

        For tests and tools that step the loop; the service's loop never needs to wait. On
        the loop thread while it reads the bus itself (`poll`), this reads the bus too.
        """
        until = self._clock() + timeout_s
        rx = self._receiver
        while True:
            if rx is not None and threading.get_ident() == self._loop_thread:
                rx.drain()  # reads only while the receive thread is parked
            pos_count, status_count = self._protocol.answer_counts()
            if all(map(_gt, pos_count.tolist(), self._pos_count_at_sync)) and all(
                map(_gt, status_count.tolist(), self._status_count_at_sync)
            ):
                return True
            if self._clock() > until:
                return False
            time.sleep(0.0005)

    def measurements(self, now: float | None = None) -> WheelMeasurements:
        """The latest measured wheel states (wheel level), see `hw.types.WheelMeasurements`.

        On the loop thread this is the start of the cycle (`poll`: the bus is read, the
        cycle's snapshot taken). Each call gives new arrays (a reader may keep them).
        """
        t = self._clock() if now is None else now
        ints, times = self.poll(t)[:2]
        m = self._m
        # wheel = motor / (sign * gear), motor = counts / cpr: as MotorScaling.wheel_from_motor
        # rounds it (the same IEEE operations as numpy's), for the 2M motors at once; the
        # heading is the encoder angle + the heading at encoder 0 (Harmonicas: the neutral
        # angle); one array of six rows
        # (one loop, no comprehensions: each would be a function call of its own)
        rows = [0.0] * (6 * m)
        zero = self._heading_zero_list
        motors = zip(ints[0], ints[1], times[0], self._cpr_list, self._scale_list, strict=True)
        for j, (p, v, at, c, k) in enumerate(motors):
            if j < m:  # steer: heading, rate
                rows[j] = zero[j] + p / c / k
                rows[m + j] = v / c / k
            else:  # drive (j = m + wheel): angle, rate
                rows[m + j] = p / c / k
                rows[2 * m + j] = v / c / k
            rows[4 * m + j] = t - at if at < t else 0.0  # steer_age, drive_age (>= 0)
        steer_angle, steer_rate, drive_angle, drive_rate, steer_age, drive_age = np.array(
            rows
        ).reshape(6, m)
        fresh = self._synced and all(map(_gt, ints[2], self._pos_count_at_sync))
        return WheelMeasurements(
            steer_angle=steer_angle,
            steer_rate=steer_rate,
            drive_angle=drive_angle,
            drive_rate=drive_rate,
            steer_age=steer_age,
            drive_age=drive_age,
            fresh=fresh,
            timestamp=t,
        )

    def motor_index(self, node_id: int) -> int:
        """Index (0..2M-1) of the motor with that node ID; KeyError if none."""
        for i, mc in enumerate(self._motors):
            if mc.node_id == node_id:
                return i
        raise KeyError(f"no motor with node ID {node_id}")

    @property
    def motor_kinds(self) -> tuple[MotorKind, ...]:
        return tuple(mc.kind for mc in self._motors)

    def __enter__(self) -> UndercarriageDriver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


__all__ = ["TrafficStats", "UndercarriageDriver"]
