"""testkit.candump: error frames keep their class in candump -l logs; other frames as python-can's.

can-utils' log2long (Debian's can-utils; CI installs it, PPF_REQUIRE_SYSTEMD=1 there makes it
required) reads the file back as an independent check.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import can
import pytest

from hw.bus import CAN_ERR_BUSOFF, CAN_ERR_CRTL, health_from_error_frame
from hw.types import BusHealth
from testkit.candump import CandumpWriter

BUS_OFF = can.Message(
    timestamp=10.5, arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, data=bytes(8)
)
WARNING = can.Message(
    timestamp=10.6,
    arbitration_id=CAN_ERR_CRTL,
    is_error_frame=True,
    data=bytes([0, 0x04, 0, 0, 0, 0, 0, 0]),
)
DATA = can.Message(
    timestamp=10.7, arbitration_id=0x181, is_extended_id=False, data=bytes.fromhex("0102030405")
)


def _write(path: Path) -> list[str]:
    writer = CandumpWriter(str(path), channel="vcan0")
    for msg in (BUS_OFF, WARNING, DATA):
        writer(msg)
    writer.stop()
    return path.read_text().splitlines()


def test_error_frames_keep_their_class(tmp_path: Path) -> None:
    lines = _write(tmp_path / "bus.log")
    assert lines[0] == "(10.500000) vcan0 20000040#0000000000000000"
    assert lines[1] == "(10.600000) vcan0 20000004#0004000000000000"
    assert "vcan0 181#0102030405" in lines[2]


def test_python_cans_own_writer_loses_the_class(tmp_path: Path) -> None:
    """Why the writer exists: the stock one writes bus-off as a generic bus error."""
    path = tmp_path / "stock.log"
    writer = can.Logger(str(path))
    writer(BUS_OFF)
    writer.stop()
    assert "20000080#" in path.read_text() and "20000040#" not in path.read_text()


def test_data_frames_read_back_with_python_can(tmp_path: Path) -> None:
    """python-can's reader takes only class 0x080 as an error frame (others come back as
    extended-ID frames: read those logs with can-utils); data frames are exact."""
    path = tmp_path / "bus.log"
    _write(path)
    frames = [m for m in can.LogReader(str(path)) if not m.is_extended_id]
    assert [(m.arbitration_id, bytes(m.data)) for m in frames] == [(0x181, DATA.data)]


def test_health_decoding_agrees_with_what_was_logged() -> None:
    assert health_from_error_frame(BUS_OFF) is BusHealth.BUS_OFF
    assert health_from_error_frame(WARNING) is BusHealth.WARNING


def test_log2long_reads_the_error_class(tmp_path: Path) -> None:
    tool = shutil.which("log2long")
    if tool is None:
        if os.environ.get("PPF_REQUIRE_SYSTEMD") == "1":
            pytest.fail("PPF_REQUIRE_SYSTEMD=1 but can-utils' log2long is not installed")
        pytest.skip("can-utils (log2long) is not installed")
    path = tmp_path / "bus.log"
    _write(path)
    out = subprocess.run([tool], stdin=path.open(), capture_output=True, text=True, timeout=10)
    rows = out.stdout.splitlines()
    assert "20000040" in rows[0] and "ERRORFRAME" in rows[0], out.stdout
    assert "20000004" in rows[1] and "ERRORFRAME" in rows[1], out.stdout
    assert "181" in rows[2] and "01 02 03 04 05" in rows[2], out.stdout
