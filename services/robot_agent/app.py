"""conga-robot-agent: the agent of one robot (``--robot ID``) of a scenario."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence

import zenoh

from conga.control import LAWS
from conga.scenario import ScenarioError, load
from conga.telemetry import Telemetry
from services.common.bus import RateLimitedLog
from services.common.runner import ServiceArgs, common_parser, run_service
from services.robot_agent.agent import AgentService
from services.robot_agent.config import AgentConfig, AgentConfigError, from_scenario
from services.robot_agent.drivers import DRIVERS, DriverSettings

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    p = common_parser("conga-robot-agent", "Track one robot's reference from the coordinator.")
    p.add_argument("--robot", required=True, help="robot id (one of the scenario's [[robots]])")
    p.add_argument(
        "--stale-s",
        type=float,
        default=0.2,
        help="command zero when the pose or reference is older than this (sim seconds)",
    )
    p.add_argument("--law", choices=sorted(LAWS), default=None, help="override the robot's law")
    p.add_argument("--driver", choices=sorted(DRIVERS), default="sim", help="actuator driver")
    p.add_argument(
        "--reference-wait-s",
        type=float,
        default=0.5,
        help="wall seconds to wait for a tick's reference before using the latest one",
    )
    return p


def process_name(ns: argparse.Namespace) -> str:
    return f"robot_agent_{ns.robot}"


def config_from(ns: argparse.Namespace) -> AgentConfig:
    return from_scenario(
        load(ns.scenario),
        ns.scenario,
        ns.robot,
        stale_s=ns.stale_s,
        law=ns.law,
        reference_wait_s=ns.reference_wait_s,
        driver=ns.driver,
    )


def make_service(args: ServiceArgs, session: zenoh.Session, telemetry: Telemetry) -> AgentService:
    cfg = config_from(args.extra)
    problems = RateLimitedLog(logging.getLogger("services.robot_agent.agent"))
    settings = DriverSettings(fleet=args.fleet, robot_id=cfg.robot_id, limits=cfg.limits)
    driver = DRIVERS[cfg.driver](session, settings, problems)
    return AgentService(
        cfg,
        fleet=args.fleet,
        session=session,
        telemetry=telemetry,
        driver=driver,
        problems=problems,
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:  # fail fast, before any session or recording opens
        config_from(parser.parse_args(argv))
    except (AgentConfigError, ScenarioError) as exc:
        log.error("conga-robot-agent: %s", exc)
        return 2
    return run_service(process_name, parser, make_service, argv)
