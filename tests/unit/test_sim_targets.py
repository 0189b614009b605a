"""`ppf-driver simulate --targets FILE`: users' own sequences, and clear errors for bad files."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from ppf_driver.cli import main
from ppf_driver.sim.closed_loop import simulate, trace_header
from ppf_driver.sim.scenarios import TargetKind, reversal_seam
from ppf_driver.sim.targets import TargetsError, scenario_from_csv_text


def test_twist_targets_take_the_antipode_choice() -> None:
    sc = scenario_from_csv_text("duration,vx,vy,wz\n1.5,0.3,0,0\n2,-0.3,0,0\n", "f.csv")
    assert sc.kind is TargetKind.TWIST and sc.choose_antipode
    assert [s.duration for s in sc.sections] == [1.5, 2.0]
    assert sc.sections[1].target == (-0.3, 0.0, 0.0)


def test_icm_targets_in_any_column_order() -> None:
    sc = scenario_from_csv_text(" theta , duration,rho,phi\n0.8,3,0.5,0\n", "f.csv")
    assert sc.kind is TargetKind.ICM and not sc.choose_antipode
    assert sc.sections[0].target == (0.5, 0.0, 0.8)


def test_a_file_with_reversal_seams_targets_runs_like_the_scenario() -> None:
    built_in = reversal_seam()
    lines = ["duration,vx,vy,wz"] + [
        f"{s.duration!r},{s.target[0]!r},{s.target[1]!r},{s.target[2]!r}" for s in built_in.sections
    ]
    from_file = scenario_from_csv_text("\n".join(lines) + "\n", "rs.csv")
    a, b = simulate(built_in), simulate(from_file)
    np.testing.assert_array_equal(a.steer_meas, b.steer_meas)
    np.testing.assert_array_equal(a.icm, b.icm)


@pytest.mark.parametrize(
    ("text", "words"),
    [
        ("", ["empty"]),
        ("duration,vx,vy\n1,0,0\n", ["missing", "wz"]),
        ("vx,vy,wz\n0,0,0\n", ["missing", "duration"]),
        ("duration,vx,vy,wz,rho\n1,0,0,0,1\n", ["header"]),
        ("duration,vx,vy,wz,extra\n1,0,0,0,1\n", ["unknown", "extra"]),
        ("time,speed\n1,2\n", ["line 1", "duration,vx,vy,wz"]),
        ("duration,vx,vy,wz\n", ["no targets"]),
        ("duration,vx,vy,wz\n1,nan,0,0\n", ["line 2", "vx", "finite"]),
        ("duration,vx,vy,wz\n1,0,0,0\n1,0,inf,0\n", ["line 3", "vy", "finite"]),
        ("duration,vx,vy,wz\n-1,0.3,0,0\n", ["line 2", "duration", "> 0"]),
        ("duration,vx,vy,wz\n0,0.3,0,0\n", ["line 2", "duration", "> 0"]),
        ("duration,vx,vy,wz\n1,fast,0,0\n", ["line 2", "vx", "not a number"]),
        ("duration,vx,vy,wz\n1,0.3,0\n", ["line 2", "3 values"]),
        ("duration,rho,phi,theta\n1,0.5,0,2.0\n", ["theta", "pi/2"]),
        ("duration,vx,vy,wz\n4000,0.3,0,0\n", ["total duration"]),
    ],
)
def test_bad_files_are_named(text: str, words: list[str]) -> None:
    with pytest.raises(TargetsError) as info:
        scenario_from_csv_text(text, "bad.csv")
    message = str(info.value)
    assert "bad.csv" in message
    for word in words:
        assert word in message


def test_cli_runs_targets_and_writes_the_trace(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    targets = tmp_path / "t.csv"
    targets.write_text("duration,rho,phi,theta\n1,0.4,0,0\n1,0.4,0,0.5\n", encoding="utf-8")
    trace = tmp_path / "trace.csv"
    assert main(["simulate", "--targets", str(targets), "--trace", str(trace)]) == 0
    out = capsys.readouterr().out
    assert "2 icm targets" in out and "slip residual" in out
    with trace.open(encoding="utf-8") as f:
        rows = list(csv.reader(f))
    assert rows[0] == trace_header(4)
    assert len(rows) == 1 + 100  # 2 s at 20 ms


@pytest.mark.parametrize(
    ("text", "word"),
    [
        ("duration,vx,vy\n1,0,0\n", "wz"),
        ("duration,vx,vy,wz\n1,nan,0,0\n", "finite"),
        ("duration,vx,vy,wz\n-2,0,0,0\n", "duration"),
    ],
)
def test_cli_reports_bad_files_and_writes_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, word: str
) -> None:
    targets = tmp_path / "t.csv"
    targets.write_text(text, encoding="utf-8")
    trace = tmp_path / "trace.csv"
    assert main(["simulate", "--targets", str(targets), "--trace", str(trace)]) == 2
    out = capsys.readouterr().out
    assert "--targets" in out and word in out and str(targets) in out
    assert not trace.exists()


def test_cli_reports_a_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--targets", str(tmp_path / "nope.csv")]) == 2
    assert "cannot read" in capsys.readouterr().out
