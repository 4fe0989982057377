"""The mocap simulator's PyBullet world: one physics client, one ground plane, one stepping loop.

Every robot kind (TurtleBot3 now, a Laikago later) plugs in through the `Robot` protocol. The world
owns the only call to `stepSimulation`; per physics step it calls every robot's `apply(dt_s)`
(write motor commands), steps once, then calls every robot's `read()` (refresh cached state).
Stepping once per robot would advance shared time N times per tick, so robots never step it.

Every pybullet call passes `physicsClientId`, so several worlds can live in one process (tests do).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from types import MappingProxyType, TracebackType
from typing import Protocol

import pybullet as p
import pybullet_data

_log = logging.getLogger(__name__)

GRAVITY_MPS2 = 9.81


class WorldError(ValueError):
    """A misuse of the world: a bad step, a duplicate robot id, or a call after `close()`."""


class Robot(Protocol):
    """What the world needs from a simulated robot; kinds differ only in how they drive joints."""

    @property
    def robot_id(self) -> str: ...

    @property
    def kind(self) -> str: ...

    @property
    def body_id(self) -> int: ...

    def apply(self, dt_s: float) -> None:
        """Write this step's motor commands to pybullet (before the physics step)."""
        ...

    def read(self) -> None:
        """Refresh cached state from pybullet (after the physics step)."""
        ...

    def truth(self) -> tuple[float, float, float]:
        """Ground-truth planar pose (x_m, y_m, theta_rad) from the last `read()`."""
        ...


class World:
    """One pybullet physics client with gravity, a ground plane and a fixed step `dt_s`."""

    def __init__(self, *, dt_s: float = 1.0 / 240.0, gui: bool = False) -> None:
        if not (math.isfinite(dt_s) and 0.0 < dt_s <= 0.05):
            raise WorldError(f"dt_s must be in (0, 0.05] s, got {dt_s!r}")
        self._dt_s = dt_s
        self._steps = 0
        self._robots: dict[str, Robot] = {}
        self._client_id: int = p.connect(p.GUI if gui else p.DIRECT)
        if self._client_id < 0:
            raise WorldError("could not connect to pybullet (is another GUI client open?)")
        self._connected = True
        cid = self._client_id
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, -GRAVITY_MPS2, physicsClientId=cid)
        # numSubSteps=0: one stepSimulation advances exactly dt_s, so time_s = steps * dt_s holds.
        p.setPhysicsEngineParameter(
            fixedTimeStep=dt_s,
            numSubSteps=0,
            deterministicOverlappingPairs=1,
            physicsClientId=cid,
        )
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        self._plane_id: int = p.loadURDF("plane.urdf", physicsClientId=cid)
        _log.debug("world %d: connected (gui=%s, dt_s=%.6f)", cid, gui, dt_s)

    @property
    def client_id(self) -> int:
        """The pybullet physics client id; pass it to robot constructors."""
        return self._client_id

    @property
    def plane_id(self) -> int:
        return self._plane_id

    @property
    def dt_s(self) -> float:
        return self._dt_s

    @property
    def steps(self) -> int:
        """Physics steps taken since construction."""
        return self._steps

    @property
    def time_s(self) -> float:
        """Simulated time: steps * dt_s (computed, so it does not drift from float sums)."""
        return self._steps * self._dt_s

    @property
    def robots(self) -> Mapping[str, Robot]:
        """Registered robots by id, in registration order (read-only view)."""
        return MappingProxyType(self._robots)

    @property
    def closed(self) -> bool:
        return not self._connected

    def add(self, robot: Robot) -> None:
        """Register a robot built in this world's client; it is stepped from the next `step()`."""
        self._check_open()
        if robot.robot_id in self._robots:
            raise WorldError(
                f"robot id {robot.robot_id!r} is already in the world; "
                f"known: {sorted(self._robots)}"
            )
        self._robots[robot.robot_id] = robot

    def step(self, n: int = 1) -> None:
        """Advance n physics steps: all robots apply, one stepSimulation, all robots read."""
        self._check_open()
        if n < 0:
            raise WorldError(f"step count must be >= 0, got {n}")
        robots = tuple(self._robots.values())
        for _ in range(n):
            for robot in robots:
                robot.apply(self._dt_s)
            p.stepSimulation(physicsClientId=self._client_id)
            self._steps += 1
            for robot in robots:
                robot.read()

    def close(self) -> None:
        """Disconnect from pybullet; safe to call more than once."""
        if self._connected:
            self._connected = False
            p.disconnect(physicsClientId=self._client_id)
            _log.debug("world %d: disconnected", self._client_id)

    def __enter__(self) -> World:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _check_open(self) -> None:
        if not self._connected:
            raise WorldError("the world is closed")
