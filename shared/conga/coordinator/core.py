"""The coordinator's logic without Zenoh: the shared path, the roster, reference propagation, the
teleop queue, the estop latch, and the fault handling (membership, obstacles, detours, restart).

The loop feeds it decoded messages (``on_odometry``, ``on_teleop``, ``on_alive``) and, for every
localisation frame it accepts, calls :meth:`CoordinatorCore.on_frame`, which returns everything to
publish and log for that frame (:class:`FrameOutput`): one References message for the whole line,
and the path and roster when due. All times are the frame clock (the frames' stamps), so a lockstep
run is deterministic and a real motion-capture system drives it the same way.

Per frame, in this order: take the frame's poses (a body the system lost in this frame is not a
measurement; one outside the site's bounds neither); apply the teleop commands that are due (stamp
<= frame stamp, in arrival order); project every robot's measured pose onto the path (filtered
with its odometry for UWB-grade localisation, :mod:`.measured`); take over a restored state (first
frame after a restart, :mod:`.restore`); membership (liveliness changes, pose timeout, stuck:
:mod:`.roster`), a waiting robot behind the tail joins it; obstacles (a lost robot in the way:
detour spliced in, or the robots behind capped: :mod:`.route`); propagate the references (or hold
them under estop); joining robots that hold their place become followers. Robots out of the line
whose agent is alive get a ``hold`` reference at the pose where they left it, so they stay put.

Then, once the frame's references went out, :meth:`CoordinatorCore.after_frame` does the path
work that is for the next frame, off this frame's deadline: apply the teleop commands due by the
next frame (a turn's re-plan costs 3-4 ms, several frame deadlines of every robot at once when it
was done before the references; it bends the path from the leader's reference of this frame,
exactly where it would have bent it at the start of the next one); keep road ahead of the
leader's reference (a straight extension, ~2 ms); prune segments far behind the tail. A caller
that does not call it gets the same done at the start of the next :meth:`~CoordinatorCore.on_frame`
(the same numbers, only later). A path changed there is announced with the next frame's output,
whose references are the first computed on it.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

import msgspec

from conga import events
from conga.coordinator import membership as mb
from conga.coordinator import outbox
from conga.coordinator.config import CoordinatorConfig, CoordinatorError
from conga.coordinator.measured import Seen
from conga.coordinator.pace import estop_hold
from conga.coordinator.restore import Resume
from conga.coordinator.roster import RosterSteps
from conga.coordinator.route import RouteSteps
from conga.coordinator.state import EMPTY, NS_PER_S
from conga.messages import (
    BodyPose,
    Frame,
    Odometry,
    PathMessage,
    References,
    RobotRef,
    RobotState,
    Role,
    Roster,
    TeleopCommand,
    TeleopKind,
)
from conga.path import Path, PathError
from conga.propagation import (
    PropagationState,
    RobotReference,
    initial_state,
    propagate,
    reorder,
)
from conga.scenario import Scenario, initial_path

__all__ = ["CoordinatorConfig", "CoordinatorCore", "CoordinatorError", "FrameOutput"]

log = logging.getLogger(__name__)

_START = "start"
_RESTORED = "restored"
_MIN_DT_S = 1e-6  # a frame stamped like the last one still yields references (lockstep waits)
_MAX_DT_S = 0.25  # after a gap in the frames the line does not leap
_MIN_STEP_S = 0.01  # a restarted frame source's clock is carried on one such step after the old


@dataclass(frozen=True, kw_only=True)
class FrameOutput:
    """What one frame produced: messages to publish and values to log."""

    stamp_ns: int
    references: References
    """The line's references (leader first), then ``hold`` ones for live robots out of it."""
    path: PathMessage | None
    """The path to publish now (it changed, or the periodic republish is due)."""
    path_changed: bool
    roster: Roster | None
    """The roster to publish now (it changed, or the periodic republish is due)."""
    roster_changed: bool
    events: tuple[events.Event, ...]
    s_measured_m: Mapping[str, float]
    """Measured arc length of every robot in the line, in line order."""
    gaps_m: Mapping[str, float]
    """Per follower: measured arc-length gap to the robot ahead of it."""
    v_cmd_mps: float
    v_line_mps: float
    """The leader's reference speed: ``v_cmd_mps``, less while the line waits for a gap to close."""


class CoordinatorCore(RosterSteps, RouteSteps):
    """Path, roster, propagation state, V_cmd, teleop queue, estop latch and faults of one fleet."""

    def __init__(
        self, cfg: CoordinatorConfig, path: Path, s_leader_m: float, *, epoch: int = 0
    ) -> None:
        super().__init__(cfg, path, epoch=epoch)
        start = initial_state(cfg.robot_ids, s_leader_m, cfg.propagation)
        self._s_meas = dict(zip(start.order, start.s_ref_m, strict=True))
        self._order = tuple(cfg.robot_ids)
        self._prop = reorder(EMPTY, self._order, self._s_meas)
        self._update_states(mb.RosterChange(reason=_START), force=True)

    @classmethod
    def from_scenario(
        cls, scenario: Scenario, cfg: CoordinatorConfig | None = None, *, epoch: int = 0
    ) -> CoordinatorCore:
        path, s_leader = initial_path(scenario)
        return cls(cfg or CoordinatorConfig.from_scenario(scenario), path, s_leader, epoch=epoch)

    @classmethod
    def resumed(cls, cfg: CoordinatorConfig, resume: Resume, *, epoch: int = 0) -> CoordinatorCore:
        """A core that takes over a running fleet (see :mod:`.restore`); it publishes nothing
        new until its first frame, where every reference continues from the stored one."""
        core = cls(cfg, resume.path, resume.path.s_start_m, epoch=epoch)
        core._events.clear()
        core._path_id = resume.path_id
        core._estop = resume.estop
        core._stopped = resume.stopped
        if resume.speed_mps is not None:
            core._speed_mps = resume.speed_mps
        if resume.order and resume.order[0] in resume.references:
            u_lead = resume.references[resume.order[0]].u_mps
            if 0.0 < u_lead < core.v_cmd_mps:
                core._pace.waiting_mps = u_lead  # the line was waiting for a gap: go on from that
        core._s_meas = {rid: ref.s_m for rid, ref in resume.references.items()}
        core._order = resume.order
        core._waiting = set(resume.waiting)
        core._joining = set(resume.joining)
        core._lost_reason = {rid: _RESTORED for rid in cfg.robot_ids if rid not in resume.order}
        core._resume = resume
        core._prop = EMPTY
        return core

    # --- read-only views -------------------------------------------------------------------------

    @property
    def path(self) -> Path:
        return self._path

    @property
    def path_id(self) -> int:
        return self._path_id

    @property
    def order(self) -> tuple[str, ...]:
        return self._order

    @property
    def states(self) -> Mapping[str, RobotState]:
        return dict(self._states)

    @property
    def estopped(self) -> bool:
        return self._estop

    @property
    def stopped(self) -> bool:
        return self._stopped

    @property
    def v_line_mps(self) -> float:
        return 0.0 if self._estop else self._pace.now(self.v_cmd_mps)

    @property
    def now_ns(self) -> int:
        """The frame clock: the newest frame's stamp (0 before the first)."""
        return self._raw_now_ns

    @property
    def origin_ns(self) -> int | None:
        """The first frame's stamp (None before it)."""
        return self._first_stamp_ns

    @property
    def s_measured_m(self) -> Mapping[str, float]:
        return dict(self._s_meas)

    @property
    def propagation_state(self) -> PropagationState:
        return self._prop

    @property
    def dropped(self) -> Mapping[str, int]:
        """Inputs dropped so far, by reason (unknown_robot, unknown_body, invalid_body,
        out_of_bounds, old_pose, old_teleop, teleop_ahead, replan_failed, restore_far)."""
        return dict(self._dropped)

    @property
    def pending_teleop(self) -> int:
        return self._teleop.pending

    # --- inputs ----------------------------------------------------------------------------------

    def on_odometry(self, odom: Odometry) -> bool:
        """Predict a robot's filtered pose with its odometry (only where poses are filtered);
        False (and counted) for an unknown robot."""
        if odom.robot_id not in self._known:
            self._drop("unknown_robot")
            return False
        if self._clock_offset_ns:  # the bases' clock is the frames' (one clock per site)
            odom = msgspec.structs.replace(odom, stamp_ns=odom.stamp_ns + self._clock_offset_ns)
        self._meas.add_odometry(odom)
        return True

    def on_teleop(self, cmd: TeleopCommand, *, now_s: float = 0.0) -> str | None:
        """Queue a command (applied at the first frame stamped at or after its ``stamp_ns``);
        None, or why it was dropped (and counted): see :mod:`.teleop`. ``now_s`` is the caller's
        wall clock (replay rules of long-silent sources)."""
        why = self._teleop.offer(cmd, now_ns=self._raw_now_ns, now_s=now_s)
        if why is not None:
            self._drop(why)
        return why

    def on_frame(self, frame: Frame) -> FrameOutput:
        """Compute this frame's references (the caller has checked the frame's order)."""
        stamp_ns = self._fleet_clock(frame)
        last = self._last_stamp_ns
        dt_s = _MIN_DT_S if last is None else (stamp_ns - last) / NS_PER_S
        dt_s = min(_MAX_DT_S, max(_MIN_DT_S, dt_s))
        self._last_stamp_ns = stamp_ns
        self._now_ns = max(self._now_ns, stamp_ns)
        self._raw_now_ns = frame.stamp_ns
        if self._first_stamp_ns is None:
            self._first_stamp_ns = frame.stamp_ns
        self._frame = frame
        if self._after_due:
            self.after_frame()
        self._take_poses(frame, stamp_ns)
        for cmd in self._teleop.due(frame.stamp_ns):
            self._apply(cmd)
        self._meas.filter()
        self._project()
        self._take_over()
        self._membership()
        self._admit_waiting()
        caps = self._handle_obstacles(dt_s)
        if self._estop:
            self._prop, refs = estop_hold(self._prop, self._path, self._s_meas)
        else:
            refs = self._propagate(dt_s, caps)
        self._settle_joining(refs)
        if self._path is not self._path_announced:
            self._path_announced = self._path
            self._path_id += 1
            self._path_dirty = True
            self._events.append(events.text(events.PATH, self._describe_path()))
        self._after_due = True
        self._next_stamp_ns = frame.stamp_ns + round(dt_s * NS_PER_S)
        out_events, self._events = tuple(self._events), []
        path_changed, roster_changed = self._path_dirty, self._roster_dirty
        return FrameOutput(
            stamp_ns=frame.stamp_ns,
            references=self._references(frame, refs),
            path=self.path_message() if self._due(self._path_dirty, self._path_sent_ns) else None,
            path_changed=path_changed,
            roster=self.roster_message()
            if self._due(self._roster_dirty, self._roster_sent_ns)
            else None,
            roster_changed=roster_changed,
            events=out_events,
            s_measured_m={rid: self._s_meas[rid] for rid in self._order},
            gaps_m={
                b: self._s_meas[a] - self._s_meas[b]
                for a, b in zip(self._order, self._order[1:], strict=False)
            },
            v_cmd_mps=self.v_cmd_mps,
            v_line_mps=self.v_line_mps,
        )

    def after_frame(self) -> None:
        """The path work for the next frame (see the module docstring): teleop commands due by
        the next frame, road ahead of the leader, pruning behind the tail. Call it once the
        frame's output went out; a second call before the next frame does nothing."""
        if not self._after_due:
            return
        self._after_due = False
        for cmd in self._teleop.due(self._next_stamp_ns):
            self._apply(cmd)
        self._keep_ahead()
        self._prune()

    def _fleet_clock(self, frame: Frame) -> int:
        """The frame's stamp on the core's own clock, which never runs backwards: a frame source
        that restarts on a clock of its own that started again (a restarted simulator counts from
        0) is carried on from where the old one stopped, so poses, timeouts and watchdogs keep
        comparing like with like. A source on one continuous clock (a mocap host) needs none."""
        stream = (frame.source, frame.epoch)
        last = self._last_stamp_ns
        if (
            self._stream is not None
            and stream != self._stream
            and last is not None
            and frame.stamp_ns + self._clock_offset_ns <= last
        ):
            self._clock_offset_ns = last + round(_MIN_STEP_S * NS_PER_S) - frame.stamp_ns
        self._stream = stream
        return frame.stamp_ns + self._clock_offset_ns

    def _take_poses(self, frame: Frame, stamp_ns: int) -> None:
        bounds = self.cfg.bounds_m
        for body in frame.bodies:
            if body.robot_id not in self._known:
                self._drop("unknown_body")
                continue
            if not body.valid:
                self._drop("invalid_body")
                continue
            if not (bounds[0] <= body.x_m <= bounds[2] and bounds[1] <= body.y_m <= bounds[3]):
                self._drop("out_of_bounds")
                continue
            seen = Seen(body.x_m, body.y_m, body.theta_rad, stamp_ns)
            if not self._meas.add_pose(body.robot_id, seen):
                self._drop("old_pose")

    # --- per-frame steps ---------------------------------------------------------------------

    def _apply(self, cmd: TeleopCommand) -> None:
        kind = cmd.kind
        estop_before = self._estop
        rejected = None
        if kind is TeleopKind.TURN:
            try:
                self._turn(cmd.value)
            except PathError as exc:
                self._drop("replan_failed")
                log.warning("turn %s from %s rejected: %s", cmd.value, cmd.source, exc)
                rejected = str(exc)
        elif kind is TeleopKind.SPEED:
            self._speed_mps = cmd.value  # while stopped this is the speed resume restores
            self._roster_dirty = True  # the roster carries it (what a restart resumes at)
        elif kind is TeleopKind.STOP:
            self._stopped = True
        elif kind is TeleopKind.RESUME:
            self._stopped = False
        elif kind is TeleopKind.ESTOP or kind is TeleopKind.RELEASE:
            self._estop = kind is TeleopKind.ESTOP
        applied = events.TeleopApplied(
            kind=str(kind), value=cmd.value, source=cmd.source, rejected=rejected
        )
        self._events.append(events.teleop(applied))
        if self._estop != estop_before:
            self._update_states(mb.RosterChange(reason=str(kind)))

    def _take_over(self) -> None:
        """First frame after a restore: every stored reference is where the line goes on from,
        unless the robot is measured far from it (then it starts where it is)."""
        resume, self._resume = self._resume, None
        if resume is None:
            return
        order = tuple(rid for rid in resume.order if rid in self._s_meas)
        refs = dict(resume.references)
        for rid in list(refs):
            pose = self._meas.get(rid)
            ref = refs[rid]
            far = pose is None or (
                (pose.x_m - ref.x_m) ** 2 + (pose.y_m - ref.y_m) ** 2 > self.cfg.restore_tol_m**2
            )
            if far:
                log.warning("restart: %s is not near its stored reference: started afresh", rid)
                self._drop("restore_far")
                del refs[rid]
                self._s_meas.pop(rid, None)
        self._project()  # robots whose stored reference was dropped: their measured s
        order = tuple(rid for rid in order if rid in self._s_meas)
        have = tuple(rid for rid in order if rid in refs)
        stored = PropagationState(
            order=have,
            s_ref_m=tuple(refs[rid].s_m for rid in have),
            offset_m=tuple(0.0 for _ in have),
            u_ref_mps=tuple(refs[rid].u_mps for rid in have),
        )
        self._prop = reorder(stored, order, self._s_meas)
        self._order = order
        self._joining &= set(order)
        for rid in self.cfg.robot_ids:
            if rid not in order:
                self._park(rid)
        self._update_states(mb.RosterChange(reason=_RESTORED), force=True)

    def _propagate(self, dt_s: float, caps: Mapping[str, float]) -> list[RobotReference]:
        v_line, targets = self._pace.targets(
            self._prop, self._path, joining=self._joining, v_cmd_mps=self.v_cmd_mps, dt_s=dt_s
        )
        self._prop, refs = propagate(
            self._prop,
            self._path,
            self._s_meas,
            v_cmd_mps=v_line,
            dt_s=dt_s,
            cfg=self.cfg.propagation,
            caps_m=caps or None,
            offset_targets_m=targets or None,
        )
        return refs

    # --- messages --------------------------------------------------------------------------------

    def _measured(self, robot_id: str) -> BodyPose:
        frame = self._frame
        body = None if frame is None else frame.body(robot_id)
        return outbox.lost_body(robot_id) if body is None else body

    def _references(self, frame: Frame, refs: list[RobotReference]) -> References:
        line: list[RobotRef] = []
        for r in refs:
            role = Role.HOLD if self._estop else (Role.LEADER if r.index == 0 else Role.FOLLOWER)
            line.append(outbox.robot_ref(r, role, self._measured(r.robot_id)))
        for rid in self.cfg.robot_ids:
            held = self._hold_pose.get(rid)
            if rid in self._order or held is None or not self._alive.get(rid, False):
                continue
            s = self._s_meas.get(rid, 0.0)
            line.append(outbox.hold_ref(rid, len(line), s, held, self._measured(rid)))
        self._ref_seq += 1
        return outbox.references(
            seq=self._ref_seq,
            epoch=self.epoch,
            frame=frame,
            path_id=self._path_id,
            v_cmd_mps=self.v_cmd_mps,
            v_line_mps=self.v_line_mps,
            estop=self._estop,
            refs=line,
        )

    def path_message(self) -> PathMessage:
        """The current path as a message (next seq, stamped with the frame clock)."""
        self._path_seq += 1
        self._path_sent_ns = self._now_ns
        self._path_dirty = False
        return self._path_out.message(
            self._path,
            seq=self._path_seq,
            epoch=self.epoch,
            path_id=self._path_id,
            now_ns=self._now_ns,
        )

    def roster_message(self) -> Roster:
        """The current roster as a message (next seq, stamped with the frame clock)."""
        self._roster_seq += 1
        self._roster_sent_ns = self._now_ns
        self._roster_dirty = False
        return outbox.roster(
            seq=self._roster_seq,
            epoch=self.epoch,
            now_ns=self._now_ns,
            order=self._order,
            states=self._states,
            spacing_m=self.cfg.propagation.spacing_m,
            speed_mps=self._speed_mps,
        )

    def _due(self, dirty: bool, sent_ns: int | None) -> bool:
        period_ns = round(self.cfg.republish_s * NS_PER_S)
        return dirty or sent_ns is None or self._now_ns - sent_ns >= period_ns
