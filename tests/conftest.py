"""Every test: the service's state directory (the latched e-stop) is a fresh one.

STATE_DIRECTORY is what systemd sets; a `ppf-driver run` or `demo` subprocess a test starts
inherits it, so no test sees another's latched stop (nor the developer's own).

Once per session, before the first test: the compiled controller kernels are compiled into
numba's on-disk cache (or loaded from it), so that a service a test starts loads them
instead of compiling them within its start-up timeout.
"""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(autouse=True)
def _state_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels() -> None:
    from ppf_driver.core.backend import cache_writable, numba_available

    if numba_available() and cache_writable():
        from ppf_driver.core import compiled
        from ppf_driver.core.controllers import ControllerParams
        from ppf_driver.core.undercarriage import Undercarriage

        compiled.warm_up(Undercarriage.care_o_bot_3(), ControllerParams())
