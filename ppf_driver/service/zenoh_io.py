"""The Zenoh edge of the driver service: command subscribers, telemetry, status, liveliness.

Threads: Zenoh runs the subscriber and queryable callbacks on its own threads. They only decode,
arbitrate between senders (arbitration.py, under a lock, in arrival order; a rejected sender's
command is dropped here) and store the newest message in a lock-protected latest-value slot
(never a queue); the control loop takes the slots once per cycle (`take_inputs`) and hands
them to the pure CommandFilter.
Telemetry goes the other way through a latest-wins slot per key, drained by one background
publisher thread (``ppf-zenoh-pub``) that encodes the JSON and calls put(), so the loop never
waits on serialisation or the network. An exception in that thread or in a callback is stored
and re-raised by `check()`; the loop calls it every cycle.

Every input has a size cap checked on the sample before its bytes are copied or parsed
(`INPUT_CAPS`); an oversize payload is counted (OVERSIZE), never logged whole. Decoders raise
only CommandError, whatever the bytes; on the e-stop key anything that is no well-formed
release engages the stop, whatever went wrong.

Keys (prefix ``ppf`` by default, see ZenohKeys):

    {prefix}/cmd_vel                                  in  JSON twist
    {topic}  (default cmd_vel)                        in  CDR twist, zenoh-bridge-ros2dds
    {topic}  (default cmd_vel)                        in  CDR TwistStamped (not 52 bytes)
    */{topic}/*/*                                     in  CDR Twist / TwistStamped, rmw_zenoh:
                                                      only the configured domain (default 0),
                                                      the right type hash and an attachment
                                                      (ros_io.RosEdge screens and counts)
    {domain}/odom|tf|joint_states/<type>/<hash>, odom, tf, joint_states   out  CDR (ros_io)
    @ros2_lv/{domain}/...                             liveliness: the ROS 2 node (ros_graph)
    {prefix}/estop                                    in  JSON {"stop": bool}, fail safe
    {prefix}/reset                                    in  JSON {"reset": true}
    {prefix}/odom, {prefix}/state                     out JSON telemetry
    {prefix}/status                                   queryable, JSON
    {prefix}/alive                                    liveliness token while the service runs
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from ppf_driver.errors import CommandError, ConfigError, PpfError, ZenohError
from ppf_driver.service.arbitration import Arbiter
from ppf_driver.service.codecs import (
    _SCAN_JSON,
    ANONYMOUS_ESTOP,
    CDR_TWIST_BYTES,
    MAX_JSON_BYTES,
    MAX_SOURCE_CHARS,
    CommandEncoding,
    EstopCommand,
    ResetCommand,
    TwistCommand,
    check_size,
    encode_json,
    estop_from_payload,
    log_safe,
    reset_from_json,
    twist_from_cdr,
    twist_from_json,
)
from ppf_driver.service.command_filter import CommandFilter, InputBatch, RejectReason, reason_for
from ppf_driver.service.ros_graph import RosSettings
from ppf_driver.service.ros_io import RosEdge
from ppf_driver.service.ros_messages import (
    MAX_TWIST_STAMPED_BYTES,
    OdometrySample,
    twist_command_from_bridge,
)
from ppf_driver.service.telemetry import StateMessage
from ppf_driver.service.wake import Wake
from ppf_driver.service.zenoh_config import default_robot_config, load_config

_log = logging.getLogger(__name__)

T = TypeVar("T")

ROS_TWIST_TYPE = "geometry_msgs::msg::dds_::Twist_"
ROS_TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
"""rmw_zenoh's type hash of geometry_msgs/msg/Twist (Jazzy and later; used by the client)."""

#: Size caps (bytes) per input, checked on the sample before its payload is copied.
INPUT_CAPS = {
    "cmd_vel": MAX_JSON_BYTES,
    "cmd_vel bridge": MAX_TWIST_STAMPED_BYTES,  # a Twist is 52 bytes, a TwistStamped more
    "cmd_vel rmw": MAX_TWIST_STAMPED_BYTES,
    "estop": MAX_JSON_BYTES,
    "reset": MAX_JSON_BYTES,
    "status query": MAX_JSON_BYTES,
}
_JSON_TWIST_CAP = INPUT_CAPS["cmd_vel"]
_BRIDGE_TWIST_CAP = INPUT_CAPS["cmd_vel bridge"]
_JSON = CommandEncoding.JSON.value  # the source of a JSON command that names none

#: E-stop events kept per cycle (per source the newest engage and the newest release).
_MAX_ESTOP_SOURCES = 32

_CHUNK = re.compile(r"^[A-Za-z0-9_\-.~]+$")


def _check_key_path(value: str, name: str) -> str:
    if (
        not isinstance(value, str)
        or not value
        or not all(_CHUNK.match(c) for c in value.split("/"))
    ):
        raise ConfigError(
            f"zenoh {name}: expected chunks of letters, digits, _ - . ~ separated by '/', "
            f"no wildcards and no leading or trailing '/', got {value!r}"
        )
    return value


@dataclass(frozen=True)
class ZenohKeys:
    """The key expressions of the service.

    prefix: of every ppf key (default "ppf"). ros_topic: the ROS 2 topic without its leading
    slash (default "cmd_vel"; "robot1/cmd_vel" for a namespace). ros_domain: ROS_DOMAIN_ID the
    rmw_zenoh subscriber accepts and the ROS outputs use (default 0; None: accept any, publish
    on 0).
    """

    prefix: str = "ppf"
    ros_topic: str = "cmd_vel"
    ros_domain: int | None = 0

    def __post_init__(self) -> None:
        _check_key_path(self.prefix, "prefix")
        _check_key_path(self.ros_topic, "ros_topic")
        d = self.ros_domain
        if d is not None and (isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= 232):
            raise ConfigError(f"zenoh ros_domain: expected an integer 0..232 or None, got {d!r}")

    @property
    def cmd_vel(self) -> str:
        return f"{self.prefix}/cmd_vel"

    @property
    def cmd_vel_bridge(self) -> str:
        return self.ros_topic

    @property
    def cmd_vel_rmw(self) -> str:
        """Every domain, type and hash: RosEdge screens them (and counts what is not ours)."""
        return f"*/{self.ros_topic}/*/*"

    def cmd_vel_rmw_publish(self, domain: int = 0) -> str:
        """The concrete key an rmw_zenoh publisher in `domain` uses (for the client)."""
        d = domain if self.ros_domain is None else self.ros_domain
        return f"{d}/{self.ros_topic}/{ROS_TWIST_TYPE}/{ROS_TWIST_HASH}"

    @property
    def estop(self) -> str:
        return f"{self.prefix}/estop"

    @property
    def reset(self) -> str:
        return f"{self.prefix}/reset"

    @property
    def odom(self) -> str:
        return f"{self.prefix}/odom"

    @property
    def state(self) -> str:
        return f"{self.prefix}/state"

    @property
    def status(self) -> str:
        return f"{self.prefix}/status"

    @property
    def alive(self) -> str:
        return f"{self.prefix}/alive"

    def as_dict(self) -> dict[str, str]:
        return {
            "cmd_vel": self.cmd_vel,
            "cmd_vel_bridge": self.cmd_vel_bridge,
            "cmd_vel_rmw": self.cmd_vel_rmw,
            "estop": self.estop,
            "reset": self.reset,
            "odom": self.odom,
            "state": self.state,
            "status": self.status,
            "alive": self.alive,
        }


class LatestSlot(Generic[T]):
    """A thread-safe single-value mailbox: put() replaces, take() empties. Never grows."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._value: T | None = None
        self.replaced = 0  # values overwritten before anyone took them

    def put(self, value: T) -> None:
        with self._lock:
            if self._value is not None:
                self.replaced += 1
            self._value = value

    def take(self) -> T | None:
        if self._value is None:  # empty (a put racing with this is taken the next time)
            return None
        with self._lock:
            value, self._value = self._value, None
            return value


class _EstopSlot:
    """E-stop events since the last take: per source its newest engage and newest release
    (so a stop released before the loop looked still counts, and no source's stop hides
    another's), at most _MAX_ESTOP_SOURCES sources; more engages count as anonymous ones."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._events: dict[tuple[str, bool], tuple[EstopCommand, float]] = {}
        self.dropped_releases = 0

    def put(self, command: EstopCommand, at: float) -> None:
        key = (command.source, command.stop)
        with self._lock:
            if key not in self._events and len(self._events) >= 2 * _MAX_ESTOP_SOURCES:
                if not command.stop:
                    self.dropped_releases += 1
                    return
                command = EstopCommand(True, ANONYMOUS_ESTOP, command.failsafe)
                key = (ANONYMOUS_ESTOP, True)
            self._events[key] = (command, at)

    def take(self) -> tuple[tuple[EstopCommand, float], ...]:
        """The events, oldest first."""
        if not self._events:  # none (a put racing with this is taken the next time)
            return ()
        with self._lock:
            events, self._events = self._events, {}
        return tuple(sorted(events.values(), key=lambda e: e[1]))


class _RejectTally:
    """Decoder failures per reason since the last take (count and last message)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pending: dict[RejectReason, tuple[int, str]] = {}

    def add(self, reason: RejectReason, detail: str) -> None:
        with self._lock:
            count, _ = self._pending.get(reason, (0, ""))
            self._pending[reason] = (count + 1, detail)

    def take(self) -> tuple[tuple[RejectReason, int, str], ...]:
        if not self._pending:  # none (an add racing with this is taken the next time)
            return ()
        with self._lock:
            pending, self._pending = self._pending, {}
        return tuple((r, n, d) for r, (n, d) in pending.items())


#: A telemetry message as the loop hands it over: JSON-ready, or typed (shaped off-thread).
Message = StateMessage | Mapping[str, Any]


class _Publisher(threading.Thread):
    """Background telemetry publisher: latest-wins slot per key, JSON encoding, put().
    on_error: called (in this thread) after a failure was stored in `error`."""

    def __init__(
        self,
        publishers: Mapping[str, zenoh.Publisher],
        on_error: Callable[[], None] | None = None,
    ) -> None:
        super().__init__(name="ppf-zenoh-pub", daemon=True)
        self._on_error = on_error
        self._publishers = dict(publishers)
        self._lock = threading.Lock()
        self._pending: dict[str, Message] = {}
        self._wake = Wake()
        self._stopping = False
        self.error: BaseException | None = None
        self.published = dict.fromkeys(publishers, 0)
        self.replaced = dict.fromkeys(publishers, 0)

    def submit(self, name: str, message: Message) -> None:
        with self._lock:
            if name in self._pending:
                self.replaced[name] += 1
            self._pending[name] = message
        self._wake.set()

    def stop(self, timeout: float = 2.0) -> None:
        self._stopping = True
        self._wake.set()
        if self.is_alive():
            self.join(timeout)

    def run(self) -> None:
        try:
            while True:
                self._wake.wait()
                with self._lock:
                    pending, self._pending = self._pending, {}
                for name, message in pending.items():
                    self._publishers[name].put(encode_json(_wire(message)))
                    self.published[name] += 1
                if self._stopping:
                    return
        except BaseException as err:  # stored and re-raised by ZenohIO.check()
            self.error = err
            _log.exception("telemetry publisher thread failed")
            if self._on_error is not None:
                self._on_error()


def _wire(message: Message) -> Mapping[str, Any]:
    """The JSON-ready form of a telemetry message (a StateMessage is shaped here)."""
    return message.to_dict() if isinstance(message, StateMessage) else message


StatusProvider = Callable[[], Mapping[str, Any]]
#: Screens a decoded velocity command: (reason, log line) if it can never be driven, else None.
TwistScreen = Callable[[TwistCommand], tuple[RejectReason, str] | None]


class ZenohIO:
    """The service's Zenoh session: inputs for the command filter, telemetry, status, liveliness.

    config: a zenoh.Config (load_config, loopback_config), or the path of a standard Zenoh
    JSON5 file; None: default_robot_config().
    status_provider: called on a Zenoh thread for each ``{prefix}/status`` query; returns a
    JSON-ready mapping (configuration, health, drive states). It must be thread-safe, e.g.
    return a snapshot the loop stores. ZenohIO adds a ``"zenoh"`` entry with its own counters.
    clock: arrival times of commands (s); must be the loop's clock.
    background_publish: publish telemetry from the ``ppf-zenoh-pub`` thread (default) or inline.
    twist_screen: checks each decoded velocity command before it enters the latest-value slot
    (the service passes the command filter's screen_twist); a command it rejects is counted as
    a rejection and never displaces a valid one the loop has not taken yet.
    arbiter: arbitration between senders (arbitration.py); a command it rejects never enters
    the latest-value slot, so it never reaches the filter nor refreshes its stale timer.
    None: no arbitration, the latest command wins whoever sent it.

    Use as a context manager, or open() ... close().
    """

    def __init__(
        self,
        config: zenoh.Config | str | Path | None = None,
        *,
        keys: ZenohKeys | None = None,
        status_provider: StatusProvider | None = None,
        clock: Callable[[], float] = time.monotonic,
        background_publish: bool = True,
        twist_screen: TwistScreen | None = None,
        arbiter: Arbiter | None = None,
        ros: RosSettings | None = None,
        num_wheels: int = 4,
    ) -> None:
        self.keys = keys or ZenohKeys()
        self._ros = RosEdge(
            ros or RosSettings(),
            cmd_vel_topic=self.keys.ros_topic,
            domain=self.keys.ros_domain,
            num_wheels=num_wheels,
        )
        self._config = load_config(config) if isinstance(config, str | Path) else config
        self._status_provider = status_provider
        self._clock = clock
        self._background = background_publish
        self._twist_screen = twist_screen
        self._arbiter = arbiter
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._token: zenoh.LivelinessToken | None = None
        self._twist = LatestSlot[tuple[TwistCommand, float]]()
        self._zero = LatestSlot[tuple[TwistCommand, float]]()
        self._estop = _EstopSlot()
        self._reset = LatestSlot[tuple[ResetCommand, float]]()
        self._rejects = _RejectTally()
        # Set (after the put) by every callback that fills one of the four input slots above,
        # cleared by take_inputs before it empties them: while it is False there is nothing
        # to take, and feed() skips the locks and the batch (a set that races with the clear
        # is seen by the next take).
        self._inputs_pending = False
        # Set by every callback and publisher thread after it handed something over (an
        # input, a reset request, an error), cleared by poll(): while it is False the loop's
        # poll() is one attribute test.
        self.attention = False
        self._failed = False  # set with attention by every error hand-over: poll() checks
        self._ros.on_error = self._attend
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._pub_thread: _Publisher | None = None
        self._callback_error: BaseException | None = None
        # The counters below, and the arbiter's offer with the slot put after it (so that
        # commands enter the slot in arrival order): one lock, taken once per command.
        self._lock = threading.Lock()
        self._received: dict[str, int] = {e.value: 0 for e in CommandEncoding} | {
            "estop": 0,
            "reset": 0,
        }
        self._decode_failures = 0
        self._oversize: dict[str, int] = dict.fromkeys(INPUT_CAPS, 0)
        self._estop_failsafe = 0
        self._reset_rejected = 0
        self._queries = 0
        self._direct_published = {"odom": 0, "state": 0}
        self._unread = {"odom": 0, "state": 0}  # telemetry not built: no subscriber (wanted)
        # Whether any telemetry publisher has a reader (True when unknown, before open()):
        # while not, the loop asks no wanted() but counts its telemetry cycles here (both
        # messages unread, added to stats()["telemetry_unread"]).
        self.telemetry_read = True
        self.telemetry_unread_cycles = 0
        self._matching: dict[str, bool] = {}  # per publisher: a subscriber matches (listener)

    # -------------------------------------------------------------------------- lifecycle

    def open(self) -> ZenohIO:
        """Open the session, declare subscribers, publishers, the queryable and the token."""
        if self._session is not None:
            raise ZenohError("ZenohIO.open: already open")
        config = self._config if self._config is not None else default_robot_config()
        try:
            session = zenoh.open(config)
        except zenoh.ZError as err:
            raise ZenohError(f"cannot open the Zenoh session: {err}") from err
        self._session = session
        try:
            k = self.keys
            self._declared = [
                session.declare_subscriber(k.cmd_vel, self._on_json_twist),
                session.declare_subscriber(k.cmd_vel_bridge, self._on_bridge_twist),
                session.declare_subscriber(k.cmd_vel_rmw, self._on_rmw_twist),
                session.declare_subscriber(k.estop, self._on_estop),
                session.declare_subscriber(k.reset, self._on_reset),
                session.declare_queryable(k.status, self._on_status_query),
            ]
            # DROP: a slow subscriber never backs up into the service (telemetry is latest-wins).
            drop = zenoh.CongestionControl.DROP
            self._publishers = {
                "odom": session.declare_publisher(
                    k.odom, encoding="application/json", congestion_control=drop
                ),
                "state": session.declare_publisher(
                    k.state, encoding="application/json", congestion_control=drop
                ),
            }
            # Who reads the telemetry, kept by Zenoh's matching listeners (asking the
            # publisher's matching_status costs tens of us in the loop): listener first, then
            # the current status, so no change between the two is lost.
            for name, pub in self._publishers.items():
                self._declared.append(
                    pub.declare_matching_listener(partial(self._on_matching, name))
                )
                status = pub.matching_status  # a MatchingStatus (the stubs say bool)
                self._matching[name] = bool(getattr(status, "matching", status))
            self.telemetry_read = any(self._matching.values())
            if self._background:
                self._pub_thread = _Publisher(self._publishers, on_error=self._attend)
                self._pub_thread.start()
            self._token = session.liveliness().declare_token(k.alive)
            self._ros.open(session)
        except zenoh.ZError as err:
            self.close()
            raise ZenohError(f"cannot declare the Zenoh entities: {err}") from err
        _log.info("zenoh session %s open, keys %s", session.zid(), self.keys.as_dict())
        return self

    def close(self) -> None:
        """Withdraw the liveliness token, stop the publisher thread, close the session."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self._ros.close()
        if self._pub_thread is not None:
            self._pub_thread.stop()
        for entity in self._declared:
            entity.undeclare()
        self._declared = []
        for pub in self._publishers.values():
            pub.undeclare()
        self._publishers = {}
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> ZenohIO:
        return self.open()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise ZenohError("ZenohIO: the session is not open")
        return self._session

    def set_status_provider(self, provider: StatusProvider | None) -> None:
        self._status_provider = provider

    # ---------------------------------------------------------------------------- inputs

    def take_inputs(self) -> InputBatch:
        """Everything received since the last call (newest twist, e-stop events, rejections)."""
        self._inputs_pending = False
        zero = self._zero.take()
        twist = self._twist.take()
        return InputBatch(
            twist, self._estop.take(), self._rejects.take(), None if zero is twist else zero
        )

    def feed(self, command_filter: CommandFilter, now: float) -> None:
        """take_inputs() into `command_filter` (shorthand for the loop); nothing to do when
        nothing arrived since the last take (the filter's stale timer runs in its step)."""
        if self._inputs_pending:  # take_inputs and ingest, in line (the same orders)
            self._inputs_pending = False
            # the twist before the e-stop events: an e-stop left for the next cycle is
            # newer than every twist taken now
            zero, twist = self._zero.take(), self._twist.take()
            estop, rejections = self._estop.take(), self._rejects.take()
            for reason, count, detail in rejections:
                command_filter.count_rejected(reason, count, detail, now)
            for command, at in estop:
                command_filter.offer_estop(command, at)
            if zero is not None and zero is not twist:
                command_filter.offer_twist(*zero)
            if twist is not None:
                command_filter.offer_twist(*twist)

    def poll(self, command_filter: CommandFilter, now: float) -> tuple[ResetCommand, float] | None:
        """The loop's one call per cycle: if anything was handed over since the last poll
        (`attention`), check(), feed() and take_reset() (the reset request is returned);
        else nothing at all."""
        if not self.attention:
            return None
        self.attention = False  # before the takes: a hand-over racing with them is seen next
        if self._failed:
            self.check()
        self.feed(command_filter, now)
        return self.take_reset()

    def _attend(self) -> None:
        """A publisher thread stored its failure."""
        self._failed = self.attention = True

    def take_reset(self) -> tuple[ResetCommand, float] | None:
        """The newest valid reset request since the last call (and its arrival time), or None."""
        return self._reset.take()

    def _guard(self, what: str, fn: Callable[[], None]) -> None:
        try:
            fn()
        except CommandError as err:
            self._rejected(err)
        except Exception as err:  # a bug: keep it for check(), never lose it
            self._callback_failed(what, err)

    def _rejected(self, err: CommandError) -> None:
        """A refused input: its reason counted and logged (rate-limited), one decode failure."""
        self._rejects.add(reason_for(err), log_safe(str(err), 200))
        self._inputs_pending = self.attention = True
        with self._lock:
            self._decode_failures += 1

    def _callback_failed(self, what: str, err: Exception) -> None:
        """A bug in a callback: logged and kept for the loop (`poll`/`check` re-raise it)."""
        _log.exception("zenoh callback %s failed", what)
        self._callback_error = err
        self._failed = self.attention = True

    def _payload(self, sample: zenoh.Sample, what: str) -> bytes:
        """The sample's bytes, after its size cap (OversizeCommandError, counted)."""
        size = len(sample.payload)
        if size > INPUT_CAPS[what]:
            with self._lock:
                self._oversize[what] += 1
        check_size(size, INPUT_CAPS[what], what)
        return sample.payload.to_bytes()

    def _put_twist(self, command: TwistCommand, sender: str | None = None) -> None:
        """Screen, count, arbitrate and store one decoded command (its arrival time is taken
        under the lock, so the slot sees commands in arrival order). sender: the rmw GID (hex)
        if known; else the command's own source names it."""
        encoding = command.encoding
        screen = self._twist_screen
        rejection = screen(command) if screen is not None else None
        with self._lock:
            self._received[encoding._value_] += 1  # .value: a Python-level property
            if rejection is None:
                now = self._clock()
                arbiter = self._arbiter
                source = sender if sender is not None else command.source
                if arbiter is None or arbiter.offer(encoding, source, now).accepted:
                    event = (command, now)
                    if not (command.vx or command.vy or command.wz):
                        self._zero.put(event)  # the re-arm gate must see it, even if replaced
                    self._twist.put(event)
                    self._inputs_pending = self.attention = True
                return
        self._rejects.add(*rejection)
        self._inputs_pending = self.attention = True

    def _on_json_twist(self, sample: zenoh.Sample) -> None:
        # _guard, _payload and the decoder's usual case written out: a twist arrives every
        # 50 ms or so, on a thread whose caches are cold by then, where every call layer costs
        # (the same checks, in order). The usual message, a JSON object of three finite floats
        # with at most a valid source and a float stamp, is read here; anything else goes to
        # twist_from_json, which raises what it always raised.
        try:
            payload = sample.payload
            size = len(payload)
            if size > _JSON_TWIST_CAP:
                with self._lock:
                    self._oversize["cmd_vel"] += 1
                check_size(size, _JSON_TWIST_CAP, "cmd_vel")
            command = None
            try:
                text = payload.to_string()  # UTF-8, strict (else the decoder says so)
                obj, end = _SCAN_JSON(text, 0)
            except Exception:  # not the usual case: the decoder says what is wrong
                obj, end = None, -1
            if type(obj) is dict and end == len(text):
                vx, vy, wz = obj.get("vx"), obj.get("vy"), obj.get("wz")
                source, stamp = obj.get("source", _JSON), obj.get("stamp")
                isfinite = math.isfinite
                if (
                    type(vx) is float
                    and type(vy) is float
                    and type(wz) is float
                    and isfinite(vx)
                    and isfinite(vy)
                    and isfinite(wz)
                    and type(source) is str
                    and 0 < len(source) <= MAX_SOURCE_CHARS
                    and source.isprintable()
                    and (
                        (type(stamp) is float and isfinite(stamp))
                        or (stamp is None and "stamp" not in obj)
                    )
                ):
                    command = TwistCommand(vx, vy, wz, CommandEncoding.JSON, source, stamp)
            if command is None:
                command = twist_from_json(payload.to_bytes())
            self._put_twist(command)
        except CommandError as err:
            self._rejected(err)
        except Exception as err:  # a bug: keep it for check(), never lose it
            self._callback_failed("cmd_vel", err)

    def _on_bridge_twist(self, sample: zenoh.Sample) -> None:
        # written out as _on_json_twist (the same checks as _guard and _payload, in order)
        try:
            payload = sample.payload
            size = len(payload)
            if size > _BRIDGE_TWIST_CAP:
                with self._lock:
                    self._oversize["cmd_vel bridge"] += 1
                check_size(size, _BRIDGE_TWIST_CAP, "cmd_vel bridge")
            raw = payload.to_bytes()
            self._put_twist(
                twist_from_cdr(raw, CommandEncoding.CDR_BRIDGE)
                if size == CDR_TWIST_BYTES
                else twist_command_from_bridge(raw)
            )
        except CommandError as err:
            self._rejected(err)
        except Exception as err:  # a bug: keep it for check(), never lose it
            self._callback_failed("cmd_vel bridge", err)

    def _on_rmw_twist(self, sample: zenoh.Sample) -> None:
        def handle() -> None:
            # Screened first (domain, type hash, attachment, order: ros_io.RosEdge), then the
            # arbitration knows the sender by the attachment's GID.
            payload = self._payload(sample, "cmd_vel rmw")
            attachment = None if sample.attachment is None else sample.attachment.to_bytes()
            got = self._ros.command_and_sender(str(sample.key_expr), payload, attachment)
            if got is not None:
                self._put_twist(*got)

        self._guard("cmd_vel rmw", handle)

    def _on_estop(self, sample: zenoh.Sample) -> None:
        """Fail safe: whatever arrives here and is no well-formed release engages the stop."""
        at = self._clock()
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                command = EstopCommand(True, ANONYMOUS_ESTOP, "a delete on the e-stop key")
            elif len(sample.payload) > INPUT_CAPS["estop"]:
                with self._lock:
                    self._oversize["estop"] += 1
                size, cap = len(sample.payload), INPUT_CAPS["estop"]
                command = EstopCommand(
                    True, ANONYMOUS_ESTOP, f"payload of {size} bytes, longer than {cap}"
                )
            else:
                command = estop_from_payload(sample.payload.to_bytes())
        except Exception as err:  # still a stop, whatever failed
            command = EstopCommand(True, ANONYMOUS_ESTOP, f"undecodable ({type(err).__name__})")
        self._estop.put(command, at)
        self._inputs_pending = self.attention = True
        with self._lock:
            self._received["estop"] += 1
            if command.failsafe is not None:
                self._estop_failsafe += 1

    def _on_reset(self, sample: zenoh.Sample) -> None:
        at = self._clock()
        with self._lock:
            self._received["reset"] += 1
        try:
            command = reset_from_json(self._payload(sample, "reset"))
        except CommandError as err:
            with self._lock:
                self._reset_rejected += 1
                n = self._reset_rejected
            if n <= 3 or n % 100 == 0:  # never a log line per message of a flood
                _log.warning("reset ignored (%d so far): %s", n, log_safe(str(err), 200))
            return
        except Exception as err:
            self._callback_failed("reset", err)
            return
        self._reset.put((command, at))
        self.attention = True

    # ---------------------------------------------------------------------------- status

    def stats(self) -> dict[str, Any]:
        """Counters of the edge (JSON-ready): received per encoding, decode failures, ..."""
        with self._lock:
            out: dict[str, Any] = {
                "received": dict(self._received),
                "decode_failures": self._decode_failures,
                "status_queries": self._queries,
                "oversize": dict(self._oversize),
                "estop_failsafe": self._estop_failsafe,
                "reset_rejected": self._reset_rejected,
            }
        out["twist_replaced"] = self._twist.replaced
        if self._pub_thread is not None:
            out["published"] = dict(self._pub_thread.published)
            out["telemetry_replaced"] = dict(self._pub_thread.replaced)
        else:
            out["published"] = dict(self._direct_published)
        skipped = self.telemetry_unread_cycles
        out["telemetry_unread"] = {name: n + skipped for name, n in self._unread.items()}
        out["keys"] = self.keys.as_dict()
        out["ros"] = self._ros.stats()
        if self._session is not None:
            out["zid"] = str(self._session.zid())
        return out

    def arbitration(self) -> dict[str, Any]:
        """The arbiter's state (JSON-ready): active input and source, counts per source."""
        if self._arbiter is None:
            return {"enabled": False}
        with self._lock:
            return self._arbiter.snapshot(self._clock())

    def arbitration_active(self) -> dict[str, str] | None:
        """{"input", "source"} of the sender that drives now, None if none (or no arbiter)."""
        if self._arbiter is None:
            return None
        with self._lock:
            active = self._arbiter.active(self._clock())
        return None if active is None else {"input": active[0], "source": active[1]}

    def _on_status_query(self, query: zenoh.Query) -> None:
        with self._lock:
            self._queries += 1
        payload_in = query.payload
        if payload_in is not None and len(payload_in) > INPUT_CAPS["status query"]:
            with self._lock:
                self._oversize["status query"] += 1
            cap = INPUT_CAPS["status query"]
            query.reply_err(f"query payload of {len(payload_in)} bytes, longer than {cap}")
            return
        try:
            status: dict[str, Any] = dict(self._status_provider() if self._status_provider else {})
            status["zenoh"] = self.stats()
            status["arbitration"] = self.arbitration()
            payload = encode_json(status)
        except Exception as err:  # the provider's bug: answer with an error, keep serving
            _log.exception("status provider failed")
            query.reply_err(f"status provider failed: {type(err).__name__}: {err}")
            return
        query.reply(self.keys.status, payload, encoding="application/json")

    # --------------------------------------------------------------------------- telemetry

    def publish_odom(self, message: Mapping[str, Any]) -> None:
        """Publish a ``{prefix}/odom`` message (see telemetry.odom_message). Never blocks long."""
        self._publish("odom", message)

    def wanted(self, name: str) -> bool:
        """Whether any subscriber (of any session: dashboard, bridge, client) matches the
        ``odom`` / ``state`` publisher now, so that the loop builds a message only for a
        reader. Counted in stats()["telemetry_unread"] when not; True when unknown (before
        open), so that such a publish still raises."""
        matching = self._matching.get(name) if self._publishers else None
        if matching is None:
            return True
        if not matching:
            self._unread[name] += 1
        return matching

    def _on_matching(self, name: str, status: Any) -> None:
        self._matching[name] = bool(getattr(status, "matching", status))
        self.telemetry_read = any(self._matching.values())

    def publish_state(self, message: StateMessage | Mapping[str, Any]) -> None:
        """Publish a ``{prefix}/state`` message: a telemetry.StateMessage (shaped to JSON by
        the publisher thread, only if no newer one replaced it) or its dict."""
        self._publish("state", message)

    def ros_wanted(self) -> bool:
        """Whether anybody reads odom, tf or joint_states for ROS 2 (ros_io.RosEdge.wanted)."""
        return self._ros.wanted()

    def publish_ros(self, sample: OdometrySample) -> None:
        """Publish odom, tf and joint_states for ROS 2 (ros_io.RosEdge, off-thread)."""
        self._ros.submit(sample)

    def _publish(self, name: str, message: Message) -> None:
        if self._pub_thread is not None:
            self._pub_thread.submit(name, message)
            return
        publisher = self._publishers.get(name)
        if publisher is None:
            raise ZenohError("ZenohIO: publish before open() or after close()")
        publisher.put(encode_json(_wire(message)))
        self._direct_published[name] += 1

    # ------------------------------------------------------------------------------ health

    def check(self) -> None:
        """Re-raise an exception stored by the publisher thread or a callback (then clear it)."""
        if self._pub_thread is not None and self._pub_thread.error is not None:
            err = self._pub_thread.error
            raise PpfError(f"telemetry publisher thread failed: {err!r}") from err
        if self._ros.error is not None:
            raise PpfError(f"ROS publisher thread failed: {self._ros.error!r}") from self._ros.error
        if self._callback_error is not None:
            err2, self._callback_error = self._callback_error, None
            raise PpfError(f"a zenoh callback failed: {err2!r}") from err2
