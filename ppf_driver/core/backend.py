"""Which implementation of the cycle's hot recurrences runs (`ControllerBackend`).

numpy is the reference and always there; compiled is `ppf_driver.core.compiled` (numba),
the same math to rounding (tests/unit/test_compiled_agreement.py). `auto` takes compiled
where numba is installed and its on-disk cache can be written, else numpy: without a cache
every start would compile the kernels again (seconds on a PC, minutes under emulation);
`compiled` compiles then anyway. numba's cache is `$NUMBA_CACHE_DIR` if set (the systemd
unit sets it under its CacheDirectory), else the package's `__pycache__`, else
`~/.cache`. numba itself is imported only by a compiled BaseController, so
`import ppf_driver.core` loads numpy and the standard library only.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
from pathlib import Path

from ppf_driver.core.controllers.params import ControllerBackend

logger = logging.getLogger(__name__)


def numba_available() -> bool:
    """True if numba can be imported (without importing it)."""
    return importlib.util.find_spec("numba") is not None


def _writable(directory: Path) -> bool:
    """The directory, or the nearest existing parent it would be made in, is writable."""
    for d in (directory, *directory.parents):
        if d.exists():
            return d.is_dir() and os.access(d, os.W_OK | os.X_OK)
    return False


def cache_writable() -> bool:
    """Whether numba can keep compiled kernels on disk (the places its locators try)."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    places = [Path(env)] if env else []
    places.append(Path(__file__).resolve().parent / "__pycache__")
    with contextlib.suppress(RuntimeError):  # no home directory
        places.append(Path.home() / ".cache" / "numba")
    return any(_writable(p) for p in places)


def resolve_backend(backend: ControllerBackend) -> ControllerBackend:
    """NUMPY or COMPILED for `backend`; AUTO becomes COMPILED where numba is installed and
    its cache is writable.

    COMPILED without numba raises ValueError naming the fix.
    """
    if not isinstance(backend, ControllerBackend):
        raise ValueError(f"backend: expected a ControllerBackend, got {backend!r}")
    if backend is ControllerBackend.NUMPY:
        return backend
    if backend is ControllerBackend.COMPILED and numba_available():
        return backend
    if backend is ControllerBackend.AUTO and numba_available():
        if cache_writable():
            return ControllerBackend.COMPILED
        logger.info(
            "numba has no writable cache directory (set NUMBA_CACHE_DIR): the controller "
            "runs on the numpy backend rather than compile at every start"
        )
        return ControllerBackend.NUMPY
    if backend is ControllerBackend.COMPILED:
        raise ValueError(
            "backend: 'compiled' needs numba (pip install numba, or the package's "
            'dependencies); set [controller] backend = "numpy" or "auto" to run without it'
        )
    logger.info("numba is not installed: the controller runs on the numpy backend")
    return ControllerBackend.NUMPY


__all__ = ["cache_writable", "numba_available", "resolve_backend"]
