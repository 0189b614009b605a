"""May the dashboard release the e-stop? The service's rules, read from ``ppf/status`` (pure).

The service decides (ppf_driver/service/estop.py, docs/service.md "E-stop"): a release frees
only the latch of its own source, unless the source is one of ``[estop] release_stations``,
which free every latch. The dashboard releases as its ``estop_source`` (default
``dashboard``), so its "Release e-stop" button frees what the dashboard itself engaged, or
everything when the service names it a release station; otherwise it sends nothing and says
who holds the stop. A release the service refuses for a stop still being sent
(``release_quiet_s``) is repeated until it counts (`DashboardApp.release`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class ReleaseDecision:
    """allowed: send the release; frees_all: as a release station; holders: who holds it;
    known: decided on the service's status (False: no status, one release sent, the service
    decides)."""

    allowed: bool
    reason: str
    frees_all: bool = False
    holders: tuple[str, ...] = ()
    known: bool = True


def _holders(status: Mapping[str, Any]) -> tuple[str, ...] | None:
    estop = status.get("estop")
    if not isinstance(estop, Mapping):
        return None
    holders = estop.get("holders")
    if not isinstance(holders, list):
        return None
    out = []
    for h in holders:
        if isinstance(h, Mapping) and isinstance(h.get("source"), str):
            out.append(h["source"])
    return tuple(out)


def release_quiet_s(status: Mapping[str, Any] | None, default: float = 0.5) -> float:
    """The service's ``[estop] release_quiet_s`` from its status (default when absent)."""
    config = status.get("configuration") if isinstance(status, Mapping) else None
    estop = config.get("estop") if isinstance(config, Mapping) else None
    value = estop.get("release_quiet_s") if isinstance(estop, Mapping) else None
    if isinstance(value, int | float) and not isinstance(value, bool) and 0 <= value <= 60:
        return float(value)
    return default


def release_stations(status: Mapping[str, Any]) -> tuple[str, ...]:
    config = status.get("configuration")
    estop = config.get("estop") if isinstance(config, Mapping) else None
    stations = estop.get("release_stations") if isinstance(estop, Mapping) else None
    if not isinstance(stations, list):
        return ()
    return tuple(s for s in stations if isinstance(s, str))


def release_decision(status: Mapping[str, Any] | None, source: str) -> ReleaseDecision:
    """What the dashboard (as `source`) may release, by the service's latest status."""
    holders = None if status is None else _holders(status)
    if status is None or holders is None:
        return ReleaseDecision(
            True, "no e-stop state from ppf/status: sent once, the service decides", known=False
        )
    if not holders:
        return ReleaseDecision(False, "the e-stop is not engaged: nothing to release")
    if source in release_stations(status):
        return ReleaseDecision(True, f"{source!r} is a release station", True, holders)
    if source in holders:
        others = [h for h in holders if h != source]
        note = f"; still held by {', '.join(map(repr, others))}" if others else ""
        return ReleaseDecision(True, f"releases the stop {source!r} engaged{note}", False, holders)
    who = ", ".join(map(repr, holders))
    return ReleaseDecision(
        False,
        f"held by {who}: only they or a release station ([estop] release_stations) may "
        "release it; nothing sent",
        False,
        holders,
    )
