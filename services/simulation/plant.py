"""The simulated world: the PyBullet bodies and each robot's base firmware, stepped tick by tick.

Per tick ``k`` (sim time ``t_k = k * dt``) the owner hands each robot its newest command
(:meth:`Plant.command`), reads ground truth and the bases' odometry, and steps physics to
``t_{k+1}`` (:meth:`Plant.advance`, any physics rate, no drift). Faults that act on the plant are
here: a stall holds a robot's wheels still (its agent keeps commanding; its odometry sees the
wheels stopped). A walking robot that falls is reported once (:meth:`Plant.new_falls`).

Used by mocap_sim and by the in-process fleet runner (:mod:`services.inprocess`), so both run
the same bodies, firmware and stepping.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass

from conga.geometry import Pose2D
from conga.messages import Odometry
from conga.scenario import Scenario
from services.simulation.firmware import DiffDriveFirmware
from services.simulation.robots import SPAWNERS, DrivenRobot, has_fallen, spawn_poses
from services.simulation.world import World

log = logging.getLogger(__name__)

NS_PER_S = 1_000_000_000


@dataclass
class _Base:
    body: DrivenRobot
    firmware: DiffDriveFirmware
    timeouts_seen: int = 0
    fell: bool = False
    odom_seq: int = 0


class Plant:
    """Every robot of a scenario in one PyBullet world, with its firmware."""

    def __init__(
        self, scenario: Scenario, *, dt_ns: int, settle_s: float, gui: bool, epoch: int
    ) -> None:
        self._dt_ns = dt_ns
        self._physics_hz = scenario.run.physics_hz
        self._epoch = epoch
        self._world = World(dt_s=1.0 / self._physics_hz, gui=gui)
        self._bases: dict[str, _Base] = {}
        spawn = spawn_poses(scenario)
        for robot in scenario.robots:
            body, firmware = SPAWNERS[robot.kind](
                self._world, robot.robot_id, spawn[robot.robot_id]
            )
            self._world.add(body)
            self._bases[robot.robot_id] = _Base(body=body, firmware=firmware)
        self._world.step(round(settle_s * self._physics_hz))
        for base in self._bases.values():
            x, y, theta = base.body.truth()
            base.firmware.reset_odometry(x_m=x, y_m=y, theta_rad=theta)
        self._stalled_until_s: dict[str, float] = {}

    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(self._bases)

    def truth(self, robot_id: str) -> Pose2D:
        return Pose2D(*self._bases[robot_id].body.truth())

    def truths(self) -> dict[str, Pose2D]:
        return {rid: Pose2D(*b.body.truth()) for rid, b in self._bases.items()}

    def stall(self, robot_id: str, until_s: float) -> None:
        """Hold ``robot_id``'s wheels still until sim time ``until_s`` (a blocked robot)."""
        self._stalled_until_s[robot_id] = until_s

    def new_falls(self) -> list[str]:
        """Walking robots that fell since the last call (each reported once; latched)."""
        out = []
        for rid, base in self._bases.items():
            if not base.fell and has_fallen(base.body):
                base.fell = True
                out.append(rid)
        return out

    def odometry(self, tick: int) -> list[Odometry]:
        """Every base's odometry at tick ``tick`` (its encoders now), as the base publishes it."""
        stamp_ns = tick * self._dt_ns
        now_s = stamp_ns / NS_PER_S
        out = []
        for rid, base in self._bases.items():
            odom = base.firmware.update_odometry(*base.body.wheel_angles(), now_s)
            out.append(odom.message(rid, seq=base.odom_seq, stamp_ns=stamp_ns, epoch=self._epoch))
            base.odom_seq += 1
        return out

    def advance(self, tick: int, commands: Mapping[str, tuple[float, float]]) -> list[str]:
        """Hand each robot its command (``commands``: the robots that got a new one this tick),
        step physics from ``t_tick`` to ``t_{tick+1}``; returns the robots whose firmware timed
        out (no command for its dead-man time: the wheels stopped)."""
        now_s = tick * self._dt_ns / NS_PER_S
        timed_out = []
        for rid, base in self._bases.items():
            if rid in commands:
                base.firmware.command(*commands[rid], now_s)
            targets = base.firmware.wheel_targets(now_s)
            if now_s < self._stalled_until_s.get(rid, -math.inf):
                targets = (0.0, 0.0)  # a stall fault: the wheels are blocked
            base.body.set_wheel_targets(*targets)
            if base.firmware.timeout_count > base.timeouts_seen:
                base.timeouts_seen = base.firmware.timeout_count
                timed_out.append(rid)
        self._world.step(self._physics_steps(tick + 1) - self._physics_steps(tick))
        return timed_out

    def _physics_steps(self, tick: int) -> int:
        """Physics steps from t_0 to t_tick; any physics_hz / rate_hz ratio, no drift."""
        return round(tick * self._dt_ns * self._physics_hz / NS_PER_S)

    def close(self) -> None:
        self._world.close()
