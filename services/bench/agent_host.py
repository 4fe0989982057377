"""Several robot agents in one process: the bench's "fewer processes" experiment.

``python -m services.bench.agent_host SCENARIO --robot FIRST --robots a,b,c [agent args]`` builds one
:class:`~services.robot_agent.service.AgentService` per robot with robot_agent's own factory, on one
zenoh session and one Rerun stream, and steps them from one loop thread. They share one inbox, so
a message for any of them wakes the loop, which then lets each react (none blocks). Every
agent keeps its own subscribers, liveliness token, driver and watchdogs: on the bus the fleet looks
the same; what changes is one interpreter, one session and one wake-up instead of one per robot.
Not a service of the product: it measures what consolidating agents would buy.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence

import zenoh

from services.common.inbox import Inbox
from services.common.runner import ServiceArgs, run_service
from services.robot_agent import app as agent_app
from services.robot_agent.service import AgentService
from services.telemetry import Telemetry


class AgentHost:
    """The Service (start / step / close) of several agents."""

    def __init__(self, agents: Sequence[AgentService], inbox: Inbox) -> None:
        self._agents = list(agents)
        self._inbox = inbox

    def start(self) -> None:
        for agent in self._agents:
            agent.start()

    def step(self, timeout_s: float) -> bool:
        self._inbox.pump(min(timeout_s, 0.05))
        for agent in self._agents:
            agent.react()
        return True

    def close(self) -> None:
        errors: list[BaseException] = []
        for agent in self._agents:
            try:
                agent.close()
            except Exception as exc:  # close every agent (each sends its zero command) first
                errors.append(exc)
        if errors:
            raise errors[0]


def make_host(args: ServiceArgs, session: zenoh.Session, telemetry: Telemetry) -> AgentHost:
    inbox = Inbox()  # one inbox: any agent's input wakes the host
    agents = []
    for rid in str(args.extra.robots).split(","):
        extra = argparse.Namespace(**{**vars(args.extra), "robot": rid})
        host_args = dataclasses.replace(args, extra=extra)
        agents.append(agent_app.make_service(host_args, session, telemetry, inbox=inbox))
    return AgentHost(agents, inbox)


def main(argv: Sequence[str] | None = None) -> int:
    parser = agent_app.build_parser()
    parser.prog = "python -m services.bench.agent_host"
    parser.add_argument("--robots", required=True, help="comma-separated robot ids to host")
    parser.add_argument("--host-name", default="robot_agent_host", help="process name")
    return run_service(lambda ns: str(ns.host_name), parser, make_host, argv)


if __name__ == "__main__":
    import sys

    sys.exit(main())
