"""Run every benchmark of the project and write benchmarks/results/RESULTS.md.

    .venv/bin/python benchmarks/run_all.py            # full runs (~15-25 min on 2 cores)
    .venv/bin/python benchmarks/run_all.py --short    # CI-friendly short runs (~3-5 min)
    .venv/bin/python benchmarks/run_all.py --only bench_bus bench_zenoh --out /tmp/R.md
    .venv/bin/python benchmarks/run_all.py --render benchmarks/results/RESULTS.json  # no runs

Each ``benchmarks/bench_*.py`` runs in its own process, one after the other (never two at once:
they measure timing on shared cores). Known benchmarks get their short/full arguments from
`BENCHMARKS`; a new ``bench_*.py`` that is not listed there runs without arguments. What a
benchmark prints is kept; when it can write JSON, that goes to a temporary file and is kept
too (raw figures: ``results/RESULTS.json``). RESULTS.md has the machine (CPU model, cores,
memory, load average before and after each benchmark, Python, kernel, library versions), a
summary, and per benchmark a table: its own Markdown tables if it prints any, else its
column-aligned text tables turned into Markdown, else its JSON flattened; the full output
follows in a collapsed block. Exit status: 0 if every benchmark exited 0, else 1.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS_DIR = HERE / "results"


@dataclass(frozen=True)
class Bench:
    """How to run one benchmark script.

    short / full: extra arguments of the two modes. json_arg: its option taking a JSON output
    path (None: it has none). markdown_arg: an option that prints the JSON's tables as
    Markdown without running anything (called after the run, with json_arg).
    """

    script: str
    what: str
    short: tuple[str, ...] = ()
    full: tuple[str, ...] = ()
    json_arg: str | None = None
    markdown_arg: str | None = None
    timeout_short_s: float = 600.0
    timeout_full_s: float = 3600.0


BENCHMARKS: tuple[Bench, ...] = (
    Bench(
        "bench_controllers.py",
        "controller step times (vectorised PPF vs a Python loop)",
        short=("--samples", "500", "--blocks", "4"),
    ),
    Bench(
        "bench_convergence.py",
        "PPF convergence matrix: fig5 over horizon, iterations and loop rate",
    ),
    Bench(
        "tune_controllers.py",
        "the four controllers tuned with one budget, compared on held-out sequences",
        short=("--budget", "2", "--train", "1", "--heldout", "1", "--quick"),
    ),
    Bench(
        "bench_zenoh.py",
        "Zenoh edge: decode, put, put -> callback latency",
        short=("--n", "300"),
        json_arg="--json",
    ),
    Bench(
        "bench_bus.py",
        "bus load and cycle cost of the CAN drive chain at 50/200 Hz",
        short=("--rates", "50", "200", "--duration", "2"),
        json_arg="--json",
    ),
    Bench(
        "bench_bus_elmo.py",
        "bus load per cycle of both drive protocols: CiA 402 and Elmo Harmonica",
        short=("--rates", "50", "100", "--duration", "2"),
        json_arg="--json",
    ),
    Bench(
        "bench_service.py",
        "service loop jitter at 50/200 Hz, CPU, command latency (put -> RPDO)",
        short=("--seconds", "6", "--rates", "50", "200"),
        json_arg="--json",
        markdown_arg="--markdown",
    ),
    Bench(
        "bench_cycle.py",
        "one control cycle's CPU by stage (loop thread, simulator in its own process)",
        short=("--seconds", "3"),
        full=("--seconds", "15"),
    ),
    Bench(
        "bench_cold.py",
        "the cold-start tax: small work timed back to back and after a sleep",
        short=("--calls", "100"),
    ),
    Bench(
        "bench_rates.py",
        "service CPU per cycle, jitter, missed deadlines at 50/200/500 Hz, simulator apart",
        short=("--seconds", "5"),
        full=("--seconds", "30"),
        json_arg="--json",
    ),
    Bench(
        "bench_host_stalls.py",
        "the host's floor: the service's loop with an empty cycle, one per CPU, SCHED_FIFO 99",
        short=("--seconds", "5", "--rates", "50", "200"),
        full=("--seconds", "60"),
        json_arg="--json",
    ),
    Bench(
        "bench_dashboard.py",
        "dashboard impact: loop jitter with 0 and N dashboard clients",
        short=("--clients", "ws", "-n", "2", "--phase", "5", "--rounds", "1"),
    ),
    Bench(
        "bench_reliability.py",
        "reliability: time to a safe stop per fault, recovery, load",
        short=("--rows", "faults"),
        json_arg="--json",
    ),
)


@dataclass
class Run:
    """The outcome of one benchmark run."""

    bench: Bench
    argv: list[str]
    returncode: int | None = None
    wall_s: float = 0.0
    load_before: tuple[float, float, float] = (0.0, 0.0, 0.0)
    load_after: tuple[float, float, float] = (0.0, 0.0, 0.0)
    stdout: str = ""
    stderr: str = ""
    data: Any = None
    markdown: str = ""
    timed_out: bool = False
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.returncode == 0 and not self.timed_out


# ------------------------------------------------------------------------------ machine
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _mem_gib() -> str:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return f"{int(line.split()[1]) / 2**20:.1f} GiB"
    except OSError:
        pass
    return "unknown"


def _version(module: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(module)
    except metadata.PackageNotFoundError:
        return "not installed"


def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        )
        dirty = subprocess.run(
            ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=False,
        ).stdout.strip()
        return out.stdout.strip() + (" (working tree has local changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def machine() -> dict[str, str]:
    """What the figures were measured on."""
    uname = platform.uname()
    return {
        "CPU": _cpu_model(),
        "cores (os.cpu_count)": str(os.cpu_count()),
        "memory": _mem_gib(),
        "load average at start (1/5/15 min)": "{:.2f} / {:.2f} / {:.2f}".format(*os.getloadavg()),
        "Python": f"{platform.python_version()} ({platform.python_implementation()})",
        "kernel": f"{uname.system} {uname.release} {uname.machine}",
        "numpy / python-can / eclipse-zenoh": " / ".join(
            _version(m) for m in ("numpy", "python-can", "eclipse-zenoh")
        ),
        "commit": _git_commit(),
    }


# ------------------------------------------------------------------------------ running
def discover(only: list[str] | None = None) -> list[Bench]:
    """The known benchmarks that exist, then any other benchmarks/bench_*.py (no arguments)."""
    known = {b.script: b for b in BENCHMARKS}
    present = sorted(p.name for p in HERE.glob("bench_*.py"))
    out = [b for b in BENCHMARKS if b.script in present]
    out += [
        Bench(name, "(not listed in run_all.BENCHMARKS)") for name in present if name not in known
    ]
    if only:
        wanted = {n if n.endswith(".py") else f"{n}.py" for n in only}
        unknown = wanted - {b.script for b in out}
        if unknown:
            raise SystemExit(f"run_all: no such benchmark: {', '.join(sorted(unknown))}")
        out = [b for b in out if b.script in wanted]
    return out


def run_one(bench: Bench, *, short: bool, tmp: Path, echo: bool) -> Run:
    """Run `bench` in a child process and collect what it printed and wrote."""
    args = list(bench.short if short else bench.full)
    json_path = tmp / f"{Path(bench.script).stem}.json"
    if bench.json_arg:
        args += [bench.json_arg, str(json_path)]
    argv = [sys.executable, str(HERE / bench.script), *args]
    run = Run(bench, argv, load_before=os.getloadavg())
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    timeout = bench.timeout_short_s if short else bench.timeout_full_s
    t0 = time.monotonic()
    try:
        proc = subprocess.run(
            argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout, check=False
        )
        run.returncode, run.stdout, run.stderr = proc.returncode, proc.stdout, proc.stderr
    except subprocess.TimeoutExpired as err:
        run.timed_out = True
        run.stdout = _text(err.stdout)
        run.stderr = _text(err.stderr) + f"\n[run_all] killed after {timeout:.0f} s"
    run.wall_s = time.monotonic() - t0
    run.load_after = os.getloadavg()
    if json_path.exists():
        try:
            run.data = json.loads(json_path.read_text())
        except ValueError as err:
            run.notes.append(f"its JSON did not parse: {err}")
    if bench.markdown_arg and bench.json_arg and json_path.exists():
        md = subprocess.run(
            [
                sys.executable,
                str(HERE / bench.script),
                bench.json_arg,
                str(json_path),
                bench.markdown_arg,
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        if md.returncode == 0:
            run.markdown = md.stdout
    if echo:
        status = "ok" if run.ok else f"FAILED (rc={run.returncode}, timed out={run.timed_out})"
        print(f"[run_all] {bench.script}: {status} in {run.wall_s:.1f} s", flush=True)
    return run


def markdown_of(bench: Bench, json_path: Path) -> str:
    """The benchmark's own Markdown rendering of its JSON (``markdown_arg``), or ""."""
    if not (bench.markdown_arg and bench.json_arg and json_path.exists()):
        return ""
    script = str(HERE / bench.script)
    md = subprocess.run(
        [sys.executable, script, bench.json_arg, str(json_path), bench.markdown_arg],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    return md.stdout if md.returncode == 0 else ""


def runs_from_json(raw: dict[str, Any], tmp: Path) -> list[Run]:
    """The runs of a RESULTS.json (for --render), with the benchmarks' Markdown redone."""
    known = {b.script: b for b in BENCHMARKS}
    runs = []
    for item in raw["runs"]:
        bench = known.get(item["script"], Bench(item["script"], "(not listed)"))
        run = Run(
            bench,
            [sys.executable, *item["argv"]],
            returncode=item["returncode"],
            wall_s=item["wall_s"],
            load_before=tuple(item["load_before"]),
            load_after=tuple(item["load_after"]),
            stdout=item["stdout"],
            data=item["data"],
            timed_out=item["timed_out"],
        )
        if run.data is not None:
            path = tmp / f"{Path(bench.script).stem}.json"
            path.write_text(json.dumps(run.data))
            run.markdown = markdown_of(bench, path)
        runs.append(run)
    return runs


def _text(raw: bytes | str | None) -> str:
    if raw is None:
        return ""
    return raw if isinstance(raw, str) else raw.decode("utf-8", "replace")


# ------------------------------------------------------------------------------ tables
def markdown_tables(text: str) -> list[str]:
    """The Markdown tables (runs of lines starting with '|', with a |---| rule) in `text`."""
    out: list[str] = []
    block: list[str] = []
    for line in [*text.splitlines(), ""]:
        if line.lstrip().startswith("|"):
            block.append(line.strip())
            continue
        if len(block) >= 2 and re.match(r"^\|[\s:|-]+\|$", block[1]):
            out.append("\n".join(block))
        block = []
    return out


def text_tables(text: str) -> list[list[list[str]]]:
    """Column-aligned text tables: runs of >= 2 lines that split (on 2+ spaces) into the same
    number (>= 3) of cells. The header is the run's first line if none of its cells is a
    number, else the line just above the run when it has as many cells (split on 2+ spaces,
    else on any space), else blank."""
    lines = text.splitlines()
    tables: list[list[list[str]]] = []

    def cells_of(line: str) -> list[str]:
        if re.search("[\u2500-\u257f]", line):  # box drawing (banners), not a table
            return []
        return [c for c in re.split(r"\s{2,}", line.strip()) if c]

    def close(first: int, run: list[list[str]]) -> None:
        if len(run) < 2:
            return
        n = len(run[0])
        if not any(_is_number(c) for c in run[0]):
            tables.append(run)
            return
        prev = lines[first - 1] if first > 0 else ""
        for cand in (cells_of(prev), prev.split()):
            if len(cand) == n:
                tables.append([cand, *run])
                return
        tables.append([[""] * n, *run])

    run: list[list[str]] = []
    first = 0
    for i, line in enumerate([*lines, ""]):
        cells = cells_of(line)
        if len(cells) >= 3 and (not run or len(cells) == len(run[0])):
            if not run:
                first = i
            run.append(cells)
            continue
        close(first, run)
        run, first = ([cells], i) if len(cells) >= 3 else ([], i)
    return tables


def _is_number(cell: str) -> bool:
    try:
        float(cell.rstrip("%x"))
    except ValueError:
        return False
    return True


def render_rows(rows: list[list[str]]) -> str:
    def esc(cell: str) -> str:
        return cell.replace("|", "\\|")

    head, *body = rows
    lines = ["| " + " | ".join(esc(c) for c in head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(esc(c) for c in r) + " |" for r in body]
    return "\n".join(lines)


def flatten(data: Any, prefix: str = "") -> list[tuple[str, str]]:
    """(key path, value) of every scalar in a JSON document (lists of scalars joined)."""
    if isinstance(data, dict):
        out: list[tuple[str, str]] = []
        for k, v in data.items():
            out += flatten(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    if isinstance(data, list):
        if all(not isinstance(x, dict | list) for x in data):
            return [
                (prefix, ", ".join(_fmt(x) for x in data[:12]) + (" ..." if len(data) > 12 else ""))
            ]
        out = []
        for i, v in enumerate(data):
            out += flatten(v, f"{prefix}[{i}]")
        return out
    return [(prefix, _fmt(data))]


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return f"{x:.6g}"
    return str(x)


def tables_of(run: Run, max_json_rows: int = 60) -> list[str]:
    """Markdown tables for one run, best source first (see the module docstring)."""
    md = markdown_tables(run.markdown) or markdown_tables(run.stdout)
    if md:
        return md
    txt = text_tables(run.stdout)
    if txt:
        return [render_rows(t) for t in txt]
    if run.data is not None:
        rows = flatten(run.data)
        table = [["figure", "value"], *[[k, v] for k, v in rows[:max_json_rows]]]
        more = (
            f"\n\n({len(rows) - max_json_rows} more in RESULTS.json)"
            if len(rows) > max_json_rows
            else ""
        )
        return [render_rows(table) + more]
    return []


# ------------------------------------------------------------------------------ report
def report(runs: list[Run], info: dict[str, str], *, short: bool, started: str) -> str:
    mode = "short runs" if short else "full runs"
    lines = [
        "# Benchmark results",
        "",
        f"Written by `benchmarks/run_all.py{' --short' if short else ''}` ({mode}) on "
        f"{started}. Each benchmark ran alone, one after the other. Timing figures depend on "
        "the machine and its load (the load average is given per benchmark): compare ratios "
        "measured in one run.",
        "",
        "## Machine",
        "",
        "| | |",
        "|---|---|",
        *[f"| {k} | {v} |" for k, v in info.items()],
        "",
        "## Summary",
        "",
        "| benchmark | what | status | wall time | load before / after |",
        "|---|---|---|---|---|",
    ]
    for r in runs:
        status = "ok" if r.ok else ("timed out" if r.timed_out else f"FAILED (exit {r.returncode})")
        lines.append(
            f"| `{r.bench.script}` | {r.bench.what} | {status} | {r.wall_s:.1f} s | "
            f"{r.load_before[0]:.2f} / {r.load_after[0]:.2f} |"
        )
    for r in runs:
        cmd = " ".join([".venv/bin/python", f"benchmarks/{r.bench.script}", *r.argv[2:]])
        cmd = re.sub(r"(--json) \S+", r"\1 FILE", cmd)
        lines += ["", f"## {Path(r.bench.script).stem}: {r.bench.what}", "", f"`{cmd}`", ""]
        if not r.ok:
            tail = "\n".join((r.stderr or r.stdout).strip().splitlines()[-15:])
            lines += [
                f"**Did not finish cleanly** (exit {r.returncode}):",
                "",
                "```",
                tail,
                "```",
                "",
            ]
        lines += [f"_{n}_" for n in r.notes]
        tables = tables_of(r)
        for t in tables:
            lines += [t, ""]
        if not tables:
            lines += ["(no table in its output)", ""]
        out = r.stdout.strip()
        if out:
            lines += [
                "<details><summary>printed output</summary>",
                "",
                "```",
                out,
                "```",
                "",
                "</details>",
            ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--short", action="store_true", help="short, CI-friendly runs")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run only these benchmarks")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "RESULTS.md")
    parser.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    parser.add_argument(
        "--render", type=Path, metavar="RESULTS.json", help="only rewrite --out from a JSON"
    )
    args = parser.parse_args(argv)
    if args.render:
        raw = json.loads(args.render.read_text())
        with tempfile.TemporaryDirectory(prefix="ppf-bench-") as tmp:
            rendered = runs_from_json(raw, Path(tmp))
        text = report(rendered, raw["machine"], short=raw["short"], started=raw["started"])
        args.out.write_text(text, encoding="utf-8")
        print(f"[run_all] wrote {args.out} from {args.render}")
        return 0

    benches = discover(args.only)
    if args.list:
        for b in benches:
            print(f"{b.script:<24} {b.what}\n{'':<24} short: {' '.join(b.short) or '-'}")
        return 0
    started = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    info = machine()
    runs: list[Run] = []
    with tempfile.TemporaryDirectory(prefix="ppf-bench-") as tmp:
        for b in benches:
            print(f"[run_all] {b.script} {'(short)' if args.short else ''} ...", flush=True)
            runs.append(run_one(b, short=args.short, tmp=Path(tmp), echo=True))
    info["load average at end (1/5/15 min)"] = "{:.2f} / {:.2f} / {:.2f}".format(*os.getloadavg())
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(report(runs, info, short=args.short, started=started), encoding="utf-8")
    raw = {
        "machine": info,
        "short": args.short,
        "started": started,
        "runs": [
            {
                "script": r.bench.script,
                "argv": r.argv[1:],
                "returncode": r.returncode,
                "timed_out": r.timed_out,
                "wall_s": r.wall_s,
                "load_before": r.load_before,
                "load_after": r.load_after,
                "data": r.data,
                "stdout": r.stdout,
            }
            for r in runs
        ],
    }
    args.out.with_suffix(".json").write_text(json.dumps(raw, indent=1, default=str) + "\n")
    print(f"[run_all] wrote {args.out} and {args.out.with_suffix('.json').name}")
    failed = [r.bench.script for r in runs if not r.ok]
    if failed:
        print(f"[run_all] FAILED: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
