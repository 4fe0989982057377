"""The simulated base's driver: VelocityCommand on ``keys.command``, Odometry from ``keys.odom``.

Odometry of another robot, and odometry out of order for its base's epoch (a replay, a duplicate,
a counter far ahead: :data:`conga.freshness.MESSAGES`), is dropped and counted.
"""

from __future__ import annotations

import threading
import time
from collections import deque

import zenoh

from conga import keys
from conga.control import Command, saturate
from conga.freshness import MESSAGES, StreamOrder, Verdict
from conga.messages import Odometry, Status, VelocityCommand
from services.common.inbox import Inbox
from services.common.mailbox import RateLimitedLog
from services.common.receive import SMALL_MESSAGE_BYTES, decoding_callback, in_link_order
from services.robot_agent.drivers import CommandTag, DriverSettings

_MAX_BUFFERED = 1024


class SimDriver:
    name = "sim"

    def __init__(
        self,
        session: zenoh.Session,
        settings: DriverSettings,
        problems: RateLimitedLog,
        *,
        inbox: Inbox | None = None,
    ) -> None:
        """``inbox``: odometry is decoded on the loop that pumps it (else on zenoh's thread)."""
        self._settings = settings
        self._problems = problems
        self._lock = threading.Lock()
        self._odom: deque[Odometry] = deque(maxlen=_MAX_BUFFERED)
        self._order = StreamOrder(MESSAGES)
        self._seq = 0
        self._epoch = time.time_ns()
        fleet, rid = settings.fleet, settings.robot_id
        self._pub = session.declare_publisher(keys.command(fleet, rid), express=True)
        on_odom = decoding_callback(
            Odometry, self._on_odom, problems, max_bytes=SMALL_MESSAGE_BYTES, robot_key=True
        )
        key = keys.odom(fleet, rid)
        self._sub = (
            inbox.subscribe(session, key, on_odom)
            if inbox is not None
            else session.declare_subscriber(key, in_link_order(on_odom))
        )
        self._closed = False

    def _on_odom(self, msg: Odometry) -> None:
        with self._lock:
            verdict = self._order.offer(msg.epoch, msg.seq, msg.stamp_ns, time.monotonic())
            if verdict is not Verdict.ACCEPT:
                self._problems.warning(
                    f"odometry_{verdict}",
                    "dropped odometry seq %d of %s: %s",
                    msg.seq,
                    self._settings.robot_id,
                    verdict,
                )
                return
            self._odom.append(msg)

    def send(self, cmd: Command, *, status: Status, tag: CommandTag) -> Command:
        sent, _ = saturate(cmd, self._settings.limits)
        msg = VelocityCommand(
            seq=self._seq,
            stamp_ns=tag.stamp_ns,
            robot_id=self._settings.robot_id,
            epoch=self._epoch,
            frame_source=tag.frame_source,
            frame_epoch=tag.frame_epoch,
            frame=tag.frame,
            u_mps=sent.u_mps,
            omega_radps=sent.omega_radps,
            frame_wall_ns=tag.frame_wall_ns,
            status=status,
        )
        self._seq += 1
        self._pub.put(msg.encode())
        return sent

    def odometry(self) -> list[Odometry]:
        with self._lock:
            out = list(self._odom)
            self._odom.clear()
            return out

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._sub.undeclare()
            self._pub.undeclare()
