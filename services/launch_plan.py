"""What `conga launch` starts for a scenario or site: one child per service and robot.

* a simulated scenario: mocap_sim (the world, its localisation and the bases), the coordinator,
  one agent per robot, teleop;
* a site without the simulator (every robot ``driver = "ros2"``, localisation ``ros2`` or
  ``motioncapture``): the localisation bridge instead of mocap_sim, realtime;
* the simulator standing in (``[sim] stand_in = true``): mocap_sim plays the ROS 2 robots (and the
  ROS 2 mocap node), plus the localisation bridge when the localisation is ``ros2``; realtime.

Children join the launcher's private loopback hub (each also listens on a port of its own, so
gossip links them directly), or, with ``--connect ENDPOINT``, an existing router as Zenoh clients
(nothing of ours listens then).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from conga.scenario import Scenario
from services.common.zenoh_config import endpoint, free_ports

AGENT_LEASE_MS = 500
"""Agents advertise a short lease so a hung (not killed) agent drops out of the roster quickly."""


@dataclass(frozen=True, kw_only=True)
class Planned:
    name: str
    argv: list[str]


def services_of(scenario: Scenario) -> list[str]:
    """The children's names, in start order (the clock last: it waits for the others)."""
    names = ["coordinator", *(f"robot_agent_{r}" for r in scenario.robot_ids), "teleop"]
    if scenario.localisation.source != "sim":
        names.insert(0, "localisation")
    if scenario.simulated:
        names.append("mocap_sim")
    return names


def clock_of(scenario: Scenario, asked: str | None) -> str:
    """The clock a run uses: lockstep only when the simulator is the whole world."""
    real = not scenario.simulated or scenario.sim.stand_in or scenario.localisation.source != "sim"
    if real:
        return "realtime"
    return asked or scenario.run.clock


def plan(
    scenario: Scenario,
    *,
    scenario_copy: Path,
    run_dir: Path,
    run_id: str,
    clock: str,
    duration_s: float,
    hub: str | None,
    connect: str | None,
    viewer_url: str | None,
    gui: bool,
    keyboard: bool,
) -> list[Planned]:
    names = services_of(scenario)
    common = [
        str(scenario_copy),
        "--run-dir", str(run_dir),
        "--run-id", run_id,
        "--clock", clock,
        "--duration", repr(duration_s),
    ]  # fmt: skip
    if connect is not None:
        common += ["--connect", connect, "--mode", "client"]
        listens: list[list[str]] = [[] for _ in names]
    else:
        assert hub is not None
        common += ["--connect", hub]
        listens = [["--listen", endpoint(p)] for p in free_ports(len(names))]
    if viewer_url is not None:
        common += ["--viewer-url", viewer_url]
    out = []
    for name, listen in zip(names, listens, strict=True):
        module = "robot_agent" if name.startswith("robot_agent_") else name
        argv = [sys.executable, "-m", f"services.{module}", *common, *listen]
        if module == "robot_agent":
            argv += ["--robot", name.removeprefix("robot_agent_")]
            argv += ["--lease-ms", str(AGENT_LEASE_MS)]
        if name == "mocap_sim" and gui:
            argv.append("--gui")
        if name == "teleop" and keyboard:
            argv.append("--keyboard")
        out.append(Planned(name=name, argv=argv))
    return out
