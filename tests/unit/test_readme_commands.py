"""The README's commands after the README's own install (`pip install -e .`, no extras) end
cleanly or fail with a one-line hint, never a traceback. The missing extras are simulated by
blocking their import in the child interpreter (sys.modules[name] = None)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

BLOCK = "import sys; sys.modules['matplotlib'] = None; sys.modules['playwright'] = None; "


def ppf(
    args: list[str], tmp_path: Path, block_extras: bool = True
) -> subprocess.CompletedProcess[str]:
    code = (BLOCK if block_extras else "") + (
        "from ppf_driver.cli import main; sys.exit(main(sys.argv[1:]))"
    )
    return subprocess.run(
        [sys.executable, "-c", "import sys; " + code, *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
        stdin=subprocess.DEVNULL,
        # No demo of this host is found (its own runtime dir): clients go to 127.0.0.1:7448.
        env={**os.environ, "XDG_RUNTIME_DIR": str(tmp_path)},
    )


def one_line_error(result: subprocess.CompletedProcess[str]) -> str:
    assert "Traceback" not in result.stderr + result.stdout, result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("ppf-driver")]
    assert len(errors) == 1, result.stderr
    return errors[0]


@pytest.mark.parametrize(
    "args",
    [
        [
            "simulate",
            "--scenario",
            "fig5",
            "--controller",
            "ppf",
            "--trace",
            "t.csv",
            "--plot",
            "p.png",
        ],
        ["fig4", "--out", "f.png"],
    ],
)
def test_plots_without_matplotlib_give_a_one_line_hint(args: list[str], tmp_path: Path) -> None:
    result = ppf(args, tmp_path)
    assert result.returncode == 2
    assert "pip install 'ppf-driver[plot]'" in one_line_error(result)
    assert not (tmp_path / "p.png").exists()


def test_simulate_trace_works_without_extras(tmp_path: Path) -> None:
    args = ["simulate", "--scenario", "fig5", "--controller", "ppf", "--trace", "t.csv"]
    result = ppf(args, tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "t.csv").read_text().startswith("t,target_phi")


def _kernel_has_can() -> bool:
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError:
        return False
    return True


@pytest.mark.skipif(_kernel_has_can(), reason="this kernel has SocketCAN")
def test_sim_on_socketcan_without_kernel_support_says_what_to_do(tmp_path: Path) -> None:
    result = ppf(["sim", "--bus", "socketcan:vcan0"], tmp_path)
    assert result.returncode == 2
    line = one_line_error(result)
    assert "Errno 97" in line and "this kernel has no SocketCAN" in line and "--sim" in line


def test_teleop_with_no_joystick_and_keyboard_without_a_terminal(tmp_path: Path) -> None:
    joystick = ppf(["teleop", "--joystick", str(tmp_path / "js9"), "--duration", "1"], tmp_path)
    assert joystick.returncode == 1 and "cannot open" in one_line_error(joystick)
    keyboard = ppf(["teleop", "--keyboard", "--duration", "1"], tmp_path)
    assert keyboard.returncode == 2, keyboard.stderr
    one_line_error(keyboard)


def test_run_with_a_missing_config_names_the_file(tmp_path: Path) -> None:
    result = ppf(["run", "--config", str(tmp_path / "config.toml")], tmp_path)
    assert result.returncode == 2
    assert "config.toml" in one_line_error(result)
