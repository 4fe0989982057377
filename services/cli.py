"""The `conga` command: launch a run, report on it, replay it, run a zenoh router, deploy a site over hosts
(`certs`, `deploy`), simulate in-process, or benchmark."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path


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
    """A zenoh router: its own config file (`conga deploy`'s router.json5), or loopback."""
    import zenoh

    from services.common.zenoh_config import BusConfig, BusError, endpoint, open_session

    # A config file (what `conga deploy` writes) names its own listeners; --port / --listen
    # override it only when given.
    listen = tuple(ns.listen)
    if not listen and (ns.config is None or ns.port is not None):
        listen = (endpoint(ns.port or 7447),)
    zenoh.init_log_from_env_or("warn")  # denials of the access control show with RUST_LOG
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    try:
        cfg = BusConfig(mode="router", listen=listen, config_file=ns.config)
        session = open_session(cfg)
    except BusError as exc:
        print(f"error: the router did not start: {exc}", file=sys.stderr)
        return 2
    with session:
        where = ", ".join(listen) if listen else f"the endpoints of {ns.config}"
        print(f"zenoh router on {where} (Ctrl-C to stop)", flush=True)
        stop.wait()
    return 0


def _certs(ns: argparse.Namespace) -> int:
    from services.deploy import certs

    return certs.main(ns)


def _deploy(ns: argparse.Namespace) -> int:
    from services.deploy import write

    return write.main(ns)


def _sim(ns: argparse.Namespace) -> int:
    from services.sim import run_scenario

    summary = run_scenario(ns.scenario, duration_s=ns.duration)
    print(json.dumps(summary, indent=2))
    return 0


def _bench(ns: argparse.Namespace) -> int:
    from services.bench.runner import run

    return run(ns)


def _router_arguments(ro: argparse.ArgumentParser) -> None:
    ro.add_argument(
        "--port", type=int, default=None, help="listen on tcp/127.0.0.1:PORT (default 7447)"
    )
    ro.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="listen here instead (e.g. tcp/10.0.0.1:7447, this host's LAN address; never 0.0.0.0)",
    )
    ro.add_argument("--config", type=Path, default=None, help="router JSON5 config to start from")


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["router"]:
        # A restarted router is back in a fraction of a second: none of the fleet's imports
        # (rerun, scipy, matplotlib) for it.
        ro = argparse.ArgumentParser(prog="conga router", description=_router.__doc__)
        _router_arguments(ro)
        return _router(ro.parse_args(args[1:]))
    from services import launch

    p = argparse.ArgumentParser(prog="conga", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    launch.add_arguments(
        sub.add_parser("launch", help="run a scenario: every service, then report")
    )
    rp = sub.add_parser("report", help="metrics.json and plots of a finished run")
    rp.add_argument("run_dir", type=Path)
    from services import replay

    replay.add_arguments(
        sub.add_parser("replay", help="a run in the viewer, or its inputs through new controllers")
    )
    _router_arguments(
        sub.add_parser("router", help="a zenoh router for multi-host fleets (loopback here)")
    )
    from services.deploy.args import certs_arguments, deploy_arguments

    certs_arguments(sub.add_parser("certs", help="a CA and one key/certificate per site role"))
    deploy_arguments(
        sub.add_parser("deploy", help="every host's Zenoh config, systemd units and README")
    )
    si = sub.add_parser("sim", help="the scenario in one process (kinematic unicycles, no zenoh)")
    si.add_argument("scenario", type=Path)
    si.add_argument("--duration", type=float, default=None)
    from services.bench.runner import add_arguments as bench_arguments

    bench_arguments(sub.add_parser("bench", help="benchmarks: print tables, write results.json"))
    ns = p.parse_args(args)
    handlers = {
        "launch": launch.main,
        "report": _report,
        "replay": replay.main,
        "router": _router,
        "certs": _certs,
        "deploy": _deploy,
        "sim": _sim,
        "bench": _bench,
    }
    return handlers[ns.command](ns)


if __name__ == "__main__":
    sys.exit(main())
