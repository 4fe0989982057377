"""The robot agent's hardware boundary: a Driver sends clipped commands and reports odometry.

The simulated base (mocap_sim's firmware over Zenoh) is one driver; a ROS 2 / real robot driver is
another entry in :data:`DRIVERS`, picked by ``--driver``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import zenoh

from conga import keys
from conga.control import Command, Limits, saturate
from conga.messages import Odometry, Status, VelocityCommand
from services.common.bus import (
    SMALL_MESSAGE_BYTES,
    RateLimitedLog,
    TickOrder,
    decoding_callback,
    in_link_order,
)


class Driver(Protocol):
    def send(
        self,
        cmd: Command,
        *,
        tick: int,
        stamp_ns: int,
        pose_sent_wall_ns: int,
        status: Status,
    ) -> Command:
        """Send ``cmd`` clipped to the robot's limits; return what was actually sent."""
        ...

    def odometry(self) -> Odometry | None:
        """The latest wheel odometry, or None before the first one."""
        ...

    def close(self) -> None: ...


@dataclass(frozen=True, kw_only=True)
class DriverSettings:
    fleet: str
    robot_id: str
    limits: Limits


DriverFactory = Callable[[zenoh.Session, DriverSettings, RateLimitedLog], Driver]


class SimDriver:
    """Publishes VelocityCommand on ``keys.command``; keeps the latest Odometry of ``keys.odom``.

    Odometry of another robot, and odometry not newer than the one held (a replay or duplicate),
    is dropped and counted (kinds "unknown_robot", "old_odometry").
    """

    def __init__(
        self, session: zenoh.Session, settings: DriverSettings, problems: RateLimitedLog
    ) -> None:
        self._settings = settings
        self._problems = problems
        self._lock = threading.Lock()
        self._odom: Odometry | None = None
        self._order = TickOrder()
        self._seq = 0
        fleet, rid = settings.fleet, settings.robot_id
        self._pub = session.declare_publisher(keys.command(fleet, rid))
        # In link order, like the agent's Tick subscriber: a tick's odometry arrives before it.
        self._sub = session.declare_subscriber(
            keys.odom(fleet, rid),
            in_link_order(
                decoding_callback(Odometry, self._on_odom, problems, max_bytes=SMALL_MESSAGE_BYTES)
            ),
        )
        self._closed = False

    def _on_odom(self, msg: Odometry) -> None:
        if msg.robot_id != self._settings.robot_id:
            self._problems.warning(
                "unknown_robot", "dropped odometry of %r on %s's key", msg.robot_id, self._id
            )
            return
        with self._lock:
            if not self._order.accept(msg.tick):
                self._problems.warning(
                    "old_odometry", "dropped odometry of tick %d on %s's key", msg.tick, self._id
                )
                return
            self._odom = msg

    @property
    def _id(self) -> str:
        return self._settings.robot_id

    def send(
        self,
        cmd: Command,
        *,
        tick: int,
        stamp_ns: int,
        pose_sent_wall_ns: int,
        status: Status,
    ) -> Command:
        sent, _ = saturate(cmd, self._settings.limits)
        msg = VelocityCommand(
            seq=self._seq,
            stamp_ns=stamp_ns,
            robot_id=self._id,
            tick=tick,
            u_mps=sent.u_mps,
            omega_radps=sent.omega_radps,
            pose_sent_wall_ns=pose_sent_wall_ns,
            status=status,
        )
        self._seq += 1
        self._pub.put(msg.encode())
        return sent

    def odometry(self) -> Odometry | None:
        with self._lock:
            return self._odom

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._sub.undeclare()
            self._pub.undeclare()


DRIVERS: dict[str, DriverFactory] = {"sim": SimDriver}
