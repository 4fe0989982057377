"""The robot_agent process: :class:`~conga.agent.AgentCore` wired to Zenoh and a Driver.

Inputs (:class:`.inputs.AgentInputs`: replays, strangers and absurd numbers dropped and counted):
localisation frames and the coordinator's References, in link order on zenoh's thread; teleop
estop / release; the path and roster (kept for a restarted coordinator's state query,
:mod:`conga.agent_state`); the coordinator's liveliness. Odometry comes from the driver.

When to compute frame k (once per frame): when the References of frame k are in (the normal case:
they carry this robot's measured pose in frame k too, so they also stand for a frame that has not
arrived yet); or, when frame k is in but its references are not, after ``reference_wait_s`` of
wall time, with the newest references (the core calls them stale if they are too old), and then
at once for later frames until references come on time again; at once when the coordinator's
liveliness token is gone or the newest references are already stale. In lockstep the simulator
waits for every live agent's command for frame k, so an agent answers every frame; there it also
waits (within the same budget) for the base's odometry up to the frame's publication.

The watchdog runs on this process's wall clock, independently of any input: when no frame, or no
references, have come for ``watchdog_s`` the driver is sent a zero command (repeated every
``watchdog_repeat_s`` while it holds): a real base keeps its last command otherwise. ``close()``
sends zero too. AgentStatus goes out every ``status_period_s`` of frame time and on every change.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from conga import keys
from conga.agent import AgentCore
from conga.agent_state import replies
from conga.control import ZERO, Command, LawOutput
from conga.messages import (
    AgentStatus,
    BodyPose,
    Frame,
    Message,
    Odometry,
    PathMessage,
    References,
    Roster,
    Status,
    TeleopCommand,
    TeleopKind,
)
from services.common.mailbox import Mailbox, RateLimitedLog
from services.common.receive import SMALL_MESSAGE_BYTES, decoding_callback, in_link_order
from services.robot_agent.config import ServiceConfig
from services.robot_agent.drivers import NO_FRAME, CommandTag, Driver
from services.robot_agent.inputs import AgentInputs, HeldFrame, HeldReferences
from services.telemetry import Telemetry

log = logging.getLogger(__name__)

NO_INPUT_AGE_MS = 1e9
"""AgentStatus age reported for an input never received (the field must be finite)."""
ROSTER_BYTES = 64 * 1024
_QUERIES = "queries"
_TELEOP = "teleop"
_MAX_WAIT_S = 0.05

FrameId = tuple[str, int, int]


class AgentService:
    """The robot_agent process loop (see the module docstring for when it computes)."""

    def __init__(
        self,
        cfg: ServiceConfig,
        *,
        fleet: str,
        session: zenoh.Session,
        telemetry: Telemetry,
        driver: Driver,
        problems: RateLimitedLog | None = None,
        wall_clock_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self.core = AgentCore(cfg.agent)
        self.problems = problems or RateLimitedLog(log)
        self.inputs = AgentInputs(cfg.robot_id)
        self._cfg = cfg
        self._fleet = fleet
        self._session = session
        self._telemetry = telemetry
        self._driver = driver
        self._wall_s = wall_clock_s
        self._mail = Mailbox()
        self._version = 0
        self._declared: list[Any] = []
        self._status_pub: Any = None
        self._odometry: deque[Odometry] = deque(maxlen=4096)
        self._odometry_stamp_ns: int | None = None  # the newest odometry used
        self._done: FrameId | None = None
        self._last_tag = NO_FRAME
        self._reference_late = False
        self._status: Status | None = None
        self._status_seq = 0
        self._status_sent_ns: int | None = None
        self._epoch = time.time_ns()
        self._armed_s: float | None = None  # wall time the first input came (the watchdog's start)
        self._zero_sent_s: float | None = None  # wall time of the last zero command sent
        self._watchdog: Status | None = None  # the stale input the watchdog is holding for
        self.watchdog_stops = 0
        self._closed = False

    # --- Service ---------------------------------------------------------------------------------

    def start(self) -> None:
        s, f, rid, problems = self._session, self._fleet, self._cfg.robot_id, self.problems
        inputs, mail = self.inputs, self._mail
        small = {"max_bytes": SMALL_MESSAGE_BYTES}

        def offered(offer: Callable[[Any, float], str | None]) -> Callable[[Any], None]:
            def deliver(msg: Message) -> None:
                why = offer(msg, self._wall_s())
                if why is None:
                    self._mail.notify()
                else:
                    self.problems.warning(why, "%s: dropped a %s: %s", rid, type(msg).__name__, why)

            return deliver

        self._declared += [
            s.declare_subscriber(
                keys.frames(f),
                in_link_order(
                    decoding_callback(Frame, offered(inputs.offer_frame), problems, **small)
                ),
            ),
            s.declare_subscriber(
                keys.references(f),
                in_link_order(
                    decoding_callback(
                        References, offered(inputs.offer_references), problems, **small
                    )
                ),
            ),
            s.declare_subscriber(
                keys.teleop(f),
                in_link_order(decoding_callback(TeleopCommand, self._on_teleop, problems, **small)),
            ),
            s.declare_subscriber(
                keys.path(f),
                decoding_callback(PathMessage, self._stored(inputs.offer_path), problems),
            ),
            s.declare_subscriber(
                keys.roster(f),
                decoding_callback(
                    Roster, self._stored(inputs.offer_roster), problems, max_bytes=ROSTER_BYTES
                ),
            ),
            s.liveliness().declare_subscriber(
                keys.coordinator_alive(f), self._on_coordinator, history=True
            ),
            s.declare_queryable(keys.agent_state(f, rid), lambda q: mail.push(_QUERIES, q)),
        ]
        self._status_pub = s.declare_publisher(keys.agent_status(f, rid))
        self._send(ZERO, Status.STOPPED, NO_FRAME)  # the base starts from a known, safe command
        # The token last: mocap_sim waits for it, so everything above is in place by frame 0.
        self._declared.append(s.liveliness().declare_token(keys.agent_alive(f, rid)))
        a = self._cfg.agent
        log.info(
            "%s: %s law, gains %s, %s driver, %s clock, stale after %.3f s, references waited "
            "for %.1f ms, watchdog %.0f ms, filter %s",
            rid, a.law, a.gains, self._driver.name, self._cfg.clock, a.stale_s,
            self._cfg.reference_wait_s * 1e3, self._cfg.watchdog_s * 1e3, a.filter,
        )  # fmt: skip

    def _stored(self, offer: Callable[[Any], str | None]) -> Callable[[Any], None]:
        def deliver(msg: Message) -> None:
            why = offer(msg)
            if why is not None:
                self.problems.warning(why, "%s: not stored: a %s (%s)", self._cfg.robot_id,
                                      type(msg).__name__, why)  # fmt: skip

        return deliver

    @property
    def coordinator_alive(self) -> bool | None:
        """The coordinator's liveliness token: present, gone, or None (not heard of yet)."""
        alive: bool | None = self._mail.latest("coordinator_alive")
        return alive

    def _on_teleop(self, cmd: TeleopCommand) -> None:
        # Only what the agent acts on is queued, so a flood of other kinds cannot push out an estop.
        if cmd.kind in (TeleopKind.ESTOP, TeleopKind.RELEASE):
            self._mail.push(_TELEOP, cmd)

    def _on_coordinator(self, sample: zenoh.Sample) -> None:
        self._mail.put_latest("coordinator_alive", sample.kind == zenoh.SampleKind.PUT)

    def step(self, timeout_s: float) -> bool:
        wait = max(0.0, min(timeout_s, _MAX_WAIT_S, self._next_deadline_s() - self._wall_s()))
        self._version = self._mail.wait(self._version, wait)
        for query in self._mail.drain(_QUERIES):
            self._answer(query)
        for cmd in self._mail.drain(_TELEOP):
            why = self.core.teleop(cmd)
            if why is not None:
                self.problems.warning(
                    why, "%s: dropped a %s teleop command (seq %d): %s", self._cfg.robot_id,
                    cmd.kind, cmd.seq, why,
                )  # fmt: skip
        self._odometry.extend(self._driver.odometry())
        self._compute_if_ready()
        self._watch(self._wall_s())
        return True

    def close(self) -> None:
        """Send a zero command (status stopped), then leave the bus; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        tag = self._last_tag
        try:
            stop = CommandTag(
                frame_source=tag.frame_source,
                frame_epoch=tag.frame_epoch,
                frame=tag.frame,
                stamp_ns=tag.stamp_ns,
                frame_wall_ns=0,  # carries no latency sample
            )
            sent = self._send(ZERO, Status.STOPPED, stop)
            self._record(stop.stamp_ns, sent, Status.STOPPED)
            log.info(
                "%s: stopped (zero command sent after frame %d); dropped %s; watchdog stops %d; "
                "odometry jumps %d, outliers rejected %d",
                self._cfg.robot_id, tag.frame, dict(sorted(self.problems.counts.items())),
                self.watchdog_stops, self.core.odometry_jumps, self.core.rejected,
            )  # fmt: skip
        finally:
            for query in self._mail.drain(_QUERIES):
                query.drop()
            for declared in reversed(self._declared):
                declared.undeclare()
            self._declared.clear()
            if self._status_pub is not None:
                self._status_pub.undeclare()
                self._status_pub = None
            self._driver.close()

    # --- when to compute ---------------------------------------------------------------------------

    def _compute_if_ready(self) -> None:
        held_f, held_r = self.inputs.frame, self.inputs.references
        target = self._target(held_f, held_r)
        if target is None:
            return
        fid, frame_wall_s, sent_ns = target
        refs_on_time = held_r is not None and _rid(held_r) == fid
        if refs_on_time:
            self._reference_late = False
        elif not self._go_without_references(held_f, held_r, frame_wall_s):
            return
        waiting_odometry = self._cfg.clock == "lockstep" and not self._has_odometry(sent_ns)
        if waiting_odometry and self._wall_s() - frame_wall_s < self._cfg.reference_wait_s:
            return  # the base's odometry up to this frame is on its way
        self._compute(fid, held_f, held_r, sent_ns)

    def _target(
        self, held_f: HeldFrame | None, held_r: HeldReferences | None
    ) -> tuple[FrameId, float, int] | None:
        """The newest frame not computed yet: (id, when it arrived, its publication stamp)."""
        best: tuple[FrameId, float, int] | None = None
        if held_f is not None:
            f = held_f.frame
            best = ((f.source, f.epoch, f.frame), held_f.wall_s, f.sent_ns)
        if held_r is not None:
            rid = _rid(held_r)
            # References ahead of the newest frame of the same stream stand for their frame (they
            # carry this robot's pose in it); another stream's references never set the clock.
            if best is None or (rid[:2] == best[0][:2] and rid[2] > best[0][2]):
                best = (rid, held_r.wall_s, held_r.references.frame_sent_ns)
        done = self._done
        if best is None or best[0] == done:
            return None
        if done is not None and best[0][:2] == done[:2] and best[0][2] < done[2]:
            return None
        return best

    def _go_without_references(
        self, held_f: HeldFrame | None, held_r: HeldReferences | None, frame_wall_s: float
    ) -> bool:
        if self._reference_late or self.coordinator_alive is False or held_r is None:
            return True  # waited in vain last time / nobody to wait for: do not slow frames down
        if held_f is not None:
            age_ns = held_f.frame.stamp_ns - held_r.references.stamp_ns
            if age_ns > self._cfg.agent.stale_ns:
                return True  # the newest references are stale anyway
        if self._wall_s() - frame_wall_s < self._cfg.reference_wait_s:
            return False
        log.warning(
            "%s: no references for frame %d after %.1f ms: using the newest (frame %d)",
            self._cfg.robot_id,
            -1 if held_f is None else held_f.frame.frame,
            self._cfg.reference_wait_s * 1e3,
            held_r.references.frame,
        )
        self._reference_late = True
        return True

    def _has_odometry(self, sent_ns: int) -> bool:
        """Whether odometry up to ``sent_ns`` is in (a base that never sent any: nothing to wait
        for)."""
        if not self._odometry:
            return self._odometry_stamp_ns is None or self._odometry_stamp_ns >= sent_ns
        return self._odometry[-1].stamp_ns >= sent_ns

    def _next_deadline_s(self) -> float:
        """When the loop must look again without any new input (wait budget, watchdog)."""
        now = self._wall_s()
        deadlines = [now + _MAX_WAIT_S]
        held_f = self.inputs.frame
        if held_f is not None:
            f = held_f.frame
            if (f.source, f.epoch, f.frame) != self._done:
                deadlines.append(held_f.wall_s + self._cfg.reference_wait_s)
            deadlines.append(held_f.wall_s + self._cfg.watchdog_s)
        held_r = self.inputs.references
        if held_r is not None:
            deadlines.append(held_r.wall_s + self._cfg.watchdog_s)
        if self._zero_sent_s is not None and self._watchdog is not None:
            deadlines.append(self._zero_sent_s + self._cfg.watchdog_repeat_s)
        return min(deadlines)

    # --- computing -------------------------------------------------------------------------------

    def _compute(
        self,
        fid: FrameId,
        held_f: HeldFrame | None,
        held_r: HeldReferences | None,
        sent_ns: int,
    ) -> None:
        lockstep = self._cfg.clock == "lockstep"
        while self._odometry and (not lockstep or self._odometry[0].stamp_ns <= sent_ns):
            odom = self._odometry.popleft()
            self._odometry_stamp_ns = odom.stamp_ns
            self.core.on_odometry(
                odom.stamp_ns, (odom.x_m, odom.y_m, odom.theta_rad), epoch=odom.epoch
            )
        frame = held_f.frame if held_f is not None else None
        if frame is not None and (frame.source, frame.epoch, frame.frame) == fid:
            stamp_ns, wall_ns = frame.stamp_ns, frame.wall_ns
            measured = frame.body(self._cfg.robot_id)
        else:
            assert held_r is not None  # the target came from the references
            refs = held_r.references
            stamp_ns, wall_ns, measured = refs.stamp_ns, refs.frame_wall_ns, held_r.mine.measured
        measured = self._in_bounds(measured)
        cmd, status, out = self.core.on_frame(
            stamp_ns=stamp_ns,
            measured=measured,
            reference=None if held_r is None else held_r.mine,
            reference_stamp_ns=None if held_r is None else held_r.references.stamp_ns,
            coordinator_alive=self.coordinator_alive is not False,
        )
        tag = CommandTag(
            frame_source=fid[0], frame_epoch=fid[1], frame=fid[2], stamp_ns=stamp_ns,
            frame_wall_ns=wall_ns,
        )  # fmt: skip
        sent = self._send(cmd, status, tag)
        self._done, self._last_tag = fid, tag
        self._record(stamp_ns, sent, status, out)

    def _in_bounds(self, body: BodyPose | None) -> BodyPose | None:
        if body is None or not body.valid:
            return body
        x0, y0, x1, y1 = self._cfg.bounds_m
        if x0 <= body.x_m <= x1 and y0 <= body.y_m <= y1:
            return body
        self.problems.warning(
            "out_of_bounds", "%s: measured outside the site at (%.2f, %.2f): not used",
            self._cfg.robot_id, body.x_m, body.y_m,
        )  # fmt: skip
        return BodyPose(robot_id=body.robot_id, x_m=0.0, y_m=0.0, theta_rad=0.0, valid=False)

    def _send(self, cmd: Command, status: Status, tag: CommandTag) -> Command:
        sent = self._driver.send(cmd, status=status, tag=tag)
        zero = sent.u_mps == 0.0 and sent.omega_radps == 0.0
        self._zero_sent_s = self._wall_s() if zero else None
        return sent

    # --- the watchdog ----------------------------------------------------------------------------

    def _watch(self, now_s: float) -> None:
        """Zero through the driver when frames or references stopped coming (wall clock)."""
        held_f, held_r = self.inputs.frame, self.inputs.references
        if held_f is None and held_r is None:
            return  # nothing came yet: the base is at the zero command start() sent
        if self._armed_s is None:
            self._armed_s = now_s  # the first input: each kind is owed from now on
        limit = self._cfg.watchdog_s
        frame_s = self._armed_s if held_f is None else held_f.wall_s
        refs_s = self._armed_s if held_r is None else held_r.wall_s
        stale: Status | None = None
        if now_s - frame_s > limit:
            stale = Status.STALE_POSE
        elif now_s - refs_s > limit:
            stale = Status.STALE_REFERENCE
        if stale is None:
            if self._watchdog is not None:
                log.info("%s: inputs are back: the watchdog lets go", self._cfg.robot_id)
            self._watchdog = None
            return
        if self._watchdog is None:
            self.watchdog_stops += 1
            what = "frames" if stale is Status.STALE_POSE else "references"
            log.warning(
                "%s: no %s for %.0f ms: watchdog stop (zero command)",
                self._cfg.robot_id, what, (now_s - min(frame_s, refs_s)) * 1e3,
            )  # fmt: skip
        changed = self._watchdog is not stale
        self._watchdog = stale
        recent = (
            self._zero_sent_s is not None
            and now_s - self._zero_sent_s < self._cfg.watchdog_repeat_s
        )
        if changed or not recent:
            tag = self._last_tag
            quiet = CommandTag(
                frame_source=tag.frame_source,
                frame_epoch=tag.frame_epoch,
                frame=tag.frame,
                stamp_ns=tag.stamp_ns,
                frame_wall_ns=0,
            )
            self._send(ZERO, stale, quiet)
        if changed:
            self._status = stale
            self._publish_status(self._last_tag.stamp_ns, force=True)

    # --- outputs ---------------------------------------------------------------------------------

    def _record(
        self, stamp_ns: int, sent: Command, status: Status, out: LawOutput | None = None
    ) -> None:
        rid, tm = self._cfg.robot_id, self._telemetry
        tm.set_time(stamp_ns)
        if out is not None:
            tm.log_errors(rid, out.e1, out.e2, out.e3)
        tm.log_command(rid, sent.u_mps, sent.omega_radps)
        changed = status != self._status
        if changed:
            tm.log_event("status", f"{rid} {status}")
        self._status = status
        self._publish_status(stamp_ns, force=changed)

    def _publish_status(self, stamp_ns: int, *, force: bool = False) -> None:
        last = self._status_sent_ns
        due = last is None or not 0 <= stamp_ns - last < self._cfg.status_period_ns
        if (force or due) and self._status_pub is not None:
            self._status_pub.put(self._status_message(stamp_ns).encode())
            self._status_sent_ns = stamp_ns

    def _status_message(self, stamp_ns: int) -> AgentStatus:
        held_r = self.inputs.references
        pose_age, ref_age = self.core.pose_age_s, self.core.reference_age_s
        msg = AgentStatus(
            seq=self._status_seq,
            stamp_ns=stamp_ns,
            robot_id=self._cfg.robot_id,
            epoch=self._epoch,
            kind=self._cfg.agent.kind,
            driver=self._driver.name,
            status=Status.STALE_POSE if self._status is None else self._status,
            last_s_m=0.0 if held_r is None else held_r.mine.s_m,
            pose_age_ms=NO_INPUT_AGE_MS
            if pose_age is None
            else min(NO_INPUT_AGE_MS, pose_age * 1e3),
            reference_age_ms=NO_INPUT_AGE_MS
            if ref_age is None
            else min(NO_INPUT_AGE_MS, ref_age * 1e3),
            watchdog_stops=self.watchdog_stops,
        )
        self._status_seq += 1
        return msg

    def _answer(self, query: zenoh.Query) -> None:
        """Reply to a state query (the contract is in :mod:`conga.agent_state`)."""
        status = self._status_message(self._last_tag.stamp_ns)
        held_r = self.inputs.references
        key = keys.agent_state(self._fleet, self._cfg.robot_id)
        try:
            for payload in replies(
                status,
                None if held_r is None else held_r.references,
                self.inputs.path,
                self.inputs.roster,
            ):
                query.reply(key, payload)
        except zenoh.ZError as exc:  # the querier left, or its selector does not match the key
            self.problems.warning("query", "could not answer a state query: %s", exc)
        finally:
            query.drop()


def _rid(held: HeldReferences) -> FrameId:
    r = held.references
    return (r.frame_source, r.frame_epoch, r.frame)
