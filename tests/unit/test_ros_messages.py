"""ROS 2 codecs against independent references: rosbags (Jazzy type store: RIHS01 hashes, CDR)
and zenoh's own zenoh-ext serialiser (rmw_zenoh's attachment)."""

from __future__ import annotations

import contextlib
import math
import struct

import numpy as np
import pytest
import zenoh
import zenoh.ext as zext
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from ppf_driver.errors import CommandError, MalformedCommandError, NonFiniteCommandError
from ppf_driver.service.codecs import CommandEncoding, twist_to_cdr
from ppf_driver.service.ros_messages import (
    UNMEASURED_VARIANCE,
    Attachment,
    OdometrySample,
    RosEncoder,
    RosType,
    attachment_from_bytes,
    joint_state_to_cdr,
    odometry_to_cdr,
    pose_covariance,
    tf_to_cdr,
    twist_command_from_bridge,
    twist_command_from_stamped,
    twist_stamped_to_cdr,
)

TS = get_typestore(Stores.ROS2_JAZZY)
NAMES = tuple(f"j{i}" for i in range(8))


def sample(**overrides: object) -> OdometrySample:
    values: dict[str, object] = {
        "stamp_ns": 1_765_000_000_123_456_789,
        "x": 1.5,
        "y": -0.25,
        "yaw": 0.7,
        "vx": 0.3,
        "vy": -0.1,
        "wz": 0.4,
        "distance": 2.0,
        "turned": 1.0,
        "steer_position": (0.1, 0.2, 0.3, 0.4),
        "steer_velocity": (1.0, 2.0, 3.0, 4.0),
        "wheel_position": (10.0, 20.0, 30.0, 40.0),
        "wheel_velocity": (-1.0, -2.0, -3.0, -4.0),
    }
    values.update(overrides)
    return OdometrySample(**values)  # type: ignore[arg-type]


@pytest.mark.parametrize("ros_type", list(RosType))
def test_type_hashes_and_names_are_rosbags_jazzy(ros_type: RosType) -> None:
    assert ros_type.type_hash == TS.hash_rihs01(ros_type.value)
    package, _, name = ros_type.value.split("/")
    assert ros_type.dds_name == f"{package}::msg::dds_::{name}_"


def test_odometry_decodes_with_rosbags() -> None:
    s = sample()
    msg = TS.deserialize_cdr(odometry_to_cdr(s, "odom", "base_link"), "nav_msgs/msg/Odometry")
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_765_000_000, 123_456_789)
    assert (msg.header.frame_id, msg.child_frame_id) == ("odom", "base_link")
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    assert (p.x, p.y, p.z) == (1.5, -0.25, 0.0)
    assert 2 * math.atan2(q.z, q.w) == pytest.approx(0.7) and q.x == q.y == 0.0
    t = msg.twist.twist
    assert (t.linear.x, t.linear.y, t.angular.z) == (0.3, -0.1, 0.4)
    pose_cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert np.array_equal(pose_cov, np.diag(np.diag(pose_cov)))
    assert pose_cov[2, 2] == pose_cov[3, 3] == pose_cov[4, 4] == UNMEASURED_VARIANCE
    assert 0 < pose_cov[0, 0] == pose_cov[1, 1] < 0.01
    twist_cov = np.asarray(msg.twist.covariance).reshape(6, 6)
    assert np.all(np.diag(twist_cov) > 0)


def test_tf_and_joint_state_decode_with_rosbags() -> None:
    s = sample()
    tf = TS.deserialize_cdr(tf_to_cdr(s, "odom", "base_link"), "tf2_msgs/msg/TFMessage")
    assert len(tf.transforms) == 1
    t = tf.transforms[0]
    assert (t.header.frame_id, t.child_frame_id) == ("odom", "base_link")
    assert (t.transform.translation.x, t.transform.translation.y) == (1.5, -0.25)
    js = TS.deserialize_cdr(joint_state_to_cdr(s, NAMES), "sensor_msgs/msg/JointState")
    assert list(js.name) == list(NAMES)
    assert list(js.position) == [0.1, 0.2, 0.3, 0.4, 10.0, 20.0, 30.0, 40.0]
    assert list(js.velocity) == [1.0, 2.0, 3.0, 4.0, -1.0, -2.0, -3.0, -4.0]
    assert len(js.effort) == 0
    with pytest.raises(ValueError, match="7 names for 8"):
        joint_state_to_cdr(s, NAMES[:7])


def test_outputs_are_byte_identical_to_rosbags_serialisation() -> None:
    """Not just decodable: the same bytes rosbags writes (alignment, string padding)."""
    s = sample()
    for data, ros_type in (
        (odometry_to_cdr(s, "odom", "base_link"), "nav_msgs/msg/Odometry"),
        (tf_to_cdr(s, "odom", "base_link"), "tf2_msgs/msg/TFMessage"),
        (joint_state_to_cdr(s, NAMES), "sensor_msgs/msg/JointState"),
    ):
        assert bytes(TS.serialize_cdr(TS.deserialize_cdr(data, ros_type), ros_type)) == data


def _rosbags_twist_stamped(vx: float, vy: float, wz: float, frame: str, le: bool) -> bytes:
    m = TS.types
    v3 = m["geometry_msgs/msg/Vector3"]
    msg = m["geometry_msgs/msg/TwistStamped"](
        header=m["std_msgs/msg/Header"](
            stamp=m["builtin_interfaces/msg/Time"](sec=12, nanosec=500_000_000), frame_id=frame
        ),
        twist=m["geometry_msgs/msg/Twist"](
            linear=v3(x=vx, y=vy, z=0.0), angular=v3(x=0.0, y=0.0, z=wz)
        ),
    )
    return bytes(TS.serialize_cdr(msg, "geometry_msgs/msg/TwistStamped", little_endian=le))


@pytest.mark.parametrize("le", [True, False])
@pytest.mark.parametrize("frame", ["", "base_link", "abc"])
def test_twist_stamped_from_rosbags(le: bool, frame: str) -> None:
    cmd = twist_command_from_stamped(_rosbags_twist_stamped(0.2, -0.1, 0.3, frame, le))
    assert cmd.as_tuple() == (0.2, -0.1, 0.3)
    assert cmd.stamp == 12.5 and cmd.encoding is CommandEncoding.CDR_RMW
    assert _rosbags_twist_stamped(0.2, -0.1, 0.3, "base_link", True) == twist_stamped_to_cdr(
        0.2, -0.1, 0.3, 12_500_000_000, "base_link"
    )


def test_bridge_key_tells_twist_from_twist_stamped_by_length() -> None:
    assert twist_command_from_bridge(twist_to_cdr(0.1, 0, 0)).as_tuple() == (0.1, 0.0, 0.0)
    stamped = twist_command_from_bridge(_rosbags_twist_stamped(0.4, 0, 0, "", True))
    assert stamped.as_tuple() == (0.4, 0.0, 0.0)
    assert stamped.encoding is CommandEncoding.CDR_BRIDGE
    assert min(len(_rosbags_twist_stamped(0, 0, 0, "", le)) for le in (True, False)) > 52


def test_twist_stamped_rejections() -> None:
    good = _rosbags_twist_stamped(0.1, 0, 0, "base_link", True)
    with pytest.raises(NonFiniteCommandError):
        twist_command_from_stamped(_rosbags_twist_stamped(math.nan, 0, 0, "", True))
    with pytest.raises(MalformedCommandError, match="truncated"):
        twist_command_from_stamped(good[:-8])
    with pytest.raises(MalformedCommandError, match="after the message"):
        twist_command_from_stamped(good + bytes(8))
    with pytest.raises(MalformedCommandError, match="header"):
        twist_command_from_stamped(b"\x07\x07\x00\x00" + good[4:])
    with pytest.raises(MalformedCommandError, match="longer than"):
        twist_command_from_stamped(good[:4] + bytes(2000))
    huge_string = good[:12] + struct.pack("<I", 10**9) + good[16:]
    with pytest.raises(MalformedCommandError, match="impossible"):
        twist_command_from_stamped(huge_string)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_raise_only_command_errors(data: bytes) -> None:
    for payload in (data, b"\x00\x01\x00\x00" + data):
        with contextlib.suppress(CommandError):
            twist_command_from_stamped(payload)
        with contextlib.suppress(CommandError):
            twist_command_from_bridge(payload)
        with contextlib.suppress(CommandError):
            attachment_from_bytes(payload)


def test_attachment_is_zenoh_ext_serialisation_of_int64_int64_gid() -> None:
    gid = bytes(range(16))
    att = Attachment(7, 1_765_000_000_000_000_000, gid)
    reference = zext.z_serialize((zext.Int64(7), zext.Int64(1_765_000_000_000_000_000), gid))
    assert att.encode() == reference.to_bytes()
    assert attachment_from_bytes(reference.to_bytes()) == att
    seq, stamp, back = zext.z_deserialize(
        tuple[zext.Int64, zext.Int64, bytes], zenoh.ZBytes(att.encode())
    )
    assert (seq, stamp, back) == (7, 1_765_000_000_000_000_000, gid)
    with pytest.raises(MalformedCommandError, match="missing"):
        attachment_from_bytes(None)
    with pytest.raises(MalformedCommandError, match="33 bytes"):
        attachment_from_bytes(att.encode()[:-1])
    with pytest.raises(MalformedCommandError, match="GID length"):
        attachment_from_bytes(att.encode()[:16] + b"\x11" + gid)
    with pytest.raises(ValueError, match="16 bytes"):
        Attachment(1, 1, b"short")


def test_pose_covariance_grows_with_path_and_rotation() -> None:
    still = pose_covariance(0.0, 0.0)
    driven = pose_covariance(10.0, 0.0)
    turned = pose_covariance(0.0, 6.0)
    assert still[0] > 0 and still[35] > 0
    assert driven[0] == pytest.approx((0.001 + 0.02 * 10.0) ** 2)
    assert driven[35] > still[35] and turned[35] > still[35] and turned[0] == still[0]


finite = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(
    stamp=st.integers(0, 2**31 * 1_000_000_000 - 1),  # int32 seconds (ROS 2 Time)
    pose=st.tuples(finite, finite, finite),
    twist=st.tuples(finite, finite, finite),
    path=st.tuples(finite, finite),
    joints=st.lists(finite, min_size=16, max_size=16),
)
def test_the_template_encoder_writes_the_reference_bytes(
    stamp: int,
    pose: tuple[float, float, float],
    twist: tuple[float, float, float],
    path: tuple[float, float],
    joints: list[float],
) -> None:
    """RosEncoder (templates laid out once) == odometry_to_cdr, tf_to_cdr, joint_state_to_cdr."""
    s = sample(
        stamp_ns=stamp,
        x=pose[0],
        y=pose[1],
        yaw=pose[2],
        vx=twist[0],
        vy=twist[1],
        wz=twist[2],
        distance=path[0],
        turned=path[1],
        steer_position=tuple(joints[0:4]),
        steer_velocity=tuple(joints[4:8]),
        wheel_position=tuple(joints[8:12]),
        wheel_velocity=tuple(joints[12:16]),
    )
    for frames in (("odom", "base_link"), ("robot1/odom", "robot1/base_footprint")):
        enc = RosEncoder(*frames, NAMES)
        assert enc.odometry(s) == odometry_to_cdr(s, *frames)
        assert enc.tf(s) == tf_to_cdr(s, *frames)
        assert enc.joint_state(s) == joint_state_to_cdr(s, NAMES)
    with pytest.raises(ValueError, match="8 names for 6 positions"):
        three = (0.0, 0.0, 0.0)
        RosEncoder("odom", "base_link", NAMES).joint_state(
            sample(
                steer_position=three,
                steer_velocity=three,
                wheel_position=three,
                wheel_velocity=three,
            )
        )
