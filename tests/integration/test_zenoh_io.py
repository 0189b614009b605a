"""ZenohIO against a PpfClient: two real Zenoh sessions on loopback (peer mode, multicast
scouting off, explicit tcp/127.0.0.1:<free port> endpoints).

Zenoh declarations take a moment to propagate, so senders repeat until the service sees the
message; the deadlines only bound a failing test, they assert no timing.
"""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from functools import partial
from typing import Any

import numpy as np
import pytest

from ppf_driver.errors import CommandError, ConfigError, PpfError, ZenohError
from ppf_driver.service.client import PpfClient
from ppf_driver.service.codecs import (
    CommandEncoding,
    EstopCommand,
    OdomMessage,
    TwistCommand,
    twist_from_json,
    twist_to_cdr,
)
from ppf_driver.service.command_filter import (
    CommandFilter,
    CommandState,
    FilterConfig,
    RejectReason,
    reason_for,
    screen_twist,
)
from ppf_driver.service.ros_messages import OdometrySample
from ppf_driver.service.telemetry import Pose2D, odom_message
from ppf_driver.service.zenoh_config import loopback_config
from ppf_driver.service.zenoh_io import LatestSlot, ZenohIO, ZenohKeys, _EstopSlot
from testkit.net import free_port
from testkit.wait import DEADLINE, wait_for

STATUS = {"config": {"rate_hz": 50.0}, "health": "ok", "drives": ["OPERATION_ENABLED"] * 4}


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def service(port: int) -> Iterator[ZenohIO]:
    with ZenohIO(loopback_config(listen_port=port), status_provider=lambda: STATUS) as io:
        yield io


@pytest.fixture
def client(service: ZenohIO, port: int) -> Iterator[PpfClient]:
    with PpfClient(loopback_config(connect=[port]), source="pytest") as c:
        yield c


def receive_twist(
    service: ZenohIO,
    send: Callable[[], None],
    want: Callable[[TwistCommand], bool] = lambda _c: True,
) -> Any:
    """Send (repeatedly) until the service has a twist that `want` accepts; (command, time)."""
    got: list[Any] = []

    def poll() -> bool:
        batch = service.take_inputs()
        if batch.twist is not None and want(batch.twist[0]):
            got.append(batch.twist)
        return bool(got)

    wait_for(poll, "a twist at the service", send)
    return got[-1]


def settle(service: ZenohIO, send: Callable[[float], None], marker: float = 0.123) -> None:
    """Send one marker command and take inputs until it arrives: every earlier message from
    the same session (in order on one link) has then been received."""
    send(marker)
    seen: list[float] = []

    def poll() -> bool:
        batch = service.take_inputs()
        if batch.twist is not None:
            seen.append(batch.twist[0].vx)
        return bool(seen) and seen[-1] == marker

    wait_for(poll, "the marker command")


# ------------------------------------------------------------------------------- commands


def test_json_twist_arrives_decoded(service: ZenohIO, client: PpfClient) -> None:
    command, received_at = receive_twist(service, lambda: client.send_twist(0.2, 0.1, -0.3))
    assert command.as_tuple() == (0.2, 0.1, -0.3)
    assert command.encoding is CommandEncoding.JSON
    assert command.source == "pytest"
    assert received_at <= time.monotonic()


@pytest.mark.parametrize("encoding", ["cdr-bridge", "cdr-rmw"])
@pytest.mark.parametrize("big_endian", [False, True])
def test_cdr_twist_arrives_decoded(
    service: ZenohIO, client: PpfClient, encoding: Any, big_endian: bool
) -> None:
    command, _ = receive_twist(
        service,
        lambda: client.send_twist(0.5, -0.25, 0.75, encoding=encoding, big_endian=big_endian),
    )
    assert command.as_tuple() == (0.5, -0.25, 0.75)
    assert command.encoding is CommandEncoding(encoding)


@pytest.mark.parametrize("encoding", ["cdr-bridge", "cdr-rmw"])
def test_twist_stamped_arrives_decoded(service: ZenohIO, client: PpfClient, encoding: Any) -> None:
    command, _ = receive_twist(
        service,
        lambda: client.send_twist(0.4, 0.1, -0.2, encoding=encoding, stamped=True, stamp=12.5),
    )
    assert command.as_tuple() == (0.4, 0.1, -0.2)
    assert command.encoding is CommandEncoding(encoding)
    assert command.stamp == 12.5


def test_rmw_only_the_configured_domain(port: int) -> None:
    keys = ZenohKeys(ros_domain=3)
    with (
        ZenohIO(loopback_config(listen_port=port), keys=keys) as io,
        PpfClient(loopback_config(connect=[port]), keys=keys) as c3,
        PpfClient(loopback_config(connect=[port]), keys=keys, ros_domain=7) as c7,
    ):
        receive_twist(io, lambda: c3.send_twist(0.1, 0, 0, encoding="cdr-rmw"))
        settle(io, lambda v: c3.send_twist(v, 0, 0, encoding="cdr-rmw"))
        wait_for(
            lambda: io.stats()["ros"]["rejected"]["wrong_domain"] > 0,
            "a Twist on domain 7 counted as not ours",
            lambda: c7.send_twist(0.9, 0, 0, encoding="cdr-rmw"),
        )
        before = io.stats()["received"]["cdr-rmw"]
        c7.send_twist(0.9, 0, 0, encoding="cdr-rmw")
        settle(io, lambda v: c3.send_twist(v, 0, 0, encoding="cdr-rmw"), marker=0.2)
        assert io.stats()["received"]["cdr-rmw"] == before + 1
    assert ZenohKeys().ros_domain == 0
    assert ZenohKeys().cmd_vel_rmw == "*/cmd_vel/*/*"


def test_namespaced_ros_topic(port: int) -> None:
    keys = ZenohKeys(ros_topic="robot1/cmd_vel")
    with (
        ZenohIO(loopback_config(listen_port=port), keys=keys) as io,
        PpfClient(loopback_config(connect=[port]), keys=keys) as c,
    ):
        for encoding in (CommandEncoding.CDR_BRIDGE, CommandEncoding.CDR_RMW):

            def send(e: Any = encoding.value) -> None:
                c.send_twist(0.3, 0, 0, encoding=e)

            def want(cmd: TwistCommand, e: CommandEncoding = encoding) -> bool:
                return cmd.encoding is e

            command, _ = receive_twist(io, send, want)
            assert command.as_tuple() == (0.3, 0.0, 0.0)


def test_latest_twist_wins_in_a_bounded_slot(service: ZenohIO, client: PpfClient) -> None:
    receive_twist(service, lambda: client.send_twist(0.0, 0.0, 0.0))
    settle(service, lambda v: client.send_twist(v, 0.0, 0.0))
    start = service.stats()["received"]["json"]
    replaced = service.stats()["twist_replaced"]
    n = 50
    for i in range(n):
        client.send_twist(0.01 * i, 0.0, 0.0)
    wait_for(lambda: service.stats()["received"]["json"] >= start + n, "50 commands")
    batch = service.take_inputs()
    assert batch.twist is not None
    assert batch.twist[0].vx == pytest.approx(0.01 * (n - 1))
    assert service.stats()["twist_replaced"] - replaced == n - 1
    assert service.take_inputs().twist is None


def test_a_screened_out_command_never_displaces_a_valid_one(port: int) -> None:
    """A valid command followed at once by an out-of-range and a NaN one (three senders, say):
    the loop still finds the valid one in the slot, and both rejections are counted."""
    limits = FilterConfig()
    with (
        ZenohIO(
            loopback_config(listen_port=port), twist_screen=partial(screen_twist, limits)
        ) as io,
        PpfClient(loopback_config(connect=[port])) as client,
    ):
        receive_twist(io, lambda: client.send_twist(0.0, 0.0, 0.0))
        settle(io, lambda v: client.send_twist(v, 0.0, 0.0))
        start = io.stats()["received"]
        client.send_twist(0.3, 0.0, 0.0)
        client.put("cmd_vel", twist_to_cdr(9.9, 0.0, 0.0))  # 9 times the limit
        client.put("ppf/cmd_vel", b'{"vx": NaN, "vy": 0.0, "wz": 0.0}')  # fails in the decoder

        def all_arrived() -> bool:
            now = io.stats()
            return (
                now["received"]["json"] > start["json"]
                and now["received"]["cdr-bridge"] > start["cdr-bridge"]
                and now["decode_failures"] > 0
            )

        wait_for(all_arrived, "the three commands")
        batch = io.take_inputs()
        assert batch.twist is not None and batch.twist[0].as_tuple() == (0.3, 0.0, 0.0)
        reasons = {reason: count for reason, count, _ in batch.rejections}
        assert reasons == {RejectReason.OUT_OF_RANGE: 1, RejectReason.NON_FINITE: 1}
        f = CommandFilter(limits)
        f.ingest(batch, time.monotonic())
        assert f.accepted == 1
        assert f.rejected[RejectReason.OUT_OF_RANGE] == 1


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        ((0.3, 0.0, 0.0), None),
        ((1.6, 0.0, 0.0), None),  # over the limit 1.1 but within the margin: clamped later
        ((1.2, 1.2, 0.0), RejectReason.OUT_OF_RANGE),  # |(vx, vy)| 1.70 > 1.1 * 1.5
        ((0.0, 0.0, -2.6), None),
        ((0.0, 0.0, 2.8), RejectReason.OUT_OF_RANGE),  # > 1.8 * 1.5
        ((math.nan, 0.0, 0.0), RejectReason.NON_FINITE),
        ((0.0, 0.0, -math.inf), RejectReason.NON_FINITE),
    ],
)
def test_screen_twist(values: tuple[float, float, float], expected: RejectReason | None) -> None:
    command = TwistCommand(*values, encoding=CommandEncoding.JSON, source="t")
    screened = screen_twist(FilterConfig(clamp_margin=0.5), command)
    assert (None if screened is None else screened[0]) is expected
    if screened is not None:
        assert screened[1].startswith("t: ")  # the log line names the sender


def test_estop_stops_and_holds_until_released(service: ZenohIO, client: PpfClient) -> None:
    f = CommandFilter(FilterConfig(linear_accel=1e6, angular_accel=1e6, estop_linear_decel=1e6))

    def fed(predicate: Callable[[], bool]) -> Callable[[], bool]:
        def poll() -> bool:
            service.feed(f, time.monotonic())
            return predicate()

        return poll

    receive_twist(service, lambda: client.send_twist(0.0, 0.0, 0.0))
    settle(service, lambda v: client.send_twist(v, 0.0, 0.0))
    wait_for(fed(lambda: f.estop), "the e-stop at the service", lambda: client.estop(True))
    # a command during the e-stop does not move the base (and, sent after every stop message,
    # it arrives after all of them)
    client.send_twist(0.4, 0.0, 0.0)
    wait_for(fed(lambda: f.rejected[RejectReason.DURING_ESTOP] > 0), "a rejected command")
    out = f.step(time.monotonic(), 0.02)
    assert out.state is CommandState.ESTOP
    assert not out.twist.any()
    wait_for(fed(lambda: not f.estop), "the release", lambda: client.estop(False))
    out = f.step(time.monotonic(), 0.02)
    assert out.state is CommandState.NO_COMMAND  # the release alone moves nothing
    assert not out.twist.any()
    # the re-arm gate: the old command, still streamed, does not move the base ...
    wait_for(
        fed(lambda: f.rejected[RejectReason.NOT_REARMED] > 0),
        "the streamed command rejected after the release",
        lambda: client.send_twist(0.4, 0.0, 0.0),
    )
    assert not f.step(time.monotonic(), 0.02).twist.any()
    # ... a zero twist re-arms the sender, then a new command moves it
    wait_for(
        fed(lambda: f.is_armed(client.source)),
        "the zero twist re-arming the sender",
        lambda: client.send_twist(0.0, 0.0, 0.0),
    )
    wait_for(
        fed(lambda: f.step(time.monotonic(), 0.02).twist[0] > 0),
        "motion after the release",
        lambda: client.send_twist(0.4, 0.0, 0.0),
    )


#: JSON twists the callback reads itself (the usual case) and ones it leaves to the decoder.
JSON_TWISTS = [
    b'{"vx":0.25,"vy":-0.5,"wz":0.125}',
    b'{"vx":0.25,"vy":-0.5,"wz":0.125,"source":"teleop","stamp":12.5}',
    b'{"vx":0.25,"vy":-0.5,"wz":0.125,"stamp":null}',
    b'{"vx":1,"vy":0,"wz":0.5,"source":"ints"}',
    b'{"vx":0.1,"vy":0.0,"wz":0.0,"source":""}',
    b'{"vx":0.1,"vy":0.0,"wz":0.0,"source":"tab\\there"}',
    b'{"vx":0.1,"vy":0.0,"wz":0.0,"source":"' + b"s" * 65 + b'"}',
    b'{"vx":0.1,"vy":0.0,"wz":0.0,"source":"\\u00e9t\\u00e9"}',
    b'{"vx":0.1,"vy":0.0,"wz":0.0,"source":7}',
    b'{"vx":0.1,"vy":0.0,"wz":0.0,"stamp":Infinity}',
    b'{"vx":-Infinity,"vy":0.0,"wz":0.0}',
    b'{"vx":0.1,"vy":0.0,"wz":true}',
    b'{"vx":0.1,"vy":0.0,"wz":0.0} ',
    b' {"vx":0.1,"vy":0.0,"wz":0.0}',
    b'{"vx":0.1,"vy":0.0,"wz":0.0}x',
    b"[0.1,0.0,0.0]",
    b'{"vx":0.1,"vy":0.0,"wz":0.0,"vx":0.2}',
    b'{"vx":1e999,"vy":0.0,"wz":0.0}',
    b'\xff{"vx":0.1}',
    b'{"vx":0.1,"vy":0.0,"wz":0.0,"source":"\xed\xa0\x80"}',  # a surrogate: not UTF-8
    b'{"vx":0.1,"vy":0.0,"wz":0.0,"source":"\xc0\xaf"}',  # an overlong '/': not UTF-8
]


def test_every_json_twist_is_read_as_the_decoder_reads_it(
    service: ZenohIO, client: PpfClient
) -> None:
    """The callback's own reading of the usual JSON twist gives the decoder's command, and
    every other payload the decoder's rejection (reason and count)."""
    receive_twist(service, lambda: client.send_twist(0.0, 0.0, 0.0))
    settle(service, lambda v: client.send_twist(v, 0.0, 0.0))
    for payload in JSON_TWISTS:
        try:
            expected: TwistCommand | RejectReason = twist_from_json(payload)
        except CommandError as err:
            expected = reason_for(err)
        failures = service.stats()["decode_failures"]
        client.put(client.keys.cmd_vel, payload)
        got: list[Any] = []

        def arrived(failures: int = failures, got: list[Any] = got) -> bool:
            batch = service.take_inputs()
            got.extend(r for r, _n, _d in batch.rejections)
            if batch.twist is not None:
                got.append(batch.twist[0])
            return bool(got) or service.stats()["decode_failures"] > failures

        wait_for(arrived, f"the service's answer to {payload!r}")
        if not got:  # the failure was counted before its rejection was taken
            got.extend(r for r, _n, _d in service.take_inputs().rejections)
        assert got == [expected], payload


def test_garbage_is_counted_and_never_passed_on(service: ZenohIO, client: PpfClient) -> None:
    receive_twist(service, lambda: client.send_twist(0.0, 0.0, 0.0))
    settle(service, lambda v: client.send_twist(v, 0.0, 0.0))
    f = CommandFilter()
    garbage = [
        (client.keys.cmd_vel, b"garbage"),
        (client.keys.cmd_vel, b'{"vx": NaN, "vy": 0, "wz": 0}'),
        (client.keys.cmd_vel, b'{"vx": 0.1, "vy": 0}'),
        (client.keys.cmd_vel_bridge, twist_to_cdr(0.1, 0, 0)[:51]),
        (
            client.keys.cmd_vel_bridge,
            b"\x00\x01\x00\x00" + bytes.fromhex("000000000000f87f") + bytes(40),
        ),
        (client.keys.cmd_vel_rmw_publish(), b"\x00\x07\x00\x00" + bytes(48)),
        (client.keys.cmd_vel, b'{"vx": 0.1, "vy": 0, "wz": 0, "pad": "' + b"x" * 2000 + b'"}'),
    ]
    for key, payload in garbage:
        rmw = key == client.keys.cmd_vel_rmw_publish()
        client.put(key, payload, attachment=client.rmw_attachment() if rmw else None)
    client.send_twist(50.0, 0.0, 0.0)  # decodes, but far out of range

    def counted() -> bool:
        service.feed(f, time.monotonic())
        r = f.rejected
        return (
            r[RejectReason.MALFORMED] >= 4
            and r[RejectReason.NON_FINITE] >= 2
            and r[RejectReason.OUT_OF_RANGE] >= 1
            and r[RejectReason.OVERSIZE] >= 1
        )

    wait_for(counted, "all rejections counted")
    assert f.rejected[RejectReason.MALFORMED] == 4
    assert f.rejected[RejectReason.NON_FINITE] == 2
    assert f.rejected[RejectReason.OVERSIZE] == 1
    assert service.stats()["oversize"]["cmd_vel"] == 1
    assert f.accepted == 0
    out = f.step(time.monotonic(), 0.02)
    assert out.state is CommandState.NO_COMMAND
    assert not out.twist.any()
    assert service.stats()["decode_failures"] == 7
    # garbage on the e-stop key is no rejection: it engages the stop (fail safe)
    client.put(client.keys.estop, b'{"stop": "yes"}')
    wait_for(lambda: (service.feed(f, time.monotonic()), f.estop)[1], "the fail-safe stop")
    assert service.stats()["estop_failsafe"] == 1
    assert f.latch.summary()["failsafe_engages"] == 1
    service.check()  # decode failures are not service errors
    # and the service keeps serving
    command, _ = receive_twist(service, lambda: client.send_twist(0.1, 0.0, 0.0))
    assert command.vx == 0.1


def test_json_command_through_filter_goes_stale(service: ZenohIO, client: PpfClient) -> None:
    f = CommandFilter(FilterConfig(stale_timeout_s=0.5, linear_accel=1e6))
    command, at = receive_twist(service, lambda: client.send_twist(0.3, 0.0, 0.0))
    f.offer_twist(command, at)
    assert f.step(at + 0.1, 0.02).state is CommandState.ACTIVE
    stale = f.step(at + 0.6, 0.02)
    assert stale.state is CommandState.STALE
    assert not stale.twist.any()


def test_feed_with_nothing_new_skips_the_slots_and_still_goes_stale(
    service: ZenohIO, client: PpfClient
) -> None:
    """The loop's early-out: feed() takes nothing while nothing arrived, and the filter's
    stale timer still runs on its own (the base stops when the sender goes quiet)."""
    f = CommandFilter(FilterConfig(stale_timeout_s=0.3, linear_accel=1e6))
    wait_for(
        lambda: service.feed(f, time.monotonic()) or f.accepted > 0,
        "a twist through feed",
        lambda: client.send_twist(0.3, 0.0, 0.0),
    )
    assert f.step(time.monotonic(), 0.02).state is CommandState.ACTIVE
    states = []

    def stale() -> bool:
        service.feed(f, time.monotonic())  # late repeats of the send, then nothing
        states.append(f.step(time.monotonic(), 0.02))
        return states[-1].state is CommandState.STALE

    wait_for(stale, "the command to go stale")
    assert not states[-1].twist.any()
    assert not service._inputs_pending  # nothing arrived since the last take
    assert service.take_inputs() == type(service.take_inputs())()  # and nothing is left


def test_feed_takes_an_estop_after_a_quiet_spell(service: ZenohIO, client: PpfClient) -> None:
    """No input is lost to the early-out: an e-stop after cycles with nothing new engages."""
    f = CommandFilter(FilterConfig())
    for _ in range(3):
        service.feed(f, time.monotonic())
        f.step(time.monotonic(), 0.02)
    wait_for(
        lambda: service.feed(f, time.monotonic()) or f.step(time.monotonic(), 0.02).estop,
        "the e-stop through feed",
        lambda: client.estop(True),
    )
    assert f.step(time.monotonic(), 0.02).state is CommandState.ESTOP


# ------------------------------------------------------------------------ status, liveliness


def test_status_queryable_answers(service: ZenohIO, client: PpfClient) -> None:
    status: dict[str, Any] = {}

    def ask() -> bool:
        try:
            status.update(client.get_status(timeout=1.0))
        except ZenohError:
            return False
        return True

    wait_for(ask, "a status answer")
    assert status["health"] == "ok"
    assert status["config"] == {"rate_hz": 50.0}
    assert status["drives"] == ["OPERATION_ENABLED"] * 4
    assert status["zenoh"]["keys"]["cmd_vel"] == "ppf/cmd_vel"
    assert status["zenoh"]["status_queries"] >= 1


def test_status_provider_error_is_an_error_reply(service: ZenohIO, client: PpfClient) -> None:
    def broken() -> dict[str, Any]:
        raise RuntimeError("drive table not ready")

    service.set_status_provider(broken)
    messages: list[str] = []

    def ask() -> bool:
        try:
            client.get_status(timeout=1.0)
        except ZenohError as err:
            messages.append(str(err))
            return "drive table not ready" in str(err)
        return False

    wait_for(ask, "an error reply")
    service.set_status_provider(lambda: {"health": "ok again"})
    assert client.get_status()["health"] == "ok again"


def test_liveliness_seen_coming_and_going() -> None:
    port = free_port()
    events: list[bool] = []
    seen = threading.Condition()

    def on_change(alive: bool) -> None:
        with seen:
            events.append(alive)
            seen.notify_all()

    # The client listens, the service connects: the client is there before the service.
    with PpfClient(loopback_config(listen_port=port)) as c:
        c.watch_alive(on_change)
        assert not c.service_alive
        io = ZenohIO(loopback_config(connect=[port])).open()
        try:
            with seen:
                assert seen.wait_for(lambda: events == [True], DEADLINE)
            assert c.service_alive
        finally:
            io.close()
        with seen:
            assert seen.wait_for(lambda: events == [True, False], DEADLINE)
        assert not c.service_alive


_SERVICE_PROCESS = """
import sys, time
from ppf_driver.service.zenoh_config import loopback_config
from ppf_driver.service.zenoh_io import ZenohIO
io = ZenohIO(loopback_config(connect=[int(sys.argv[1])])).open()
print("open", flush=True)
time.sleep(600)
"""


def test_liveliness_gone_when_the_service_process_is_killed() -> None:
    port = free_port()
    events: list[bool] = []
    seen = threading.Condition()

    def on_change(alive: bool) -> None:
        with seen:
            events.append(alive)
            seen.notify_all()

    with PpfClient(loopback_config(listen_port=port)) as c:
        c.watch_alive(on_change)
        proc = subprocess.Popen(
            [sys.executable, "-c", _SERVICE_PROCESS, str(port)], stdout=subprocess.PIPE, text=True
        )
        try:
            with seen:
                assert seen.wait_for(lambda: events == [True], DEADLINE)
            proc.kill()  # no clean close: the token must still go
            proc.wait(DEADLINE)
            with seen:
                assert seen.wait_for(lambda: events == [True, False], DEADLINE)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            if proc.stdout is not None:
                proc.stdout.close()


# ------------------------------------------------------------------------------- telemetry


def test_odom_and_state_received(service: ZenohIO, client: PpfClient) -> None:
    odoms: list[OdomMessage] = []
    states: list[dict[str, Any]] = []
    client.subscribe_odom(odoms.append)
    client.subscribe_state(states.append)
    odom = odom_message(1.25, Pose2D(1.0, -2.0, 0.5), np.array([0.1, 0.2, 0.3]))
    state = {
        "t": 1.25,
        "command": {"age": math.inf, "estop": False},
        "wheels": {"steer_meas": [0.1] * 4},
    }

    def send() -> None:
        service.publish_odom(odom)
        service.publish_state(state)

    wait_for(lambda: bool(odoms) and bool(states), "telemetry at the client", send)
    assert odoms[-1] == OdomMessage(1.25, 1.0, -2.0, 0.5, 0.1, 0.2, 0.3)
    assert states[-1]["command"] == {"age": None, "estop": False}
    assert states[-1]["wheels"]["steer_meas"] == [0.1] * 4
    assert service.stats()["published"]["odom"] >= 1
    service.check()


def test_inline_publishing(port: int) -> None:
    with (
        ZenohIO(loopback_config(listen_port=port), background_publish=False) as io,
        PpfClient(loopback_config(connect=[port])) as c,
    ):
        odoms: list[OdomMessage] = []
        c.subscribe_odom(odoms.append)
        msg = odom_message(0.5, Pose2D(), [0.0, 0.0, 0.0])
        wait_for(lambda: bool(odoms), "odom", lambda: io.publish_odom(msg))
        assert odoms[-1].t == 0.5
    with pytest.raises(ZenohError, match="publish"):
        io.publish_odom(msg)


def test_publisher_thread_error_is_not_lost(service: ZenohIO) -> None:
    service.publish_state({"wheels": np.zeros(4)})  # a numpy array is not JSON: a loop bug
    wait_for(lambda: not service._pub_thread.is_alive(), "the publisher thread to fail")  # type: ignore[union-attr]
    with pytest.raises(PpfError, match="publisher"):
        service.poll(CommandFilter(), time.monotonic())  # the loop's path: it raised attention


def test_ros_publisher_thread_error_is_not_lost(service: ZenohIO) -> None:
    from ppf_driver.service.ros_messages import OdometrySample

    three = (0.0, 0.0, 0.0)  # 3 wheels for 8 joint names: a loop bug
    bad = OdometrySample(1, 0, 0, 0, 0, 0, 0, 0, 0, three, three, three, three)
    # a reader of joint_states (the outputs nobody reads are not encoded)
    reader = service.session.declare_subscriber("joint_states", lambda _s: None)
    wait_for(service.ros_wanted, "a matching reader of the ROS outputs")
    service.publish_ros(bad)
    wait_for(lambda: service._ros.error is not None, "the ROS publisher thread to fail")
    with pytest.raises(PpfError, match=r"ROS publisher thread failed.*8 names for 6 positions"):
        service.poll(CommandFilter(), time.monotonic())  # the loop's path: it raised attention
    reader.undeclare()


def test_ros_outputs_built_only_for_a_reader(service: ZenohIO) -> None:
    """Without a subscriber of odom, tf or joint_states the loop builds no sample (counted);
    with one it does, and only the topics read are put."""
    unread = service.stats()["ros"]["unread"]
    assert not service.ros_wanted()
    assert service.stats()["ros"]["unread"] == unread + 1
    got: list[Any] = []
    reader = service.session.declare_subscriber("tf", got.append)
    wait_for(service.ros_wanted, "a matching reader of tf")
    sample = OdometrySample(1, 0.5, 0, 0, 0, 0, 0, 0, 0, *([(0.0,) * 4] * 4))
    wait_for(lambda: bool(got), "a tf message", lambda: service.publish_ros(sample))
    published = service.stats()["ros"]["published"]
    assert published["/tf"] > 0
    assert published["/odom"] == published["/joint_states"] == 0
    reader.undeclare()


def test_callback_error_is_not_lost(port: int) -> None:
    calls = [0]

    def clock() -> float:  # a bug in the clock the loop handed over
        calls[0] += 1
        raise RuntimeError("clock broke")

    with (
        ZenohIO(loopback_config(listen_port=port), clock=clock) as io,
        PpfClient(loopback_config(connect=[port])) as c,
    ):
        wait_for(lambda: calls[0] > 0, "a callback", lambda: c.send_twist(0.1, 0.0, 0.0))
        with pytest.raises(PpfError, match="clock broke"):
            io.poll(CommandFilter(), time.monotonic())  # the loop's path: it raised attention


def test_poll_takes_what_the_callbacks_handed_over_and_nothing_else(
    service: ZenohIO, client: PpfClient
) -> None:
    """poll() is the loop's one call: the twist, e-stop and reset of the callbacks reach the
    filter and the loop; with nothing handed over since the last poll it takes nothing."""
    f = CommandFilter()
    wait_for(
        lambda: (service.poll(f, time.monotonic()), f.accepted)[1] > 0,
        "a twist through poll",
        lambda: client.send_twist(0.1, 0.0, 0.0),
    )
    settle(service, lambda v: client.send_twist(v, 0.0, 0.0))  # (take_inputs, not poll)
    service.poll(f, time.monotonic())
    assert not service.attention
    accepted = f.accepted
    assert service.poll(f, time.monotonic()) is None
    assert f.accepted == accepted
    got: list[Any] = []
    wait_for(
        lambda: got.append(service.poll(f, time.monotonic())) or got[-1] is not None,
        "a reset request through poll",
        client.reset,
    )
    assert got[-1][0].source == client.source
    wait_for(
        lambda: (service.poll(f, time.monotonic()), f.estop)[1],
        "the e-stop through poll",
        lambda: client.estop(True),
    )
    service.check()


def test_session_from_a_json5_file(tmp_path: Any) -> None:
    port = free_port()
    path = tmp_path / "zenoh.json5"
    path.write_text(
        "// a standard Zenoh configuration file\n"
        "{ mode: 'peer', scouting: { multicast: { enabled: false } },\n"
        f"  listen: {{ endpoints: ['tcp/127.0.0.1:{port}'] }}, }}\n"
    )
    with (
        ZenohIO(path, keys=ZenohKeys(prefix="robot7")) as io,
        PpfClient(loopback_config(connect=[port]), keys=ZenohKeys(prefix="robot7")) as c,
    ):
        command, _ = receive_twist(io, lambda: c.send_twist(0.1, 0.2, 0.3))
        assert command.as_tuple() == (0.1, 0.2, 0.3)
        assert c.get_status()["zenoh"]["keys"]["odom"] == "robot7/odom"


# ------------------------------------------------------------------------ slots (no session)


def test_latest_slot_replaces_and_empties() -> None:
    slot = LatestSlot[int]()
    assert slot.take() is None
    slot.put(1)
    slot.put(2)
    assert slot.take() == 2
    assert slot.take() is None
    assert slot.replaced == 1


def test_estop_slot_keeps_a_stop_released_before_the_loop_looked() -> None:
    slot = _EstopSlot()
    slot.put(EstopCommand(True), 1.0)
    slot.put(EstopCommand(False), 1.1)
    assert [(c.stop, t) for c, t in slot.take()] == [(True, 1.0), (False, 1.1)]
    assert slot.take() == ()
    slot.put(EstopCommand(False), 2.0)
    assert [(c.stop, t) for c, t in slot.take()] == [(False, 2.0)]
    slot.put(EstopCommand(False), 3.0)
    slot.put(EstopCommand(True), 3.1)
    assert [(c.stop, t) for c, t in slot.take()] == [(False, 3.0), (True, 3.1)]
    # one source's stop never hides another's; per source the newest of each kind
    slot.put(EstopCommand(True, "a"), 4.0)
    slot.put(EstopCommand(True, "b"), 4.1)
    slot.put(EstopCommand(True, "a"), 4.2)
    assert [(c.source, t) for c, t in slot.take()] == [("b", 4.1), ("a", 4.2)]


def test_keys_validation() -> None:
    for bad in ("", "ppf/", "/ppf", "pp*f", "a//b", "ppf/**", "ppf?x"):
        with pytest.raises(ConfigError, match="prefix"):
            ZenohKeys(prefix=bad)
    with pytest.raises(ConfigError, match="ros_domain"):
        ZenohKeys(ros_domain=-1)
    keys = ZenohKeys(prefix="base2", ros_domain=5)
    assert keys.cmd_vel_rmw == "*/cmd_vel/*/*"
    assert keys.as_dict()["alive"] == "base2/alive"
