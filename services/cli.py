"""The `conga` command: launch a run, report on it, run a zenoh router, simulate in-process, or
benchmark."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

from services import launch


def _report(ns: argparse.Namespace) -> int:
    from services.report import ReportError, format_table, report

    try:
        metrics = report(ns.run_dir)
    except ReportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(format_table(metrics))
    return 0


def _router(ns: argparse.Namespace) -> int:
    from services.common.zenoh_config import BusConfig, endpoint, open_session

    cfg = BusConfig(mode="router", listen=(endpoint(ns.port),), config_file=ns.config)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    with open_session(cfg):
        print(f"zenoh router on {endpoint(ns.port)} (Ctrl-C to stop)")
        stop.wait()
    return 0


def _sim(ns: argparse.Namespace) -> int:
    from services.sim import run_scenario

    summary = run_scenario(ns.scenario, duration_s=ns.duration)
    print(json.dumps(summary, indent=2))
    return 0


def _bench(ns: argparse.Namespace) -> int:
    from services.bench.runner import run

    return run(ns)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="conga", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    launch.add_arguments(
        sub.add_parser("launch", help="run a scenario: every service, then report")
    )
    rp = sub.add_parser("report", help="metrics.json and plots of a finished run")
    rp.add_argument("run_dir", type=Path)
    ro = sub.add_parser("router", help="a zenoh router for multi-host fleets (loopback here)")
    ro.add_argument("--port", type=int, default=7447)
    ro.add_argument("--config", type=Path, default=None, help="router JSON5 config to start from")
    si = sub.add_parser("sim", help="the scenario in one process (kinematic unicycles, no zenoh)")
    si.add_argument("scenario", type=Path)
    si.add_argument("--duration", type=float, default=None)
    from services.bench.runner import add_arguments as bench_arguments

    bench_arguments(sub.add_parser("bench", help="benchmarks: print tables, write results.json"))
    ns = p.parse_args(argv)
    handlers = {
        "launch": launch.main,
        "report": _report,
        "router": _router,
        "sim": _sim,
        "bench": _bench,
    }
    return handlers[ns.command](ns)


if __name__ == "__main__":
    sys.exit(main())
