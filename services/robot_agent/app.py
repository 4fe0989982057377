"""conga-robot-agent: the agent of one robot (``--robot ID``) of a scenario."""

from __future__ import annotations

import argparse
import dataclasses
import logging
from collections.abc import Sequence

import zenoh

from conga import input_record as ir
from conga import ros2
from conga.control import LAWS
from conga.scenario import Scenario, ScenarioError, load
from services.common.inbox import Inbox
from services.common.input_log import InputLog, path_for
from services.common.mailbox import RateLimitedLog
from services.common.runner import ServiceArgs, common_parser, run_service
from services.robot_agent.config import AgentConfigError, ServiceConfig, from_scenario
from services.robot_agent.drivers import DRIVERS, DriverSettings, Ros2Settings
from services.robot_agent.service import AgentService
from services.telemetry import Telemetry

log = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    p = common_parser("conga-robot-agent", "Track one robot's reference from the coordinator.")
    p.add_argument("--robot", required=True, help="robot id (one of the scenario's [[robots]])")
    p.add_argument(
        "--stale-s",
        type=float,
        default=0.2,
        help="command zero when the measurement or reference is older than this (frame time)",
    )
    p.add_argument("--law", choices=sorted(LAWS), default=None, help="override the robot's law")
    p.add_argument(
        "--driver",
        choices=sorted(DRIVERS),
        default=None,
        help="the robot's driver (default: its driver in the scenario)",
    )
    p.add_argument(
        "--reference-wait-s",
        type=float,
        default=None,
        help="wall seconds to wait for a frame's references before using the newest ones "
        "(default: 0.5 in lockstep, half a frame period in realtime)",
    )
    p.add_argument(
        "--watchdog-s",
        type=float,
        default=None,
        help="wall seconds without frames or references before the robot is sent zero "
        "(default: 0.25 in realtime, 1.0 in lockstep)",
    )
    return p


def process_name(ns: argparse.Namespace) -> str:
    return f"robot_agent_{ns.robot}"


def config_from(ns: argparse.Namespace) -> ServiceConfig:
    return from_scenario(
        load(ns.scenario),
        ns.scenario,
        ns.robot,
        clock=ns.clock,
        stale_s=ns.stale_s,
        law=ns.law,
        reference_wait_s=ns.reference_wait_s,
        watchdog_s=ns.watchdog_s,
        driver=ns.driver,
    )


def make_service(
    args: ServiceArgs,
    session: zenoh.Session,
    telemetry: Telemetry,
    *,
    inbox: Inbox | None = None,
) -> AgentService:
    """``inbox``: share one with other agents of this process (default: its own)."""
    cfg = config_from(args.extra)
    problems = RateLimitedLog(logging.getLogger("services.robot_agent.service"))
    settings = driver_settings(args.scenario, cfg, args.fleet)
    inbox = inbox or Inbox()
    driver = DRIVERS[cfg.driver](session, settings, problems, inbox)
    header = ir.Header(
        version=ir.FORMAT_VERSION,
        role="agent",
        process=args.process,
        clock=cfg.clock,
        robot_id=cfg.robot_id,
        settings={
            "agent": dataclasses.asdict(cfg.agent),
            "reference_wait_s": cfg.reference_wait_s,
            "watchdog_s": cfg.watchdog_s,
        },
    )
    return AgentService(
        cfg,
        fleet=args.fleet,
        session=session,
        telemetry=telemetry,
        driver=driver,
        problems=problems,
        inbox=inbox,
        input_log=InputLog(path_for(args.run_dir, args.process), header),
        guard=True,
    )


def driver_settings(scenario: Scenario, cfg: ServiceConfig, fleet: str) -> DriverSettings:
    """What the robot's driver needs: its limits, and for a ROS 2 robot how to reach it."""
    spec = scenario.robot(cfg.robot_id)
    ros = None
    if cfg.driver == "ros2":
        r = scenario.ros2
        wire = ros2.Wire(distro=r.distro, transport=r.transport, domain_id=r.domain_id)  # type: ignore[arg-type]
        ros = Ros2Settings(
            wire=wire, namespace=spec.namespace, endpoint=spec.endpoint or r.endpoint
        )
    return DriverSettings(fleet=fleet, robot_id=cfg.robot_id, limits=cfg.agent.limits, ros2=ros)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:  # fail fast, before any session or recording opens
        config_from(parser.parse_args(argv))
    except (AgentConfigError, ScenarioError) as exc:
        log.error("conga-robot-agent: %s", exc)
        return 2
    return run_service(process_name, parser, make_service, argv)
