"""Config tables into frozen dataclasses: one set of field validators, one table reader.

Every section of the config file is a table handed to its dataclass's `from_table` /
`from_toml_table` (the one loader is `ppf_driver.service.config.load_config`). The dataclass
checks its own fields in `__post_init__` with the validators here, so a value built in code
is checked like one read from a file. A ConfigError names the table, the key and the value;
the loader prefixes the file.

Deprecated keys: a dataclass lists `RENAMED_KEYS = {old: new}` (or `renamed_keys()` is called
with a scale for a change of unit, e.g. ms -> s). The old name is read for one release, with
a DeprecationWarning (and a log warning) naming the new key; both names at once are an error.

No I/O and no imports beyond the standard library and `ppf_driver.errors`: the pure core
validates its tables with these too.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Callable, Mapping
from dataclasses import MISSING, fields
from typing import Any, TypeVar

from ppf_driver.errors import ConfigError

T = TypeVar("T")
log = logging.getLogger(__name__)

#: A field check: (value, "table.key") -> the value normalised (e.g. int -> float).
Check = Callable[[Any, str], Any]


# ------------------------------------------------------------------------------- validators
def _fail(where: str, value: Any, expected: str) -> ConfigError:
    return ConfigError(f"{where} = {value!r}: expected {expected}")


def _bounds(lo: float | None, hi: float | None, lo_open: bool) -> str:
    if lo is None and hi is None:
        return ""
    if hi is None:
        return f" {'>' if lo_open else '>='} {lo:g}"
    if lo is None:
        return f" <= {hi:g}"
    return f" in {'(' if lo_open else '['}{lo:g}, {hi:g}]"


def number(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    unit: str = "",
    as_float: bool = True,
) -> Check:
    """A finite number (not true/false) within [lo, hi] ((lo, hi] with lo_open); -> float
    (as_float=False: the value as given, e.g. an int stays an int)."""
    expected = f"a finite number{_bounds(lo, hi, lo_open)}{f' {unit}' if unit else ''}"

    def check(value: Any, where: str) -> float:
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
            or (lo is not None and (value <= lo if lo_open else value < lo))
            or (hi is not None and value > hi)
        ):
            raise _fail(where, value, expected)
        if not as_float:
            return value
        if isinstance(value, int) and float(value) != value:
            raise _fail(where, value, f"{expected} (this integer has no exact float)")
        return float(value)

    return check


#: The commonest: a finite number > 0 (as a float; `positive_as_given`: unconverted).
positive = number(0.0, lo_open=True)
positive_as_given = number(0.0, lo_open=True, as_float=False)


def integer(lo: int | None = None, hi: int | None = None, *, unit: str = "") -> Check:
    """An integer (not true/false) within [lo, hi]."""
    expected = f"an integer{_bounds(lo, hi, False)}{f' {unit}' if unit else ''}"

    def check(value: Any, where: str) -> int:
        if (
            isinstance(value, bool)
            or not isinstance(value, int)
            or (lo is not None and value < lo)
            or (hi is not None and value > hi)
        ):
            raise _fail(where, value, expected)
        return value

    return check


def flag(value: Any, where: str) -> bool:
    """true or false."""
    if not isinstance(value, bool):
        raise _fail(where, value, "true or false")
    return value


def text(*, empty: bool = False, what: str = "a string") -> Check:
    """A string (non-empty unless `empty`)."""

    def check(value: Any, where: str) -> str:
        if not isinstance(value, str) or (not empty and not value):
            raise _fail(where, value, what)
        return value

    return check


def check_fields(obj: object, where: str, checks: Mapping[str, Check]) -> None:
    """Run `checks[name]` on each named field of the (frozen) dataclass `obj` and store the
    normalised value; the first failure raises ConfigError naming `where.name`."""
    for name, check in checks.items():
        value = check(getattr(obj, name), f"{where}.{name}")
        object.__setattr__(obj, name, value)


# ------------------------------------------------------------------------------- tables
def check_known_keys(table: Mapping[str, Any], known: set[str], where: str) -> None:
    """ConfigError naming the keys of `table` that are not in `known` (and what is known)."""
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")


def renamed_keys(
    table: Mapping[str, Any],
    renames: Mapping[str, str | tuple[str, float]],
    where: str,
) -> dict[str, Any]:
    """A copy of `table` with each deprecated key under its new name.

    renames: {old: new} or {old: (new, scale)} (the value is multiplied by scale, e.g. 1e-3
    for a key that went from ms to s). Reading an old key warns once per read, naming the
    new key; a table with both names is a ConfigError.
    """
    out = dict(table)
    for old, spec in renames.items():
        if old not in out:
            continue
        new, scale = (spec, None) if isinstance(spec, str) else spec
        if new in out:
            raise ConfigError(
                f"{where}: both {old!r} (deprecated) and {new!r} are set; keep only {new!r}"
            )
        value = out.pop(old)
        if scale is not None:
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise _fail(f"{where}.{old}", value, "a number")
            value = value * scale
        message = (
            f"{where}.{old} is deprecated and will be removed in the next release: "
            f"use {new}"
            + (f" (in its unit: {old} * {scale:g} = {value!r})" if scale is not None else "")
        )
        warnings.warn(message, DeprecationWarning, stacklevel=3)
        log.warning("%s", message)
        out[new] = value
    return out


def dataclass_from_table(cls: type[T], table: Mapping[str, Any] | None, where: str) -> T:
    """`cls(**table)` for a parsed TOML table (None: the defaults): not a table, or a key that
    is not a field, is a ConfigError naming `where`; the values are checked by `cls` itself.
    Keys in `cls.RENAMED_KEYS` ({old: new}) are read under their new names, with a warning."""
    if table is None:
        return cls()
    if not isinstance(table, Mapping):
        raise ConfigError(f"{where}: expected a table, got {table!r}")
    renames: Mapping[str, str] = getattr(cls, "RENAMED_KEYS", {})
    values = renamed_keys(table, renames, where) if renames else dict(table)
    check_known_keys(values, {f.name for f in fields(cls)}, where)  # type: ignore[arg-type]
    return cls(**values)


def missing_keys(cls: type, table: Mapping[str, Any]) -> list[str]:
    """The fields of dataclass `cls` without a default that `table` does not give."""
    return sorted(
        f.name
        for f in fields(cls)
        if f.name not in table and f.default is MISSING and f.default_factory is MISSING
    )
