"""The robots mocap_sim simulates: one spawner per kind (a registry, not an if/elif chain).

A spawner builds a robot's body in the world and the firmware that drives it; a kind with extra
needs (the laikago: an optional dependency and a physics rate) also has a start-up check, run by
:func:`check_supported` so mocap_sim fails fast with a message naming the robot. Start poses follow
the paper's initial configuration: robot i stands ``i * spacing`` behind the leader on the initial
path, heading along it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Protocol, runtime_checkable

import numpy as np

from conga.geometry import Pose2D
from conga.scenario import Scenario, initial_path
from services.simulation.firmware import TB3_TICKS_PER_REV, DiffDriveFirmware
from services.simulation.turtlebot3 import TurtleBot3
from services.simulation.world import Robot, World


class RobotKindError(ValueError):
    """A robot whose kind mocap_sim has no simulation model for."""


class DrivenRobot(Robot, Protocol):
    """A simulated base the firmware drives: wheel speed targets in, encoder angles out.

    A walking robot speaks this through a virtual differential drive (see :mod:`.laikago`).
    """

    def set_wheel_targets(self, left_radps: float, right_radps: float) -> None: ...

    def wheel_angles(self) -> tuple[float, float]: ...


@runtime_checkable
class CanFall(Protocol):
    """A robot that can fall over (a walking one); a TurtleBot3 model cannot."""

    @property
    def fallen(self) -> bool: ...


def has_fallen(body: Robot) -> bool:
    """Whether ``body`` is a robot that can fall and has fallen (latched)."""
    # getattr, not isinstance(body, CanFall): a runtime Protocol check walks the protocol's
    # attributes on every call (7 % of mocap_sim's time at 120 Hz, called per robot and frame).
    return bool(getattr(body, "fallen", False))


Spawner = Callable[[World, str, Pose2D], tuple[DrivenRobot, DiffDriveFirmware]]


def _spawn_turtlebot3(
    world: World, robot_id: str, pose: Pose2D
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


def _spawn_laikago(
    world: World, robot_id: str, pose: Pose2D
) -> tuple[DrivenRobot, DiffDriveFirmware]:
    # Imported here: the quadruped needs the optional motion_imitation dependency.
    from services.simulation.laikago import Laikago, firmware_for

    body = Laikago(robot_id, world.client_id, *pose, dt_s=world.dt_s)
    return body, firmware_for(body.spec)


def _check_laikago(scenario: Scenario, robot_id: str) -> None:
    from services.simulation.laikago import LaikagoError, check_physics_rate
    from services.simulation.locomotion import LocomotionError, check_available

    try:
        check_available()
        check_physics_rate(scenario.run.physics_hz)
    except (LocomotionError, LaikagoError) as exc:
        raise RobotKindError(f"robot {robot_id!r} is a laikago: {exc}") from None


SPAWNERS: Mapping[str, Spawner] = {"turtlebot3": _spawn_turtlebot3, "laikago": _spawn_laikago}
"""Robot kinds mocap_sim can simulate."""

_CHECKS: Mapping[str, Callable[[Scenario, str], None]] = {"laikago": _check_laikago}
"""Start-up checks of kinds with extra needs (an optional dependency, a physics rate)."""


def check_supported(scenario: Scenario) -> None:
    """Raise RobotKindError naming the first robot mocap_sim cannot simulate as configured."""
    for robot in scenario.robots:
        if robot.kind not in SPAWNERS:
            raise RobotKindError(
                f"robot {robot.robot_id!r} has kind {robot.kind!r}, which mocap_sim cannot "
                f"simulate yet (supported: {', '.join(SPAWNERS)}); change its kind in the scenario"
            )
        check = _CHECKS.get(robot.kind)
        if check is not None:
            check(scenario, robot.robot_id)


def spawn_poses(scenario: Scenario) -> dict[str, Pose2D]:
    """Start poses: robot i at s_leader - i * spacing on the initial path, heading along it."""
    path, s_leader = initial_path(scenario)
    s = s_leader - scenario.fleet.spacing_m * np.arange(len(scenario.robots), dtype=float)
    at = path.evaluate(s)
    return {
        rid: Pose2D(float(at.x_m[i]), float(at.y_m[i]), float(at.theta_rad[i]))
        for i, rid in enumerate(scenario.robot_ids)
    }
