"""The layout of the tree: no test-only module ships, benchmarks use testkit (never `tests`),
and no test function is longer than 60 lines.

Static (ast) reads of the sources; only `ppf_driver.cli` is imported, for its command table.
A shipped module is one of the packages pyproject.toml ships; it counts as used when it is
reachable from what runs in production: the console scripts of [project.scripts], the
sub-command modules the CLI dispatches to (`cli.COMMANDS`), ``__main__`` modules and modules
with an ``if __name__ == "__main__"`` block (``python -m`` tools), and modules shipped code
names as a string (``python -m pkg.mod``, ``import_module("pkg.mod")``).
Imports inside functions count (the CLI imports its commands lazily); importing ``a.b.c``
imports ``a`` and ``a.b`` as well.
"""

from __future__ import annotations

import ast
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

from ppf_driver import cli

REPO = Path(__file__).resolve().parents[2]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
#: The limit of issue 19: a test longer than this is split into focused tests.
MAX_TEST_LINES = 60


def shipped_packages() -> list[str]:
    include = PYPROJECT["tool"]["setuptools"]["packages"]["find"]["include"]
    return sorted(p.rstrip("*") for p in include)


def module_files(root: Path, package: str) -> dict[str, Path]:
    """Dotted name -> file of every module of `package` under `root` (__init__: the package)."""
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


def imported_names(path: Path, module: str) -> Iterator[str]:
    """Every module `path` imports (anywhere in it), as dotted names, with `from x import y`
    also giving x.y (y may be a submodule), and every string constant (for -m and importlib;
    a "module:attribute" string, as the protocol registry hw/protocols.py names its entries,
    gives its module)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            yield base
            yield from (f"{base}.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            yield node.value
            if node.value.count(":") == 1:
                yield node.value.partition(":")[0]


def with_parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:k]) for k in range(1, len(parts) + 1)]


def _runs_as_main(path: Path) -> bool:
    """The module has an ``if __name__ == "__main__":`` block (a ``python -m`` tool)."""
    for node in ast.parse(path.read_text(encoding="utf-8"), str(path)).body:
        test = node.test if isinstance(node, ast.If) else None
        if (
            isinstance(test, ast.Compare)
            and isinstance(test.left, ast.Name)
            and test.left.id == "__name__"
            and isinstance(test.comparators[0], ast.Constant)
            and test.comparators[0].value == "__main__"
        ):
            return True
    return False


def shipped_roots(modules: dict[str, Path]) -> set[str]:
    scripts = PYPROJECT["project"]["scripts"].values()
    roots = {spec.partition(":")[0] for spec in scripts}
    roots |= {cli._module_for(command) for command in cli.COMMANDS}  # importlib, by name
    roots |= {
        name for name in modules if name.endswith(".__main__") or _runs_as_main(modules[name])
    }
    return roots


def reachable(modules: dict[str, Path], roots: set[str]) -> set[str]:
    seen: set[str] = set()
    todo = [r for root in roots for r in with_parents(root)]
    while todo:
        name = todo.pop()
        if name in seen or name not in modules:
            continue
        seen.add(name)
        for imported in imported_names(modules[name], name):
            todo.extend(n for n in with_parents(imported) if n in modules)
    return seen


def all_shipped_modules() -> dict[str, Path]:
    modules: dict[str, Path] = {}
    for package in shipped_packages():
        modules |= module_files(REPO, package)
    return modules


def test_the_layout_check_sees_the_shipped_packages_and_the_cli() -> None:
    modules = all_shipped_modules()
    assert {"ppf_driver", "hw", "sim_backend", "dashboard"} <= set(shipped_packages())
    assert "ppf_driver.cli" in shipped_roots(modules)
    used = reachable(modules, shipped_roots(modules))
    # The CLI imports its commands lazily: they must be found all the same.
    assert {"ppf_driver.commands.run", "ppf_driver.service.app", "dashboard.app"} <= used


def test_the_import_walk_finds_an_unused_module(tmp_path: Path) -> None:
    """The check can fail: a module nothing shipped imports is listed, one imported in a
    function or named for ``-m`` is not."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "cli.py").write_text(
        "def main():\n    from pkg import lazy\n    run('pkg.child')\n    load('pkg.entry:Thing')\n"
    )
    (pkg / "entry.py").write_text("")
    (pkg / "lazy.py").write_text("from .helper import x\n")
    (pkg / "helper.py").write_text("x = 1\n")
    (pkg / "child.py").write_text("")
    (pkg / "only_tests.py").write_text("")
    modules = module_files(tmp_path, "pkg")
    assert sorted(set(modules) - reachable(modules, {"pkg.cli"})) == ["pkg.only_tests"]


def test_every_shipped_module_is_used_by_shipped_code() -> None:
    """A module only tests or benchmarks import belongs in testkit/ or tests/, not in a
    package the wheel ships."""
    modules = all_shipped_modules()
    unused = sorted(set(modules) - reachable(modules, shipped_roots(modules)))
    assert unused == [], f"shipped but reachable from no entry point: {unused}"


def _imports_of(directory: str) -> Iterator[tuple[Path, str]]:
    for path in sorted((REPO / directory).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
            if isinstance(node, ast.Import):
                yield from ((path, a.name) for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                yield path, node.module


@pytest.mark.parametrize(
    ("directory", "forbidden"),
    [
        ("benchmarks", ("tests",)),
        ("testkit", ("tests",)),
        *((package, ("tests", "testkit")) for package in shipped_packages()),
    ],
)
def test_no_import_of_the_test_packages(directory: str, forbidden: tuple[str, ...]) -> None:
    """Benchmarks and testkit do not import `tests`; shipped code imports neither."""
    bad = [
        f"{path.relative_to(REPO)}: {name}"
        for path, name in _imports_of(directory)
        if name.split(".")[0] in forbidden
    ]
    assert bad == []


def long_tests(root: Path) -> list[str]:
    """Test functions (test*) of more than MAX_TEST_LINES lines under `root`, longest first."""
    found = []
    for path in sorted(root.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.name.startswith(
                "test"
            ):
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines > MAX_TEST_LINES:
                    found.append((lines, f"{path.relative_to(root)}::{node.name} ({lines} lines)"))
    return [text for _, text in sorted(found, reverse=True)]


def test_the_length_check_counts_a_long_test(tmp_path: Path) -> None:
    body = "".join(f"    x{k} = {k}\n" for k in range(MAX_TEST_LINES))
    (tmp_path / "test_x.py").write_text(f"def test_long():\n{body}\ndef test_short():\n    pass\n")
    assert long_tests(tmp_path) == [f"test_x.py::test_long ({MAX_TEST_LINES + 1} lines)"]


def test_no_test_function_is_longer_than_60_lines() -> None:
    """Long tests are split into focused ones sharing fixtures and helpers (issue 19)."""
    assert long_tests(REPO / "tests") == []
