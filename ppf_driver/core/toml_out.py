"""A small TOML writer for the values the core stores (stdlib has only a reader).

Shipped, not test-only: `Undercarriage.to_toml()` (the documented way to write a base's
`[undercarriage]` table, docs/core.md) and `Undercarriage.__hash__` use it. It keeps the
control core free of a runtime dependency on a TOML writer package.
"""

from __future__ import annotations

import math
from typing import Any

_ESCAPES = {
    '"': '\\"',
    "\\": "\\\\",
    "\b": "\\b",
    "\t": "\\t",
    "\n": "\\n",
    "\f": "\\f",
    "\r": "\\r",
}


def _string(text: str, key: str) -> str:
    """A TOML basic string: escape quote, backslash and control characters (U+0000-U+001F,
    U+007F); everything else verbatim (TOML files are UTF-8; \\u escapes of surrogate pairs,
    as json writes them, are invalid TOML)."""
    out = []
    for ch in text:
        code = ord(ch)
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif code < 0x20 or code == 0x7F:
            out.append(f"\\u{code:04x}")
        elif 0xD800 <= code <= 0xDFFF:
            raise ValueError(f"{key}: cannot write a lone surrogate {ch!r} to TOML")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _value(value: Any, key: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"{key}: cannot write non-finite {value!r} to TOML")
        return repr(value)
    if isinstance(value, str):
        return _string(value, key)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_value(v, key) for v in value) + "]"
    raise ValueError(f"{key}: cannot write {type(value).__name__} to TOML")


def dumps_toml(data: dict[str, Any], _prefix: str = "") -> str:
    """Serialise nested dicts of scalars and lists to TOML text."""
    lines: list[str] = []
    tables: list[tuple[str, dict[str, Any]]] = []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append((key, value))
        else:
            lines.append(f"{key} = {_value(value, _prefix + key)}")
    out = "\n".join(lines)
    for key, table in tables:
        name = f"{_prefix}{key}"
        body = dumps_toml(table, name + ".")
        out += ("\n\n" if out else "") + f"[{name}]\n" + body
    return out + ("\n" if out and not out.endswith("\n") else "")
