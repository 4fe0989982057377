"""The simulator standing in for the real world (``[sim] stand_in = true``): ROS 2 TurtleBot3s and
a ROS 2 motion-capture node, on the ROS 2 wire (:mod:`conga.ros2`).

For every robot (all have ``driver = "ros2"``) it is what ``turtlebot3_node`` is on a real robot:
it subscribes ``<ns>/cmd_vel`` on the exact key the robot's rmw_zenoh subscription declares
(Jazzy TwistStamped / Humble Twist, its type hash) and, over rmw_zenoh, drops every sample without
a valid 33-byte attachment, as rmw_zenoh does; it publishes ``<ns>/odom`` (nav_msgs/Odometry from
the simulated encoders, with its attachment). With a ``ros2`` localisation it is the mocap node
too: ``/poses`` as a NamedPoseArray (or one PoseStamped per body on ``pose_topic``), bodies named
as ``[localisation] bodies`` says, a lost body left out (as motion_capture_tracking does); with
the simulator's localisation, mocap_sim's frames go out as usual. Its entities declare the
liveliness tokens a real robot's would (node, publishers, subscriptions).

When robots have an ``endpoint`` (their own Zenoh router), the stand-in listens there as that
router would (loopback only: this is a stand-in on one machine). Stamps are the simulator's clock,
as the rest of the run's.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import zenoh

from conga import ros2
from conga.messages import Frame, Odometry
from conga.scenario import Scenario
from services.common.mailbox import RateLimitedLog

log = logging.getLogger(__name__)


class StandInError(ValueError):
    """A stand-in that cannot be set up as the site asks (a non-loopback endpoint)."""


@dataclass
class _Entity:
    """One ROS 2 publisher of the stand-in: its key, publisher, sequence and GID."""

    key: str
    pub: Any
    gid: bytes
    seq: int = 1

    def put(self, data: bytes, wire: ros2.Wire, stamp_ns: int) -> None:
        if wire.attached:
            att = ros2.Attachment(sequence=self.seq, source_timestamp_ns=stamp_ns, gid=self.gid)
            self.pub.put(data, attachment=att.encode())
        else:
            self.pub.put(data)
        self.seq += 1


def _listen_session(endpoint: str) -> zenoh.Session:
    if not endpoint.startswith(("tcp/127.0.0.1:", "tls/127.0.0.1:")):
        raise StandInError(
            f"the stand-in plays a robot's router at {endpoint!r}: only 127.0.0.1 endpoints"
        )
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps("router"))
    config.insert_json5("listen/endpoints", json.dumps([endpoint]))
    config.insert_json5("connect/endpoints", "[]")
    config.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(config)


class RosStandIn:
    """The ROS 2 side of the simulated world."""

    def __init__(
        self, session: zenoh.Session, scenario: Scenario, problems: RateLimitedLog
    ) -> None:
        r = scenario.ros2
        self.wire = ros2.Wire(distro=r.distro, transport=r.transport, domain_id=r.domain_id)  # type: ignore[arg-type]
        self._problems = problems
        self._lock = threading.Lock()
        self._commands: dict[str, tuple[float, float]] = {}
        self._declared: list[Any] = []
        self._sessions: dict[str, zenoh.Session] = {}
        self._odom: dict[str, _Entity] = {}
        self._poses: dict[str, _Entity] = {}
        self.received = 0
        cmd_type = ros2.cmd_vel_type(self.wire.distro)
        for robot in scenario.robots:
            s = self._session_for(session, robot.endpoint or r.endpoint)
            zid = str(s.info.zid())
            ns = robot.namespace
            cmd_topic, odom_topic = ros2.fq_topic(ns, "cmd_vel"), ros2.fq_topic(ns, "odom")
            cmd_key = self.wire.key(cmd_topic, cmd_type)
            self._declared.append(
                s.declare_subscriber(
                    cmd_key, zenoh.handlers.Callback(self._on_cmd(robot.robot_id), indirect=False)
                )
            )
            tokens = self._tokens(
                s, zid, ns, "turtlebot3_node",
                [("MS", cmd_topic, cmd_type), ("MP", odom_topic, ros2.ODOMETRY)],
            )  # fmt: skip
            self._odom[robot.robot_id] = _Entity(
                key=self.wire.key(odom_topic, ros2.ODOMETRY),
                pub=s.declare_publisher(self.wire.key(odom_topic, ros2.ODOMETRY)),
                gid=ros2.gid_for(tokens[-1]),
            )
        self._loc = scenario.localisation
        if self._loc.source == "ros2":
            s = self._session_for(session, self._loc.endpoint or r.endpoint)
            zid = str(s.info.zid())
            if self._loc.pose_topic is None:
                topics = {"": self._loc.topic}
                msgtype = ros2.NAMED_POSE_ARRAY
            else:
                topics = {
                    rid: self._loc.pose_topic.format(name=self._loc.body_of(rid))
                    for rid in scenario.robot_ids
                }
                msgtype = ros2.POSE_STAMPED
            entities = [("MP", t, msgtype) for t in topics.values()]
            tokens = self._tokens(s, zid, "/", "motion_capture_tracking_node", entities)
            for (name, topic), token in zip(topics.items(), tokens[1:], strict=True):
                key = self.wire.key(topic, msgtype)
                self._poses[name] = _Entity(
                    key=key, pub=s.declare_publisher(key), gid=ros2.gid_for(token)
                )
        log.info(
            "stand-in: %d ROS 2 robots (%s, %s), poses %s",
            len(self._odom), self.wire.distro, self.wire.transport,
            ", ".join(e.key for e in self._poses.values()) or "as frames",
        )  # fmt: skip

    def _session_for(self, fleet: zenoh.Session, endpoint: str | None) -> zenoh.Session:
        if endpoint is None:
            return fleet
        if endpoint not in self._sessions:
            self._sessions[endpoint] = _listen_session(endpoint)
        return self._sessions[endpoint]

    def _tokens(
        self,
        s: zenoh.Session,
        zid: str,
        namespace: str,
        node: str,
        entities: Iterable[tuple[str, str, str]],
    ) -> list[str]:
        """The node's and its entities' liveliness tokens, declared (rmw_zenoh only)."""
        entities = list(entities)
        if not self.wire.attached:
            return ["" for _ in range(len(entities) + 1)]
        common = {"domain_id": self.wire.domain_id, "zid": zid, "node_id": 0}
        out = [ros2.node_token(**common, namespace=namespace, node=node)]
        for i, (kind, topic, msgtype) in enumerate(entities, start=1):
            out.append(
                ros2.endpoint_token(
                    **common,
                    entity_id=i,
                    kind=kind,
                    namespace=namespace,
                    node=node,  # type: ignore[arg-type]
                    topic=topic,
                    msgtype=msgtype,
                    distro=self.wire.distro,
                )
            )
        self._declared += [s.liveliness().declare_token(t) for t in out]
        return out

    def _on_cmd(self, robot_id: str) -> Any:
        def on_cmd(sample: zenoh.Sample) -> None:
            if self.wire.attached:
                att = sample.attachment
                try:
                    if att is None:
                        raise ros2.Ros2Error("no attachment")
                    ros2.decode_attachment(att.to_bytes())
                except ros2.Ros2Error as exc:  # rmw_zenoh drops these (and logs an error)
                    self._problems.warning(
                        "ros_attachment", "dropped cmd_vel of %s: %s", robot_id, exc
                    )
                    return
            try:
                twist = ros2.decode_cmd_vel(self.wire.distro, sample.payload.to_bytes())
            except ros2.Ros2Error as exc:
                self._problems.warning("ros_decode", "dropped cmd_vel of %s: %s", robot_id, exc)
                return
            with self._lock:
                self._commands[robot_id] = (twist.u_mps, twist.omega_radps)
                self.received += 1

        return on_cmd

    def commands(self) -> dict[str, tuple[float, float]]:
        """The newest command of each robot since the last call."""
        with self._lock:
            out, self._commands = self._commands, {}
            return out

    def publish_odometry(self, odometry: Iterable[Odometry]) -> None:
        for odom in odometry:
            reading = ros2.Odom2D(
                stamp_ns=odom.stamp_ns, frame_id="odom", child_frame_id="base_footprint",
                x_m=odom.x_m, y_m=odom.y_m, theta_rad=odom.theta_rad, v_mps=odom.v_mps,
                omega_radps=odom.omega_radps,
            )  # fmt: skip
            self._odom[odom.robot_id].put(
                ros2.encode_odometry(self.wire.distro, reading), self.wire, odom.stamp_ns
            )

    @property
    def publishes_poses(self) -> bool:
        return bool(self._poses)

    def publish_poses(self, frame: Frame) -> None:
        """One frame as the mocap node publishes it (lost bodies left out)."""
        seen = [
            ros2.NamedPose(
                name=self._loc.body_of(b.robot_id),
                x_m=b.x_m,
                y_m=b.y_m,
                z_m=0.0,
                q=ros2.quaternion_of(b.theta_rad),
            )
            for b in frame.bodies
            if b.valid
        ]
        if "" in self._poses:
            msg = ros2.PoseArray(stamp_ns=frame.stamp_ns, frame_id="world", poses=tuple(seen))
            self._poses[""].put(
                ros2.encode_named_pose_array(self.wire.distro, msg), self.wire, frame.stamp_ns
            )
            return
        names = {self._loc.body_of(rid): rid for rid in self._poses}
        for pose in seen:
            entity = self._poses[names[pose.name]]
            data = ros2.encode_pose_stamped(self.wire.distro, frame.stamp_ns, "world", pose)
            entity.put(data, self.wire, frame.stamp_ns)

    def close(self) -> None:
        for d in reversed(self._declared):
            d.undeclare()
        for e in (*self._odom.values(), *self._poses.values()):
            e.pub.undeclare()
        for s in self._sessions.values():
            s.close()
