"""The service's configuration: one TOML file parsed into frozen, typed, validated dataclasses.

Sections and who parses them:

    [undercarriage] [motors] [bus] [drives]   hw.config (geometry, scaling, CAN, drives)
    [controller]                              ppf_driver.core.controllers.ControllerParams
    [command_filter]                          ppf_driver.service.command_filter.FilterConfig
    [arbitration]                             ppf_driver.service.arbitration.ArbitrationConfig
    [service]                                 ServiceSettings (loop rate, telemetry, shutdown,
                                              state_dir)
    [estop]                                   ppf_driver.service.estop.EstopSettings
    [zenoh]                                   ZenohSettings (prefix, ROS 2 topic, config file)
    [dashboard]                               dashboard.config.DashboardConfig
    [teleop]                                  ppf_driver.teleop.config.TeleopConfig

`load_config` is the one loader: `ppf_driver.config_file.read_toml` reads the file, and each
section goes to its typed `from_table` / `from_toml_table`; the field checks are the shared
validators of `ppf_driver.config_tables`. Every error names the file, the section and the key
(and the value). Deprecated key names are read for one release with a warning naming the new
key (the `RENAMED_KEYS` of each table).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ppf_driver.config_file import read_toml
from ppf_driver.config_tables import Check, check_fields, check_known_keys, flag, integer, number
from ppf_driver.core.controllers import ControllerKind, ControllerParams
from ppf_driver.core.controllers.params import RANGES, STUDY_ONLY
from ppf_driver.core.stability import unstable_laws
from ppf_driver.errors import ConfigError
from ppf_driver.service.arbitration import ArbitrationConfig
from ppf_driver.service.command_filter import FilterConfig
from ppf_driver.service.estop import EstopSettings

if TYPE_CHECKING:
    from dashboard.config import DashboardConfig
    from ppf_driver.teleop.config import TeleopConfig

log = logging.getLogger(__name__)

#: The documented default configuration (Care-O-bot 3, cob3-3 profile).
DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "data" / "care-o-bot-3.toml"

_KNOWN_SECTIONS = {
    "undercarriage",
    "motors",
    "bus",
    "drives",
    "controller",
    "command_filter",
    "arbitration",
    "service",
    "estop",
    "zenoh",
    "dashboard",
    "teleop",
    "sim",
}


_SERVICE_CHECKS: dict[str, Check] = {
    "rate_hz": number(1.0, 1000.0, unit="Hz"),
    "telemetry_divisor": integer(1),
    "shutdown_zero_cycles": integer(1),
    "start_timeout_s": number(0.0, lo_open=True, unit="s"),
    "shutdown_max_s": number(0.0, lo_open=True, unit="s"),
    "reset_timeout_s": number(0.0, lo_open=True, unit="s"),
    "dashboard": flag,
}


def _state_dir(value: Any, where: str) -> str | None:
    if value is not None and (not isinstance(value, str) or not value):
        raise ConfigError(f"{where} = {value!r}: expected a directory path")
    return value


_SERVICE_CHECKS["state_dir"] = _state_dir


@dataclass(frozen=True)
class ServiceSettings:
    """[service]: the control loop and what it publishes.

    rate_hz: loop rate (Hz, 1..1000; the controller's h = 1/rate must lie in 2..40 ms).
    controller: "ppf" | "pf" (the STUDY_ONLY kinds are refused).
    telemetry_divisor: publish ppf/state and ppf/odom every n-th cycle.
    start_timeout_s: bring-up time allowed for the drives.
    shutdown_zero_cycles: cycles of zero command on SIGTERM before quick stop and disable
    (longer if the base is still moving, at most shutdown_max_s).
    state_dir: where the latched e-stop is kept across restarts (None: $STATE_DIRECTORY, else
    $XDG_STATE_HOME/ppf-driver, else ~/.local/state/ppf-driver; see state_file.py).
    reset_timeout_s: how long one fault reset may take before it is given up.
    """

    rate_hz: float = 50.0
    controller: ControllerKind = ControllerKind.PPF
    telemetry_divisor: int = 1
    start_timeout_s: float = 10.0
    shutdown_zero_cycles: int = 5
    shutdown_max_s: float = 1.5
    dashboard: bool = False
    state_dir: str | None = None
    reset_timeout_s: float = 1.5

    def __post_init__(self) -> None:
        check_fields(self, "service", _SERVICE_CHECKS)

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class ZenohSettings:
    """[zenoh]: prefix of the ppf keys, the ROS 2 node and topics, an optional Zenoh JSON5 file.

    ros_topic: the cmd_vel topic, relative to ros_namespace. ros_domain: the ROS domain
    accepted and published on (default 0). ros_node, ros_namespace, ros_rate_hz,
    ros_odom_frame, ros_base_frame, ros_joint_names: see ros_graph.RosSettings.
    """

    prefix: str = "ppf"
    ros_topic: str = "cmd_vel"
    ros_domain: int | None = 0
    config_file: str | None = None
    ros_node: str = "ppf_driver"
    ros_namespace: str = ""
    ros_rate_hz: float = 20.0
    ros_odom_frame: str = "odom"
    ros_base_frame: str = "base_link"
    ros_joint_names: tuple[str, ...] = ()

    @property
    def ros_cmd_vel_topic(self) -> str:
        """The cmd_vel topic with the namespace, without a leading '/' ("robot1/cmd_vel")."""
        ns = self.ros_namespace.strip("/")
        return f"{ns}/{self.ros_topic}" if ns else self.ros_topic

    def ros_settings(self) -> Any:
        """The ros_graph.RosSettings of these keys."""
        from ppf_driver.service.ros_graph import RosSettings

        return RosSettings(
            node=self.ros_node,
            namespace=self.ros_namespace,
            rate_hz=self.ros_rate_hz,
            odom_frame=self.ros_odom_frame,
            base_frame=self.ros_base_frame,
            joint_names=self.ros_joint_names,
        )


@dataclass(frozen=True, eq=False)
class DriverConfig:
    """The whole service configuration (see the module docstring for the sections)."""

    source: str
    document: dict[str, Any]
    hw: Any  # hw.config.HwConfig (imported lazily: the service config does not need CAN)
    controller: ControllerParams
    command_filter: FilterConfig
    service: ServiceSettings
    estop: EstopSettings
    zenoh: ZenohSettings
    dashboard: DashboardConfig  # imported when the config is built, like hw
    teleop: TeleopConfig
    arbitration: ArbitrationConfig = field(default_factory=ArbitrationConfig)

    @property
    def undercarriage(self) -> Any:
        return self.hw.undercarriage

    def summary(self) -> dict[str, Any]:
        """JSON-ready configuration for ppf/status and the start-up log line."""
        return {
            "source": self.source,
            "undercarriage": self.hw.undercarriage.to_toml_table(),
            "controller": self.controller.to_toml_table(),
            "command_filter": {
                **{
                    f.name: getattr(self.command_filter, f.name)
                    for f in fields(self.command_filter)
                },
                # the old names, kept for one release
                **{
                    old: getattr(self.command_filter, new)
                    for old, new in FilterConfig.RENAMED_KEYS.items()
                },
            },
            "service": {
                "rate_hz": self.service.rate_hz,
                "controller": self.service.controller.value,
                "telemetry_divisor": self.service.telemetry_divisor,
            },
            "estop": self.estop.summary(),
            "arbitration": self.arbitration.to_dict(),
            "bus": self.hw.bus.spec if hasattr(self.hw.bus, "spec") else str(self.hw.bus),
            "protocol": str(self.hw.drives.protocol),
            "zenoh": {
                "prefix": self.zenoh.prefix,
                "ros_topic": self.zenoh.ros_topic,
                "ros_domain": self.zenoh.ros_domain,
                "config_file": self.zenoh.config_file,
                "ros_node": self.zenoh.ros_node,
                "ros_namespace": self.zenoh.ros_namespace,
                "ros_rate_hz": self.zenoh.ros_rate_hz,
            },
        }


def _table(doc: dict[str, Any], name: str, source: str) -> dict[str, Any]:
    value = doc.get(name, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{source}: [{name}] must be a table, got {value!r}")
    return value


def service_settings_from_table(table: dict[str, Any], where: str) -> ServiceSettings:
    check_known_keys(table, {f.name for f in fields(ServiceSettings)}, where)
    values = dict(table)
    kind = values.get("controller", ControllerKind.PPF.value)
    try:
        values["controller"] = (
            ControllerKind(kind) if not isinstance(kind, ControllerKind) else kind
        )
    except ValueError as err:
        choices = [k.value for k in ControllerKind if k not in STUDY_ONLY]
        raise ConfigError(f"{where}.controller: expected one of {choices}, got {kind!r}") from err
    if values["controller"] in STUDY_ONLY:
        raise ConfigError(
            f"{where}.controller = {values['controller'].value!r}: a study baseline only "
            "(ppf-driver simulate, benchmarks/), the service refuses it: it is not safe on "
            "arbitrary commands (docs/controllers.md); use 'ppf' or 'pf'"
        )
    try:
        return ServiceSettings(**values)
    except ConfigError as err:
        raise ConfigError(str(err).replace("service.", f"{where}.", 1)) from err


def _zenoh_from(table: dict[str, Any], where: str, base: Path | None) -> ZenohSettings:
    from ppf_driver.service.zenoh_io import ZenohKeys

    check_known_keys(table, {f.name for f in fields(ZenohSettings)}, where)
    values = dict(table)
    names = values.get("ros_joint_names", [])
    if not isinstance(names, list | tuple):
        raise ConfigError(f"{where}.ros_joint_names: expected a list of names, got {names!r}")
    values["ros_joint_names"] = tuple(names)
    rate = values.get("ros_rate_hz")
    if isinstance(rate, int) and not isinstance(rate, bool):
        values["ros_rate_hz"] = float(rate)
    try:
        settings = ZenohSettings(**values)
        settings.ros_settings()  # first: the namespace must be a string before it is joined
        ZenohKeys(
            prefix=settings.prefix,
            ros_topic=settings.ros_cmd_vel_topic,
            ros_domain=settings.ros_domain,
        )
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from err
    cfg_file = values.get("config_file")
    if cfg_file is not None:
        if not isinstance(cfg_file, str) or not cfg_file:
            raise ConfigError(f"{where}.config_file: expected a file path, got {cfg_file!r}")
        path = Path(cfg_file)
        if not path.is_absolute() and base is not None:
            path = base / path
        values["config_file"] = str(path)
    return ZenohSettings(**values)


def _prediction_step(
    controller: ControllerParams,
    table: dict[str, Any],
    service: ServiceSettings,
    source: str,
) -> ControllerParams:
    """The prediction step follows the loop rate: h = 1/rate_hz when [controller] omits h;
    an explicit h must equal the period (the receding horizon shifts by one period).

    Below the tested rates (a period longer than the tested h, e.g. the vcan tests at 2 Hz
    under CPU emulation) h is held at the longest tested step and a warning says so: the
    plan then looks less far ahead than one period, as the controller did before h followed
    the rate. Faster than the tested rates is refused.
    """
    period = service.period_s
    h_max = RANGES["h"][1]
    if period > h_max and "h" not in table:
        log.warning(
            "%s: service.rate_hz = %g is below the tested loop rates (%g Hz and up): the "
            "prediction step h is held at %g s instead of the period %g s",
            source,
            service.rate_hz,
            1.0 / h_max,
            h_max,
            period,
        )
        return controller.replace(h=h_max)
    if "h" in table and abs(controller.h - period) > 1e-9 * period:
        raise ConfigError(
            f"{source}: controller.h = {controller.h!r} differs from the control period "
            f"{period:g} s (service.rate_hz = {service.rate_hz:g}); omit h, it follows the rate"
        )
    try:
        return controller.replace(h=period)
    except ValueError as err:
        raise ConfigError(
            f"{source}: service.rate_hz = {service.rate_hz:g}: the prediction step h follows "
            f"the rate and {err}"
        ) from err


def _clients_from(doc: dict[str, Any], source: str) -> tuple[DashboardConfig, TeleopConfig]:
    """[dashboard] and [teleop] as their typed configs (errors name the file)."""
    from dashboard.config import DashboardConfig
    from ppf_driver.teleop.config import TeleopConfig

    try:
        return (
            DashboardConfig.from_toml_table(_table(doc, "dashboard", source)),
            TeleopConfig.from_toml_table(_table(doc, "teleop", source)),
        )
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from err


def config_from_document(
    doc: dict[str, Any], source: str = "<config>", base: Path | None = None
) -> DriverConfig:
    """Build the DriverConfig from a parsed TOML document; raises ConfigError."""
    from hw.config import hw_config_from_dict

    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: expected a TOML document, got {doc!r}")
    unknown = sorted(set(doc) - _KNOWN_SECTIONS)
    if unknown:
        raise ConfigError(
            f"{source}: unknown section(s) {unknown}; known: {sorted(_KNOWN_SECTIONS)}"
        )
    hw = hw_config_from_dict(doc, source)
    controller_table = _table(doc, "controller", source)
    try:
        controller = ControllerParams.from_toml_table(
            controller_table, where=f"{source}: controller"
        )
    except ValueError as err:
        raise ConfigError(str(err)) from err
    try:
        command_filter = FilterConfig.from_mapping(_table(doc, "command_filter", source))
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from err
    uc = hw.undercarriage
    if (
        command_filter.max_linear_speed > uc.max_linear_speed
        or command_filter.max_angular_speed > uc.max_angular_speed
    ):
        raise ConfigError(
            f"{source}: command_filter limits (max_linear_speed = "
            f"{command_filter.max_linear_speed} m/s, max_angular_speed = "
            f"{command_filter.max_angular_speed} rad/s) exceed the undercarriage's "
            f"(max_linear_speed = {uc.max_linear_speed} m/s, "
            f"max_angular_speed = {uc.max_angular_speed} rad/s)"
        )
    service = service_settings_from_table(_table(doc, "service", source), f"{source}: service")
    unstable = unstable_laws(
        uc,
        (controller.rho_stiffness, controller.rho_damping, controller.rho_mass),
        service.period_s,
        icm_law=(controller.k_p, controller.k_v, controller.m),
    )
    if unstable:
        raise ConfigError(
            f"{source}: service.rate_hz = {service.rate_hz:g}: "
            + "; ".join(str(law) for law in unstable)
            + " (raise rate_hz, or soften the gains)"
        )
    controller = _prediction_step(controller, controller_table, service, source)
    estop = EstopSettings.from_table(_table(doc, "estop", source), f"{source}: estop")
    zenoh_settings = _zenoh_from(_table(doc, "zenoh", source), f"{source}: zenoh", base)
    dashboard, teleop = _clients_from(doc, source)
    try:
        arbitration = ArbitrationConfig.from_mapping(_table(doc, "arbitration", source))
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from err
    return DriverConfig(
        source=source,
        document=doc,
        hw=hw,
        controller=controller,
        command_filter=command_filter,
        service=service,
        estop=estop,
        zenoh=zenoh_settings,
        dashboard=dashboard,
        teleop=teleop,
        arbitration=arbitration,
    )


def load_config(path: str | Path | None = None) -> DriverConfig:
    """Load and validate a config file (default: the packaged Care-O-bot 3 profile)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG
    return config_from_document(read_toml(p), str(p), p.parent)
