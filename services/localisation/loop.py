"""The localisation bridge's loop: the source's readings as Frames on ``keys.frames``.

Readings come from a source's callback or thread (:mod:`.sources`) through a FIFO; the loop makes
each into a Frame (:class:`conga.framing.Framer`: body names to robots, the mocap world to the
fleet's plane, missing bodies marked), stamped with the instant the bodies were measured. A source
with one topic per body (PoseStamped) is gathered: every ``1 / rate_hz`` the bodies that came
since the last frame make one. A source whose stamps go backwards has restarted: the bridge starts
a new epoch, so every receiver follows it again (:mod:`conga.freshness`). ``sent_ns`` is the
arrival time when the source's stamps are on this host's clock (within 10 s of it), else the
stamp itself (a source on another clock, e.g. the simulator's). The measured rate and the age of
the frames (arrival minus stamp) are logged, and every robot's measured pose is recorded
(``robots/<id>/measured/*``: what the report uses on a site without ground truth).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

import zenoh

from conga import entities, keys, ros2
from conga.framing import Body, Framer
from conga.messages import Frame
from conga.scenario import Scenario
from services.common.mailbox import Mailbox, RateLimitedLog
from services.common.zenoh_config import open_client_session
from services.localisation.sources import MotionCaptureSource, Reading, Ros2Source
from services.telemetry import Telemetry

log = logging.getLogger(__name__)

_READINGS = "readings"
_SAME_CLOCK_NS = 10_000_000_000
_NS = 1_000_000_000


class LocalisationLoop:
    def __init__(
        self,
        *,
        scenario: Scenario,
        session: zenoh.Session,
        telemetry: Telemetry,
        fleet: str,
        wall_clock_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self._scenario = scenario
        self._loc = scenario.localisation
        self._session = session
        self._telemetry = telemetry
        self._fleet = keys.check_id(fleet, "fleet id")
        self._wall_s = wall_clock_s
        self._mail = Mailbox(fifo_depth=256)
        self._problems = RateLimitedLog(log)
        self._version = 0
        self._source: Ros2Source | MotionCaptureSource | None = None
        self._ros_session: zenoh.Session | None = None
        self._pub: zenoh.Publisher | None = None
        ids = scenario.robot_ids
        self.source_id = "ros2_poses" if self._loc.source == "ros2" else self._loc.system
        self._framer = self._new_framer(time.time_ns())
        self._last_stamp_ns = -1
        self._gathered: dict[str, tuple[Body, int]] = {}
        self._next_gather_s = 0.0
        self._rate_hz: float | None = None
        self._last_frame_s: float | None = None
        self.frames = 0
        self._names = tuple(self._loc.body_of(rid) for rid in ids)

    def _new_framer(self, epoch: int) -> Framer:
        return Framer(
            robot_ids=self._scenario.robot_ids,
            source=self.source_id,
            epoch=epoch,
            bodies=self._loc.bodies,
            offset_m=self._loc.offset_m,
            rotation_rad=self._loc.rotation_rad,
        )

    def start(self) -> None:
        loc, s = self._loc, self._session
        self._pub = s.declare_publisher(
            keys.frames(self._fleet), express=True, congestion_control=zenoh.CongestionControl.BLOCK
        )
        if loc.source == "ros2":
            r = self._scenario.ros2
            wire = ros2.Wire(distro=r.distro, transport=r.transport, domain_id=r.domain_id)  # type: ignore[arg-type]
            endpoint = loc.endpoint or r.endpoint
            if endpoint is not None:
                self._ros_session = open_client_session(endpoint)
            self._source = Ros2Source(
                self._ros_session or s,
                wire,
                topic=loc.topic,
                pose_topic=loc.pose_topic,
                body_names=self._names,
                deliver=self._push,
                problems=self._problems,
            )
            where = ", ".join(self._source.keys)
        else:
            self._source = MotionCaptureSource(
                system=loc.system,
                host=loc.host,
                options=dict(loc.options),
                latency_ms=loc.latency_ms,
                deliver=self._push,
            )
            where = f"{loc.system} {loc.host}".strip()
        log.info(
            "localisation: %s -> %s (bodies %s, rotation %.3f rad, offset %s)",
            where, keys.frames(self._fleet), dict(zip(self._scenario.robot_ids, self._names, strict=True)),
            loc.rotation_rad, loc.offset_m,
        )  # fmt: skip

    def _push(self, reading: Reading) -> None:
        self._mail.push(_READINGS, reading)

    def step(self, timeout_s: float) -> bool:
        gathering = self._loc.source == "ros2" and self._loc.pose_topic is not None
        if gathering:
            timeout_s = max(0.0, min(timeout_s, self._next_gather_s - self._wall_s()))
        self._version = self._mail.wait(self._version, timeout_s)
        for reading in self._mail.drain(_READINGS):
            if gathering:
                for body in reading.bodies:
                    self._gathered[body.name] = (body, reading.stamp_ns)
                self._gather_arrival_ns = reading.arrival_ns
            else:
                self._publish(reading.bodies, reading.stamp_ns, reading.arrival_ns)
        if gathering and self._wall_s() >= self._next_gather_s:
            self._next_gather_s = self._wall_s() + 1.0 / self._loc.rate_hz
            if self._gathered:
                stamp = max(st for _, st in self._gathered.values())
                bodies = [b for b, _ in self._gathered.values()]
                self._gathered.clear()
                self._publish(bodies, stamp, time.time_ns())
        return True

    def _publish(self, bodies: Any, stamp_ns: int, arrival_ns: int) -> None:
        if stamp_ns < 0:
            self._problems.warning("stamp", "dropped a reading stamped before 1970 (%d)", stamp_ns)
            return
        if stamp_ns <= self._last_stamp_ns:
            if stamp_ns == self._last_stamp_ns:
                self._problems.warning("duplicate", "dropped a reading stamped like the last one")
                return
            log.warning("the source's stamps went backwards: it restarted; a new epoch")
            self._framer = self._new_framer(time.time_ns())
        self._last_stamp_ns = stamp_ns
        same_clock = abs(arrival_ns - stamp_ns) < _SAME_CLOCK_NS
        frame = self._framer.frame(
            list(bodies),
            stamp_ns=stamp_ns,
            sent_ns=arrival_ns if same_clock else stamp_ns,
            wall_ns=arrival_ns,
        )
        if self._pub is not None:
            self._pub.put(frame.encode())
        self.frames += 1
        self._record(frame, (arrival_ns - stamp_ns) * 1e-6 if same_clock else None)

    def _record(self, frame: Frame, age_ms: float | None) -> None:
        tm = self._telemetry
        tm.set_time(frame.stamp_ns)
        now = self._wall_s()
        if self._last_frame_s is not None and now > self._last_frame_s:
            rate = 1.0 / (now - self._last_frame_s)
            self._rate_hz = (
                rate if self._rate_hz is None else self._rate_hz + 0.05 * (rate - self._rate_hz)
            )
            tm.log_scalar(entities.LOC_RATE, self._rate_hz)
        self._last_frame_s = now
        if age_ms is not None:
            tm.log_scalar(entities.LOC_AGE, age_ms)
        for body in frame.bodies:
            if body.valid:
                tm.log_measured_pose(body.robot_id, body.x_m, body.y_m, body.theta_rad, series=True)
            else:
                self._problems.warning(
                    "lost_body", "%s not seen in frame %d", body.robot_id, frame.frame
                )

    def close(self) -> None:
        if self._source is not None:
            self._source.close()
            self._source = None
        if self._pub is not None:
            self._pub.undeclare()
            self._pub = None
        if self._ros_session is not None:
            self._ros_session.close()
            self._ros_session = None
        log.info(
            "localisation closed after %d frames; unknown bodies %d, invalid %d; dropped %s",
            self.frames, self._framer.unknown_bodies, self._framer.invalid_bodies,
            dict(self._problems.counts),
        )  # fmt: skip
