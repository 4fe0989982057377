"""Where the localisation bridge's bodies come from: a ROS 2 topic, or a motion-capture system.

Each source hands :class:`Reading` objects (the bodies of one report, when it was measured on the
source's clock, when it arrived here) to a callback; it must not block the callback's caller.

* :class:`Ros2Source`: ``motion_capture_tracking_interfaces/msg/NamedPoseArray`` on one topic (the
  Crazyswarm2 convention, default ``/poses``), or one ``geometry_msgs/msg/PoseStamped`` topic per
  body (``pose_topic = "/{name}/pose"``: vrpn_client_ros2, mocap4r2), over rmw_zenoh or
  zenoh-bridge-ros2dds (:mod:`conga.ros2`). Stamps are the messages' header stamps. Over
  rmw_zenoh a sample without a valid attachment is dropped, as rmw_zenoh does, and a node with a
  subscription token is declared so ``ros2 node list`` shows the bridge.
* :class:`MotionCaptureSource`: the ``motioncapture`` package (libmotioncapture, as Crazyswarm2
  uses it: OptiTrack, Vicon, Qualisys, VRPN, and a ``mock`` backend for tests) on a thread of its
  own (``waitForNextFrame`` blocks). Its Python API has no time stamps: a frame is stamped with
  its arrival less the system's configured latency.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from conga import ros2
from conga.framing import Body
from services.common.mailbox import RateLimitedLog

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class Reading:
    bodies: tuple[Body, ...]
    stamp_ns: int
    """When measured, on the source's clock (a ROS header stamp; arrival less latency)."""
    arrival_ns: int
    """This host's wall clock when it arrived."""


Deliver = Callable[[Reading], None]


class Ros2Source:
    def __init__(
        self,
        session: zenoh.Session,
        wire: ros2.Wire,
        *,
        topic: str,
        pose_topic: str | None,
        body_names: tuple[str, ...],
        deliver: Deliver,
        problems: RateLimitedLog,
    ) -> None:
        self._wire = wire
        self._deliver = deliver
        self._problems = problems
        self._declared: list[Any] = []
        self.keys: list[str] = []
        if pose_topic is None:
            key = wire.key_any_hash(topic, ros2.NAMED_POSE_ARRAY)
            self._subscribe(session, key, self._on_array)
            topics = [(topic, ros2.NAMED_POSE_ARRAY)]
        else:
            topics = []
            for name in body_names:
                t = pose_topic.format(name=name)
                key = wire.key_any_hash(t, ros2.POSE_STAMPED)
                self._subscribe(session, key, self._pose_stamped(name))
                topics.append((t, ros2.POSE_STAMPED))
        if wire.attached:
            self._declare_tokens(session, topics)

    def _subscribe(
        self, session: zenoh.Session, key: str, cb: Callable[[zenoh.Sample], None]
    ) -> None:
        self.keys.append(key)
        self._declared.append(
            session.declare_subscriber(key, zenoh.handlers.Callback(cb, indirect=False))
        )

    def _declare_tokens(self, session: zenoh.Session, topics: list[tuple[str, str]]) -> None:
        zid = str(session.info.zid())
        common = {"domain_id": self._wire.domain_id, "zid": zid, "node_id": 0}
        live = session.liveliness()
        self._declared.append(
            live.declare_token(ros2.node_token(**common, namespace="/", node="conga_localisation"))
        )
        for i, (topic, msgtype) in enumerate(topics, start=1):
            token = ros2.endpoint_token(
                **common, entity_id=i, kind="MS", namespace="/", node="conga_localisation",
                topic=topic, msgtype=msgtype, distro=self._wire.distro,
            )  # fmt: skip
            self._declared.append(live.declare_token(token))

    def _payload(self, sample: zenoh.Sample) -> bytes | None:
        if self._wire.attached:
            att = sample.attachment
            try:
                if att is None:
                    raise ros2.Ros2Error("no attachment")
                ros2.decode_attachment(att.to_bytes())
            except ros2.Ros2Error as exc:
                self._problems.warning(
                    "attachment", "dropped a sample on %s: %s", sample.key_expr, exc
                )
                return None
        return sample.payload.to_bytes()

    def _on_array(self, sample: zenoh.Sample) -> None:
        arrival = time.time_ns()
        data = self._payload(sample)
        if data is None:
            return
        try:
            msg = ros2.decode_named_pose_array(self._wire.distro, data)
        except ros2.Ros2Error as exc:
            self._problems.warning("decode", "dropped poses on %s: %s", sample.key_expr, exc)
            return
        self._deliver(_reading(msg, arrival))

    def _pose_stamped(self, name: str) -> Callable[[zenoh.Sample], None]:
        def on_pose(sample: zenoh.Sample) -> None:
            arrival = time.time_ns()
            data = self._payload(sample)
            if data is None:
                return
            try:
                msg = ros2.decode_pose_stamped(self._wire.distro, data, name)
            except ros2.Ros2Error as exc:
                self._problems.warning("decode", "dropped a pose on %s: %s", sample.key_expr, exc)
                return
            self._deliver(_reading(msg, arrival))

        return on_pose

    def close(self) -> None:
        for d in reversed(self._declared):
            d.undeclare()
        self._declared.clear()


def _reading(msg: ros2.PoseArray, arrival_ns: int) -> Reading:
    bodies = tuple(Body(name=p.name, x_m=p.x_m, y_m=p.y_m, z_m=p.z_m, q=p.q) for p in msg.poses)
    return Reading(bodies=bodies, stamp_ns=msg.stamp_ns, arrival_ns=arrival_ns)


class MotionCaptureSource:
    """A libmotioncapture system on a reader thread (``waitForNextFrame`` blocks)."""

    def __init__(
        self,
        *,
        system: str,
        host: str,
        options: dict[str, str],
        latency_ms: float,
        deliver: Deliver,
    ) -> None:
        import motioncapture  # the optional real-hardware dependency, imported when used

        config = dict(options)
        if host:
            config.setdefault("hostname", host)
        log.info("connecting to %s motion capture (%s)", system, host or "no host")
        self._mc = motioncapture.connect(system, config)
        self._latency_ns = round(latency_ms * 1e6)
        self._deliver = deliver
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="motioncapture", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._mc.waitForNextFrame()
            arrival = time.time_ns()
            bodies = []
            for name, rb in self._mc.rigidBodies.items():
                p, r = rb.position, rb.rotation
                bodies.append(
                    Body(
                        name=str(name),
                        x_m=float(p[0]),
                        y_m=float(p[1]),
                        z_m=float(p[2]),
                        q=(float(r.x), float(r.y), float(r.z), float(r.w)),
                    )
                )
            self._deliver(
                Reading(
                    bodies=tuple(bodies), stamp_ns=arrival - self._latency_ns, arrival_ns=arrival
                )
            )

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)  # a system that stopped sending blocks the thread: daemon
