"""Every test: the service's state directory (the latched e-stop) is a fresh one.

STATE_DIRECTORY is what systemd sets; a `ppf-driver run` or `demo` subprocess a test starts
inherits it, so no test sees another's latched stop (nor the developer's own).
"""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(autouse=True)
def _state_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))
