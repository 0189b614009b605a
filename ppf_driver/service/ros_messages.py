"""ROS 2 messages of the driver as CDR, and rmw_zenoh's attachment: pure codecs, no Zenoh.

In:  ``geometry_msgs/TwistStamped`` (and ``geometry_msgs/Twist`` through codecs.twist_from_cdr),
     CDR_LE or CDR_BE. Decoders raise only `CommandError` subclasses, whatever the bytes.
Out: ``nav_msgs/Odometry``, ``tf2_msgs/TFMessage`` (one odom -> base_link transform),
     ``sensor_msgs/JointState``, always CDR_LE (what every ROS 2 node on x86 and ARM sends).

CDR (XCDR1, as rmw_zenoh and DDS carry it): a 4-byte encapsulation header (``00 01 00 00`` little
endian, ``00 00 00 00`` big endian), then the fields in declaration order, each primitive aligned
to its own size counted from the end of the header; a string is a uint32 length that includes
the terminating NUL, the bytes, then the NUL; a sequence is a uint32 count, then the elements.

Attachment (rmw_zenoh on Jazzy and later, zenoh-cpp's ``zenoh::ext::Serializer``): int64
sequence_number, int64 source_timestamp (ns since the epoch), then the 16-byte source GID as a
sequence: a LEB128 length (one byte, 0x10) and the bytes, little endian: 33 bytes in all.

Type hashes (RIHS01) are constants here: tests recompute them with rosbags' type store (Jazzy).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import Enum

from ppf_driver.errors import MalformedCommandError, NonFiniteCommandError
from ppf_driver.service.codecs import (
    CDR_BE_HEADER,
    CDR_LE_HEADER,
    CDR_TWIST_BYTES,
    CommandEncoding,
    TwistCommand,
    twist_from_cdr,
)


class RosType(Enum):
    """The ROS 2 message types the driver speaks: value = the ROS name (package/msg/Name)."""

    TWIST = "geometry_msgs/msg/Twist"
    TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
    ODOMETRY = "nav_msgs/msg/Odometry"
    TF_MESSAGE = "tf2_msgs/msg/TFMessage"
    JOINT_STATE = "sensor_msgs/msg/JointState"

    @property
    def dds_name(self) -> str:
        """The DDS type name rmw_zenoh puts in keys and tokens: ``pkg::msg::dds_::Name_``."""
        package, kind, name = self.value.split("/")
        return f"{package}::{kind}::dds_::{name}_"

    @property
    def type_hash(self) -> str:
        """RIHS01 type hash (ROS 2 Jazzy and later)."""
        return TYPE_HASHES[self]


TYPE_HASHES: dict[RosType, str] = {
    RosType.TWIST: "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    RosType.TWIST_STAMPED: (
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
    ),
    RosType.ODOMETRY: "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    RosType.TF_MESSAGE: ("RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087"),
    RosType.JOINT_STATE: (
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
    ),
}

MAX_TWIST_STAMPED_BYTES = 1024
"""Longest accepted TwistStamped payload (bytes): a frame_id of up to ~950 characters."""

GID_BYTES = 16
ATTACHMENT_BYTES = 33
_ATTACHMENT = struct.Struct(f"<qqB{GID_BYTES}s")

# --------------------------------------------------------------------------- covariance
#: Standard deviation of the odometry position per metre driven (m/m): 2 % of the path, the
#: usual figure for wheel odometry on a hard floor (slip, wheel radius and axis tolerance).
POSE_XY_STD_PER_M = 0.02
#: Standard deviation of the odometry yaw per radian turned and per metre driven (rad/rad,
#: rad/m): steered caster wheels scrub while the base turns.
POSE_YAW_STD_PER_RAD = 0.05
POSE_YAW_STD_PER_M = 0.01
#: Floor of the pose standard deviations (m, rad), so a covariance is never exactly zero.
POSE_STD_MIN = 0.001
#: Twist standard deviations: a floor (m/s, rad/s, the encoder quantisation over one cycle)
#: plus a share of the speed (slip).
TWIST_LINEAR_STD_MIN = 0.005
TWIST_ANGULAR_STD_MIN = 0.01
TWIST_STD_PER_SPEED = 0.05
#: Variance of what a planar base never measures (z, roll, pitch and their rates): "unknown",
#: the value ROS 2 consumers (robot_localization, Nav2) read as "ignore this component".
UNMEASURED_VARIANCE = 1.0e6


@dataclass(frozen=True, slots=True)
class Attachment:
    """rmw_zenoh's per-sample attachment: sequence number (from 1), source time (ns), GID."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes

    def __post_init__(self) -> None:
        if len(self.gid) != GID_BYTES:
            raise ValueError(f"Attachment.gid: expected {GID_BYTES} bytes, got {len(self.gid)}")

    def encode(self) -> bytes:
        """The 33 bytes rmw_zenoh's AttachmentData::serialize_to_zbytes produces."""
        return _ATTACHMENT.pack(
            self.sequence_number, self.source_timestamp_ns, GID_BYTES, bytes(self.gid)
        )


def attachment_from_bytes(data: bytes | None) -> Attachment:
    """Decode an rmw_zenoh attachment; raises MalformedCommandError (absent, wrong size)."""
    if data is None:
        raise MalformedCommandError("rmw attachment: missing (rmw_zenoh drops such samples)")
    if len(data) != ATTACHMENT_BYTES:
        raise MalformedCommandError(
            f"rmw attachment: expected {ATTACHMENT_BYTES} bytes (int64, int64, 16-byte GID), "
            f"got {len(data)}: {bytes(data[:40]).hex()}"
        )
    seq, stamp, length, gid = _ATTACHMENT.unpack(data)
    if length != GID_BYTES:
        raise MalformedCommandError(f"rmw attachment: GID length {length}, expected {GID_BYTES}")
    return Attachment(seq, stamp, gid)


# --------------------------------------------------------------------------- CDR writer


class _CdrWriter:
    """Little-endian CDR writer; alignment counted from the end of the encapsulation header."""

    def __init__(self) -> None:
        self._buf = bytearray(CDR_LE_HEADER)

    def _align(self, n: int) -> None:
        pad = (-(len(self._buf) - 4)) % n
        self._buf += b"\x00" * pad

    def u32(self, value: int) -> None:
        self._align(4)
        self._buf += struct.pack("<I", value)

    def i32(self, value: int) -> None:
        self._align(4)
        self._buf += struct.pack("<i", value)

    def f64s(self, *values: float) -> int:
        """Append float64 values; returns the offset of the first (for a template)."""
        self._align(8)
        at = len(self._buf)
        self._buf += struct.pack(f"<{len(values)}d", *values)
        return at

    def string(self, value: str) -> None:
        data = value.encode("utf-8")
        self.u32(len(data) + 1)
        self._buf += data + b"\x00"

    def header(self, stamp_ns: int, frame_id: str) -> None:
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        self.i32(sec)
        self.u32(nanosec)
        self.string(frame_id)

    def f64_sequence(self, values: tuple[float, ...]) -> int:
        """Append a sequence of float64; returns the offset of the first value."""
        self.u32(len(values))
        if values:
            return self.f64s(*values)
        return len(self._buf)

    def bytes(self) -> bytes:
        return bytes(self._buf)


def quaternion_from_yaw(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by `yaw` (rad) about z."""
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


@dataclass(frozen=True, slots=True)
class OdometrySample:
    """What the ROS outputs of one publication carry (the loop fills it, the edge encodes it).

    stamp_ns: wall-clock time (ns since the epoch, ROS time). x, y (m), yaw (rad): pose in the
    odom frame. vx, vy (m/s), wz (rad/s): measured body twist (base_link frame).
    distance (m), turned (rad): path length and total |rotation| so far (for the covariance).
    steer_position, steer_velocity (rad, rad/s), wheel_position, wheel_velocity (rad, rad/s):
    per wheel module, W1..W4; wheel values are the rolling of the wheel (coupling removed).
    """

    stamp_ns: int
    x: float
    y: float
    yaw: float
    vx: float
    vy: float
    wz: float
    distance: float
    turned: float
    steer_position: tuple[float, ...]
    steer_velocity: tuple[float, ...]
    wheel_position: tuple[float, ...]
    wheel_velocity: tuple[float, ...]


def _diag6(values: tuple[float, float, float, float, float, float]) -> tuple[float, ...]:
    out = [0.0] * 36
    for i, v in enumerate(values):
        out[i * 7] = v
    return tuple(out)


def pose_covariance(distance: float, turned: float) -> tuple[float, ...]:
    """Row-major 6x6 (x, y, z, roll, pitch, yaw) covariance of the odometry pose (m², rad²).

    Dead reckoning: the standard deviation grows with the path (POSE_XY_STD_PER_M) and the
    rotation (POSE_YAW_STD_PER_RAD); z, roll and pitch are UNMEASURED_VARIANCE.
    """
    xy = POSE_STD_MIN + POSE_XY_STD_PER_M * abs(distance)
    yaw = POSE_STD_MIN + POSE_YAW_STD_PER_RAD * abs(turned) + POSE_YAW_STD_PER_M * abs(distance)
    u = UNMEASURED_VARIANCE
    return _diag6((xy * xy, xy * xy, u, u, u, yaw * yaw))


def twist_covariance(vx: float, vy: float, wz: float) -> tuple[float, ...]:
    """Row-major 6x6 covariance of the measured body twist (m²/s², rad²/s²)."""
    lin = TWIST_LINEAR_STD_MIN + TWIST_STD_PER_SPEED * math.hypot(vx, vy)
    ang = TWIST_ANGULAR_STD_MIN + TWIST_STD_PER_SPEED * abs(wz)
    u = UNMEASURED_VARIANCE
    return _diag6((lin * lin, lin * lin, u, u, u, ang * ang))


def odometry_to_cdr(sample: OdometrySample, frame_id: str, child_frame_id: str) -> bytes:
    """``nav_msgs/Odometry``: pose in `frame_id`, twist in `child_frame_id`, with covariance."""
    w = _CdrWriter()
    w.header(sample.stamp_ns, frame_id)
    w.string(child_frame_id)
    w.f64s(sample.x, sample.y, 0.0, *quaternion_from_yaw(sample.yaw))
    w.f64s(*pose_covariance(sample.distance, sample.turned))
    w.f64s(sample.vx, sample.vy, 0.0, 0.0, 0.0, sample.wz)
    w.f64s(*twist_covariance(sample.vx, sample.vy, sample.wz))
    return w.bytes()


def tf_to_cdr(sample: OdometrySample, frame_id: str, child_frame_id: str) -> bytes:
    """``tf2_msgs/TFMessage`` with one transform `frame_id` -> `child_frame_id` (the pose)."""
    w = _CdrWriter()
    w.u32(1)
    w.header(sample.stamp_ns, frame_id)
    w.string(child_frame_id)
    w.f64s(sample.x, sample.y, 0.0, *quaternion_from_yaw(sample.yaw))
    return w.bytes()


def joint_state_to_cdr(sample: OdometrySample, names: tuple[str, ...]) -> bytes:
    """``sensor_msgs/JointState``: steering joints then wheel joints (`names`, 2M), no effort."""
    position = (*sample.steer_position, *sample.wheel_position)
    velocity = (*sample.steer_velocity, *sample.wheel_velocity)
    if not len(names) == len(position) == len(velocity):
        raise ValueError(
            f"joint_state_to_cdr: {len(names)} names for {len(position)} positions and "
            f"{len(velocity)} velocities"
        )
    w = _CdrWriter()
    w.header(sample.stamp_ns, "")
    w.u32(len(names))
    for name in names:
        w.string(name)
    w.f64_sequence(position)
    w.f64_sequence(velocity)
    w.f64_sequence(())
    return w.bytes()


# --------------------------------------------------------------------------- fixed layouts

_STAMP = struct.Struct("<iI")  # builtin_interfaces/Time: sec, nanosec
_F64 = struct.Struct("<d")
_POSE = struct.Struct("<7d")  # x, y, z and the quaternion x, y, z, w
_TWIST = struct.Struct("<6d")
#: Offsets (in float64s) of the measured entries on a 6x6 covariance's diagonal: x, y, yaw.
_DIAGONAL = (0, 7, 35)
#: The header stamp right after the 4-byte encapsulation header (int32 alignment holds).
_STAMP_AT = 4


class RosEncoder:
    """The ROS outputs of one RosEdge (frames and joint names fixed for its life), encoded
    into templates laid out once: each message's bytes are a copy of its template with the
    sample's values packed in at fixed offsets. Byte for byte what odometry_to_cdr, tf_to_cdr
    and joint_state_to_cdr write (a test checks), at a fraction of their cost on the
    publisher thread."""

    def __init__(self, frame_id: str, child_frame_id: str, joint_names: tuple[str, ...]) -> None:
        self.frame_id = frame_id
        self.child_frame_id = child_frame_id
        self.joint_names = joint_names
        # nav_msgs/Odometry: header, child frame, pose (7), its covariance (36), twist (6),
        # its covariance (36); the template carries the unmeasured variances
        zero_pose = pose_covariance(0.0, 0.0)
        zero_twist = twist_covariance(0.0, 0.0, 0.0)
        w = _CdrWriter()
        w.header(0, frame_id)
        w.string(child_frame_id)
        self._odom_pose = w.f64s(*([0.0] * 7))
        self._odom_pose_cov = w.f64s(*zero_pose)
        self._odom_twist = w.f64s(*([0.0] * 6))
        self._odom_twist_cov = w.f64s(*zero_twist)
        self._odom = w.bytes()
        # tf2_msgs/TFMessage with one transform
        w = _CdrWriter()
        w.u32(1)
        w.header(0, frame_id)
        w.string(child_frame_id)
        self._tf_stamp = 8  # after the encapsulation header and the sequence count
        self._tf_pose = w.f64s(*([0.0] * 7))
        self._tf = w.bytes()
        # sensor_msgs/JointState: positions and velocities of the 2M joints, no effort
        n = len(joint_names)
        w = _CdrWriter()
        w.header(0, "")
        w.u32(n)
        for name in joint_names:
            w.string(name)
        self._js_position = w.f64_sequence((0.0,) * n)
        self._js_velocity = w.f64_sequence((0.0,) * n)
        w.f64_sequence(())
        self._js = w.bytes()
        self._js_values = struct.Struct(f"<{n}d")

    def odometry(self, sample: OdometrySample) -> bytes:
        """``nav_msgs/Odometry`` (odometry_to_cdr with this encoder's frames)."""
        buf = bytearray(self._odom)
        _STAMP.pack_into(buf, _STAMP_AT, *divmod(int(sample.stamp_ns), 1_000_000_000))
        qz, qw = math.sin(sample.yaw / 2.0), math.cos(sample.yaw / 2.0)
        _POSE.pack_into(buf, self._odom_pose, sample.x, sample.y, 0.0, 0.0, 0.0, qz, qw)
        xy = POSE_STD_MIN + POSE_XY_STD_PER_M * abs(sample.distance)
        yaw = (
            POSE_STD_MIN
            + POSE_YAW_STD_PER_RAD * abs(sample.turned)
            + POSE_YAW_STD_PER_M * abs(sample.distance)
        )
        self._diagonal(buf, self._odom_pose_cov, xy * xy, yaw * yaw)
        vx, vy, wz = sample.vx, sample.vy, sample.wz
        _TWIST.pack_into(buf, self._odom_twist, vx, vy, 0.0, 0.0, 0.0, wz)
        lin = TWIST_LINEAR_STD_MIN + TWIST_STD_PER_SPEED * math.hypot(vx, vy)
        ang = TWIST_ANGULAR_STD_MIN + TWIST_STD_PER_SPEED * abs(wz)
        self._diagonal(buf, self._odom_twist_cov, lin * lin, ang * ang)
        return bytes(buf)

    @staticmethod
    def _diagonal(buf: bytearray, at: int, planar: float, angular: float) -> None:
        x, y, yaw = _DIAGONAL
        _F64.pack_into(buf, at + 8 * x, planar)
        _F64.pack_into(buf, at + 8 * y, planar)
        _F64.pack_into(buf, at + 8 * yaw, angular)

    def tf(self, sample: OdometrySample) -> bytes:
        """``tf2_msgs/TFMessage`` (tf_to_cdr with this encoder's frames)."""
        buf = bytearray(self._tf)
        _STAMP.pack_into(buf, self._tf_stamp, *divmod(int(sample.stamp_ns), 1_000_000_000))
        qz, qw = math.sin(sample.yaw / 2.0), math.cos(sample.yaw / 2.0)
        _POSE.pack_into(buf, self._tf_pose, sample.x, sample.y, 0.0, 0.0, 0.0, qz, qw)
        return bytes(buf)

    def joint_state(self, sample: OdometrySample) -> bytes:
        """``sensor_msgs/JointState`` (joint_state_to_cdr with this encoder's names)."""
        position = (*sample.steer_position, *sample.wheel_position)
        velocity = (*sample.steer_velocity, *sample.wheel_velocity)
        n = len(self.joint_names)
        if not n == len(position) == len(velocity):
            raise ValueError(
                f"joint_state_to_cdr: {n} names for {len(position)} positions and "
                f"{len(velocity)} velocities"
            )
        buf = bytearray(self._js)
        _STAMP.pack_into(buf, _STAMP_AT, *divmod(int(sample.stamp_ns), 1_000_000_000))
        self._js_values.pack_into(buf, self._js_position, *position)
        self._js_values.pack_into(buf, self._js_velocity, *velocity)
        return bytes(buf)


# --------------------------------------------------------------------------- CDR reader


class _CdrReader:
    """Bounds-checked CDR reader of either byte order; errors are MalformedCommandError."""

    def __init__(self, payload: bytes, what: str) -> None:
        self._what = what
        head = bytes(payload[:4])
        if head == CDR_LE_HEADER:
            self._order = "<"
        elif head == CDR_BE_HEADER:
            self._order = ">"
        else:
            raise MalformedCommandError(
                f"{what}: encapsulation header {head.hex(' ')} is neither CDR_LE (00 01 00 00) "
                "nor CDR_BE (00 00 00 00)"
            )
        self._data = bytes(payload)
        self._pos = 4

    def _take(self, size: int, align: int) -> bytes:
        self._pos += (-(self._pos - 4)) % align
        end = self._pos + size
        if end > len(self._data):
            raise MalformedCommandError(
                f"{self._what}: truncated at byte {self._pos} of {len(self._data)}"
            )
        out = self._data[self._pos : end]
        self._pos = end
        return out

    def u32(self) -> int:
        value: int = struct.unpack(self._order + "I", self._take(4, 4))[0]
        return value

    def i32(self) -> int:
        value: int = struct.unpack(self._order + "i", self._take(4, 4))[0]
        return value

    def f64s(self, n: int) -> tuple[float, ...]:
        values: tuple[float, ...] = struct.unpack(f"{self._order}{n}d", self._take(8 * n, 8))
        return values

    def string(self) -> str:
        length = self.u32()
        if length == 0 or length > len(self._data):
            raise MalformedCommandError(f"{self._what}: string length {length} is impossible")
        raw = self._take(length, 1)
        if raw[-1] != 0:
            raise MalformedCommandError(f"{self._what}: string not NUL-terminated")
        try:
            return raw[:-1].decode("utf-8")
        except UnicodeDecodeError as err:
            raise MalformedCommandError(f"{self._what}: string is not UTF-8") from err

    def done(self) -> None:
        # Up to 3 bytes of padding after the last field are allowed (DDS pads to 4).
        if len(self._data) - self._pos > 3:
            raise MalformedCommandError(
                f"{self._what}: {len(self._data) - self._pos} bytes after the message"
            )


@dataclass(frozen=True, slots=True)
class TwistStampedMessage:
    """A decoded TwistStamped: header (stamp in ns since the epoch, frame_id) and the twist."""

    stamp_ns: int
    frame_id: str
    linear: tuple[float, float, float]
    angular: tuple[float, float, float]


def twist_stamped_from_cdr(payload: bytes) -> TwistStampedMessage:
    """Decode a CDR ``geometry_msgs/TwistStamped``; raises MalformedCommandError or
    NonFiniteCommandError (any of the six values NaN or Inf)."""
    what = "cmd_vel CDR TwistStamped"
    if len(payload) > MAX_TWIST_STAMPED_BYTES:
        raise MalformedCommandError(
            f"{what}: {len(payload)} bytes, longer than {MAX_TWIST_STAMPED_BYTES}"
        )
    r = _CdrReader(payload, what)
    sec = r.i32()
    nanosec = r.u32()
    frame_id = r.string()
    values = r.f64s(6)
    r.done()
    if not all(math.isfinite(v) for v in values):
        raise NonFiniteCommandError(f"{what}: values must be finite, got {values!r}")
    return TwistStampedMessage(
        sec * 1_000_000_000 + nanosec,
        frame_id,
        (values[0], values[1], values[2]),
        (values[3], values[4], values[5]),
    )


def twist_command_from_stamped(
    payload: bytes, encoding: CommandEncoding = CommandEncoding.CDR_RMW
) -> TwistCommand:
    """A TwistCommand from a CDR TwistStamped (the header stamp becomes the sender's stamp, s).

    Raises MalformedCommandError, NonFiniteCommandError; a frame_id other than "" or the base
    frame is not checked (Nav2 sends "base_link" or "", teleop nodes often "").
    """
    msg = twist_stamped_from_cdr(payload)
    return TwistCommand(
        msg.linear[0],
        msg.linear[1],
        msg.angular[2],
        encoding,
        encoding.value,
        msg.stamp_ns / 1e9,
    )


def twist_command_from_bridge(payload: bytes) -> TwistCommand:
    """The bridge key (zenoh-bridge-ros2dds) carries no type: a 52-byte payload is a Twist,
    any other length a TwistStamped (which is never 52 bytes: at least 68)."""
    if len(payload) == CDR_TWIST_BYTES:
        return twist_from_cdr(payload, CommandEncoding.CDR_BRIDGE)
    return twist_command_from_stamped(payload, CommandEncoding.CDR_BRIDGE)


def twist_stamped_to_cdr(
    vx: float, vy: float, wz: float, stamp_ns: int = 0, frame_id: str = "base_link"
) -> bytes:
    """Encode a CDR_LE ``geometry_msgs/TwistStamped`` (the client side)."""
    w = _CdrWriter()
    w.header(stamp_ns, frame_id)
    w.f64s(float(vx), float(vy), 0.0, 0.0, 0.0, float(wz))
    return w.bytes()
