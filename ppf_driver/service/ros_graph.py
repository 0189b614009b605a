"""The driver as a ROS 2 node in rmw_zenoh's graph: names, topic keys, liveliness tokens, GIDs.

rmw_zenoh (Jazzy and later) builds the ROS graph from liveliness tokens, one per entity:

    @ros2_lv/<domain>/<zid>/<nid>/<id>/<kind>/<enclave>/<namespace>/<node>
        [/<topic>/<type>/<type hash>/<qos>]          (publishers and subscriptions)

kind: NN node, MP publisher, MS subscription. Names are "mangled": every '/' becomes '%', so
the empty namespace "/" is '%' and the topic "/cmd_vel" is '%cmd_vel'. qos is
``reliability:durability:history,depth:deadline s,ns:lifespan s,ns:liveliness,lease s,ns`` with
an empty field for rmw_zenoh's default (reliable, volatile, keep last, ...): a depth of 10 is
``::,10:,:,:,,``. Data goes on ``<domain>/<topic without its leading '/'>/<type>/<type hash>``.

The GID of an entity (in every sample's attachment) is a 16-byte hash of its token's key
expression, as rmw_zenoh does (it uses XXH3-128; this module uses BLAKE2b-128: any stable
16-byte id unique per entity is what subscribers rely on).
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass, field
from enum import Enum

from ppf_driver.errors import ConfigError
from ppf_driver.service.ros_messages import RosType

ADMIN_SPACE = "@ros2_lv"
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_FRAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_./\-]*$")

#: Joint names of the Care-O-bot 3 base (cob_description), wheel modules W1..W4 =
#: front-left, back-left, back-right, front-right.
COB3_STEER_JOINTS = (
    "fl_caster_rotation_joint",
    "bl_caster_rotation_joint",
    "br_caster_rotation_joint",
    "fr_caster_rotation_joint",
)
COB3_WHEEL_JOINTS = (
    "fl_caster_r_wheel_joint",
    "bl_caster_r_wheel_joint",
    "br_caster_r_wheel_joint",
    "fr_caster_r_wheel_joint",
)


class EntityKind(Enum):
    """rmw_zenoh's entity kinds in a liveliness token."""

    NODE = "NN"
    PUBLISHER = "MP"
    SUBSCRIPTION = "MS"


def mangle(name: str) -> str:
    """rmw_zenoh's mangle_name: '/' -> '%'."""
    return name.replace("/", "%")


def default_joint_names(num_wheels: int) -> tuple[str, ...]:
    """Steering joints then wheel joints: Care-O-bot 3's names for 4 wheels, else generic."""
    if num_wheels == 4:
        return COB3_STEER_JOINTS + COB3_WHEEL_JOINTS
    steer = tuple(f"wheel{i + 1}_steer_joint" for i in range(num_wheels))
    return steer + tuple(f"wheel{i + 1}_drive_joint" for i in range(num_wheels))


@dataclass(frozen=True)
class RosSettings:
    """How the driver appears in ROS 2 (the ``ros_*`` keys of ``[zenoh]``).

    node: node name (default "ppf_driver"). namespace: "" (the root, "/") or e.g. "robot1"; it
    prefixes the node and every topic (cmd_vel, odom, tf, joint_states). rate_hz: rate of
    odom, tf and joint_states (Hz, 0.1..1000; at most the loop rate in effect).
    odom_frame, base_frame: frame ids of the odometry (odom -> base_link).
    joint_names: 2M names, steering joints W1..WM then wheel joints (empty: the default).
    """

    node: str = "ppf_driver"
    namespace: str = ""
    rate_hz: float = 20.0
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    joint_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.node, str) or not _NAME.match(self.node):
            raise ConfigError(
                f"zenoh ros_node: expected a ROS name (a letter, then letters, digits, _), "
                f"got {self.node!r}"
            )
        ns = self.namespace
        if not isinstance(ns, str) or (
            ns.strip("/") and not all(_NAME.match(c) for c in ns.strip("/").split("/"))
        ):
            raise ConfigError(
                f"zenoh ros_namespace: expected '' or names separated by '/', got {ns!r}"
            )
        r = self.rate_hz
        if (
            isinstance(r, bool)
            or not isinstance(r, int | float)
            or not (math.isfinite(r) and 0.1 <= r <= 1000.0)
        ):
            raise ConfigError(f"zenoh ros_rate_hz: expected a number in [0.1, 1000], got {r!r}")
        frames = (("ros_odom_frame", self.odom_frame), ("ros_base_frame", self.base_frame))
        for key, value in frames:
            if not isinstance(value, str) or not _FRAME.match(value):
                raise ConfigError(f"zenoh {key}: expected a frame id, got {value!r}")
        names = self.joint_names
        if not isinstance(names, tuple) or not all(
            isinstance(n, str) and _FRAME.match(n) for n in names
        ):
            raise ConfigError(f"zenoh ros_joint_names: expected a list of names, got {names!r}")
        if len(set(names)) != len(names):
            raise ConfigError(f"zenoh ros_joint_names: names must be unique, got {names!r}")

    @property
    def ros_namespace(self) -> str:
        """The node's namespace as ROS writes it: "/" or "/robot1"."""
        return "/" + self.namespace.strip("/")

    def topic(self, relative: str) -> str:
        """The absolute ROS topic of `relative` in this namespace, e.g. "/robot1/odom"."""
        ns = self.namespace.strip("/")
        return f"/{ns}/{relative}" if ns else f"/{relative}"

    def joints(self, num_wheels: int) -> tuple[str, ...]:
        names = self.joint_names or default_joint_names(num_wheels)
        if len(names) != 2 * num_wheels:
            raise ConfigError(
                f"zenoh ros_joint_names: expected {2 * num_wheels} names (steering then wheel "
                f"joints of {num_wheels} modules), got {len(names)}"
            )
        return names


@dataclass(frozen=True)
class RosTopic:
    """One topic endpoint of the node: absolute name, message type, history depth (QoS)."""

    name: str
    type: RosType
    depth: int = 10

    def key(self, domain: int) -> str:
        """The rmw_zenoh data key: ``<domain>/<topic>/<dds type>/<type hash>``."""
        return f"{domain}/{self.name.strip('/')}/{self.type.dds_name}/{self.type.type_hash}"

    @property
    def bridge_key(self) -> str:
        """The zenoh-bridge-ros2dds key: the topic without its leading '/'."""
        return self.name.strip("/")

    @property
    def qos(self) -> str:
        return f"::,{self.depth}:,:,:,,"


@dataclass(frozen=True)
class Entity:
    """One entity of the graph with its liveliness key expression and GID."""

    kind: EntityKind
    key: str
    topic: RosTopic | None = None
    gid: bytes = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "gid", hashlib.blake2b(self.key.encode(), digest_size=16).digest())


@dataclass(frozen=True)
class RosGraph:
    """The node and its endpoints for one Zenoh session (zid) in one ROS domain."""

    domain: int
    zid: str
    settings: RosSettings
    subscriptions: tuple[RosTopic, ...]
    publications: tuple[RosTopic, ...]

    def _key(self, entity_id: int, kind: EntityKind, topic: RosTopic | None) -> str:
        s = self.settings
        parts = [
            ADMIN_SPACE,
            str(self.domain),
            self.zid,
            "0",
            str(entity_id),
            kind.value,
            mangle("/"),
            mangle(s.ros_namespace),
            mangle(s.node),
        ]
        if topic is not None:
            parts += [mangle(topic.name), topic.type.dds_name, topic.type.type_hash, topic.qos]
        return "/".join(parts)

    def entities(self) -> tuple[Entity, ...]:
        """The node (id 0), its subscriptions, then its publishers (ids from 1)."""
        out = [Entity(EntityKind.NODE, self._key(0, EntityKind.NODE, None))]
        endpoints = [(EntityKind.SUBSCRIPTION, t) for t in self.subscriptions]
        endpoints += [(EntityKind.PUBLISHER, t) for t in self.publications]
        for i, (kind, topic) in enumerate(endpoints, start=1):
            out.append(Entity(kind, self._key(i, kind, topic), topic))
        return tuple(out)

    def publisher(self, topic: RosTopic) -> Entity:
        for e in self.entities():
            if e.kind is EntityKind.PUBLISHER and e.topic == topic:
                return e
        raise KeyError(f"RosGraph: no publisher of {topic.name}")
