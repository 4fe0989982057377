"""`conga replay RUN_DIR`: open a finished run in the viewer (bound to loopback), or, with
``--out``, feed its recorded inputs through the coordinator and agent cores open-loop
(:mod:`services.replay.open_loop`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, help="a finished run (runs/<run>)")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="replay the run's inputs through the cores into this directory (no viewer)",
    )
    p.add_argument(
        "--law", default=None, help="open-loop replay: every agent's tracking law (paper, frenet)"
    )
    p.add_argument(
        "--gains",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="open-loop replay: set a gain (lambda1, lambda2, lambda3) of every agent, or of one "
        "with ROBOT.NAME=VALUE (repeatable)",
    )
    p.add_argument(
        "--filter",
        default=None,
        help="open-loop replay: the agents' pose filter: a preset (optical, uwb) or "
        "FIELD=VALUE[,FIELD=VALUE] (position_tau_s, heading_tau_s, gate_m, gate_rad, "
        "max_rejections)",
    )
    p.add_argument("--port", type=int, default=None, help="viewer: web/gRPC port (default free)")


def main(ns: argparse.Namespace) -> int:
    if ns.out is None:
        from services.replay import viewer

        return viewer.main(ns)
    from services.replay import open_loop

    return open_loop.main(ns)
