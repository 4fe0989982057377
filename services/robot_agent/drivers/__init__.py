"""The robot agent's hardware boundary: a Driver sends clipped commands and reports odometry.

The simulated base (mocap_sim's firmware over Zenoh) is one driver; a ROS 2 robot's is another
entry in :data:`DRIVERS`, picked by the robot's ``driver`` in the scenario (or ``--driver``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import zenoh

from conga import ros2
from conga.control import Command, Limits
from conga.messages import Odometry, Status
from services.common.inbox import Inbox
from services.common.mailbox import RateLimitedLog


@dataclass(frozen=True, kw_only=True)
class CommandTag:
    """Which frame a command answers: the simulated base's lockstep clock matches it to the frame
    it waits for; a real driver stamps its message with ``stamp_ns``. ``frame_wall_ns`` is the
    frame's publication wall time (0: this command carries no latency sample)."""

    frame_source: str
    frame_epoch: int
    frame: int
    stamp_ns: int
    frame_wall_ns: int


NO_FRAME = CommandTag(frame_source="", frame_epoch=0, frame=0, stamp_ns=0, frame_wall_ns=0)
"""The tag of a command that answers no frame (a watchdog or exit stop before any frame)."""


class Driver(Protocol):
    name: str

    def send(self, cmd: Command, *, status: Status, tag: CommandTag) -> Command:
        """Send ``cmd`` clipped to the robot's limits; return what was actually sent."""
        ...

    def odometry(self) -> list[Odometry]:
        """Odometry samples received since the last call, oldest first."""
        ...

    def close(self) -> None: ...


@dataclass(frozen=True, kw_only=True)
class Ros2Settings:
    """How a ROS 2 robot is reached: the wire (distro, transport, domain), its namespace and,
    optionally, its own Zenoh router."""

    wire: ros2.Wire
    namespace: str
    endpoint: str | None = None


@dataclass(frozen=True, kw_only=True)
class DriverSettings:
    fleet: str
    robot_id: str
    limits: Limits
    ros2: Ros2Settings | None = None


DriverFactory = Callable[[zenoh.Session, DriverSettings, RateLimitedLog, Inbox], Driver]
"""(session, settings, problems, the agent's inbox: odometry is received on the agent's loop)."""


def _sim(
    session: zenoh.Session, settings: DriverSettings, problems: RateLimitedLog, inbox: Inbox
) -> Driver:
    from services.robot_agent.drivers.sim import SimDriver

    return SimDriver(session, settings, problems, inbox=inbox)


def _ros2(
    session: zenoh.Session, settings: DriverSettings, problems: RateLimitedLog, inbox: Inbox
) -> Driver:
    from services.robot_agent.drivers.ros2 import Ros2Driver

    return Ros2Driver(session, settings, problems, inbox=inbox)


DRIVERS: dict[str, DriverFactory] = {"sim": _sim, "ros2": _ros2}
