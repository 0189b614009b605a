"""The driver as a ROS 2 citizen, seen by an outside client that knows only rmw_zenoh's formats.

The outside client here uses nothing of ppf_driver's ROS code: a plain Zenoh session on loopback,
rmw_zenoh's documented liveliness token and data key formats (parsed here), and rosbags (Jazzy
type store) for the RIHS01 type hashes and as the CDR (de)serialiser. It must

- see the node, its subscriptions and publishers with their types and hashes (``@ros2_lv``),
- decode nav_msgs/Odometry, tf2_msgs/TFMessage and sensor_msgs/JointState, each with an rmw
  attachment, whose pose follows the simulated base,
- drive the base with geometry_msgs/TwistStamped (with an attachment, as rclcpp would send),
- and find that a Twist on another ROS domain, a wrong type hash or a missing attachment
  does nothing (and is counted).
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from ppf_driver.service.zenoh_config import loopback_config
from testkit.service_rig import DEADLINE, SEND_PERIOD, Rig, wait_for

TS = get_typestore(Stores.ROS2_JAZZY)
GID = bytes(range(100, 116))


def dds(ros_type: str) -> str:
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def rmw_key(domain: int, topic: str, ros_type: str) -> str:
    """rmw_zenoh's data key: <domain>/<topic without the leading '/'>/<type>/<hash>."""
    return f"{domain}/{topic.strip('/')}/{dds(ros_type)}/{TS.hash_rihs01(ros_type)}"


def attachment(seq: int) -> bytes:
    """rmw_zenoh's attachment (zenoh-ext serialised int64, int64, 16-byte sequence)."""
    return struct.pack("<qqB16s", seq, time.time_ns(), 16, GID)


@dataclass(frozen=True)
class Token:
    """One parsed rmw_zenoh liveliness token."""

    domain: int
    kind: str
    namespace: str
    node: str
    topic: str | None = None
    type: str | None = None
    type_hash: str | None = None


def parse_token(key: str) -> Token:
    parts = key.split("/")
    assert parts[0] == "@ros2_lv", key
    # @ros2_lv/<domain>/<zid>/<nid>/<id>/<kind>/<enclave>/<namespace>/<node>
    #     [/<topic>/<type>/<hash>/<qos>]
    assert len(parts) in (9, 13), key
    demangle = lambda s: s.replace("%", "/")  # noqa: E731
    topic = type_ = type_hash = None
    if len(parts) == 13:
        topic, type_, type_hash = demangle(parts[9]), parts[10], parts[11]
        qos = parts[12].split(":")
        assert len(qos) == 6, parts[12]
    return Token(
        int(parts[1]), parts[5], demangle(parts[7]), demangle(parts[8]), topic, type_, type_hash
    )


@dataclass
class Received:
    lock: threading.Lock = field(default_factory=threading.Lock)
    messages: dict[str, list[tuple[Any, bytes | None]]] = field(default_factory=dict)

    def add(self, name: str, message: Any, att: bytes | None) -> None:
        with self.lock:
            self.messages.setdefault(name, []).append((message, att))

    def last(self, name: str) -> tuple[Any, bytes | None] | None:
        with self.lock:
            got = self.messages.get(name)
            return got[-1] if got else None

    def count(self, name: str) -> int:
        with self.lock:
            return len(self.messages.get(name, []))


def subscribe(session: zenoh.Session, received: Received, topic: str, ros_type: str) -> Any:
    def on_sample(sample: zenoh.Sample) -> None:
        message = TS.deserialize_cdr(sample.payload.to_bytes(), ros_type)
        att = None if sample.attachment is None else sample.attachment.to_bytes()
        received.add(topic, message, att)

    return session.declare_subscriber(rmw_key(0, topic, ros_type), on_sample)


def twist_stamped(vx: float, vy: float, wz: float) -> bytes:
    m = TS.types
    now = time.time_ns()
    msg = m["geometry_msgs/msg/TwistStamped"](
        header=m["std_msgs/msg/Header"](
            stamp=m["builtin_interfaces/msg/Time"](sec=now // 10**9, nanosec=now % 10**9),
            frame_id="base_link",
        ),
        twist=twist_msg(vx, vy, wz),
    )
    return bytes(TS.serialize_cdr(msg, "geometry_msgs/msg/TwistStamped"))


def twist_msg(vx: float, vy: float, wz: float) -> Any:
    v3 = TS.types["geometry_msgs/msg/Vector3"]
    return TS.types["geometry_msgs/msg/Twist"](
        linear=v3(x=vx, y=vy, z=0.0), angular=v3(x=0.0, y=0.0, z=wz)
    )


def yaw_of(q: Any) -> float:
    return 2.0 * math.atan2(q.z, q.w)


OUTPUTS = {
    "/odom": "nav_msgs/msg/Odometry",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/joint_states": "sensor_msgs/msg/JointState",
}


@dataclass
class Outside:
    """The service (ros_rate_hz 25) and an outside client's Zenoh session subscribed to its
    ROS outputs (`received`)."""

    rig: Rig
    session: zenoh.Session
    received: Received
    open: bool = True

    def last(self, topic: str) -> tuple[Any, bytes | None]:
        got = self.received.last(topic)
        assert got is not None, f"no {topic} message"
        return got

    def standing_outputs(self) -> None:
        """Wait for two messages of each output (the base standing)."""
        for name in OUTPUTS:
            wait_for(lambda n=name: self.received.count(n) >= 2, f"two {name} messages")  # type: ignore[misc]

    def close(self) -> None:
        if self.open:
            self.open = False
            self.session.close()


@pytest.fixture
def outside(make_rig: Callable[..., Rig]) -> Iterator[Outside]:
    rig = make_rig("cia402", zenoh={"ros_rate_hz": 25.0})
    ros = Outside(rig, zenoh.open(loopback_config(connect=[rig.port])), Received())
    subs = [subscribe(ros.session, ros.received, t, ty) for t, ty in OUTPUTS.items()]
    try:
        yield ros
    finally:
        if ros.open:
            for sub in subs:
                sub.undeclare()
        ros.close()


def test_an_outside_ros2_client_sees_the_node_its_subscriptions_and_publishers(
    outside: Outside,
) -> None:
    tokens: list[Token] = []

    def graph() -> bool:
        tokens[:] = [
            parse_token(str(r.ok.key_expr))
            for r in outside.session.liveliness().get("@ros2_lv/0/**", timeout=2.0)
            if r.ok is not None
        ]
        return len(tokens) >= 6

    wait_for(graph, "the node's liveliness tokens")
    nodes = {(t.namespace, t.node) for t in tokens if t.kind == "NN"}
    assert nodes == {("/", "ppf_driver")}
    endpoints = {(t.kind, t.topic, t.type, t.type_hash) for t in tokens if t.kind != "NN"}
    expected = {
        ("MS", "/cmd_vel", "geometry_msgs/msg/Twist"),
        ("MS", "/cmd_vel", "geometry_msgs/msg/TwistStamped"),
        *(("MP", topic, ros_type) for topic, ros_type in OUTPUTS.items()),
    }
    assert endpoints == {(k, t, dds(ty), TS.hash_rihs01(ty)) for k, t, ty in expected}
    assert all(t.domain == 0 and t.node == "ppf_driver" for t in tokens)


def test_an_outside_ros2_client_decodes_the_outputs_with_their_attachments(
    outside: Outside,
) -> None:
    outside.standing_outputs()
    odom, att = outside.last("/odom")
    assert odom.header.frame_id == "odom" and odom.child_frame_id == "base_link"
    cov = np.asarray(odom.pose.covariance).reshape(6, 6)
    assert np.all(np.diag(cov) > 0) and np.all(cov == np.diag(np.diag(cov)))
    assert att is not None and len(att) == 33
    seq, stamp, n = struct.unpack_from("<qqB", att)
    assert seq >= 2 and n == 16 and abs(stamp - time.time_ns()) < 5e9
    tf, _ = outside.last("/tf")
    assert [(t.header.frame_id, t.child_frame_id) for t in tf.transforms] == [("odom", "base_link")]
    joints, _ = outside.last("/joint_states")
    assert len(joints.name) == 8 and len(joints.position) == 8 and len(joints.velocity) == 8
    assert joints.name[0] == "fl_caster_rotation_joint"


def test_a_twist_on_another_domain_a_wrong_type_hash_or_no_attachment_does_nothing(
    outside: Outside,
) -> None:
    rig = outside.rig
    twist_cdr = bytes(TS.serialize_cdr(twist_msg(0.3, 0.0, 0.0), "geometry_msgs/msg/Twist"))
    bad = [
        (rmw_key(42, "/cmd_vel", "geometry_msgs/msg/Twist"), twist_cdr, attachment(1)),
        (
            f"0/cmd_vel/{dds('geometry_msgs/msg/Twist')}/RIHS01_whatever",
            twist_cdr,
            attachment(2),
        ),
        (rmw_key(0, "/cmd_vel", "geometry_msgs/msg/Twist"), twist_cdr, None),
    ]
    end = time.monotonic() + 1.0
    while time.monotonic() < end:
        for key, payload, att in bad:
            outside.session.put(key, payload, attachment=att)
        time.sleep(SEND_PERIOD)
    assert rig.standing()
    status = rig.status()["zenoh"]
    assert status["received"]["cdr-rmw"] == 0  # none reached the command filter
    rejected = status["ros"]["rejected"]
    assert rejected["wrong_domain"] >= 10
    assert rejected["wrong_type_hash"] >= 10
    assert rejected["bad_attachment"] >= 10


def test_a_twist_stamped_drives_the_base_and_the_outputs_follow(outside: Outside) -> None:
    rig = outside.rig
    outside.standing_outputs()
    odom0, _ = outside.last("/odom")
    x0, yaw0 = odom0.pose.pose.position.x, yaw_of(odom0.pose.pose.orientation)
    cov0 = odom0.pose.covariance[0]
    key = rmw_key(0, "/cmd_vel", "geometry_msgs/msg/TwistStamped")
    seq = iter(range(11, 10**9))

    def send() -> None:
        outside.session.put(key, twist_stamped(0.3, 0.0, 0.4), attachment=attachment(next(seq)))

    wait_for(rig.reaches((0.3, 0.0, 0.4), rel=0.05), "the base at the TwistStamped", send)
    for _ in range(20):
        send()
        time.sleep(SEND_PERIOD)
    odom, _ = outside.last("/odom")
    truth = rig.truth()
    assert odom.twist.twist.linear.x == pytest.approx(0.3, abs=0.03)
    assert odom.twist.twist.angular.z == pytest.approx(0.4, abs=0.04)
    pose = odom.pose.pose
    assert math.hypot(pose.position.x - x0, pose.position.y) > 0.1
    assert yaw_of(pose.orientation) != pytest.approx(yaw0, abs=0.05)
    # The pose follows the true base (the sim's ground truth, from its own start pose).
    assert pose.position.x == pytest.approx(float(truth.pose[0]), abs=0.05)
    assert pose.position.y == pytest.approx(float(truth.pose[1]), abs=0.05)
    tf, _ = outside.last("/tf")
    assert tf.transforms[0].transform.translation.x == pytest.approx(pose.position.x, abs=0.05)
    joints, _ = outside.last("/joint_states")
    assert max(abs(v) for v in joints.velocity[4:]) > 1.0  # the wheels roll (rad/s)
    assert odom.pose.covariance[0] > cov0  # the covariance grew with the path
    outside.close()
    wait_for(rig.standing, "the base to stop when the TwistStamped stops", deadline=DEADLINE)


def test_ros_outputs_follow_ros_rate_hz_and_the_node_leaves_with_the_service(
    make_rig: Callable[..., Rig],
) -> None:
    """At 50 Hz with ros_rate_hz = 10, one ROS publication per 5 cycles (counts, not times),
    for a reader; with none, no sample is built (counted as unread)."""
    rig = make_rig("cia402", service={"rate_hz": 50.0}, zenoh={"ros_rate_hz": 10.0})
    unread = rig.status()["zenoh"]["ros"]["unread"]
    wait_for(lambda: rig.status()["zenoh"]["ros"]["unread"] > unread, "unread ROS samples")
    assert not any(rig.status()["zenoh"]["ros"]["published"].values())
    session = zenoh.open(loopback_config(connect=[rig.port]))
    try:
        readers = [
            session.declare_subscriber(key, lambda _s: None)
            for key in ("odom", "tf", "joint_states")  # the bridge keys
        ]
        wait_for(
            lambda: all(rig.status()["zenoh"]["ros"]["published"].values()),
            "publications for the readers",
        )
        first = rig.status()
        time.sleep(2.0)
        last = rig.status()
        cycles = last["health"]["loop"]["cycles"] - first["health"]["loop"]["cycles"]
        published = last["zenoh"]["ros"]["published"]
        before = first["zenoh"]["ros"]["published"]
        for topic in ("/odom", "/tf", "/joint_states"):
            n = published[topic] - before[topic]
            assert cycles / 5 - 3 <= n <= cycles / 5 + 3, (topic, n, cycles)
        for reader in readers:
            reader.undeclare()
        # The node leaves the ROS graph with the service: its tokens are withdrawn.

        def tokens() -> int:
            replies = session.liveliness().get("@ros2_lv/0/**", timeout=2.0)
            return sum(1 for r in replies if r.ok is not None)

        wait_for(lambda: tokens() == 6, "the six tokens of the running node")
        rig.service.stop()
        wait_for(lambda: tokens() == 0, "the tokens withdrawn when the service stops")
    finally:
        session.close()
