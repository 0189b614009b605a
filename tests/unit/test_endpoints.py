"""The endpoint rule shared by the demo, teleop, the dashboard and PpfClient."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from ppf_driver.errors import ConfigError
from ppf_driver.service.endpoints import (
    DEMO_PORT,
    ENV_CONNECT,
    LOCAL_SERVICE,
    EndpointFile,
    client_endpoint,
    client_settings,
    free_demo_port,
    runtime_dir,
)


@pytest.fixture(autouse=True)
def _no_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ENV_CONNECT, raising=False)


def test_default_is_the_local_service_and_never_scouts(tmp_path: Path) -> None:
    assert client_endpoint(directory=tmp_path) == LOCAL_SERVICE == "tcp/127.0.0.1:7448"
    settings = client_settings(LOCAL_SERVICE)
    assert settings["scouting/multicast/enabled"] is False
    assert settings["scouting/gossip/enabled"] is False
    assert settings["connect/endpoints"] == [LOCAL_SERVICE]


def test_a_running_demo_is_found_and_removed_with_its_file(tmp_path: Path) -> None:
    f = EndpointFile("tcp/127.0.0.1:7452", tmp_path)
    path = f.write()
    assert json.loads(path.read_text()) == {"pid": os.getpid(), "endpoint": "tcp/127.0.0.1:7452"}
    assert client_endpoint(directory=tmp_path) == "tcp/127.0.0.1:7452"
    f.remove()
    assert not path.exists()
    assert client_endpoint(directory=tmp_path) == LOCAL_SERVICE


def test_a_dead_demos_file_is_ignored_and_removed(tmp_path: Path) -> None:
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    path = tmp_path / "demo-1.json"
    path.write_text(json.dumps({"pid": int(dead.stdout), "endpoint": "tcp/127.0.0.1:7451"}))
    (tmp_path / "demo-2.json").write_text("not json")
    assert client_endpoint(directory=tmp_path) == LOCAL_SERVICE
    assert not path.exists()


def test_two_demos_are_an_error_naming_both(tmp_path: Path) -> None:
    EndpointFile("tcp/127.0.0.1:7450", tmp_path).write()
    other = tmp_path / "demo-other.json"
    other.write_text(json.dumps({"pid": os.getppid(), "endpoint": "tcp/127.0.0.1:7451"}))
    with pytest.raises(ConfigError, match=r"2 demos .*7450.*7451|2 demos .*7451.*7450"):
        client_endpoint(directory=tmp_path)
    assert client_endpoint("tcp/127.0.0.1:7451", tmp_path) == "tcp/127.0.0.1:7451"


def test_connect_and_environment_win(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    EndpointFile("tcp/127.0.0.1:7450", tmp_path).write()
    assert client_endpoint("tcp/robot.local:7448", tmp_path) == "tcp/robot.local:7448"
    monkeypatch.setenv(ENV_CONNECT, "tcp/10.0.0.2:7448")
    assert client_endpoint(directory=tmp_path) == "tcp/10.0.0.2:7448"
    for bad in ("robot:7448", "tcp/robot", "tcp/a b:1", "7448"):
        with pytest.raises(ConfigError, match="--connect"):
            client_endpoint(bad, tmp_path)


def test_demo_port_avoids_the_router_and_the_service() -> None:
    port = free_demo_port()
    assert DEMO_PORT <= port <= 7499 and port not in (7447, 7448)


def test_runtime_dir(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert runtime_dir() == tmp_path / "ppf-driver"
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert runtime_dir() == Path("/tmp") / f"ppf-driver-{os.getuid()}"
