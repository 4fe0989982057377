"""`conga bench [--quick] [--only NAME]`: run the benchmarks, print their tables, write results.json.

Full (``make bench``, ~25 min here): every benchmark. ``--quick`` (~3 min): the latency pair
(raw Zenoh floor + a short 4-robot realtime fleet run) and the in-process parts of the others;
benchmarks that are fleet runs only (rate, scale, lockstep, lease) are skipped. Fleet runs live under a
work directory (a temporary one unless ``--work-dir``, removed at the end unless ``--keep``),
results in ``bench/results.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shutil
import signal
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from services.bench import (
    claim,
    distribution,
    latency,
    laws,
    lease,
    lockstep,
    rate,
    scale,
    summary,
)
from services.bench.context import Context
from services.bench.procstat import StealMeter
from services.bench.table import BenchError, Table, format_table, load_text

Benchmark = Callable[[Context], "Table | list[Table]"]
BENCHMARKS: dict[str, Benchmark] = {
    summary.NAME: summary.run,
    latency.NAME: latency.run,
    rate.NAME: rate.run,
    scale.NAME: scale.run,
    lockstep.NAME: lockstep.run,
    distribution.NAME: distribution.run,
    claim.NAME: claim.run,
    laws.NAME: laws.run,
    lease.NAME: lease.run,
}
FLEET_ONLY = frozenset({rate.NAME, scale.NAME, lockstep.NAME, lease.NAME})
"""Benchmarks that are nothing but fleet runs: skipped by --quick."""
DEFAULT_OUT = Path("bench") / "results.json"


def machine() -> str:
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return (
        f"{model}, {os.cpu_count()} cores, {mem_gb:.0f} GiB, {platform.system()} "
        f"{platform.release()}, Python {platform.python_version()}"
    )


def selected(only: Sequence[str], quick: bool) -> list[str]:
    names = list(only) if only else list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        raise BenchError(f"unknown benchmark {unknown[0]!r}; known: {', '.join(BENCHMARKS)}")
    if quick and not only:
        names = [n for n in names if n not in FLEET_ONLY]
    return names


def run_all(names: Sequence[str], ctx: Context, out: Path, markdown: Path | None = None) -> int:
    started = dt.datetime.now().astimezone()
    header: dict[str, Any] = {
        "date": started.isoformat(timespec="seconds"),
        "machine": machine(),
        "mode": "quick" if ctx.quick else "full",
        "load_at_start": load_text(),
        "work_dir": str(ctx.work_dir),
    }
    print(f"# conga bench ({header['mode']}) {header['date']}")
    print(f"{header['machine']}; {header['load_at_start']}; work dir {ctx.work_dir}\n", flush=True)
    # The targets table's realtime rows need the machine as quiet as it gets: it goes first.
    tables: list[Table] = []
    failed: list[str] = []
    printed: list[str] = []
    t_start = time.monotonic()
    whole = StealMeter()
    for name in names:
        t0 = time.monotonic()
        steal = StealMeter()
        try:
            got = BENCHMARKS[name](ctx)
        except BenchError as exc:
            failed.append(name)
            print(f"### {name}: FAILED: {exc}\n", flush=True)
            continue
        machine_now = f"{load_text()}, CPU steal {steal.percent():.1f} % during it"
        for table in got if isinstance(got, list) else [got]:
            title = f"{table.title} [{machine_now}]"
            table = Table(**{**table.__dict__, "title": title, "wall_s": time.monotonic() - t0})
            tables.append(table)
            text = format_table(table)
            printed.append(text)
            print(text)
            print(f"({name}: {table.wall_s:.0f} s; {load_text()})\n", flush=True)
    header["load_at_end"] = load_text()
    header["steal_pct"] = round(whole.percent(), 2)
    header["wall_s"] = round(time.monotonic() - t_start, 1)
    doc = {**header, "failed": failed, "tables": [t.to_json() for t in tables]}
    if ctx.summary is not None:
        doc["summary"] = ctx.summary
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2, allow_nan=False))
    if markdown is not None:
        markdown.write_text("\n\n".join(printed) + "\n")
    print(f"total {header['wall_s']:.0f} s; {header['load_at_end']}; results in {out}")
    return 1 if failed else 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="the latency pair and in-process parts")
    p.add_argument(
        "--only", action="append", default=[], metavar="NAME",
        help=f"run only this benchmark (repeatable): {', '.join(BENCHMARKS)}",
    )  # fmt: skip
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="results JSON (%(default)s)")
    p.add_argument("--work-dir", type=Path, default=None, help="where fleet runs go (temp dir)")
    p.add_argument("--markdown", type=Path, default=None, help="also write the tables here")
    p.add_argument(
        "--keep", action="store_true", help="keep the temporary work dir (runs, recordings)"
    )


def run(ns: argparse.Namespace) -> int:
    try:
        names = selected(ns.only, ns.quick)
    except BenchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    temporary = ns.work_dir is None
    work = ns.work_dir or Path(tempfile.mkdtemp(prefix="conga-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    os.environ.setdefault("RERUN_TELEMETRY_ENABLED", "false")
    # SIGTERM unwinds like Ctrl-C, so a running fleet is stopped (FleetHandle.wait), not orphaned.
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        return run_all(names, Context(quick=ns.quick, work_dir=work), ns.out, ns.markdown)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
        if temporary and not ns.keep:
            shutil.rmtree(work, ignore_errors=True)


def _interrupt(signum: int, _frame: FrameType | None) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="conga bench", description=__doc__)
    add_arguments(p)
    return run(p.parse_args(argv))
