"""PpfClient: a small Zenoh client of the driver service (tests, teleop, the dashboard).

from ppf_driver.service.client import PpfClient
with PpfClient() as client:       # a demo on this host, else tcp/127.0.0.1:7448
    client.send_twist(0.2, 0.0, 0.1)                       # JSON on ppf/cmd_vel
    client.send_twist(0.2, 0.0, 0.1, encoding="cdr-rmw")   # as a ROS 2 node with rmw_zenoh
    client.send_twist(0.2, 0.0, 0.1, source="nav")         # JSON under another source name
    client.subscribe_odom(lambda odom: print(odom.x, odom.y))
    print(client.get_status()["zenoh"]["received"])
    client.estop(True)
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any, Literal

import zenoh

from ppf_driver.errors import CommandError, ZenohError
from ppf_driver.service.codecs import (
    OdomMessage,
    decode_json,
    estop_to_json,
    odom_from_json,
    reset_to_json,
    twist_to_cdr,
    twist_to_json,
)
from ppf_driver.service.rmw_attachment import GID_BYTES, attachment_to_bytes
from ppf_driver.service.ros_graph import RosTopic
from ppf_driver.service.ros_messages import RosType, twist_stamped_to_cdr
from ppf_driver.service.zenoh_io import ZenohKeys

_log = logging.getLogger(__name__)

Encoding = Literal["json", "cdr-bridge", "cdr-rmw"]


class PpfClient:
    """A Zenoh session that speaks the service's keys.

    config: zenoh.Config (e.g. loopback_config(connect=[port]) or load_config(path)); None: the
    endpoint rule of ppf_driver.service.endpoints (a demo on this host, else the service at
    tcp/127.0.0.1:7448; never scouting).
    keys: the service's keys (same prefix / ROS topic). ros_domain: the ROS_DOMAIN_ID used for
    ``encoding="cdr-rmw"`` (default: keys.ros_domain, or 0 if that is None). source: the name
    sent with JSON commands (and e-stops). rmw_gid: the 16-byte publisher GID sent in the
    rmw_zenoh attachment of ``cdr-rmw`` commands (the service's arbitration tells senders apart
    by it); default: a random one per client, as each rmw_zenoh publisher has its own.
    """

    def __init__(
        self,
        config: zenoh.Config | None = None,
        *,
        keys: ZenohKeys | None = None,
        ros_domain: int | None = None,
        source: str = "ppf-client",
        rmw_gid: bytes | None = None,
    ) -> None:
        self.keys = keys or ZenohKeys()
        self.source = source
        self.rmw_gid = os.urandom(GID_BYTES) if rmw_gid is None else bytes(rmw_gid)
        if len(self.rmw_gid) != GID_BYTES:
            raise ValueError(f"PpfClient: rmw_gid must be {GID_BYTES} bytes, got {rmw_gid!r}")
        self._rmw_sequence = 0
        self._ros_domain = ros_domain
        if config is None:
            from ppf_driver.service.endpoints import client_config

            config = client_config()
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as err:
            raise ZenohError(f"PpfClient: cannot open the Zenoh session: {err}") from err
        self._entities: list[Any] = []
        self._alive = threading.Event()
        self._alive_sub: Any = None

    # ---------------------------------------------------------------------------- commands

    def send_twist(
        self,
        vx: float,
        vy: float,
        wz: float,
        *,
        encoding: Encoding = "json",
        big_endian: bool = False,
        stamp: float | None = None,
        stamped: bool = False,
        source: str | None = None,
        rmw_attachment: bool = True,
    ) -> None:
        """Send a velocity command (m/s, m/s, rad/s) in one of the three conventions.

        stamped: a geometry_msgs/TwistStamped (CDR_LE, stamped with `stamp` or the wall clock)
        instead of a Twist (the CDR encodings only). source: the JSON ``source`` for this
        command (default: the client's). rmw_attachment: send the rmw_zenoh attachment
        (sequence number, time stamp, `rmw_gid`) with a ``cdr-rmw`` command, as rmw_zenoh does;
        False sends none (the service then drops it, as rmw_zenoh would).
        """
        attachment = None
        if encoding == "json":
            name = self.source if source is None else source
            payload = twist_to_json(vx, vy, wz, source=name, stamp=stamp)
            key = self.keys.cmd_vel
        elif encoding in ("cdr-bridge", "cdr-rmw"):
            ros_type = RosType.TWIST_STAMPED if stamped else RosType.TWIST
            if stamped:
                ns = time.time_ns() if stamp is None else int(stamp * 1e9)
                payload = twist_stamped_to_cdr(vx, vy, wz, ns)
            else:
                payload = twist_to_cdr(vx, vy, wz, big_endian=big_endian)
            if encoding == "cdr-bridge":
                key = self.keys.cmd_vel_bridge
            else:
                domain = self._ros_domain
                if domain is None:
                    domain = 0 if self.keys.ros_domain is None else self.keys.ros_domain
                key = RosTopic("/" + self.keys.ros_topic, ros_type).key(domain)
                if rmw_attachment:
                    attachment = self.rmw_attachment()
        else:
            raise ValueError(
                f"send_twist: encoding must be 'json', 'cdr-bridge' or 'cdr-rmw', got {encoding!r}"
            )
        self._session.put(key, payload, attachment=attachment)

    def estop(self, stop: bool = True, *, source: str | None = None) -> None:
        """Engage (True) or release (False) the e-stop (as `source`, default self.source).

        Only the source that engaged a stop (or a configured release station) releases it, and
        only once no stop message came for ``[estop] release_quiet_s``.
        """
        self.put(self.keys.estop, estop_to_json(stop, source=source or self.source))

    def reset(self) -> None:
        """Ask for a fault reset (``{prefix}/reset``); refused while the base moves."""
        self.put(self.keys.reset, reset_to_json(source=self.source))

    def put(
        self, key: str, payload: bytes, *, attachment: bytes | None = None, block: bool = False
    ) -> None:
        """Raw put (tests use it to send garbage). block: wait for room in the session's
        send queue instead of Zenoh's default for a put, which drops the sample when the
        queue stays full (as it does for a burst of megabyte payloads on a loaded machine)."""
        congestion = zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DEFAULT
        self._session.put(key, payload, attachment=attachment, congestion_control=congestion)

    def rmw_attachment(self) -> bytes:
        """The next rmw_zenoh attachment of this client (sequence number, now, its GID)."""
        self._rmw_sequence += 1
        return attachment_to_bytes(self._rmw_sequence, time.time_ns(), self.rmw_gid)

    # --------------------------------------------------------------------------- telemetry

    def subscribe_odom(self, callback: Callable[[OdomMessage], None]) -> None:
        """Call `callback` (on a Zenoh thread) with each decoded ppf/odom message."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(odom_from_json(sample.payload.to_bytes()))
            except CommandError as err:
                _log.warning("bad odom message: %s", err)

        self._entities.append(self._session.declare_subscriber(self.keys.odom, on_sample))

    def subscribe_state(self, callback: Callable[[dict[str, Any]], None]) -> None:
        """Call `callback` (on a Zenoh thread) with each decoded ppf/state message (a dict)."""

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(decode_json(sample.payload.to_bytes()))
            except CommandError as err:
                _log.warning("bad state message: %s", err)

        self._entities.append(self._session.declare_subscriber(self.keys.state, on_sample))

    def get_status(self, timeout: float = 2.0) -> dict[str, Any]:
        """Query ppf/status; raises ZenohError on no answer or an error reply."""
        errors: list[str] = []
        for reply in self._session.get(self.keys.status, timeout=timeout):
            if reply.ok is not None:
                return decode_json(reply.ok.payload.to_bytes())
            if reply.err is not None:
                errors.append(reply.err.payload.to_string())
        if errors:
            raise ZenohError(f"{self.keys.status}: error reply: {errors[0]}")
        raise ZenohError(f"{self.keys.status}: no answer within {timeout} s")

    # -------------------------------------------------------------------------- liveliness

    def watch_alive(self, callback: Callable[[bool], None] | None = None) -> None:
        """Follow the service's liveliness token; `callback(alive)` on each change."""

        def on_sample(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            if alive:
                self._alive.set()
            else:
                self._alive.clear()
            if callback is not None:
                callback(alive)

        if self._alive_sub is None:
            self._alive_sub = self._session.liveliness().declare_subscriber(
                self.keys.alive, on_sample, history=True
            )
            self._entities.append(self._alive_sub)

    @property
    def service_alive(self) -> bool:
        """True while the token is seen (call watch_alive() first)."""
        return self._alive.is_set()

    def wait_alive(self, timeout: float) -> bool:
        """Wait up to `timeout` s for the service's token; True if it is there."""
        self.watch_alive()
        return self._alive.wait(timeout)

    # --------------------------------------------------------------------------- lifecycle

    def close(self) -> None:
        for entity in self._entities:
            entity.undeclare()
        self._entities = []
        self._alive_sub = None
        self._session.close()

    def __enter__(self) -> PpfClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
