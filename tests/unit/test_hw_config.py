"""The [bus] and [drives] configuration: parsing, defaults, validation messages."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path

import pytest

from hw.config import (
    DEFAULT_CONFIG_PATH,
    MotorKind,
    OperationMode,
    load_hw_config,
    parse_bus_spec,
)
from ppf_driver.core import MotorScaling, Undercarriage
from ppf_driver.errors import ConfigError

BASE = tomllib.loads(DEFAULT_CONFIG_PATH.read_text())


def doc(**changes: dict) -> dict:
    data = copy.deepcopy(BASE)
    for section, values in changes.items():
        data[section].update(values)
    return data


def test_the_shipped_file_is_care_o_bot_3():
    cfg = load_hw_config(DEFAULT_CONFIG_PATH)
    assert cfg.undercarriage == Undercarriage.care_o_bot_3()
    assert cfg.motors.to_toml_table() == MotorScaling.care_o_bot_3().to_toml_table()
    assert cfg.bus.spec == "socketcan:can0" and cfg.bus.bitrate == 1_000_000
    assert [m.node_id for m in cfg.drives.steer] == [1, 3, 5, 7]
    assert [m.node_id for m in cfg.drives.drive] == [2, 4, 6, 8]
    assert [m.name for m in cfg.drives.motors][:2] == ["steer1", "steer2"]
    assert cfg.drives.motors[4].kind is MotorKind.DRIVE and cfg.drives.motors[4].wheel == 0
    assert cfg.drives.mode is OperationMode.PROFILE_VELOCITY
    assert cfg.drives.host_heartbeat_timeout_ms == 250
    assert cfg.drives.steer[0].counts_per_rad == pytest.approx(4096 / (2 * math.pi))


def test_sections_of_other_parts_are_ignored_and_scalars_broadcast():
    data = doc(drives={"steer_heartbeat_period_ms": 50, "steer_heartbeat_timeout_ms": 120})
    data["controller"] = {"anything": 1}
    data["zenoh"] = {"prefix": "ppf"}
    cfg = load_hw_config(data)
    assert [m.heartbeat_period_ms for m in cfg.drives.steer] == [50] * 4
    assert [m.heartbeat_timeout_ms for m in cfg.drives.drive] == [300] * 4


def test_with_bus_overrides_interface_and_channel():
    cfg = load_hw_config(DEFAULT_CONFIG_PATH).with_bus("virtual:ppf")
    assert (cfg.bus.interface, cfg.bus.channel) == ("virtual", "ppf")
    assert parse_bus_spec("socketcan:vcan0") == ("socketcan", "vcan0")
    with pytest.raises(ConfigError, match="IFACE:CHANNEL"):
        cfg.with_bus("vcan0")


@pytest.mark.parametrize(
    ("changes", "pattern"),
    [
        (
            {"drives": {"steer_node_ids": [1, 3, 5, 200]}},
            r"drives\.steer_node_ids = \[1, 3, 5, 200\].*1\.\.127",
        ),
        (
            {"drives": {"drive_node_ids": [2, 4, 6, 1]}},
            r"drive_node_ids = .*also in steer_node_ids",
        ),
        (
            {"drives": {"drive_node_ids": [1, 1, 1, 1]}},
            r"drives\.drive_node_ids = \[1, 1, 1, 1\].*unique",
        ),
        (
            {"drives": {"steer_node_ids": [1, 3, 3, 7]}},
            r"drives\.steer_node_ids = \[1, 3, 3, 7\].*unique",
        ),
        (
            {"drives": {"drive_counts_per_rev": [4096, 4096, 0, 4096]}},
            r"drives\.drive_counts_per_rev.*integers > 0",
        ),
        ({"drives": {"steer_max_velocity": [1.0, 2.0]}}, r"steer_max_velocity.*4 values"),
        ({"drives": {"protocol": "profibus"}}, r"drives\.protocol = 'profibus'.*cia402"),
        ({"drives": {"mode": "torque"}}, r"drives\.mode = 'torque'"),
        (
            {"drives": {"drive_heartbeat_timeout_ms": 100}},
            r"drive_heartbeat_timeout_ms.*must exceed",
        ),
        ({"drives": {"host_heartbeat_timeout_ms": 0}}, r"host_heartbeat_timeout_ms = 0"),
        ({"drives": {"spare": 1}}, r"\[drives\] unknown key\(s\) \['spare'\]"),
        ({"bus": {"channel": "can0"}}, r"bus\.channel = 'can0'.*IFACE:CHANNEL"),
        ({"bus": {"host_node_id": 3}}, r"bus\.host_node_id = 3: collides .*\(steer2, "),
        ({"bus": {"host_node_id": 0}}, r"bus\.host_node_id = 0: node ID 0 cannot be watched"),
        ({"bus": {"host_node_id": 128}}, r"bus\.host_node_id = 128: expected an integer in"),
        ({"bus": {"host_node_id": True}}, r"bus\.host_node_id = True"),
        ({"motors": {"steer_zero": [0.0, 1.0]}}, r"motors.*steer_zero"),
        ({"bus": {"bitrate": "fast"}}, r"bus\.bitrate = 'fast'"),
        ({"motors": {"steer_sign": [1.0, 1.0, 2.0, 1.0]}}, r"motors.*steer_sign"),
    ],
)
def test_errors_name_file_key_and_value(tmp_path: Path, changes, pattern):
    data = doc(**changes)
    with pytest.raises(ConfigError, match=pattern) as info:
        load_hw_config(data)
    assert "<dict>" in str(info.value)


def test_errors_from_a_file_name_the_file(tmp_path: Path):
    path = tmp_path / "robot.toml"
    path.write_text(DEFAULT_CONFIG_PATH.read_text().replace("[drives]", "[drives]\nbogus = 1", 1))
    with pytest.raises(ConfigError, match=r"robot\.toml: \[drives\] unknown key"):
        load_hw_config(path)
    path.write_text("[bus\n")
    with pytest.raises(ConfigError, match=r"robot\.toml: not valid TOML"):
        load_hw_config(path)
    with pytest.raises(ConfigError, match=r"missing\.toml: cannot read"):
        load_hw_config(tmp_path / "missing.toml")


def test_a_missing_section_is_named():
    data = copy.deepcopy(BASE)
    del data["drives"]
    with pytest.raises(ConfigError, match=r"missing section \[drives\]"):
        load_hw_config(data)


def test_host_node_id_defaults_to_127_and_is_written_as_configured():
    data = doc()
    del data["bus"]["host_node_id"]
    assert load_hw_config(data).bus.host_node_id == 127
    assert load_hw_config(doc(bus={"host_node_id": 42})).bus.host_node_id == 42


ELMO = Path(__file__).resolve().parents[2] / "config" / "care-o-bot-3-elmo.toml"


def test_steer_zero_is_the_neutral_heading_for_elmo_drives_and_zero_for_cia402():
    assert list(load_hw_config(doc()).motors.steer_zero) == [0.0] * 4
    elmo = tomllib.loads(ELMO.read_text())
    assert load_hw_config(elmo).motors.steer_zero == pytest.approx([math.pi, math.pi, 0, 0])
    del elmo["motors"]["steer_zero"]  # the default for Elmo: the neutral angles
    cfg = load_hw_config(elmo)
    assert cfg.motors.steer_zero == pytest.approx(cfg.undercarriage.neutral_steer)
    heading = cfg.motors.heading_from_motor([0.0, 0.0, 0.0, 0.0])
    assert heading == pytest.approx([math.pi, math.pi, 0.0, 0.0])
    back = cfg.motors.motor_from_heading(heading + 0.5)
    assert back == pytest.approx(0.5 * cfg.motors.steer_sign * cfg.motors.steer_gear)
