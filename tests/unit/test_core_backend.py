"""[controller] backend: parsed and refused like every key; resolved to numpy or compiled."""

from __future__ import annotations

from pathlib import Path

import pytest

from ppf_driver.core.backend import _writable, numba_available, resolve_backend
from ppf_driver.core.base_controller import BaseController
from ppf_driver.core.controllers import ControllerBackend, ControllerParams
from ppf_driver.core.undercarriage import Undercarriage


def test_backend_key_round_trips_and_defaults_to_auto() -> None:
    assert ControllerParams().backend is ControllerBackend.AUTO
    table = ControllerParams(backend="numpy").to_toml_table()
    assert table["backend"] == "numpy"
    assert ControllerParams.from_toml_table(table).backend is ControllerBackend.NUMPY


@pytest.mark.parametrize("bad", ["fast", "", 1, None, "NUMPY"])
def test_bad_backend_is_named(bad: object) -> None:
    with pytest.raises(ValueError, match=r"^controller\.backend: expected one of"):
        ControllerParams.from_toml_table({"backend": bad})


def test_numpy_is_always_numpy() -> None:
    assert resolve_backend(ControllerBackend.NUMPY) is ControllerBackend.NUMPY
    ctl = BaseController(Undercarriage.care_o_bot_3(), ControllerParams(backend="numpy"))
    assert ctl.backend is ControllerBackend.NUMPY and ctl.startup_compile_s == 0.0


def test_compiled_needs_numba_and_compiles_at_construction() -> None:
    if not numba_available():
        with pytest.raises(ValueError, match="needs numba"):
            resolve_backend(ControllerBackend.COMPILED)
        return
    ctl = BaseController(Undercarriage.care_o_bot_3(), ControllerParams(backend="compiled"))
    assert ctl.backend is ControllerBackend.COMPILED
    assert ctl.startup_compile_s > 0.0
    assert resolve_backend(ControllerBackend.AUTO) in (
        ControllerBackend.COMPILED,
        ControllerBackend.NUMPY,
    )


def test_cache_place_must_be_a_writable_directory(tmp_path: Path) -> None:
    assert _writable(tmp_path / "not" / "yet" / "made")  # made in a writable parent
    afile = tmp_path / "file"
    afile.write_text("x")
    assert not _writable(afile)
    assert not _writable(afile / "numba")
