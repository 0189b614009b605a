"""E-stop release through the dashboard follows the service's authority rules (issues 12, 16).

A real service + simulated base (the integration rig, loopback Zenoh) and a DashboardApp on
127.0.0.1 connected to it; what is checked is the service's e-stop latch (`ppf/status`
``estop``) and what the dashboard sent."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from dashboard.app import DashboardApp
from dashboard.config import DashboardConfig
from dashboard.estop_authority import release_decision
from ppf_driver.service.zenoh_config import loopback_config
from testkit.service_rig import Rig, wait_for


def _dashboard(rig: Rig, **config: Any) -> DashboardApp:
    return DashboardApp(
        DashboardConfig(port=0, **config), loopback_config(connect=[rig.port])
    ).start()


def _holders(rig: Rig) -> list[str]:
    return [h["source"] for h in rig.status()["estop"]["holders"]]


def test_the_dashboard_does_not_release_a_stop_someone_else_engaged(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig()
    app = _dashboard(rig)
    try:
        rig.client.estop(True)  # source "pytest"
        wait_for(lambda: _holders(rig) == ["pytest"], "pytest's stop")
        sent = app.estops_sent
        refused_before = rig.status()["estop"]["refused_releases"]
        decision = app.release()
        assert not decision.allowed and "'pytest'" in decision.reason
        assert app.estops_sent == sent, "a release was sent although the rules forbid it"
        assert app.releases_refused == 1
        assert _holders(rig) == ["pytest"] and rig.service.filter.estop
        assert rig.status()["estop"]["refused_releases"] == refused_before
        assert "release not sent" in app.panels.release_note.content  # type: ignore[union-attr]
    finally:
        app.stop()


def test_the_dashboard_releases_its_own_stop_after_the_quiet_window(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig()
    app = _dashboard(rig)
    try:
        app.estop(True)
        wait_for(lambda: _holders(rig) == ["dashboard"], "the dashboard's stop")
        # At once after its own stop: the service refuses releases within release_quiet_s,
        # so the dashboard repeats its release until one counts.
        decision = app.release()
        assert decision.allowed
        wait_for(lambda: not rig.service.filter.estop, "the release")
        assert app.estops_sent >= 3  # the stop and more than one release
        assert app.panels is not None and app.panels.release_note.content == "released"
    finally:
        app.stop()


def test_its_release_leaves_another_sources_stop_in_force(
    make_rig: Callable[..., Rig],
) -> None:
    rig = make_rig()
    app = _dashboard(rig)
    try:
        app.estop(True)
        rig.client.estop(True)
        wait_for(lambda: sorted(_holders(rig)) == ["dashboard", "pytest"], "both stops")
        decision = app.release()
        assert decision.allowed and "still held by 'pytest'" in decision.reason
        wait_for(lambda: _holders(rig) == ["pytest"], "the dashboard's own latch gone")
        assert rig.service.filter.estop
    finally:
        app.stop()


def test_as_a_release_station_it_releases_every_stop(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(estop={"release_stations": ["panel-1"]})
    app = _dashboard(rig, estop_source="panel-1")
    try:
        rig.client.estop(True)
        wait_for(lambda: _holders(rig) == ["pytest"], "pytest's stop")
        decision = app.release()
        assert decision.allowed and decision.frees_all
        wait_for(lambda: not rig.service.filter.estop, "the station's release")
    finally:
        app.stop()


def test_decision_without_status_sends_once_and_not_engaged_sends_nothing() -> None:
    assert release_decision(None, "dashboard").allowed
    assert not release_decision(None, "dashboard").known
    idle = {"estop": {"holders": []}}
    assert not release_decision(idle, "dashboard").allowed
