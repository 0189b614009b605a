"""The ROS 2 side of the Zenoh edge: graph tokens, rmw cmd_vel screening, odom/tf/joint_states.

`RosEdge` is owned by ZenohIO: `open(session)` declares the node's liveliness tokens and the
publishers, `close()` withdraws them. Inputs: `command_from_rmw(key, payload, attachment)`
screens a sample of the rmw_zenoh cmd_vel subscription (``*/<topic>/*/*``): the domain, the type
(Twist or TwistStamped), its RIHS01 hash and the attachment must be right, else it is counted
per reason (`RosReject`) and dropped, as rmw_zenoh itself would never deliver it. Outputs:
`submit(sample)` hands an OdometrySample to the ``ppf-ros-pub`` thread (latest wins), which
encodes Odometry, TFMessage and JointState and puts each on its rmw_zenoh key (with the
attachment: sequence number, source time, the publisher's GID) and its zenoh-bridge-ros2dds key.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from enum import Enum
from functools import partial
from typing import Any

import zenoh

from ppf_driver.errors import MalformedCommandError
from ppf_driver.service.codecs import CommandEncoding, TwistCommand, twist_from_cdr
from ppf_driver.service.ros_graph import Entity, RosGraph, RosSettings, RosTopic
from ppf_driver.service.ros_messages import (
    Attachment,
    OdometrySample,
    RosEncoder,
    RosType,
    attachment_from_bytes,
    twist_command_from_stamped,
)
from ppf_driver.service.wake import Wake

_log = logging.getLogger(__name__)

#: GIDs whose last sequence number is remembered (oldest forgotten first).
MAX_TRACKED_SENDERS = 64
_LOG_INTERVAL = 1.0  # s: at most one log line per reject reason per interval


class RosReject(Enum):
    """Why a sample on the rmw_zenoh cmd_vel key was dropped before decoding."""

    WRONG_DOMAIN = "wrong_domain"
    WRONG_TYPE = "wrong_type"
    WRONG_TYPE_HASH = "wrong_type_hash"
    BAD_ATTACHMENT = "bad_attachment"
    OUT_OF_ORDER = "out_of_order"


_CMD_TYPES = {t.dds_name: t for t in (RosType.TWIST, RosType.TWIST_STAMPED)}


class RosEdge:
    """Graph tokens, cmd_vel screening and the ROS outputs of one ZenohIO session.

    settings: node, namespace, rate, frames, joints. cmd_vel_topic: the cmd_vel topic without
    its leading '/' (ZenohKeys.ros_topic). domain: the ROS domain accepted and published on
    (None: accept any, publish on 0). num_wheels: for the joint names.
    wall_clock_ns: source time of the attachments (ns since the epoch).
    """

    def __init__(
        self,
        settings: RosSettings,
        *,
        cmd_vel_topic: str,
        domain: int | None,
        num_wheels: int = 4,
        wall_clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.settings = settings
        self.domain = domain
        self.publish_domain = 0 if domain is None else domain
        self.joint_names = settings.joints(num_wheels)
        self._encoder = RosEncoder(settings.odom_frame, settings.base_frame, self.joint_names)
        self._wall_ns = wall_clock_ns
        #: called by the publisher thread after it stored a failure (ZenohIO's attention)
        self.on_error: Callable[[], None] | None = None
        cmd = "/" + cmd_vel_topic.strip("/")
        self.subscriptions = (RosTopic(cmd, RosType.TWIST), RosTopic(cmd, RosType.TWIST_STAMPED))
        self.odom = RosTopic(settings.topic("odom"), RosType.ODOMETRY)
        self.tf = RosTopic(settings.topic("tf"), RosType.TF_MESSAGE, depth=100)
        self.joint_states = RosTopic(settings.topic("joint_states"), RosType.JOINT_STATE)
        self._lock = threading.Lock()
        self._rejected = dict.fromkeys(RosReject, 0)
        self._unread = 0  # samples not built: no reader of any output (wanted)
        self._last_log = dict.fromkeys(RosReject, -_LOG_INTERVAL)
        self._last_seq: OrderedDict[bytes, int] = OrderedDict()
        self._tokens: list[Any] = []
        self._listeners: list[Any] = []
        self._thread: _RosPublisher | None = None
        self.graph: RosGraph | None = None

    @property
    def publications(self) -> tuple[RosTopic, ...]:
        return (self.odom, self.tf, self.joint_states)

    # ------------------------------------------------------------------ lifecycle
    def open(self, session: zenoh.Session) -> None:
        """Declare the tokens (node, subscriptions, publishers) and the publishers."""
        self.graph = RosGraph(
            self.publish_domain,
            str(session.zid()),
            self.settings,
            self.subscriptions,
            self.publications,
        )
        liveliness = session.liveliness()
        self._tokens = [liveliness.declare_token(e.key) for e in self.graph.entities()]
        drop = zenoh.CongestionControl.DROP
        outputs: list[_Output] = []
        for topic in self.publications:
            entity = self.graph.publisher(topic)
            rmw = session.declare_publisher(topic.key(self.publish_domain), congestion_control=drop)
            bridge = session.declare_publisher(topic.bridge_key, congestion_control=drop)
            output = _Output(topic, entity, rmw, bridge)
            # Who reads, kept by Zenoh's matching listeners (listener first, then the current
            # status, so no change between the two is lost): a put for no reader is skipped
            # (Zenoh would route it nowhere); the graph tokens stay, so ROS tools see the
            # topics and their types whether or not anybody subscribes.
            for which, pub in (("rmw", rmw), ("bridge", bridge)):
                self._listeners.append(
                    pub.declare_matching_listener(partial(output.on_matching, which))
                )
                output.on_matching(which, pub.matching_status)
            outputs.append(output)
        self._thread = _RosPublisher(outputs, self._encode, self._wall_ns, self.on_error)
        self._thread.start()

    def close(self) -> None:
        for listener in self._listeners:
            listener.undeclare()
        self._listeners = []
        if self._thread is not None:
            self._thread.stop()
            self._thread.undeclare()
        for token in self._tokens:
            token.undeclare()
        self._tokens = []

    @property
    def error(self) -> BaseException | None:
        return None if self._thread is None else self._thread.error

    # ------------------------------------------------------------------ inputs
    def _reject(self, reason: RosReject, detail: str) -> None:
        now = time.monotonic()
        with self._lock:
            self._rejected[reason] += 1
            log = now - self._last_log[reason] >= _LOG_INTERVAL
            if log:
                self._last_log[reason] = now
        if log:
            _log.warning("rmw cmd_vel dropped (%s): %s", reason.value, detail)

    def command_from_rmw(
        self, key: str, payload: bytes, attachment: bytes | None
    ) -> TwistCommand | None:
        """Screen and decode one sample of the rmw cmd_vel subscription.

        Returns None for a sample that is not for this node (counted per RosReject); raises
        MalformedCommandError / NonFiniteCommandError for bytes that do not decode.
        """
        got = self.command_and_sender(key, payload, attachment)
        return None if got is None else got[0]

    def command_and_sender(
        self, key: str, payload: bytes, attachment: bytes | None
    ) -> tuple[TwistCommand, str] | None:
        """`command_from_rmw`, and the sender: its publisher GID (hex) from the attachment."""
        chunks = key.split("/")
        domain, type_name, type_hash = chunks[0], chunks[-2], chunks[-1]
        if not domain.isdigit() or (self.domain is not None and domain != str(self.domain)):
            want = "any" if self.domain is None else str(self.domain)
            self._reject(RosReject.WRONG_DOMAIN, f"domain {domain!r} (accepted: {want}) on {key}")
            return None
        ros_type = _CMD_TYPES.get(type_name)
        if ros_type is None:
            self._reject(RosReject.WRONG_TYPE, f"type {type_name!r} on {key}")
            return None
        if type_hash != ros_type.type_hash:
            self._reject(
                RosReject.WRONG_TYPE_HASH,
                f"type hash {type_hash!r} for {ros_type.value}, expected {ros_type.type_hash}",
            )
            return None
        try:
            meta = attachment_from_bytes(attachment)
        except MalformedCommandError as err:
            self._reject(RosReject.BAD_ATTACHMENT, f"{err} on {key}")
            return None
        if not self._in_order(meta):
            self._reject(
                RosReject.OUT_OF_ORDER,
                f"sequence number {meta.sequence_number} from {meta.gid.hex()} not after the last",
            )
            return None
        if ros_type is RosType.TWIST:
            return twist_from_cdr(payload, CommandEncoding.CDR_RMW), meta.gid.hex()
        return twist_command_from_stamped(payload, CommandEncoding.CDR_RMW), meta.gid.hex()

    def _in_order(self, meta: Attachment) -> bool:
        with self._lock:
            last = self._last_seq.get(meta.gid)
            if last is not None and meta.sequence_number <= last:
                return False
            self._last_seq[meta.gid] = meta.sequence_number
            self._last_seq.move_to_end(meta.gid)
            while len(self._last_seq) > MAX_TRACKED_SENDERS:
                self._last_seq.popitem(last=False)
        return True

    # ------------------------------------------------------------------ outputs
    def wanted(self) -> bool:
        """Whether any subscriber (rmw_zenoh, the bridge, a Zenoh client) matches one of the
        outputs now, so that the loop builds a sample only for a reader (counted in
        stats()["unread"] when not); True before open(), so that such a submit still runs."""
        thread = self._thread
        if thread is None:
            return True
        for o in thread.outputs:  # (a loop, not any() of a generator: no frame per output)
            if o.rmw_matching or o.bridge_matching:
                return True
        self._unread += 1
        return False

    def submit(self, sample: OdometrySample) -> None:
        """Hand one sample to the publisher thread (latest wins; never blocks long)."""
        if self._thread is not None:
            self._thread.submit(sample)

    def _encode(self, topic: RosTopic, sample: OdometrySample) -> bytes:
        if topic is self.odom:
            return self._encoder.odometry(sample)
        if topic is self.tf:
            return self._encoder.tf(sample)
        return self._encoder.joint_state(sample)

    def stats(self) -> dict[str, Any]:
        """JSON-ready counters: rejects per reason, published per topic, the keys."""
        with self._lock:
            rejected = {r.value: n for r, n in self._rejected.items()}
        out: dict[str, Any] = {
            "domain": self.domain,
            "node": self.settings.ros_namespace.rstrip("/") + "/" + self.settings.node,
            "rejected": rejected,
            "keys": {t.name: t.key(self.publish_domain) for t in self.publications},
        }
        out["unread"] = self._unread
        if self._thread is not None:
            out["published"] = dict(self._thread.published)
            out["replaced"] = self._thread.replaced
        return out


class _Output:
    """One ROS output: its rmw_zenoh and bridge publishers, its GID and sequence number."""

    def __init__(self, topic: RosTopic, entity: Entity, rmw: Any, bridge: Any) -> None:
        self.topic = topic
        self.entity = entity
        self.rmw = rmw
        self.bridge = bridge
        self.sequence = 0
        self.rmw_matching = True  # a subscriber matches (matching listener; True: unknown)
        self.bridge_matching = True

    @property
    def matching(self) -> bool:
        return self.rmw_matching or self.bridge_matching

    def on_matching(self, which: str, status: Any) -> None:
        matching = bool(getattr(status, "matching", status))  # a MatchingStatus (or a bool)
        if which == "rmw":
            self.rmw_matching = matching
        else:
            self.bridge_matching = matching


class _RosPublisher(threading.Thread):
    """Encodes and puts the ROS outputs off the control loop (latest-wins slot)."""

    def __init__(
        self,
        outputs: list[_Output],
        encode: Callable[[RosTopic, OdometrySample], bytes],
        wall_ns: Callable[[], int],
        on_error: Callable[[], None] | None = None,
    ) -> None:
        super().__init__(name="ppf-ros-pub", daemon=True)
        self._on_error = on_error
        self.outputs = outputs
        self._encode = encode
        self._wall_ns = wall_ns
        self._lock = threading.Lock()
        self._pending: OdometrySample | None = None
        self._wake = Wake()
        self._stopping = False
        self.error: BaseException | None = None
        self.published = {o.topic.name: 0 for o in outputs}
        self.replaced = 0

    def submit(self, sample: OdometrySample) -> None:
        with self._lock:
            if self._pending is not None:
                self.replaced += 1
            self._pending = sample
        self._wake.set()

    def stop(self, timeout: float = 2.0) -> None:
        self._stopping = True
        self._wake.set()
        if self.is_alive():
            self.join(timeout)

    def undeclare(self) -> None:
        for o in self.outputs:
            o.rmw.undeclare()
            o.bridge.undeclare()
        self.outputs = []

    def run(self) -> None:
        try:
            while True:
                self._wake.wait()
                with self._lock:
                    sample, self._pending = self._pending, None
                if sample is not None:
                    for o in self.outputs:
                        if not (o.rmw_matching or o.bridge_matching):
                            continue  # nobody reads this topic: not encoded, not put
                        payload = self._encode(o.topic, sample)
                        if o.rmw_matching:
                            o.sequence += 1
                            meta = Attachment(o.sequence, self._wall_ns(), o.entity.gid)
                            o.rmw.put(payload, attachment=meta.encode())
                        if o.bridge_matching:
                            o.bridge.put(payload)
                        self.published[o.topic.name] += 1
                if self._stopping:
                    return
        except BaseException as err:  # stored; ZenohIO.check() re-raises it
            self.error = err
            _log.exception("ROS publisher thread failed")
            if self._on_error is not None:
                self._on_error()
