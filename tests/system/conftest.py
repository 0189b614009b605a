"""Tests of the systemd unit with systemd's own tools (Debian's `systemd` package).

Skipped where systemd-analyze or strace is missing, unless PPF_REQUIRE_SYSTEMD=1 (CI), which
turns a missing tool into a failure.
"""

from __future__ import annotations

import os
import shutil

import pytest


def require_tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        if os.environ.get("PPF_REQUIRE_SYSTEMD") == "1":
            pytest.fail(f"PPF_REQUIRE_SYSTEMD=1 but {name} is not installed", pytrace=False)
        pytest.skip(f"{name} is not installed")
    return path
