"""Which implementation of the cycle's hot recurrences runs (`ControllerBackend`).

numpy is the reference and always there; compiled is `ppf_driver.core.compiled` (numba),
the same math to rounding (tests/unit/test_compiled_agreement.py). `auto` takes compiled
where numba imports, else numpy. numba is imported here only when compiled is asked for or
`auto` finds it, so `import ppf_driver.core` loads numpy and the standard library only.
"""

from __future__ import annotations

import importlib.util
import logging

from ppf_driver.core.controllers.params import ControllerBackend

logger = logging.getLogger(__name__)


def numba_available() -> bool:
    """True if numba can be imported (without importing it)."""
    return importlib.util.find_spec("numba") is not None


def resolve_backend(backend: ControllerBackend) -> ControllerBackend:
    """NUMPY or COMPILED for `backend`; AUTO becomes COMPILED where numba is installed.

    COMPILED without numba raises ValueError naming the fix.
    """
    if not isinstance(backend, ControllerBackend):
        raise ValueError(f"backend: expected a ControllerBackend, got {backend!r}")
    if backend is ControllerBackend.NUMPY:
        return backend
    if numba_available():
        return ControllerBackend.COMPILED
    if backend is ControllerBackend.COMPILED:
        raise ValueError(
            "backend: 'compiled' needs numba (pip install numba, or the package's "
            'dependencies); set [controller] backend = "numpy" or "auto" to run without it'
        )
    logger.info("numba is not installed: the controller runs on the numpy backend")
    return ControllerBackend.NUMPY


__all__ = ["numba_available", "resolve_backend"]
