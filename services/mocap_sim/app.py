"""`conga-mocap-sim`: the simulated world, its motion-capture system and the simulation clock."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import zenoh

from services.common.runner import ServiceArgs, common_parser, run_service
from services.mocap_sim.config import MocapSimConfig, add_arguments
from services.mocap_sim.loop import PROCESS, MocapSimLoop
from services.telemetry import Telemetry


def build_parser() -> argparse.ArgumentParser:
    parser = common_parser(
        "conga-mocap-sim",
        "Simulate the robots in PyBullet, publish mocap poses, odometry and the clock.",
    )
    add_arguments(parser)
    return parser


def make_loop(args: ServiceArgs, session: zenoh.Session, telemetry: Telemetry) -> MocapSimLoop:
    return MocapSimLoop(
        scenario=args.scenario,
        session=session,
        telemetry=telemetry,
        fleet=args.fleet,
        clock=args.clock,
        duration_s=args.duration_s,
        config=MocapSimConfig.from_namespace(args.extra),
    )


def main(argv: Sequence[str] | None = None) -> int:
    return run_service(PROCESS, build_parser(), make_loop, argv)
