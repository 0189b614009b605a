"""Users' own target sequences for `ppf-driver simulate --targets FILE`: a CSV with a header.

    duration,vx,vy,wz          twist targets (s, m/s, m/s, rad/s) through the whole chain,
                               with the antipode choice (like `reversal-seam`)
    duration,rho,phi,theta     ICM targets (s, m/s, rad, rad) steered directly (like `fig5`)

One target per row, held for its duration. Column order is free, names are exact (surrounding
spaces ignored); every value must be a finite number, durations > 0, |theta| <= pi/2. Errors
name the file, the line and the column.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

from ppf_driver.sim.scenarios import Scenario, Section, TargetKind

_COLUMNS = {
    TargetKind.TWIST: ("vx", "vy", "wz"),
    TargetKind.ICM: ("rho", "phi", "theta"),
}
#: Longest run a file may ask for (s): a typo in a duration must not start a day-long run.
MAX_TOTAL_DURATION = 3600.0


class TargetsError(ValueError):
    """A --targets file that cannot be used (the message names file, line and column)."""


def _number(text: str, where: str, column: str) -> float:
    try:
        value = float(text)
    except ValueError as err:
        raise TargetsError(f"{where}: {column} = {text!r}: not a number") from err
    if not math.isfinite(value):
        raise TargetsError(f"{where}: {column} = {text!r}: must be finite")
    return value


def scenario_from_csv_text(text: str, name: str = "targets") -> Scenario:
    """Parse the CSV text (see the module docstring) into a scenario named `name`."""
    rows = list(csv.reader(text.splitlines()))
    rows = [r for r in rows if any(cell.strip() for cell in r)]
    if not rows:
        raise TargetsError(
            f"{name}: empty file; expected a header duration,vx,vy,wz or duration,rho,phi,theta"
        )
    header = [cell.strip() for cell in rows[0]]
    kinds = [k for k, cols in _COLUMNS.items() if set(cols) & set(header)]
    if len(kinds) != 1:
        raise TargetsError(
            f"{name}: line 1: header {header!r}: expected the columns duration,vx,vy,wz "
            "(twist targets) or duration,rho,phi,theta (ICM targets)"
        )
    kind = kinds[0]
    wanted = ("duration", *_COLUMNS[kind])
    missing = [c for c in wanted if c not in header]
    if missing:
        raise TargetsError(f"{name}: line 1: missing column(s) {missing} in header {header!r}")
    extra = [c for c in header if c not in wanted]
    if extra or len(set(header)) != len(header):
        raise TargetsError(
            f"{name}: line 1: unknown or repeated column(s) {extra or header!r}; "
            f"expected exactly {list(wanted)}"
        )
    index = {c: header.index(c) for c in wanted}
    if len(rows) < 2:
        raise TargetsError(f"{name}: no targets after the header")
    sections = []
    total = 0.0
    for line, row in enumerate(rows[1:], start=2):
        where = f"{name}: line {line}"
        if len(row) != len(header):
            raise TargetsError(f"{where}: {len(row)} values, the header has {len(header)}")
        values = {c: _number(row[i].strip(), where, c) for c, i in index.items()}
        duration = values["duration"]
        if duration <= 0:
            raise TargetsError(f"{where}: duration = {row[index['duration']]!r}: must be > 0 s")
        if kind is TargetKind.ICM and abs(values["theta"]) > math.pi / 2:
            raise TargetsError(f"{where}: theta = {values['theta']!r}: must be in [-pi/2, pi/2]")
        total += duration
        target = (values[wanted[1]], values[wanted[2]], values[wanted[3]])
        sections.append(Section(f"{line - 1}", duration, target))
    if total > MAX_TOTAL_DURATION:
        raise TargetsError(f"{name}: total duration {total} s exceeds {MAX_TOTAL_DURATION} s")
    return Scenario(
        name=name,
        kind=kind,
        sections=tuple(sections),
        choose_antipode=kind is TargetKind.TWIST,
        description=f"{len(sections)} {kind.value} targets from {name}",
    )


def scenario_from_csv(path: Path) -> Scenario:
    """Read and parse a --targets file (TargetsError for unreadable or bad files)."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise TargetsError(f"{path}: cannot read: {err}") from err
    return scenario_from_csv_text(text, str(path))
