"""`conga-localisation`: a real motion-capture system, or a ROS 2 pose topic, as the fleet's
frames (the scenario's ``[localisation]`` table says which)."""

from __future__ import annotations

from collections.abc import Sequence

import zenoh

from services.common.runner import ServiceArgs, common_parser, run_service
from services.localisation.loop import LocalisationLoop
from services.telemetry import Telemetry

PROCESS = "localisation"


def make_loop(args: ServiceArgs, session: zenoh.Session, telemetry: Telemetry) -> LocalisationLoop:
    if args.scenario.localisation.source == "sim":
        raise SystemExit(
            'conga-localisation: [localisation] source is "sim": mocap_sim is the localisation'
        )
    return LocalisationLoop(
        scenario=args.scenario, session=session, telemetry=telemetry, fleet=args.fleet
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = common_parser(
        "conga-localisation",
        "Publish a motion-capture system's or a ROS 2 topic's poses as the fleet's frames.",
    )
    return run_service(PROCESS, parser, make_loop, argv)
