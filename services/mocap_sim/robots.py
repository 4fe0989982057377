"""The robots mocap_sim simulates: one spawner per kind (a registry, not an if/elif chain).

A spawner builds a robot's body in the world and the firmware that drives it. Start poses follow
the paper's initial configuration: robot i stands ``i * spacing`` behind the leader on the initial
path, heading along it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Protocol

import numpy as np

from conga.scenario import Scenario, initial_path
from services.mocap_sim.firmware import TB3_TICKS_PER_REV, DiffDriveFirmware
from services.mocap_sim.turtlebot3 import TurtleBot3
from services.mocap_sim.world import Robot, World


class RobotKindError(ValueError):
    """A robot whose kind mocap_sim has no simulation model for."""


class DrivenRobot(Robot, Protocol):
    """A simulated base the firmware drives: wheel speed targets in, encoder angles out."""

    def set_wheel_targets(self, left_radps: float, right_radps: float) -> None: ...

    def wheel_angles(self) -> tuple[float, float]: ...


Pose2 = tuple[float, float, float]
Spawner = Callable[[World, str, Pose2], tuple[DrivenRobot, DiffDriveFirmware]]


def _spawn_turtlebot3(
    world: World, robot_id: str, pose: Pose2
) -> tuple[DrivenRobot, DiffDriveFirmware]:
    body = TurtleBot3(robot_id, world.client_id, *pose)
    spec = body.spec
    firmware = DiffDriveFirmware(
        wheel_radius_m=spec.wheel_radius_m,
        wheel_separation_m=spec.wheel_separation_m,
        wheel_max_radps=spec.wheel_max_radps,
        ticks_per_rev=TB3_TICKS_PER_REV,
    )
    return body, firmware


SPAWNERS: Mapping[str, Spawner] = {"turtlebot3": _spawn_turtlebot3}
"""Robot kinds mocap_sim can simulate (a Laikago model comes with the quadruped issue)."""


def check_supported(scenario: Scenario) -> None:
    """Raise RobotKindError naming the first robot whose kind has no simulation model."""
    for robot in scenario.robots:
        if robot.kind not in SPAWNERS:
            raise RobotKindError(
                f"robot {robot.robot_id!r} has kind {robot.kind!r}, which mocap_sim cannot "
                f"simulate yet (supported: {', '.join(SPAWNERS)}); change its kind in the scenario"
            )


def spawn_poses(scenario: Scenario) -> dict[str, Pose2]:
    """Start poses: robot i at s_leader - i * spacing on the initial path, heading along it."""
    path, s_leader = initial_path(scenario)
    s = s_leader - scenario.fleet.spacing_m * np.arange(len(scenario.robots), dtype=float)
    at = path.evaluate(s)
    return {
        rid: (float(at.x_m[i]), float(at.y_m[i]), float(at.theta_rad[i]))
        for i, rid in enumerate(scenario.robot_ids)
    }
