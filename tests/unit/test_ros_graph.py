"""The ROS 2 graph of the driver (rmw_zenoh's token and key formats), its settings, and the
screening of rmw cmd_vel samples (domain, type, hash, attachment, order)."""

from __future__ import annotations

import pytest
from rosbags.typesys import Stores, get_typestore

from ppf_driver.errors import ConfigError, MalformedCommandError
from ppf_driver.service.codecs import twist_to_cdr
from ppf_driver.service.config import DEFAULT_CONFIG, config_from_document, load_config
from ppf_driver.service.ros_graph import EntityKind, RosGraph, RosSettings, RosTopic
from ppf_driver.service.ros_io import RosEdge, RosReject
from ppf_driver.service.ros_messages import Attachment, RosType, twist_stamped_to_cdr

TS = get_typestore(Stores.ROS2_JAZZY)
TWIST_HASH = TS.hash_rihs01("geometry_msgs/msg/Twist")


def test_tokens_are_rmw_zenohs_format() -> None:
    cmd = RosTopic("/cmd_vel", RosType.TWIST)
    odom = RosTopic("/odom", RosType.ODOMETRY)
    graph = RosGraph(0, "abc123", RosSettings(), (cmd,), (odom,))
    node, sub, pub = graph.entities()
    assert node.kind is EntityKind.NODE
    assert node.key == "@ros2_lv/0/abc123/0/0/NN/%/%/ppf_driver"
    assert sub.key == (
        "@ros2_lv/0/abc123/0/1/MS/%/%/ppf_driver/%cmd_vel/geometry_msgs::msg::dds_::Twist_/"
        f"{TWIST_HASH}/::,10:,:,:,,"
    )
    assert pub.key.startswith("@ros2_lv/0/abc123/0/2/MP/%/%/ppf_driver/%odom/nav_msgs::msg::")
    assert len({e.gid for e in graph.entities()}) == 3
    assert all(len(e.gid) == 16 for e in graph.entities())
    assert cmd.key(0) == f"0/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}"
    assert cmd.bridge_key == "cmd_vel"


def test_namespace_prefixes_node_and_topics() -> None:
    s = RosSettings(node="base", namespace="robot1")
    assert s.ros_namespace == "/robot1" and s.topic("odom") == "/robot1/odom"
    graph = RosGraph(5, "z", s, (), (RosTopic(s.topic("tf"), RosType.TF_MESSAGE, 100),))
    node, pub = graph.entities()
    assert node.key == "@ros2_lv/5/z/0/0/NN/%/%robot1/base"
    assert "/%robot1%tf/tf2_msgs::msg::dds_::TFMessage_/" in pub.key
    assert pub.key.endswith("/::,100:,:,:,,")


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("node", "1node", "ros_node"),
        ("node", "a/b", "ros_node"),
        ("namespace", "robot 1", "ros_namespace"),
        ("rate_hz", 0.0, "ros_rate_hz"),
        ("rate_hz", float("nan"), "ros_rate_hz"),
        ("rate_hz", True, "ros_rate_hz"),
        ("odom_frame", "", "ros_odom_frame"),
        ("base_frame", "a b", "ros_base_frame"),
        ("joint_names", ("a", "a"), "unique"),
    ],
)
def test_settings_validation_names_key_and_value(field: str, value: object, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        RosSettings(**{field: value})  # type: ignore[arg-type]


def test_joint_names_default_and_count() -> None:
    names = RosSettings().joints(4)
    assert names[:2] == ("fl_caster_rotation_joint", "bl_caster_rotation_joint")
    assert names[4] == "fl_caster_r_wheel_joint" and len(names) == 8
    assert RosSettings().joints(3)[0] == "wheel1_steer_joint"
    with pytest.raises(ConfigError, match="expected 8 names"):
        RosSettings(joint_names=("a", "b")).joints(4)


def test_config_keys() -> None:
    config = load_config(DEFAULT_CONFIG)
    assert config.zenoh.ros_domain == 0 and config.zenoh.ros_node == "ppf_driver"
    doc = dict(config.document)
    doc["zenoh"] = {"ros_namespace": "robot1", "ros_rate_hz": 50, "ros_domain": 7}
    z = config_from_document(doc).zenoh
    assert (z.ros_cmd_vel_topic, z.ros_rate_hz, z.ros_domain) == ("robot1/cmd_vel", 50.0, 7)
    for bad, match in (
        ({"ros_rate_hz": "fast"}, "ros_rate_hz"),
        ({"ros_joint_names": "abc"}, "ros_joint_names"),
        ({"ros_node": ""}, "ros_node"),
        ({"ros_domain": 300}, "ros_domain"),
    ):
        doc["zenoh"] = bad
        with pytest.raises(ConfigError, match=match):
            config_from_document(doc)


def _key(domain: str, type_name: str = "geometry_msgs::msg::dds_::Twist_", h: str = "") -> str:
    return f"{domain}/cmd_vel/{type_name}/{h or TWIST_HASH}"


def test_screening_counts_each_reason_and_passes_the_rest() -> None:
    edge = RosEdge(RosSettings(), cmd_vel_topic="cmd_vel", domain=0)
    gid = bytes(16)
    att = lambda seq: Attachment(seq, 1, gid).encode()  # noqa: E731
    twist = twist_to_cdr(0.1, 0, 0)
    assert edge.command_from_rmw(_key("42"), twist, att(1)) is None
    assert edge.command_from_rmw(_key("x"), twist, att(1)) is None
    assert edge.command_from_rmw(_key("0", "std_msgs::msg::dds_::String_"), twist, att(1)) is None
    assert edge.command_from_rmw(_key("0", h="RIHS01_whatever"), twist, att(1)) is None
    assert edge.command_from_rmw(_key("0", h="TypeHashNotSupported"), twist, att(1)) is None
    assert edge.command_from_rmw(_key("0"), twist, None) is None
    assert edge.command_from_rmw(_key("0"), twist, b"\x01" * 10) is None
    cmd = edge.command_from_rmw(_key("0"), twist, att(5))
    assert cmd is not None and cmd.as_tuple() == (0.1, 0.0, 0.0)
    # Wrong order: an older or repeated sequence number of the same sender is dropped.
    assert edge.command_from_rmw(_key("0"), twist, att(5)) is None
    assert edge.command_from_rmw(_key("0"), twist, att(3)) is None
    stamped = twist_stamped_to_cdr(0.2, 0, 0, 1)
    stamped_key = _key(
        "0",
        "geometry_msgs::msg::dds_::TwistStamped_",
        TS.hash_rihs01("geometry_msgs/msg/TwistStamped"),
    )
    cmd2 = edge.command_from_rmw(stamped_key, stamped, att(6))
    assert cmd2 is not None and cmd2.vx == 0.2
    # A TwistStamped under Twist's key is the wrong length for a Twist: malformed.
    with pytest.raises(MalformedCommandError):
        edge.command_from_rmw(_key("0"), stamped, att(7))
    assert edge.stats()["rejected"] == {
        RosReject.WRONG_DOMAIN.value: 2,
        RosReject.WRONG_TYPE.value: 1,
        RosReject.WRONG_TYPE_HASH.value: 2,
        RosReject.BAD_ATTACHMENT.value: 2,
        RosReject.OUT_OF_ORDER.value: 2,
    }


def test_any_domain_when_unset() -> None:
    edge = RosEdge(RosSettings(), cmd_vel_topic="cmd_vel", domain=None)
    att = Attachment(1, 1, bytes(16)).encode()
    assert edge.command_from_rmw(_key("42"), twist_to_cdr(0.1, 0, 0), att) is not None
    assert edge.publish_domain == 0
