"""A ROS 2 robot's driver: ``cmd_vel`` out and ``odom`` in on the robot's own topics, no ROS 2
installation needed (the wire: :mod:`conga.ros2`).

``transport = "rmw_zenoh"``: the robot runs rmw_zenoh_cpp; commands go to the exact key its
subscription declares (``<domain>/<ns>/cmd_vel/<pkg>::msg::dds_::<Type>_/<hash>``), CDR with the
33-byte attachment rmw_zenoh requires (sequence from 1, source time, GID), and the node, publisher
and subscription tokens are declared so ``ros2 node list`` / ``ros2 topic list`` on the robot
show the agent (node ``conga_agent_<id>`` in the robot's namespace). ``transport = "bridge"``: the
robot runs zenoh-bridge-ros2dds; key ``<ns>/cmd_vel``, raw CDR, no attachment. Jazzy robots get
``TwistStamped`` (TurtleBot3 ``enable_stamped_cmd_vel``), Humble ones ``Twist``.

Odometry (``nav_msgs/Odometry`` on ``odom``, any type hash) is decoded into the project's
Odometry, stamped with its header stamp (the robot's clock): the agent's filter aligns it with the
frames by stamp. A sample that is not valid CDR, NaN, or (rmw_zenoh) without a valid attachment
is dropped and counted; odometry stamps going backwards start a new odometry epoch (the robot's
driver restarted).

The topics travel on the agent's fleet session unless the robot has an ``endpoint`` (its own
Zenoh router, e.g. ``rmw_zenohd`` on the robot): then the driver opens a client session to it,
and closes it on ``close()``. Stopping is the agent's: its watchdog, estop and exit all send zero
through :meth:`Ros2Driver.send`.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import zenoh

from conga import ros2
from conga.control import Command, saturate
from conga.messages import Odometry, Status, checked
from services.common.inbox import Inbox
from services.common.mailbox import RateLimitedLog
from services.common.zenoh_config import open_client_session
from services.robot_agent.drivers import CommandTag, DriverSettings

_MAX_BUFFERED = 1024
_CMD_VEL = "cmd_vel"
_ODOM = "odom"


class Ros2Driver:
    name = "ros2"

    def __init__(
        self,
        session: zenoh.Session,
        settings: DriverSettings,
        problems: RateLimitedLog,
        *,
        inbox: Inbox | None = None,
    ) -> None:
        """``inbox``: odometry is decoded on the loop that pumps it (else on zenoh's thread)."""
        if settings.ros2 is None:
            raise ValueError(
                f"robot {settings.robot_id!r}: the ros2 driver needs its [ros2] settings"
            )
        ros = settings.ros2
        self._settings = settings
        self._ros = ros
        self._problems = problems
        self._own_session = open_client_session(ros.endpoint) if ros.endpoint else None
        s = self._own_session or session
        wire = ros.wire
        self._distro = wire.distro
        self._attached = wire.attached
        self._cmd_type = ros2.cmd_vel_type(wire.distro)
        cmd_topic = ros2.fq_topic(ros.namespace, _CMD_VEL)
        odom_topic = ros2.fq_topic(ros.namespace, _ODOM)
        self.cmd_key = wire.key(cmd_topic, self._cmd_type)
        self.odom_key = wire.key_any_hash(odom_topic, ros2.ODOMETRY)
        self._lock = threading.Lock()
        self._odom: deque[Odometry] = deque(maxlen=_MAX_BUFFERED)
        self._odom_seq = 0
        self._odom_epoch = time.time_ns()
        self._last_stamp_ns = -1
        self._seq = 1  # rmw_zenoh's publishers count from 1
        self._tokens: list[Any] = []
        self.tokens: tuple[str, ...] = ()
        self.gid = bytes(16)
        if self._attached:
            self._declare_tokens(s, wire, cmd_topic, odom_topic)
        self._pub = s.declare_publisher(self.cmd_key, express=True)
        self._sub = (
            inbox.subscribe(s, self.odom_key, self._on_odom)
            if inbox is not None
            else s.declare_subscriber(
                self.odom_key, zenoh.handlers.Callback(self._on_odom, indirect=False)
            )
        )
        self._closed = False

    def _declare_tokens(
        self, s: zenoh.Session, wire: ros2.Wire, cmd_topic: str, odom_topic: str
    ) -> None:
        zid = str(s.info.zid())
        node = f"conga_agent_{self._settings.robot_id}"
        common = {"domain_id": wire.domain_id, "zid": zid, "node_id": 0}
        node_token = ros2.node_token(**common, namespace=self._ros.namespace, node=node)
        pub_token = ros2.endpoint_token(
            **common, entity_id=1, kind="MP", namespace=self._ros.namespace, node=node,
            topic=cmd_topic, msgtype=self._cmd_type, distro=wire.distro,
        )  # fmt: skip
        sub_token = ros2.endpoint_token(
            **common, entity_id=2, kind="MS", namespace=self._ros.namespace, node=node,
            topic=odom_topic, msgtype=ros2.ODOMETRY, distro=wire.distro,
        )  # fmt: skip
        self.gid = ros2.gid_for(pub_token)
        self.tokens = (node_token, pub_token, sub_token)
        live = s.liveliness()
        self._tokens = [live.declare_token(t) for t in self.tokens]

    # the agent's loop (or zenoh's thread without an inbox): decode and hand over
    def _on_odom(self, sample: zenoh.Sample) -> None:
        if self._attached:
            att = sample.attachment
            try:
                if att is None:
                    raise ros2.Ros2Error("no attachment")
                ros2.decode_attachment(att.to_bytes())
            except ros2.Ros2Error as exc:
                self._problems.warning(
                    "odom_attachment", "dropped odometry on %s: %s", sample.key_expr, exc
                )
                return
        try:
            reading = ros2.decode_odometry(self._distro, sample.payload.to_bytes())
        except ros2.Ros2Error as exc:
            self._problems.warning(
                "odom_decode", "dropped odometry on %s: %s", sample.key_expr, exc
            )
            return
        with self._lock:
            if reading.stamp_ns <= self._last_stamp_ns:
                if reading.stamp_ns == self._last_stamp_ns:
                    return  # a duplicate
                self._odom_epoch = time.time_ns()  # the robot's driver restarted: a new frame
                self._odom_seq = 0
            self._last_stamp_ns = reading.stamp_ns
            try:
                odom = Odometry(
                    seq=self._odom_seq,
                    stamp_ns=max(0, reading.stamp_ns),
                    robot_id=self._settings.robot_id,
                    epoch=self._odom_epoch,
                    x_m=reading.x_m,
                    y_m=reading.y_m,
                    theta_rad=reading.theta_rad,
                    v_mps=reading.v_mps,
                    omega_radps=reading.omega_radps,
                )
                checked(odom)
            except ValueError as exc:
                self._problems.warning("odom_implausible", "dropped odometry: %s", exc)
                return
            self._odom_seq += 1
            self._odom.append(odom)

    def send(self, cmd: Command, *, status: Status, tag: CommandTag) -> Command:
        del status, tag  # the robot takes a twist; its header stamp is the time it is sent
        sent, _ = saturate(cmd, self._settings.limits)
        now_ns = time.time_ns()
        data = ros2.encode_cmd_vel(self._distro, sent.u_mps, sent.omega_radps, stamp_ns=now_ns)
        if self._attached:
            att = ros2.Attachment(sequence=self._seq, source_timestamp_ns=now_ns, gid=self.gid)
            self._pub.put(data, attachment=att.encode())
        else:
            self._pub.put(data)
        self._seq += 1
        return sent

    def odometry(self) -> list[Odometry]:
        with self._lock:
            out = list(self._odom)
            self._odom.clear()
            return out

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._sub.undeclare()
        self._pub.undeclare()
        for token in self._tokens:
            token.undeclare()
        if self._own_session is not None:
            self._own_session.close()
