"""Several robot agents in one process: the bench's "fewer processes" experiment.

``python -m services.bench.agent_host SCENARIO --robot FIRST --robots a,b,c [agent args]`` builds one
:class:`~services.robot_agent.service.AgentService` per robot with robot_agent's own factory, on one
zenoh session and one Rerun stream, and steps them from one loop thread. Their mailboxes share one
condition, so a message for any of them wakes the loop, which then steps each (none blocks). Every
agent keeps its own subscribers, liveliness token, driver and watchdogs: on the bus the fleet looks
the same; what changes is one interpreter, one session and one wake-up instead of one per robot.
Not a service of the product: it measures what consolidating agents would buy.
"""

from __future__ import annotations

import argparse
import dataclasses
import threading
from collections.abc import Sequence

import zenoh

from services.common.mailbox import Mailbox
from services.common.runner import ServiceArgs, run_service
from services.robot_agent import app as agent_app
from services.robot_agent.service import AgentService
from services.telemetry import Telemetry


class AgentHost:
    """The Service (start / step / close) of several agents."""

    def __init__(self, agents: Sequence[AgentService], cond: threading.Condition) -> None:
        self._agents = list(agents)
        self._cond = cond
        self._mailboxes: list[Mailbox] = [a._mail for a in self._agents]
        self._seen: tuple[int, ...] = ()

    def _versions(self) -> tuple[int, ...]:
        return tuple(m._version for m in self._mailboxes)

    def start(self) -> None:
        for agent in self._agents:
            agent.start()

    def step(self, timeout_s: float) -> bool:
        with self._cond:
            if self._versions() == self._seen:
                self._cond.wait(timeout_s)
            self._seen = self._versions()
        for agent in self._agents:
            agent.step(0.0)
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
    cond = threading.Condition()
    agents = []
    for rid in str(args.extra.robots).split(","):
        extra = argparse.Namespace(**{**vars(args.extra), "robot": rid})
        agent = agent_app.make_service(dataclasses.replace(args, extra=extra), session, telemetry)
        agent._mail = Mailbox(_cond=cond)  # one condition: any agent's input wakes the host
        agents.append(agent)
    return AgentHost(agents, cond)


def main(argv: Sequence[str] | None = None) -> int:
    parser = agent_app.build_parser()
    parser.prog = "python -m services.bench.agent_host"
    parser.add_argument("--robots", required=True, help="comma-separated robot ids to host")
    parser.add_argument("--host-name", default="robot_agent_host", help="process name")
    return run_service(lambda ns: str(ns.host_name), parser, make_host, argv)


if __name__ == "__main__":
    import sys

    sys.exit(main())
