"""The control core is pure: importing it loads numpy and the standard library only (and, of
the rest of ppf_driver, the error classes and the field validators `ppf_driver.config_tables`,
which import nothing else); numba is imported by ppf_driver.core.compiled alone, and only when
a compiled backend is built."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

_PROBE = """
import json, sys
before = set(sys.modules)
import ppf_driver.core
print(json.dumps({"new": sorted(set(sys.modules) - before), "all": sorted(sys.modules)}))
"""


@pytest.fixture(scope="module")
def loaded(tmp_path_factory: pytest.TempPathFactory) -> dict[str, list[str]]:
    """Modules in a fresh interpreter (isolated mode, run outside the checkout) after the import."""
    cwd = Path(tmp_path_factory.mktemp("isolation"))
    proc = subprocess.run(
        [sys.executable, "-I", "-c", _PROBE],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    result: dict[str, list[str]] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


@pytest.mark.parametrize("forbidden", ["can", "zenoh", "viser", "canopen", "matplotlib"])
def test_core_import_does_not_load(loaded: dict[str, list[str]], forbidden: str) -> None:
    hits = [m for m in loaded["all"] if m == forbidden or m.startswith(forbidden + ".")]
    assert hits == [], f"importing ppf_driver.core loaded {hits}"


def test_core_import_loads_only_numpy_and_stdlib(loaded: dict[str, list[str]]) -> None:
    allowed = set(sys.stdlib_module_names) | {"numpy", "ppf_driver"}
    foreign = sorted({m.split(".")[0] for m in loaded["new"]} - allowed)
    assert foreign == [], f"ppf_driver.core pulled in non-stdlib packages {foreign}"


def test_core_import_loads_no_service_modules(loaded: dict[str, list[str]]) -> None:
    ours = [m for m in loaded["new"] if m.startswith("ppf_driver.")]
    outside = [
        m
        for m in ours
        if not m.startswith(("ppf_driver.core", "ppf_driver.errors", "ppf_driver.config_tables"))
    ]
    assert outside == [], f"ppf_driver.core imported service-side modules {outside}"
    assert "ppf_driver.core.kinematics" in ours  # the probe really imported the core


CORE = Path(__file__).resolve().parents[2] / "ppf_driver" / "core"


def _imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            roots.add(node.module.split(".")[0])
    return roots


def test_only_the_compiled_module_imports_numba() -> None:
    sources = sorted(CORE.rglob("*.py"))
    assert CORE / "compiled.py" in sources
    importers = [p.relative_to(CORE).as_posix() for p in sources if "numba" in _imported_roots(p)]
    assert importers == ["compiled.py"]
    allowed = set(sys.stdlib_module_names) | {"numpy", "ppf_driver", "numba"}
    for path in sources:
        foreign = _imported_roots(path) - allowed
        assert foreign == set(), f"{path.name} imports {sorted(foreign)}"


_PROBE_BACKEND = """
import json, sys
from ppf_driver.core.base_controller import BaseController
from ppf_driver.core.controllers import ControllerBackend, ControllerParams
from ppf_driver.core.undercarriage import Undercarriage
BaseController(Undercarriage.care_o_bot_3(), ControllerParams(backend=ControllerBackend.{b}))
print(json.dumps(sorted({{m.split(".")[0] for m in sys.modules}})))
"""


@pytest.mark.parametrize(("backend", "loads_numba"), [("NUMPY", False), ("COMPILED", True)])
def test_numba_is_loaded_only_for_the_compiled_backend(
    tmp_path: Path, backend: str, loads_numba: bool
) -> None:
    if loads_numba:
        pytest.importorskip("numba")
    proc = subprocess.run(
        [sys.executable, "-I", "-c", _PROBE_BACKEND.format(b=backend)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    roots = set(json.loads(proc.stdout.strip().splitlines()[-1]))
    assert ("numba" in roots) is loads_numba
