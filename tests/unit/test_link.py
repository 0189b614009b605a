"""Waiting for the CAN link before the bus opens (ppf_driver.service.link).

The real /sys/class/net is used where it can be (lo is always up); a directory laid out like
it stands in for an interface that appears, or comes up, later.
"""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from ppf_driver.errors import BusError
from ppf_driver.service.link import link_is_up, wait_for_link


def _fake_link(root: Path, name: str, flags: int) -> None:
    (root / name).mkdir(parents=True, exist_ok=True)
    (root / name / "flags").write_text(f"0x{flags:x}\n")


def test_loopback_is_up_on_the_real_sysfs() -> None:
    assert link_is_up("lo") is True
    assert wait_for_link("lo", timeout_s=1.0) == pytest.approx(0.0, abs=0.5)


def test_missing_interface_times_out_naming_it() -> None:
    with pytest.raises(BusError, match=r"ppfnosuch0 does not exist after 0.3 s"):
        wait_for_link("ppfnosuch0", timeout_s=0.3, poll_s=0.05)


def test_down_link_times_out_saying_down(tmp_path: Path) -> None:
    _fake_link(tmp_path, "can0", 0x1000)  # IFF_UP clear
    assert link_is_up("can0", tmp_path) is False
    with pytest.raises(BusError, match=r"can0 is down after 0.2 s.*ip link set can0 up"):
        wait_for_link("can0", timeout_s=0.2, sys_class_net=tmp_path, poll_s=0.05)


def test_waits_until_the_link_comes_up(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    _fake_link(tmp_path, "can0", 0x1000)
    timer = threading.Timer(0.4, _fake_link, (tmp_path, "can0", 0x1001))
    timer.start()
    try:
        with caplog.at_level("INFO"):
            waited = wait_for_link("can0", timeout_s=10.0, sys_class_net=tmp_path, poll_s=0.05)
    finally:
        timer.cancel()
    assert 0.3 <= waited < 10.0
    assert "waiting for network interface can0 to come up" in caplog.text
    assert "link can0 is up" in caplog.text


@pytest.mark.parametrize("name", ["", "..", "a/b"])
def test_bad_interface_names_are_refused(name: str) -> None:
    with pytest.raises(BusError, match="invalid network interface name"):
        wait_for_link(name, timeout_s=0.1)
