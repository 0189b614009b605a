"""The `[bus]` and `[drives]` sections of the TOML configuration, parsed into frozen dataclasses.

One file holds the whole robot: `[undercarriage]` (geometry, `ppf_driver.core.Undercarriage`),
`[motors]` (signs and gear ratios, `ppf_driver.core.MotorScaling`), `[bus]` and `[drives]`
(this module). Sections owned by other parts of the service (`[controller]`, `[service]`,
`[zenoh]`, `[dashboard]`, ...) are ignored here. Every error names the file, key and value.

Per-motor keys take a list with one entry per wheel module (W1..W4) or one scalar for all.
Motor order everywhere in `hw`: the M steering motors, then the M drive motors.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hw import protocols
from ppf_driver import config_tables as checks
from ppf_driver.config_file import read_toml
from ppf_driver.config_tables import renamed_keys
from ppf_driver.core import MotorScaling, Undercarriage
from ppf_driver.errors import ConfigError

logger = logging.getLogger(__name__)


class DriveProtocolKind(enum.StrEnum):
    """The drive protocols shipped with ppf-driver (each a `hw.protocols.PROTOCOLS` entry;
    `DrivesConfig.protocol` is one of these, or the name of a protocol registered later)."""

    CIA402 = "cia402"
    ELMO = "elmo"


class OperationMode(enum.IntEnum):
    """CiA 402 modes of operation (0x6060) the driver can use for velocity control."""

    PROFILE_VELOCITY = 3
    CYCLIC_SYNC_VELOCITY = 9


class MotorKind(enum.Enum):
    STEER = "steer"
    DRIVE = "drive"


#: The host's node ID unless configured: the highest, never a Care-O-bot drive's.
HOST_NODE_ID_DEFAULT = 127


@dataclass(frozen=True)
class BusConfig:
    """The CAN bus: python-can interface and channel, bitrate (bit/s), the host's node ID.

    The host heartbeat goes out on 0x700 + host_node_id once per control cycle, and every
    drive's heartbeat consumer (0x1016 sub 1) watches that node ID. 1..127 and no drive's:
    CiA 301 reads a consumer entry with node ID 0 as unused, so 0 would disable the drives'
    host watchdog.
    """

    interface: str
    channel: str
    bitrate: int = 1_000_000
    host_node_id: int = HOST_NODE_ID_DEFAULT

    @property
    def spec(self) -> str:
        """The bus as "IFACE:CHANNEL", e.g. "socketcan:can0"."""
        return f"{self.interface}:{self.channel}"


@dataclass(frozen=True)
class MotorConfig:
    """One motor controller (drive) on the bus.

    counts_per_rev: encoder counts per motor revolution. max_velocity (counts/s), acceleration
    (counts/s^2, profile acceleration and deceleration 0x6083/0x6084), quick_stop_decel
    (counts/s^2, 0x6085). heartbeat_period_ms: the drive's heartbeat producer time (0x1017);
    heartbeat_timeout_ms: how long the host waits for it before a fault.
    """

    name: str
    kind: MotorKind
    wheel: int
    node_id: int
    counts_per_rev: int
    max_velocity: float
    acceleration: float
    quick_stop_decel: float
    heartbeat_period_ms: int
    heartbeat_timeout_ms: int

    @property
    def counts_per_rad(self) -> float:
        """Encoder counts per radian of the motor shaft."""
        return self.counts_per_rev / (2.0 * math.pi)


@dataclass(frozen=True)
class ElmoConfig:
    """The Elmo Harmonica specifics of `[drives]` (protocol = "elmo"; see docs/elmo.md).

    homing: run the steering homing in start(). homing_offsets: (M,) counts loaded into PX at
    the homing event (HM[2]), per steering motor W1..WM. homing_input: HM[3] (9: DIN1).
    homing_rate: wheel steering rate while searching the switch (rad/s). homing_gain (1/s),
    homing_dead_band (rad): the P-controller that brings each steer to zero afterwards.
    homing_timeout_s: the whole homing. homing_escape_s: how long the steers turn before HM is
    armed (a steer that starts on its switch leaves it first). steer_deceleration,
    drive_deceleration: (M,) DC (counts/s^2; AC is the motor's `acceleration`).
    status_polls_per_cycle: SR queries per cycle, round-robin over the motors (every motor's
    SR every N/polls cycles).
    """

    homing: bool
    homing_offsets: tuple[int, ...]
    homing_input: int = 9
    homing_rate: float = -1.0
    homing_gain: float = 2.5
    homing_dead_band: float = 0.03
    homing_timeout_s: float = 15.0
    homing_escape_s: float = 0.5
    steer_deceleration: tuple[float, ...] = ()
    drive_deceleration: tuple[float, ...] = ()
    status_polls_per_cycle: int = 1


@dataclass(frozen=True)
class DrivesConfig:
    """All motor controllers and the timing of their supervision.

    host_heartbeat_timeout_ms: consumer time written into each drive (0x1016 sub 1); the
    drive quick-stops (0x6007 = 3) when the host's heartbeat is missing for that long.
    sdo_timeout_s: one SDO exchange. state_timeout_s: one CiA 402 state transition.
    pdo_max_missed: consecutive cycles a drive may miss its TPDOs before a fault (1: the
    answer to a SYNC must arrive before the next cycle). pdo_answer_timeout_s: an answer
    counts as missing only once this long (s) has passed since its SYNC (a loop that catches up
    after a stall sends cycles back to back; those do not judge the previous SYNC).
    """

    protocol: str
    mode: OperationMode
    steer: tuple[MotorConfig, ...]
    drive: tuple[MotorConfig, ...]
    host_heartbeat_timeout_ms: int = 250
    sdo_timeout_s: float = 0.2
    state_timeout_s: float = 0.5
    pdo_max_missed: int = 1
    pdo_answer_timeout_s: float = 0.004
    options: object | None = None

    @property
    def pdo_answer_timeout_ms(self) -> float:
        """pdo_answer_timeout_s in ms (the old name, for the callers not moved yet)."""
        return self.pdo_answer_timeout_s * 1000.0

    @property
    def elmo(self) -> ElmoConfig | None:
        """The Elmo options (protocol = "elmo"), else None."""
        return self.options if isinstance(self.options, ElmoConfig) else None

    @property
    def motors(self) -> tuple[MotorConfig, ...]:
        """Steering motors W1..WM, then drive motors W1..WM."""
        return self.steer + self.drive


@dataclass(frozen=True)
class HwConfig:
    """Everything `hw` and `sim_backend` need, from one TOML file (`source` names it)."""

    source: str
    bus: BusConfig
    drives: DrivesConfig
    undercarriage: Undercarriage
    motors: MotorScaling

    @property
    def num_wheels(self) -> int:
        return self.undercarriage.num_wheels

    def with_bus(self, spec: str) -> HwConfig:
        """A copy on another bus ("IFACE:CHANNEL"), e.g. for `--bus` on the command line."""
        interface, channel = parse_bus_spec(spec, where="--bus")
        return dataclasses.replace(
            self, bus=dataclasses.replace(self.bus, interface=interface, channel=channel)
        )


# ---------------------------------------------------------------------------- parsing helpers
def parse_bus_spec(spec: object, *, where: str = "bus.channel") -> tuple[str, str]:
    """ "IFACE:CHANNEL" -> (interface, channel); e.g. "socketcan:vcan0", "virtual:ppf"."""
    if not isinstance(spec, str) or ":" not in spec:
        raise ConfigError(f"{where} = {spec!r}: expected 'IFACE:CHANNEL', e.g. 'socketcan:can0'")
    interface, channel = spec.split(":", 1)
    if not interface or not channel:
        raise ConfigError(f"{where} = {spec!r}: expected 'IFACE:CHANNEL', e.g. 'socketcan:can0'")
    return interface, channel


class ConfigTable:
    """A TOML table with key access that raises ConfigError naming file, key and value (the
    reader a protocol's options parser gets, see `hw.protocols`)."""

    def __init__(self, source: str, name: str, data: Any):
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: [{name}] must be a table, got {data!r}")
        self.source, self.name, self.data = source, name, data
        self.used: set[str] = set()

    def where(self, key: str) -> str:
        return f"{self.source}: {self.name}.{key}"

    def fail(self, key: str, value: Any, why: str) -> ConfigError:
        return ConfigError(f"{self.where(key)} = {value!r}: {why}")

    def get(self, key: str, default: Any = dataclasses.MISSING) -> Any:
        self.used.add(key)
        if key in self.data:
            return self.data[key]
        if default is dataclasses.MISSING:
            raise ConfigError(f"{self.where(key)}: missing")
        return default

    def integer(
        self, key: str, default: Any = dataclasses.MISSING, lo: int = 0, hi: int = 2**31
    ) -> int:
        value: int = checks.integer(lo, hi)(self.get(key, default), self.where(key))
        return value

    def number(self, key: str, default: Any = dataclasses.MISSING) -> float:
        """A finite number > 0 (the shared validator `config_tables.positive`)."""
        value: float = checks.positive(self.get(key, default), self.where(key))
        return value

    def per_motor(self, key: str, m: int, kind: type, default: Any = dataclasses.MISSING) -> list:
        """A list of m values (one per wheel module) or one scalar for all."""
        value = self.get(key, default)
        values = value if isinstance(value, list) else [value] * m
        if len(values) != m:
            raise self.fail(key, value, f"expected {m} values (one per wheel module) or one")
        out = []
        for v in values:
            ok = not isinstance(v, bool) and (
                isinstance(v, int) if kind is int else isinstance(v, int | float)
            )
            if not ok or not math.isfinite(v) or v <= 0:
                want = "integers > 0" if kind is int else "finite numbers > 0"
                raise self.fail(key, value, f"expected {want}")
            out.append(kind(v))
        return out

    def check_unknown(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ConfigError(
                f"{self.source}: [{self.name}] unknown key(s) {unknown}; known: {sorted(self.used)}"
            )


def _bus_from_table(t: ConfigTable) -> BusConfig:
    interface, channel = parse_bus_spec(t.get("channel"), where=t.where("channel"))
    bus = BusConfig(
        interface=interface,
        channel=channel,
        bitrate=t.integer("bitrate", 1_000_000, lo=10_000, hi=1_000_000),
        host_node_id=_host_node_id(t),
    )
    t.check_unknown()
    return bus


def _host_node_id(t: ConfigTable) -> int:
    value = t.get("host_node_id", HOST_NODE_ID_DEFAULT)
    if value == 0 and not isinstance(value, bool):
        raise t.fail(
            "host_node_id",
            value,
            "node ID 0 cannot be watched: CiA 301 reads a heartbeat consumer entry (0x1016) "
            "with node ID 0 as unused, so the drives would never stop when the host dies; "
            "expected 1..127, not a drive's node ID",
        )
    return int(t.integer("host_node_id", HOST_NODE_ID_DEFAULT, lo=1, hi=127))


#: [drives] keys read under their old names for one release: {old: (new, scale)}.
RENAMED_DRIVES_KEYS: dict[str, str | tuple[str, float]] = {
    "pdo_answer_timeout_ms": ("pdo_answer_timeout_s", 1e-3),
}


def _check_unique_node_ids(t: ConfigTable, steer: list[int], drive: list[int]) -> None:
    """Every motor's node ID differs from the others'; the error names the key that holds
    the duplicate (both keys when a steering and a drive motor share one)."""
    if len(set(steer)) != len(steer):
        raise t.fail("steer_node_ids", steer, "node IDs of all motors must be unique")
    if len(set(drive)) != len(drive):
        raise t.fail("drive_node_ids", drive, "node IDs of all motors must be unique")
    shared = sorted(set(steer) & set(drive))
    if shared:
        raise t.fail(
            "drive_node_ids",
            drive,
            f"node IDs {shared} are also in steer_node_ids: node IDs of all motors must be unique",
        )


def _drives_from_table(t: ConfigTable, m: int) -> DrivesConfig:
    protocol_name = t.get("protocol", "cia402")
    entry = protocols.entry(protocol_name, where=t.where("protocol"))
    protocol: str = (
        DriveProtocolKind(protocol_name)
        if protocol_name in {k.value for k in DriveProtocolKind}
        else protocol_name
    )
    mode_name = t.get("mode", "profile_velocity")
    try:
        mode = OperationMode[str(mode_name).upper()]
    except KeyError:
        known = [x.name.lower() for x in OperationMode]
        raise t.fail("mode", mode_name, f"expected one of {known}") from None

    groups: dict[MotorKind, list[MotorConfig]] = {}
    for kind in MotorKind:
        p = kind.value
        ids = t.per_motor(f"{p}_node_ids", m, int)
        cpr = t.per_motor(f"{p}_counts_per_rev", m, int)
        vmax = t.per_motor(f"{p}_max_velocity", m, float)
        acc = t.per_motor(f"{p}_acceleration", m, float)
        qsd = t.per_motor(f"{p}_quick_stop_decel", m, float)
        hbp = t.per_motor(f"{p}_heartbeat_period_ms", m, int, 100)
        hbt = t.per_motor(f"{p}_heartbeat_timeout_ms", m, int, 300)
        for i in range(m):
            if not 1 <= ids[i] <= 127:
                raise t.fail(f"{p}_node_ids", ids, "node IDs must be in 1..127")
            if hbp[i] > 0xFFFF or hbt[i] <= hbp[i]:
                raise t.fail(
                    f"{p}_heartbeat_timeout_ms",
                    hbt,
                    f"must exceed {p}_heartbeat_period_ms {hbp} (and periods < 65536 ms)",
                )
        groups[kind] = [
            MotorConfig(
                name=f"{p}{i + 1}",
                kind=kind,
                wheel=i,
                node_id=ids[i],
                counts_per_rev=cpr[i],
                max_velocity=vmax[i],
                acceleration=acc[i],
                quick_stop_decel=qsd[i],
                heartbeat_period_ms=hbp[i],
                heartbeat_timeout_ms=hbt[i],
            )
            for i in range(m)
        ]
    _check_unique_node_ids(
        t,
        [mc.node_id for mc in groups[MotorKind.STEER]],
        [mc.node_id for mc in groups[MotorKind.DRIVE]],
    )
    drives = DrivesConfig(
        protocol=protocol,
        mode=mode,
        steer=tuple(groups[MotorKind.STEER]),
        drive=tuple(groups[MotorKind.DRIVE]),
        host_heartbeat_timeout_ms=t.integer("host_heartbeat_timeout_ms", 250, lo=1, hi=0xFFFF),
        sdo_timeout_s=t.number("sdo_timeout_s", 0.2),
        state_timeout_s=t.number("state_timeout_s", 0.5),
        pdo_max_missed=t.integer("pdo_max_missed", 1, lo=1, hi=1000),
        pdo_answer_timeout_s=t.number("pdo_answer_timeout_s", 0.004),
        options=(None if entry.options is None else protocols.resolve(entry.options)(t, m, groups)),
    )
    t.check_unknown()
    return drives


def elmo_options_from_table(
    t: ConfigTable, m: int, groups: dict[MotorKind, list[MotorConfig]]
) -> ElmoConfig:
    """The Elmo-only keys of [drives] (only read when protocol = "elmo")."""
    homing = t.get("homing", True)
    if not isinstance(homing, bool):
        raise t.fail("homing", homing, "expected true or false")
    offsets = t.get("homing_offsets", [0] * m)
    ok = isinstance(offsets, list) and len(offsets) == m
    if ok:
        ok = all(
            isinstance(v, int) and not isinstance(v, bool) and -(2**31) <= v < 2**31
            for v in offsets
        )
    if not ok:
        raise t.fail("homing_offsets", offsets, f"expected {m} int32 counts (one per steer)")
    rate = t.get("homing_rate", -1.0)
    if isinstance(rate, bool) or not isinstance(rate, int | float) or not 0 < abs(rate) <= 10:
        raise t.fail("homing_rate", rate, "expected a rate in rad/s, 0 < |rate| <= 10")
    dec = {
        kind: t.per_motor(
            f"{kind.value}_deceleration", m, float, [mc.acceleration for mc in groups[kind]]
        )
        for kind in MotorKind
    }
    return ElmoConfig(
        homing=homing,
        homing_offsets=tuple(offsets),
        homing_input=t.integer("homing_input", 9, lo=0, hi=0xFFFF),
        homing_rate=float(rate),
        homing_gain=t.number("homing_gain", 2.5),
        homing_dead_band=t.number("homing_dead_band", 0.03),
        homing_timeout_s=t.number("homing_timeout_s", 15.0),
        homing_escape_s=t.number("homing_escape_s", 0.5),
        steer_deceleration=tuple(dec[MotorKind.STEER]),
        drive_deceleration=tuple(dec[MotorKind.DRIVE]),
        status_polls_per_cycle=t.integer("status_polls_per_cycle", 1, lo=1, hi=2 * m),
    )


def hw_config_from_dict(data: Mapping[str, Any], source: str = "<config>") -> HwConfig:
    """Build the HwConfig from a parsed TOML document; other sections are ignored."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: expected a TOML document (table), got {data!r}")
    for section in ("undercarriage", "motors", "bus", "drives"):
        if section not in data:
            raise ConfigError(f"{source}: missing section [{section}]")
    try:
        undercarriage = Undercarriage.from_toml_table(
            dict(data["undercarriage"]), where=f"{source}: undercarriage"
        )
    except ValueError as err:
        raise ConfigError(str(err)) from err
    try:
        motors = MotorScaling.from_toml_table(dict(data["motors"]), where=f"{source}: motors")
    except ValueError as err:
        raise ConfigError(str(err)) from err
    m = undercarriage.num_wheels
    if motors.num_wheels != m:
        raise ConfigError(
            f"{source}: motors.steer_sign has {motors.num_wheels} entries, "
            f"undercarriage has {m} wheel modules"
        )
    bus = _bus_from_table(ConfigTable(source, "bus", data["bus"]))
    drives_table = data["drives"]
    if isinstance(drives_table, Mapping):
        drives_table = renamed_keys(drives_table, RENAMED_DRIVES_KEYS, f"{source}: drives")
    drives = _drives_from_table(ConfigTable(source, "drives", drives_table), m)
    for mc in drives.motors:
        if bus.host_node_id == mc.node_id:
            raise ConfigError(
                f"{source}: bus.host_node_id = {bus.host_node_id}: collides with a drive's node "
                f"ID ({mc.name}, drives.{mc.kind.value}_node_ids); the host heartbeat needs a "
                "node ID of its own (1..127)"
            )
    if "steer_zero" not in data["motors"] and drives.protocol is DriveProtocolKind.ELMO:
        # the Harmonicas' convention (Care-O-bot's driver): homing ends at encoder angle 0,
        # and the heading there is the wheel's neutral angle (Platform.ini
        # WheelNeutralPosition), so heading = encoder angle + neutral angle
        motors = dataclasses.replace(motors, steer_zero=undercarriage.neutral_steer)
    cfg = HwConfig(source, bus, drives, undercarriage, motors)
    _warn_on_limits(cfg)
    return cfg


def _warn_on_limits(cfg: HwConfig) -> None:
    """Log when a drive's velocity limit is below the wheel limit the controller will use."""
    uc, sc = cfg.undercarriage, cfg.motors
    for mc in cfg.drives.motors:
        gear = sc.steer_gear if mc.kind is MotorKind.STEER else sc.drive_gear
        wheel_limit = uc.max_steer_rate if mc.kind is MotorKind.STEER else uc.max_drive_rate
        reach = mc.max_velocity / mc.counts_per_rad / float(gear[mc.wheel])
        if reach < wheel_limit * (1 - 1e-3):
            logger.warning(
                "%s: %s max_velocity %.0f counts/s allows %.3f rad/s at the wheel, below the "
                "undercarriage limit %.3f rad/s; set points will be clipped",
                cfg.source,
                mc.name,
                mc.max_velocity,
                reach,
                wheel_limit,
            )


def load_hw_config(path_or_dict: str | Path | Mapping[str, Any]) -> HwConfig:
    """Load and validate the hardware configuration from a TOML file or a parsed dict.

    Raises
    ------
    ConfigError
        naming the file, key and value when anything is missing or invalid.
    """
    if isinstance(path_or_dict, Mapping):
        return hw_config_from_dict(path_or_dict, "<dict>")
    path = Path(path_or_dict)
    cfg = hw_config_from_dict(read_toml(path), str(path))
    logger.info(
        "%s: bus %s, %s drives (%s), nodes steer %s drive %s",
        path,
        cfg.bus.spec,
        cfg.drives.protocol,
        cfg.drives.mode.name.lower(),
        [mc.node_id for mc in cfg.drives.steer],
        [mc.node_id for mc in cfg.drives.drive],
    )
    return cfg


#: The packaged default configuration (Care-O-bot 3, cob3-3 profile).
#: The packaged Care-O-bot 3 (cob3-3) profile, the one config file of the whole service.
DEFAULT_CONFIG_PATH = (
    Path(__file__).resolve().parent.parent / "ppf_driver" / "data" / "care-o-bot-3.toml"
)
