"""Argument checks for the control core: each raises ValueError naming what it got."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


def as_finite_array(value: ArrayLike, name: str, shape: tuple[int | None, ...]) -> FloatArray:
    """Return `value` as a float64 array of `shape` (None = any length), all finite.

    Raises ValueError saying which argument was wrong and how.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected numbers of shape {_fmt(shape)}, got {value!r}") from err
    if arr.shape != shape and (
        arr.ndim != len(shape)
        or any(want is not None and got != want for got, want in zip(arr.shape, shape, strict=True))
    ):
        raise ValueError(
            f"{name}: expected shape {_fmt(shape)}, got shape {arr.shape}: {value!r:.80}"
        )
    if not all_finite(arr):
        raise ValueError(f"{name}: must be finite, got {arr.tolist()!r}")
    return arr


def all_finite(arr: FloatArray) -> bool:
    """True if every element of the float64 array `arr` is finite (no NaN, no inf).

    The control loop checks a few dozen small arrays per cycle: one sum (a single ufunc
    reduce) answers for all of them unless it is not finite, which a NaN or inf element makes
    it; only then (or when finite elements overflow the sum) are the elements looked at.
    (Those two cases, inf - inf or an overflow in the sum, make numpy emit a RuntimeWarning.)
    """
    total = arr.sum()
    if total - total == 0.0:
        return True
    return bool(np.isfinite(arr).all())


def as_finite_float(value: float, name: str) -> float:
    """Return `value` as a finite float, or raise ValueError naming it."""
    try:
        out = float(value)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected a number, got {value!r}") from err
    if not np.isfinite(out):
        raise ValueError(f"{name}: must be finite, got {out!r}")
    return out


def as_positive_float(value: float, name: str) -> float:
    out = as_finite_float(value, name)
    if out <= 0.0:
        raise ValueError(f"{name}: must be > 0, got {out!r}")
    return out


def _fmt(shape: tuple[int | None, ...]) -> str:
    return "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
