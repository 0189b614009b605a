"""The compiled twin (numba) of `hw.frame_io.CycleSender.encode`: the cycle's set points
scaled, rounded, clipped and written into the send buffer in one call, from the loop's own
arrays (no lists, no per-motor Python work).

The only hw module that imports numba; `hw.frame_io.cycle_sender` loads it only where the
process already runs compiled code (the compiled controller backend loaded numba), so that a
numpy-backend service does not load numba for the driver. tests/unit/test_cycle_sender.py
holds it to the plain-Python encoder, byte for byte.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numba
import numpy as np

#: encode(scaling, out, steer, drive): see `encode_setpoints`.
SIGNATURE = "int64(float64[:, ::1], uint8[::1], float64[::1], float64[::1])"
#: Columns of the scaling table, one row per motor (steer motors, then drive motors).
SCALE, CPR, VMAX, LIMIT, AT = range(5)


def _jit(fn: Callable[..., Any]) -> Any:
    """njit of SIGNATURE (compiled at import) with numba's on-disk cache where a cache
    directory is writable, else without."""
    try:
        return numba.njit(SIGNATURE, cache=True)(fn)
    except RuntimeError:  # no cache locator (read-only install, no writable home)
        return numba.njit(SIGNATURE)(fn)


@_jit
def encode_setpoints(
    scaling: np.ndarray, out: np.ndarray, steer: np.ndarray, drive: np.ndarray
) -> int:  # pragma: no cover - compiled (its Python twin: CycleSender.encode)
    """Set point i (steer_rate, then drive_rate; wheel level, rad/s) ->
    k = rint(w * scale * cpr) (half to even), clipped to +-limit when |k| > vmax, written as
    an int32 little endian at out[at:at + 4]. Returns how many were clipped; -1 (nothing
    written) when one is not finite, -2 when the arrays do not have one value per row."""
    m = steer.shape[0]
    n = scaling.shape[0]
    if drive.shape[0] != m or 2 * m != n:
        return -2
    for i in range(m):
        if not (np.isfinite(steer[i]) and np.isfinite(drive[i])):
            return -1
    clipped = 0
    for i in range(n):
        w = steer[i] if i < m else drive[i - m]
        x = np.rint(w * scaling[i, SCALE] * scaling[i, CPR])
        vmax = scaling[i, VMAX]
        if x > vmax or x < -vmax:
            clipped += 1
            x = scaling[i, LIMIT] if x > 0 else -scaling[i, LIMIT]
        k = np.int64(x)
        at = np.int64(scaling[i, AT])
        out[at] = k & 0xFF
        out[at + 1] = (k >> 8) & 0xFF
        out[at + 2] = (k >> 16) & 0xFF
        out[at + 3] = (k >> 24) & 0xFF
    return clipped


__all__ = ["encode_setpoints"]
