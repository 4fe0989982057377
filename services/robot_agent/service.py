"""The robot_agent process: :class:`~conga.agent.AgentCore` wired to Zenoh and a Driver.

Inputs (:class:`.inputs.AgentInputs`: replays, strangers and absurd numbers dropped and counted):
the coordinator's References (one per localisation frame; they carry this robot's measured pose in
that frame, so they are the agent's clock), teleop estop / release, the path and roster (kept for
a restarted coordinator's state query, :mod:`conga.agent_state`), the coordinator's liveliness,
the driver's odometry. Every subscriber feeds one :class:`~services.common.inbox.Inbox`: samples
are decoded and handled on the loop's own thread, in link order.

The localisation frames themselves are subscribed to only while they are needed (a receive per
frame and agent is the largest cost of a line on a small computer, see ``conga bench``): before
the first references, while the coordinator's token is missing, while references are late (none
for :data:`LATE_PERIODS` frame periods) and while the watchdog holds; then for
:data:`FRAMES_LINGER_S` more. (The frame during which the coordinator dies therefore goes
unanswered: in realtime the base keeps its last command for that frame; in lockstep the
simulator waits its timeout for it once.) Lockstep is no exception: the references of frame k
carry this robot's pose in frame k, so an agent computes the same command from them with or
without the frame. While frames come, the rule for frame k is: compute when the References
of frame k are in; when frame k is in but its references are not, after ``reference_wait_s`` of
wall time, with the newest references (the core calls them stale if they are too old), and then
at once for later frames until references come on time again; at once when the coordinator's
liveliness token is gone or the newest references are already stale. In lockstep the simulator
waits for every live agent's command for frame k, so an agent answers every frame; there it also
waits (within the same budget) for the base's odometry up to the frame's publication.

The watchdog runs on this process's wall clock, independently of any input: when no frame, or no
references, have come for ``watchdog_s`` the driver is sent a zero command (repeated every
``watchdog_repeat_s`` while it holds): a real base keeps its last command otherwise. (References
stand for their frame: frames are owed only when references are not coming.) ``close()`` sends
zero too. AgentStatus goes out every ``status_period_s`` of frame time and on every change.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from conga import input_record as ir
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
from services.common.inbox import Inbox
from services.common.input_log import InputLog
from services.common.mailbox import RateLimitedLog
from services.common.receive import SMALL_MESSAGE_BYTES, decoding_callback
from services.common.yielding import Yielding
from services.robot_agent.config import ServiceConfig
from services.robot_agent.drivers import NO_FRAME, CommandTag, Driver
from services.robot_agent.inputs import AgentInputs, HeldFrame, HeldReferences
from services.robot_agent.loop_guard import LoopGuard
from services.telemetry import Telemetry

log = logging.getLogger(__name__)

NO_INPUT_AGE_MS = 1e9
"""AgentStatus age reported for an input never received (the field must be finite)."""
ROSTER_BYTES = 64 * 1024
_MAX_WAIT_S = 0.05
_JUST_AFTER_S = 1e-4  # the watchdog trips once its limit is exceeded, not reached
FRAMES_LINGER_S = 3.0
"""Frames stay subscribed this long after the reason to want them went away (a subscription is
a declaration every peer handles: not one per jittery frame)."""
LATE_PERIODS = 3
"""References are late after this many frame periods without any (and at least a period plus
``reference_wait_s``): an outage, not a frame's jitter on a loaded computer."""
DEFAULT_PERIOD_S = 1.0 / 30.0
"""The frame period assumed until two references have shown the real one."""

FrameId = tuple[str, int, int]
_REFERENCES_AHEAD = 2
"""References at most this many frames ahead of the newest frame stand for their frame."""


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
        inbox: Inbox | None = None,
        input_log: InputLog | None = None,
        guard: bool = False,
    ) -> None:
        """``guard``: a thread of its own stops the base when this loop stalls (realtime only;
        :mod:`services.robot_agent.loop_guard`). Off by default: a test stepping the loop by hand
        on a fake clock is a stalled loop to a real thread."""
        self.core = AgentCore(cfg.agent)
        self._input_log = input_log
        """Every call into the core, for ``conga replay --out`` (:mod:`conga.input_record`)."""
        self.problems = problems or RateLimitedLog(log)
        self._yielding = Yielding()
        self.inputs = AgentInputs(cfg.robot_id)
        self._cfg = cfg
        self._fleet = fleet
        self._session = session
        self._telemetry = telemetry
        self._driver = driver
        self._wall_s = wall_clock_s
        self.inbox = inbox or Inbox()
        self._coordinator_alive: bool | None = None
        self._queries: list[zenoh.Query] = []
        self._declared: list[Any] = []
        self._frames_sub: Any = None
        self._frames_until_s = -math.inf  # frames stay subscribed until then at least
        self._period_ns: int | None = None  # the references' frame period (stamp delta)
        self._refs_stamp_ns: int | None = None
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
        self.frames_subscriptions = 0
        """How often the frames were subscribed to (1: only at the start)."""
        self._send_lock = threading.Lock()  # the loop's commands and the guard thread's zero
        self.guard = (
            LoopGuard(cfg.watchdog_s, self._guard_stop, name=cfg.robot_id)
            if guard and cfg.clock == "realtime"
            else None
        )
        self._closed = False

    # --- Service ---------------------------------------------------------------------------------

    def start(self) -> None:
        s, f, rid, problems = self._session, self._fleet, self._cfg.robot_id, self.problems
        inputs, inbox = self.inputs, self.inbox
        small = {"max_bytes": SMALL_MESSAGE_BYTES}
        on_refs = decoding_callback(
            References, self._offered(self._on_references), problems, **small
        )
        self._declared += [
            inbox.subscribe(s, keys.references(f), on_refs),
            inbox.subscribe(
                s,
                keys.teleop(f),
                decoding_callback(TeleopCommand, self._on_teleop, problems, **small),
            ),
            inbox.subscribe(
                s,
                keys.path(f),
                decoding_callback(PathMessage, self._stored(inputs.offer_path), problems),
            ),
            inbox.subscribe(
                s,
                keys.roster(f),
                decoding_callback(
                    Roster, self._stored(inputs.offer_roster), problems, max_bytes=ROSTER_BYTES
                ),
            ),
            s.liveliness().declare_subscriber(
                keys.coordinator_alive(f), inbox.callback(self._on_coordinator), history=True
            ),
            s.declare_queryable(keys.agent_state(f, rid), inbox.callback(self._on_query)),
        ]
        self._want_frames(self._wall_s())  # before any references: the frames are the clock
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
        if self.guard is not None:
            self.guard.start()  # armed by the loop's first round after the first input

    def _offered(self, offer: Callable[[Any, float], str | None]) -> Callable[[Any], None]:
        rid = self._cfg.robot_id

        def deliver(msg: Message) -> None:
            why = offer(msg, self._wall_s())
            if why is not None:
                self.problems.warning(why, "%s: dropped a %s: %s", rid, type(msg).__name__, why)

        return deliver

    def _on_references(self, msg: References, wall_s: float) -> str | None:
        why = self.inputs.offer_references(msg, wall_s)
        if why is None:
            last, self._refs_stamp_ns = self._refs_stamp_ns, msg.stamp_ns
            if last is not None and 0 < msg.stamp_ns - last <= 1_000_000_000:
                self._period_ns = msg.stamp_ns - last
        return why

    # --- the frames, on demand ---------------------------------------------------------------------

    @property
    def frames_subscribed(self) -> bool:
        return self._frames_sub is not None

    def _frames_reason(self, now_s: float) -> str | None:
        """Why the frames are needed now (None: the references stand for them)."""
        if self._coordinator_alive is not True:
            return "no coordinator"
        held_r = self.inputs.references
        if held_r is None:
            return "no references yet"
        if now_s - held_r.wall_s > self._late_after_s():
            return "references late"
        if self._watchdog is not None:
            return "watchdog"
        return None

    def _late_after_s(self) -> float:
        period_s = DEFAULT_PERIOD_S if self._period_ns is None else self._period_ns * 1e-9
        return max(LATE_PERIODS * period_s, period_s + self._cfg.reference_wait_s)

    def _want_frames(self, now_s: float) -> None:
        reason = self._frames_reason(now_s)
        if reason is not None:
            self._frames_until_s = now_s + FRAMES_LINGER_S
            if self._frames_sub is None:
                self.frames_subscriptions += 1
                log.debug("%s: subscribing to the frames (%s)", self._cfg.robot_id, reason)
                self._frames_sub = self.inbox.subscribe(
                    self._session,
                    keys.frames(self._fleet),
                    decoding_callback(
                        Frame,
                        self._offered(self._on_frame),
                        self.problems,
                        max_bytes=SMALL_MESSAGE_BYTES,
                    ),
                )
        elif self._frames_sub is not None and now_s >= self._frames_until_s:
            log.debug("%s: the references stand for the frames again", self._cfg.robot_id)
            self._frames_sub.undeclare()
            self._frames_sub = None
            self.inputs.forget_frame()

    def _on_frame(self, msg: Frame, wall_s: float) -> str | None:
        if self._frames_sub is None:
            # Queued before the frames were let go, delivered after: held, it would stand for
            # the newest frame while the references run on past it, and nothing would be
            # answered until frames came again.
            return None
        return self.inputs.offer_frame(msg, wall_s)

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
        return self._coordinator_alive

    def _on_teleop(self, cmd: TeleopCommand) -> None:
        if cmd.kind not in (TeleopKind.ESTOP, TeleopKind.RELEASE):
            return  # the agent acts only on these (the line's speed and steering are the coordinator's)
        if self._input_log is not None:
            self._input_log.add(ir.AgentTeleop(cmd=cmd))
        why = self.core.teleop(cmd)
        if why is not None:
            self.problems.warning(
                why, "%s: dropped a %s teleop command (seq %d): %s", self._cfg.robot_id,
                cmd.kind, cmd.seq, why,
            )  # fmt: skip

    def _on_query(self, query: zenoh.Query) -> None:
        self._queries.append(query)

    def _on_coordinator(self, sample: zenoh.Sample) -> None:
        self._coordinator_alive = sample.kind == zenoh.SampleKind.PUT

    def step(self, timeout_s: float) -> bool:
        wait = max(0.0, min(timeout_s, _MAX_WAIT_S, self._next_deadline_s() - self._wall_s()))
        self.inbox.pump(wait)
        self.react()
        return True

    def react(self) -> None:
        """Act on what the inbox delivered: queries, the watchdog, the frame's command."""
        if self.guard is not None and self._armed_s is not None:
            self.guard.came_round()  # from the first input on, like the watchdog
        queries, self._queries = self._queries, []
        for query in queries:
            self._answer(query)
        self._odometry.extend(self._driver.odometry())
        now_s = self._wall_s()
        self._watch(now_s)  # first: inputs that just came lift it before computing
        self._compute_if_ready()
        self._want_frames(now_s)

    def close(self) -> None:
        """Send a zero command (status stopped), then leave the bus; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self.guard is not None:
            self.guard.close()
        tag = self._last_tag
        try:
            stop = self._quiet_tag()
            sent = self._send(ZERO, Status.STOPPED, stop)
            self._record(stop.stamp_ns, sent, Status.STOPPED)
            log.info(
                "%s: stopped (zero command sent after frame %d); dropped %s; watchdog stops %d; "
                "frames subscribed %d times; odometry jumps %d, outliers rejected %d",
                self._cfg.robot_id, tag.frame, dict(sorted(self.problems.counts.items())),
                self.watchdog_stops, self.frames_subscriptions, self.core.odometry_jumps,
                self.core.rejected,
            )  # fmt: skip
        finally:
            self.inbox.drain()
            for query in self._queries:
                query.drop()
            self._queries.clear()
            if self._frames_sub is not None:
                self._frames_sub.undeclare()
                self._frames_sub = None
            for declared in reversed(self._declared):
                declared.undeclare()
            self._declared.clear()
            if self._status_pub is not None:
                self._status_pub.undeclare()
                self._status_pub = None
            self._driver.close()
            if self._input_log is not None:
                self._input_log.close()

    # --- when to compute ---------------------------------------------------------------------------

    def _compute_if_ready(self) -> None:
        held_f, held_r = self.inputs.frame, self.inputs.references
        if held_r is not None and _rid(held_r) == self._done:
            self._reference_late = False  # the references of the frame answered came after all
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
        done = self._done
        if held_f is None:
            # Frames not subscribed: the references (in order, per :mod:`conga.freshness`) are
            # the clock; each new one is a frame to answer, unless a frame after it already was
            # (late references that come just after the frames were let go).
            if held_r is None:
                return None
            best = (_rid(held_r), held_r.wall_s, held_r.references.frame_sent_ns)
            return None if _answered(best[0], done) else best
        f = held_f.frame
        best = ((f.source, f.epoch, f.frame), held_f.wall_s, f.sent_ns)
        if held_r is not None:
            rid = _rid(held_r)
            # References just ahead of the newest frame of the same stream stand for their frame
            # (they carry this robot's pose in it); further ahead they are not believed to be a
            # frame (a forgery would otherwise leave every real frame "already done"), and
            # another stream's references never set the clock.
            ahead = rid[2] - best[0][2]
            if rid[:2] == best[0][:2] and 0 < ahead <= _REFERENCES_AHEAD:
                best = (rid, held_r.wall_s, held_r.references.frame_sent_ns)
        return None if _answered(best[0], done) else best

    def _go_without_references(
        self, held_f: HeldFrame | None, held_r: HeldReferences | None, frame_wall_s: float
    ) -> bool:
        if self._reference_late or self.coordinator_alive is False:
            return True  # waited in vain last time / nobody to wait for: do not slow frames down
        if held_r is None:  # none yet: wait for the first (a lockstep run must not depend on it)
            return self._wall_s() - frame_wall_s >= self._cfg.reference_wait_s
        if held_f is not None:
            age_ns = held_f.frame.stamp_ns - held_r.references.stamp_ns
            if age_ns > self._cfg.agent.stale_ns:
                return True  # the newest references are stale anyway
        if self._wall_s() - frame_wall_s < self._cfg.reference_wait_s:
            return False
        self.problems.warning(
            "late_references",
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
            target = self._target(held_f, self.inputs.references)
            if target is not None:  # a frame still to answer: its references are waited for
                deadlines.append(target[1] + self._cfg.reference_wait_s)
            deadlines.append(held_f.wall_s + self._cfg.watchdog_s + _JUST_AFTER_S)
        held_r = self.inputs.references
        if held_r is not None:
            deadlines.append(held_r.wall_s + self._cfg.watchdog_s + _JUST_AFTER_S)
            if self._frames_sub is None:  # when the references would be late
                deadlines.append(held_r.wall_s + self._late_after_s())
        if self._frames_sub is not None and math.isfinite(self._frames_until_s):
            deadlines.append(self._frames_until_s)
        if self._zero_sent_s is not None and self._watchdog is not None:
            deadlines.append(self._zero_sent_s + self._cfg.watchdog_repeat_s)
        # A deadline already past was acted on by the last react(): waking for it again would
        # spin (the watchdog's limit stays behind us while inputs are gone).
        return min(d for d in deadlines if d > now)

    # --- computing -------------------------------------------------------------------------------

    def _compute(
        self,
        fid: FrameId,
        held_f: HeldFrame | None,
        held_r: HeldReferences | None,
        sent_ns: int,
    ) -> None:
        lockstep, input_log = self._cfg.clock == "lockstep", self._input_log
        while self._odometry and (not lockstep or self._odometry[0].stamp_ns <= sent_ns):
            odom = self._odometry.popleft()
            self._odometry_stamp_ns = odom.stamp_ns
            if input_log is not None:
                input_log.add(ir.AgentOdometry(stamp_ns=odom.stamp_ns, x_m=odom.x_m, y_m=odom.y_m,
                                               theta_rad=odom.theta_rad, epoch=odom.epoch))  # fmt: skip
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
        by_core = cmd, status
        if self._watchdog is not None and self._cfg.clock == "realtime":
            # Inputs stopped in wall time even if the frame clock has not caught up: stay stopped.
            cmd, status, out = ZERO, self._watchdog, None
        tag = CommandTag(
            frame_source=fid[0], frame_epoch=fid[1], frame=fid[2], stamp_ns=stamp_ns,
            frame_wall_ns=wall_ns,
        )  # fmt: skip
        sent = self._send(cmd, status, tag)
        self._done, self._last_tag = fid, tag
        # The command is out: the rest (input log, telemetry, status) waits for the other
        # agents' commands (services.common.yielding; equals at SCHED_FIFO do not time-slice).
        with self._yielding:
            if input_log is not None:
                input_log.add(_frame_record(stamp_ns, measured, held_r, by_core, sent,
                                            self.coordinator_alive is not False))  # fmt: skip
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
        with self._send_lock:
            sent = self._driver.send(cmd, status=status, tag=tag)
        zero = sent.u_mps == 0.0 and sent.omega_radps == 0.0
        self._zero_sent_s = self._wall_s() if zero else None
        return sent

    def _quiet_tag(self) -> CommandTag:
        """The last frame's tag without its latency sample: a stop answers no frame."""
        return dataclasses.replace(self._last_tag, frame_wall_ns=0)

    def _guard_stop(self, stalled_s: float) -> bool | None:
        """On the guard's thread: a zero to the base (stale pose: none is being used); None if
        the loop's last command was a zero already (its watchdog's hold, a stop), False if the
        loop is stuck inside a send itself."""
        if self._zero_sent_s is not None:
            return None
        if not self._send_lock.acquire(timeout=self._cfg.watchdog_s):
            return False
        try:
            self._driver.send(ZERO, status=Status.STALE_POSE, tag=self._quiet_tag())
            return True
        finally:
            self._send_lock.release()

    # --- the watchdog ----------------------------------------------------------------------------

    def _watch(self, now_s: float) -> None:
        """Zero through the driver when frames or references stopped coming (wall clock)."""
        held_f, held_r = self.inputs.frame, self.inputs.references
        if held_f is None and held_r is None:
            return  # nothing came yet: the base is at the zero command start() sent
        if self._armed_s is None:
            self._armed_s = now_s  # the first input: each kind is owed from now on
        limit = self._cfg.watchdog_s
        refs_s = self._armed_s if held_r is None else held_r.wall_s
        # References stand for their frame: frames are owed only when references do not come.
        frame_s = refs_s if held_f is None else max(held_f.wall_s, refs_s)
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
            self._send(ZERO, stale, self._quiet_tag())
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


def _frame_record(
    stamp_ns: int,
    measured: BodyPose | None,
    held_r: HeldReferences | None,
    by_core: tuple[Command, Status],
    sent: Command,
    coordinator_alive: bool,
) -> ir.AgentFrame:
    """The input-log record of one ``AgentCore.on_frame`` call and what came of it."""
    (cmd, status), refs = by_core, None if held_r is None else held_r.references
    return ir.AgentFrame(
        stamp_ns=stamp_ns,
        measured=measured,
        reference=None if held_r is None else held_r.mine,
        reference_stamp_ns=None if refs is None else refs.stamp_ns,
        reference_frame=None if refs is None else (refs.frame_source, refs.frame_epoch, refs.frame),
        coordinator_alive=coordinator_alive,
        u_mps=cmd.u_mps,
        omega_radps=cmd.omega_radps,
        status=str(status),
        sent_u_mps=sent.u_mps,
        sent_omega_radps=sent.omega_radps,
    )


def _rid(held: HeldReferences) -> FrameId:
    r = held.references
    return (r.frame_source, r.frame_epoch, r.frame)


def _answered(fid: FrameId, done: FrameId | None) -> bool:
    """Whether frame ``fid`` was answered already, or a later frame of its stream was (frames are
    answered in order: a command for an older frame would be dropped by the base as old, and
    would have driven it with older information)."""
    if done is None:
        return False
    return fid == done or (fid[:2] == done[:2] and fid[2] < done[2])
