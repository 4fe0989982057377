"""The coordinator's logic without Zenoh: the shared path, the roster, reference propagation, the
teleop queue, the estop latch, and the fault handling (membership, obstacles, detours, restart).

The loop feeds it decoded messages (``on_pose``, ``on_odometry``, ``on_teleop``, ``on_alive``)
and, on every ``Tick``, calls ``on_tick``, which returns everything to publish and log for that
tick (:class:`TickOutput`). All times are simulation time taken from message stamps, so a
lockstep run is deterministic.

Per tick, in this order: apply the teleop commands that are due (stamp <= tick stamp, in arrival
order); project every robot's latest measured pose onto the path (filtered with its odometry for
UWB-grade localisation, :mod:`.measured`); take over a restored state (first tick after a
restart, :mod:`.restore`); membership (liveliness changes, pose timeout, stuck:
:mod:`.membership`), a waiting robot behind the tail joins it; obstacles (a lost robot in the way:
detour spliced in, or the robots behind capped: :mod:`.obstacles`); propagate the references (or
hold them under estop); joining robots that hold their place become followers; keep road ahead of
the leader's reference; prune segments far behind the tail. Robots out of the line whose agent is
alive get a ``hold`` reference at the pose where they left it, so they stay put.

Every line change goes through :meth:`CoordinatorCore.set_order` (references follow the new
spacing at a bounded rate, :func:`conga.propagation.reorder`; the one exception is a restart's
take-over, which installs the stored references as they were) and is logged as a JSON ``roster``
event ``{"order", "leader", "states", "reason", "robot"}``.
"""

from __future__ import annotations

import json
import logging
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from conga.messages import (
    Odometry,
    PathMessage,
    Pose,
    Reference,
    RobotState,
    Role,
    Roster,
    TeleopCommand,
    TeleopKind,
    Tick,
)
from conga.path import Path, PathError
from conga.propagation import (
    PropagationState,
    RobotReference,
    initial_state,
    propagate,
    reorder,
    shifted,
)
from conga.replan import extend, extend_straight
from conga.scenario import Scenario, initial_path
from services.coordinator import membership as mb
from services.coordinator.config import CoordinatorConfig, CoordinatorError
from services.coordinator.measured import Measured
from services.coordinator.obstacles import Obstacles
from services.coordinator.restore import Resume

__all__ = ["CoordinatorConfig", "CoordinatorCore", "CoordinatorError", "Event", "TickOutput"]

log = logging.getLogger(__name__)

_NS_PER_S = 1_000_000_000
_MAX_DISPLAY_SAMPLES = 2000
_MAX_STRAIGHT_EXTENSIONS = 16  # per tick; one is enough unless goal_m < keep_ahead_m
_EMPTY = PropagationState(order=(), s_ref_m=(), offset_m=(), u_ref_mps=())
_JOIN_BEHIND_M = 0.05  # a waiting robot joins once this far behind the tail's guard distance
_START = "start"
_CLOSE_LOOKAHEAD_M = 0.5  # offsets stop slewing when the path this far ahead bends tightly
_CLOSE_MARGIN_MPS = 0.005
_CLOSE_TOL_M = 0.02  # a follower this much further back than its place makes the line wait
_RESTORED = "restored"


@dataclass(frozen=True, kw_only=True)
class Event:
    """A text event for telemetry (``events/<category>``)."""

    category: str
    text: str


@dataclass(frozen=True, kw_only=True)
class TickOutput:
    """What one tick produced: messages to publish and values to log."""

    tick: int
    stamp_ns: int
    references: tuple[Reference, ...]
    """The line's references (leader first), then ``hold`` ones for live robots out of it."""
    path: PathMessage | None
    """The path to publish this tick (it changed, or the periodic republish is due)."""
    path_changed: bool
    roster: Roster | None
    """The roster to publish this tick (it changed, or the periodic republish is due)."""
    roster_changed: bool
    events: tuple[Event, ...]
    s_measured_m: Mapping[str, float]
    """Measured arc length of every robot in the line, in line order."""
    gaps_m: Mapping[str, float]
    """Per follower: measured arc-length gap to the robot ahead of it."""
    v_cmd_mps: float
    v_line_mps: float
    """The leader's reference speed: ``v_cmd_mps``, less while the line waits for a gap to close."""


class CoordinatorCore:
    """Path, roster, propagation state, V_cmd, teleop queue, estop latch and faults of one fleet."""

    def __init__(self, cfg: CoordinatorConfig, path: Path, s_leader_m: float) -> None:
        self.cfg = cfg
        self._path = path
        self._path_id = 0
        self._path_cache: dict[str, Any] = {}
        self._known = frozenset(cfg.robot_ids)
        start = initial_state(cfg.robot_ids, s_leader_m, cfg.propagation)
        self._prop = _EMPTY
        self._s_meas: dict[str, float] = dict(zip(start.order, start.s_ref_m, strict=True))
        self._meas = Measured(cfg)
        self._order: tuple[str, ...] = ()
        self._states: dict[str, RobotState] = {}
        self._speed_mps = cfg.speed_mps
        self._v_line: float | None = None  # the leader's reference speed while the line waits
        self._stopped = False
        self._estop = False
        self._queue: deque[TeleopCommand] = deque()
        self._teleop_seq: dict[str, int] = {}  # per source: the last seq taken (replays drop)
        self._last_tick: int | None = None
        self._first_stamp_ns: int | None = None
        self._now_ns = 0
        self._dropped: dict[str, int] = {}
        self._ref_seq: dict[str, int] = {}
        self._path_seq = 0
        self._roster_seq = 0
        self._path_dirty = True
        self._roster_dirty = True
        self._path_sent_ns: int | None = None
        self._roster_sent_ns: int | None = None
        self._events: list[Event] = []
        # --- membership and faults ---
        self._alive: dict[str, bool] = {}
        self._alive_events: list[tuple[str, bool]] = []
        self._lost_reason: dict[str, str] = {}
        self._waiting: set[str] = set()
        self._joining: set[str] = set()
        self._hold_pose: dict[str, tuple[float, float, float]] = {}
        self._stuck = mb.StuckWatch(
            move_m=cfg.stuck_move_m, stuck_ns=round(cfg.stuck_s * _NS_PER_S)
        )
        self._obstacles = Obstacles(cfg)
        self._capped: frozenset[str] = frozenset()
        self._on_reference_since: dict[str, int] = {}
        self._resume: Resume | None = None
        self._order = tuple(cfg.robot_ids)
        self._prop = reorder(_EMPTY, self._order, self._s_meas)
        self._update_states(mb.RosterChange(reason=_START), force=True)

    @classmethod
    def from_scenario(
        cls, scenario: Scenario, cfg: CoordinatorConfig | None = None
    ) -> CoordinatorCore:
        path, s_leader = initial_path(scenario)
        return cls(cfg or CoordinatorConfig.from_scenario(scenario), path, s_leader)

    @classmethod
    def resumed(cls, cfg: CoordinatorConfig, resume: Resume) -> CoordinatorCore:
        """A core that takes over a running fleet (see :mod:`.restore`); it publishes nothing
        new until its first tick, where every reference continues from the stored one."""
        core = cls(cfg, resume.path, resume.path.s_start_m)
        core._events.clear()
        core._path_id = resume.path_id
        core._path_seq = resume.path_seq
        core._roster_seq = resume.roster_seq
        core._ref_seq = dict(resume.reference_seq)
        core._estop = resume.estop
        core._stopped = resume.stopped
        if resume.speed_mps is not None:
            core._speed_mps = resume.speed_mps
        if resume.order and resume.order[0] in resume.references:
            u_lead = resume.references[resume.order[0]].u_mps
            if 0.0 < u_lead < core.v_cmd_mps:
                core._v_line = u_lead  # the line was waiting for a gap: go on from that speed
        core._s_meas = {rid: ref.s_m for rid, ref in resume.references.items()}
        core._order = resume.order
        core._waiting = set(resume.waiting)
        core._joining = set(resume.joining)
        core._lost_reason = {rid: _RESTORED for rid in cfg.robot_ids if rid not in resume.order}
        core._resume = resume
        core._prop = _EMPTY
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
    def v_cmd_mps(self) -> float:
        return 0.0 if self._stopped else self._speed_mps

    @property
    def estopped(self) -> bool:
        return self._estop

    @property
    def s_measured_m(self) -> Mapping[str, float]:
        return dict(self._s_meas)

    @property
    def s_reference_m(self) -> Mapping[str, float]:
        return dict(zip(self._prop.order, self._prop.s_ref_m, strict=True))

    @property
    def propagation_state(self) -> PropagationState:
        return self._prop

    @property
    def dropped(self) -> Mapping[str, int]:
        """Inputs dropped so far, by reason (unknown_robot, old_pose, old_tick, old_teleop,
        replan_failed)."""
        return dict(self._dropped)

    @property
    def pending_teleop(self) -> int:
        return len(self._queue)

    # --- membership --------------------------------------------------------------------------------

    def set_order(self, order: Sequence[str], change: mb.RosterChange | None = None) -> None:
        """The one place the line order changes (start-up, losses, joins, restore).

        References of robots that stay do not jump (:func:`conga.propagation.reorder`); robots of
        the scenario that are not in ``order`` are lost (or waiting to rejoin).
        """
        ids = tuple(order)
        unknown = [rid for rid in ids if rid not in self._known]
        if unknown:
            known = ", ".join(self.cfg.robot_ids)
            raise CoordinatorError(f"robot ids {unknown} are not in the scenario; known: {known}")
        changed = ids != self._order
        if changed:
            try:
                self._prop = reorder(self._prop, ids, self._s_meas)
            except ValueError as exc:
                raise CoordinatorError(f"cannot reorder to {list(ids)}: {exc}") from exc
            self._order = ids
        self._update_states(change or mb.RosterChange(reason="order"), force=changed)

    def on_alive(self, robot_id: str, alive: bool) -> bool:
        """An agent's liveliness token appeared (True) or went (False); applied at the next tick."""
        if robot_id not in self._known:
            self._drop("unknown_robot")
            return False
        self._alive_events.append((robot_id, alive))
        return True

    def _update_states(self, change: mb.RosterChange, *, force: bool = False) -> None:
        states = mb.states_of(
            self.cfg.robot_ids,
            self._order,
            waiting=self._waiting,
            joining=self._joining,
            estop=self._estop,
        )
        if states != self._states or force:
            self._states = states
            self._roster_dirty = True
            self._events.append(
                Event(category="roster", text=mb.roster_event(self._order, states, change))
            )

    def _lose(self, robot_id: str, reason: str) -> None:
        """Out of the line, and an obstacle where its last pose says it is (rolling to a stop)."""
        self._lost_reason[robot_id] = reason
        self._joining.discard(robot_id)
        self._waiting.discard(robot_id)
        self._stuck.forget(robot_id)
        self._park(robot_id, rolling=True)
        log.warning("robot %s lost (%s)", robot_id, reason)
        order = tuple(rid for rid in self._order if rid != robot_id)
        self.set_order(order, mb.RosterChange(reason=reason, robot=robot_id))

    def _back(self, robot_id: str, reason: str) -> None:
        """A lost robot is usable again: it waits (an obstacle, holding still) to join the tail."""
        self._waiting.add(robot_id)
        self._park(robot_id)
        self._update_states(mb.RosterChange(reason=reason, robot=robot_id))

    def _park(self, robot_id: str, *, rolling: bool = False) -> None:
        """A robot out of the line: held where its last pose is, and an obstacle there (a lost
        one may still be ``rolling``: its capsule runs on along its measured velocity)."""
        pose = self._meas.get(robot_id)
        if pose is None:
            return
        self._hold_pose[robot_id] = (pose.x_m, pose.y_m, pose.theta_rad)
        if robot_id not in self._obstacles:
            if rolling:
                self._obstacles.add(robot_id, *self._meas.motion(robot_id))
            else:
                self._obstacles.add(robot_id, (pose.x_m, pose.y_m))

    def _membership(self) -> None:
        events, self._alive_events = self._alive_events, []
        for rid, alive in events:
            was = self._alive.get(rid)
            self._alive[rid] = alive
            if not alive and rid in self._order:
                self._lose(rid, mb.LIVELINESS)
            elif not alive and rid in self._waiting:
                self._waiting.discard(rid)
                self._lost_reason[rid] = mb.LIVELINESS
                self._update_states(mb.RosterChange(reason=mb.LIVELINESS, robot=rid))
            elif alive and was is False and rid not in self._order and rid not in self._waiting:
                self._back(rid, mb.RESTARTED)
        now = self._now_ns
        timeout_ns = round(self.cfg.pose_timeout_s * _NS_PER_S)
        for rid in self._order:
            pose = self._meas.get(rid)
            seen_ns = pose.stamp_ns if pose is not None else self._first_stamp_ns or 0
            if now - seen_ns > timeout_ns:
                self._lose(rid, mb.POSE_TIMEOUT)
        self._watch_stuck()
        for rid, reason in list(self._lost_reason.items()):
            pose = self._meas.get(rid)
            back = reason == mb.POSE_TIMEOUT and rid not in self._order
            back = back and rid not in self._waiting and self._alive.get(rid) is not False
            if back and pose is not None and now - pose.stamp_ns <= timeout_ns:
                self._back(rid, mb.POSE_BACK)

    def _watch_stuck(self) -> None:
        refs = self.s_reference_m
        for i, rid in enumerate(self._order):
            pose = self._meas.get(rid)
            if pose is None or rid not in refs:
                continue
            if self._estop:
                asked = False
            elif i == 0:
                asked = self.v_cmd_mps > 0.0 and rid not in self._capped
            else:
                asked = refs[rid] - self._s_meas[rid] > self.cfg.stuck_lead_m
            if self._stuck.update(rid, pose.x_m, pose.y_m, asked=asked, now_ns=self._now_ns):
                self._lose(rid, mb.STUCK)

    def _admit_waiting(self) -> None:
        """A waiting robot joins at the tail once the whole line has passed it."""
        guard = self.cfg.propagation.guard_m + self.cfg.propagation.guard_margin_m
        for rid in sorted(self._waiting, key=self.cfg.robot_ids.index):
            me = self._meas.get(rid)
            if me is None:
                continue
            if self._order:
                tail = self._order[-1]
                if self._s_meas[rid] > self._s_meas[tail] - guard - _JOIN_BEHIND_M:
                    continue
                # Beside a detour arc length understates distance: be clear on the ground too.
                them = self._meas.get(tail)
                if them is not None and math.hypot(me.x_m - them.x_m, me.y_m - them.y_m) < guard:
                    continue
            self._waiting.discard(rid)
            self._lost_reason.pop(rid, None)
            self._obstacles.remove(rid)
            self._hold_pose.pop(rid, None)
            if self._order:
                self._joining.add(rid)
            self.set_order((*self._order, rid), mb.RosterChange(reason=mb.JOINED, robot=rid))

    def _settle_joining(self, refs: Sequence[RobotReference]) -> None:
        """A joining robot is a follower once on its reference (``join_tol_m``) for
        ``join_hold_s``; the spacing may still be closing then (it follows while it closes)."""
        hold_ns = round(self.cfg.join_hold_s * _NS_PER_S)
        for i, rid in enumerate(self._prop.order):
            if rid not in self._joining:
                continue
            pose, ref = self._meas.get(rid), refs[i]
            near = pose is not None and (
                math.hypot(pose.x_m - ref.x_m, pose.y_m - ref.y_m) < self.cfg.join_tol_m
            )
            if not near:
                self._on_reference_since.pop(rid, None)
                continue
            since = self._on_reference_since.setdefault(rid, self._now_ns)
            if self._now_ns - since >= hold_ns:
                self._joining.discard(rid)
                self._on_reference_since.pop(rid, None)
                self._update_states(mb.RosterChange(reason=mb.SETTLED, robot=rid))

    # --- inputs --------------------------------------------------------------------------------

    def on_pose(self, pose: Pose) -> bool:
        """Keep the newest measured pose of a known robot; False (and counted) if dropped."""
        if pose.robot_id not in self._known:
            self._drop("unknown_robot")
            return False
        if not self._meas.add_pose(pose):
            self._drop("old_pose")
            return False
        return True

    def on_odometry(self, odom: Odometry) -> bool:
        """Predict a robot's filtered pose with its odometry (only where poses are filtered);
        False (and counted) for an unknown robot."""
        if odom.robot_id not in self._known:
            self._drop("unknown_robot")
            return False
        self._meas.add_odometry(odom)
        return True

    def on_teleop(self, cmd: TeleopCommand) -> bool:
        """Queue a command; it is applied at the first tick whose stamp is >= its ``stamp_ns``.

        False (and counted) for a replay: a ``seq`` not above the last one taken from its source.
        An emergency stop is always taken (a replayed one stops the fleet: the safe side), so a
        forged message with a huge ``seq`` can block a source's other commands but never it.
        """
        last = self._teleop_seq.get(cmd.source)
        if cmd.kind is TeleopKind.ESTOP:
            self._queue.append(cmd)
            return True
        if last is not None and cmd.seq <= last:
            self._drop("old_teleop")
            return False
        self._teleop_seq[cmd.source] = cmd.seq
        self._queue.append(cmd)
        return True

    def on_tick(self, tick: Tick) -> TickOutput | None:
        """Compute this tick's references; None (and counted) for a tick not newer than the last."""
        if self._last_tick is not None and tick.tick <= self._last_tick:
            self._drop("old_tick")
            return None
        steps = 1 if self._last_tick is None else tick.tick - self._last_tick
        dt_s = steps * tick.dt_ns / _NS_PER_S
        self._last_tick = tick.tick
        self._now_ns = tick.stamp_ns
        if self._first_stamp_ns is None:
            self._first_stamp_ns = tick.stamp_ns
        path_before = self._path
        self._apply_due_teleop(tick.stamp_ns)
        self._meas.filter()
        self._project()
        self._take_over()
        self._membership()
        self._admit_waiting()
        caps = self._handle_obstacles(dt_s)
        refs = self._hold() if self._estop else self._propagate(dt_s, caps)
        self._settle_joining(refs)
        self._keep_ahead()
        self._prune()
        if self._path is not path_before:
            self._path_id += 1
            self._path_dirty = True
            self._path_cache = {}
            self._events.append(Event(category="path", text=self._describe_path()))
        events, self._events = tuple(self._events), []
        path_changed, roster_changed = self._path_dirty, self._roster_dirty
        line = tuple(self._reference(r, tick) for r in refs)
        return TickOutput(
            tick=tick.tick,
            stamp_ns=tick.stamp_ns,
            references=line + self._hold_references(tick, start_index=len(line)),
            path=self._path_if_due(tick.stamp_ns),
            path_changed=path_changed,
            roster=self._roster_if_due(tick.stamp_ns),
            roster_changed=roster_changed,
            events=events,
            s_measured_m={rid: self._s_meas[rid] for rid in self._order},
            gaps_m={
                b: self._s_meas[a] - self._s_meas[b]
                for a, b in zip(self._order, self._order[1:], strict=False)
            },
            v_cmd_mps=self.v_cmd_mps,
            v_line_mps=0.0 if self._estop else self._line_speed_now(),
        )

    # --- messages --------------------------------------------------------------------------------

    def path_message(self) -> PathMessage:
        """The current path as a message (next seq, stamped with the latest tick's time)."""
        if not self._path_cache:
            path = self._path
            step_m = max(self.cfg.sample_step_m, path.length_m / (_MAX_DISPLAY_SAMPLES - 1))
            self._path_cache = {
                "segments": path.to_dicts(),
                "samples_xy": path.samples(step_m).tolist(),
            }
        self._path_seq += 1
        self._path_sent_ns = self._now_ns
        self._path_dirty = False
        return PathMessage(
            seq=self._path_seq,
            stamp_ns=self._now_ns,
            path_id=self._path_id,
            s_start_m=self._path.s_start_m,
            s_end_m=self._path.s_end_m,
            segments=self._path_cache["segments"],
            samples_xy=self._path_cache["samples_xy"],
        )

    def roster_message(self) -> Roster:
        """The current roster as a message (next seq, stamped with the latest tick's time)."""
        self._roster_seq += 1
        self._roster_sent_ns = self._now_ns
        self._roster_dirty = False
        return Roster(
            seq=self._roster_seq,
            stamp_ns=self._now_ns,
            order=self._order,
            leader=self._order[0] if self._order else "",
            states=self._states,
            spacing_m=self.cfg.propagation.spacing_m,
            speed_mps=self._speed_mps,
        )

    def _due(self, dirty: bool, sent_ns: int | None, now_ns: int) -> bool:
        period_ns = round(self.cfg.republish_s * _NS_PER_S)
        return dirty or sent_ns is None or now_ns - sent_ns >= period_ns

    def _path_if_due(self, now_ns: int) -> PathMessage | None:
        return (
            self.path_message() if self._due(self._path_dirty, self._path_sent_ns, now_ns) else None
        )

    def _roster_if_due(self, now_ns: int) -> Roster | None:
        due = self._due(self._roster_dirty, self._roster_sent_ns, now_ns)
        return self.roster_message() if due else None

    def _next_seq(self, robot_id: str) -> int:
        seq = self._ref_seq[robot_id] = self._ref_seq.get(robot_id, 0) + 1
        return seq

    def _reference(self, r: RobotReference, tick: Tick) -> Reference:
        pose = self._meas.get(r.robot_id)
        role = Role.HOLD if self._estop else (Role.LEADER if r.index == 0 else Role.FOLLOWER)
        return Reference(
            seq=self._next_seq(r.robot_id),
            stamp_ns=tick.stamp_ns,
            robot_id=r.robot_id,
            tick=tick.tick,
            s_m=r.s_m,
            x_m=r.x_m,
            y_m=r.y_m,
            theta_rad=r.theta_rad,
            u_mps=r.u_mps,
            omega_radps=r.omega_radps,
            kappa_per_m=r.kappa_per_m,
            index=r.index,
            role=role,
            pose_sent_wall_ns=0 if pose is None else pose.sent_wall_ns,
        )

    def _hold_references(self, tick: Tick, *, start_index: int) -> tuple[Reference, ...]:
        """Live robots out of the line: stay where they left it (indices after the line's)."""
        out: list[Reference] = []
        for rid in self.cfg.robot_ids:
            held = self._hold_pose.get(rid)
            if rid in self._order or held is None or not self._alive.get(rid, False):
                continue
            pose = self._meas.get(rid)
            out.append(
                Reference(
                    seq=self._next_seq(rid),
                    stamp_ns=tick.stamp_ns,
                    robot_id=rid,
                    tick=tick.tick,
                    s_m=self._s_meas.get(rid, 0.0),
                    x_m=held[0],
                    y_m=held[1],
                    theta_rad=held[2],
                    u_mps=0.0,
                    omega_radps=0.0,
                    kappa_per_m=0.0,
                    index=start_index + len(out),
                    role=Role.HOLD,
                    pose_sent_wall_ns=0 if pose is None else pose.sent_wall_ns,
                )
            )
        return tuple(out)

    # --- per-tick steps ----------------------------------------------------------------------------

    def _apply_due_teleop(self, now_ns: int) -> None:
        """Every queued command that is due, in arrival order; later ones stay queued."""
        if not any(cmd.stamp_ns <= now_ns for cmd in self._queue):
            return
        due = [cmd for cmd in self._queue if cmd.stamp_ns <= now_ns]
        self._queue = deque(cmd for cmd in self._queue if cmd.stamp_ns > now_ns)
        for cmd in due:
            self._apply(cmd)

    def _apply(self, cmd: TeleopCommand) -> None:
        text = f"{cmd.kind} {cmd.value}"
        kind = cmd.kind
        estop_before = self._estop
        if kind is TeleopKind.TURN:
            try:
                self._turn(cmd.value)
            except PathError as exc:
                self._drop("replan_failed")
                log.warning("turn %s from %s rejected: %s", cmd.value, cmd.source, exc)
                text += f" rejected: {exc}"
        elif kind is TeleopKind.SPEED:
            self._speed_mps = cmd.value  # while stopped this is the speed resume restores
            self._roster_dirty = True  # the roster carries it (what a restart resumes at)
        elif kind is TeleopKind.STOP:
            self._stopped = True
        elif kind is TeleopKind.RESUME:
            self._stopped = False
        elif kind is TeleopKind.ESTOP or kind is TeleopKind.RELEASE:
            self._estop = kind is TeleopKind.ESTOP
        self._events.append(Event(category="teleop", text=text))
        if self._estop != estop_before:
            self._update_states(mb.RosterChange(reason=str(kind)))

    def _turn(self, turn_rad: float) -> None:
        if self._prop.order:
            s_from = self._prop.s_ref_m[0]
        elif self._order and self._order[0] in self._s_meas:
            s_from = self._s_meas[self._order[0]]  # resumed, before its first tick: the stored one
        else:
            s_from = self._path.s_end_m
        self._path = extend(
            self._path,
            s_from,
            turn_rad,
            self.cfg.goal_m,
            method=self.cfg.replan,
            bend_m=self.cfg.bend_m,
        )

    def _project(self) -> None:
        """Measured s of the line and of robots waiting to rejoin; lost robots widen obstacles."""
        wanted = {*self._order, *self._waiting, *(self._resume.order if self._resume else ())}
        ids = [rid for rid in self.cfg.robot_ids if rid in self._meas and rid in wanted]
        guessed = [rid for rid in ids if rid in self._s_meas]
        fresh = [rid for rid in ids if rid not in self._s_meas]
        for group, window in ((guessed, self.cfg.window_m), (fresh, None)):
            if not group:
                continue
            points = np.array([self._meas.xy(rid) for rid in group])
            guess = None if window is None else np.array([self._s_meas[rid] for rid in group])
            s = self._path.project_many(points, s_guess_m=guess, window_m=window)
            self._s_meas.update(zip(group, (float(v) for v in s), strict=True))
        for rid in self._meas:
            if rid in self._obstacles:
                self._obstacles.observe(rid, self._meas.median_xy(rid))

    def _take_over(self) -> None:
        """First tick after a restore: every stored reference is where the line goes on from."""
        resume, self._resume = self._resume, None
        if resume is None:
            return
        order = tuple(rid for rid in resume.order if rid in self._s_meas)
        refs = resume.references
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

    def _handle_obstacles(self, dt_s: float) -> Mapping[str, float]:
        if not len(self._obstacles) or not self._order:
            self._capped = frozenset()
            return {}
        result = self._obstacles.step(
            self._path,
            order=self._order,
            s_meas=self._s_meas,
            s_ref=self.s_reference_m,
            advance_m=self.v_cmd_mps * dt_s,
            guard_m=self.cfg.propagation.guard_m + self.cfg.propagation.guard_margin_m,
            now_ns=self._now_ns,
        )
        self._path = result.path
        for det in result.splices:
            self._prop = shifted(self._prop, det.s_end_old_m, det.shift_m)
            log.info(
                "detour spliced: s %.3f..%.3f (+%.3f m), clearance %.3f m, peak curvature %.2f/m",
                det.s_start_m,
                det.s_end_old_m,
                det.shift_m,
                det.min_clearance_m,
                det.max_curvature_per_m,
            )
        for ev in result.events:
            text = json.dumps(
                {"robot": ev.robot_id, "x_m": ev.x_m, "y_m": ev.y_m, "action": ev.action}
            )
            self._events.append(Event(category="obstacle", text=text))
        self._capped = frozenset(result.caps_m)
        return result.caps_m

    def _propagate(self, dt_s: float, caps: Mapping[str, float]) -> list[RobotReference]:
        # A joining robot keeps the gap it joined with (it first has to get onto the path at its
        # own pace); it closes up to its place in the line only once it follows. Elsewhere a
        # gap closes only as fast as the path just ahead lets the robot go faster than the line
        # (a TurtleBot3's wheel limit: u <= 0.22 / (1 + 0.08 |kappa|)), else it falls behind; so
        # while one is open the line waits (see _line_speed).
        spacing, targets = self.cfg.propagation.spacing_m, {}
        order, offsets = self._prop.order, self._prop.offset_m
        # Only a robot away from its place needs its speed limit (the curvature ahead of it).
        resting = all(off == i * spacing for i, off in enumerate(offsets))
        limits = [math.inf] * len(order) if resting else self._speed_limits_ahead()
        closing = [
            i
            for i in range(1, len(order))
            if order[i] not in self._joining and offsets[i] - i * spacing > _CLOSE_TOL_M
        ]
        # The line waits for the closing robots' straight-road speed; a bend they are in only
        # slows their closing for a while (the clamp below), not the whole line.
        v_line = self._line_speed(dt_s, [self.cfg.speed_limit_mps(order[i], 0.0) for i in closing])
        for i, (rid, off, top) in enumerate(zip(order, offsets, limits, strict=True)):
            rate = max(0.0, top - v_line - _CLOSE_MARGIN_MPS)
            if rid in self._joining:
                targets[rid] = off
            elif rate < self.cfg.propagation.spacing_rate_mps:
                step = rate * dt_s
                targets[rid] = off + float(np.clip(i * spacing - off, -step, step))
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

    def _line_speed(self, dt_s: float, closing_limits: Sequence[float]) -> float:
        """The leader's reference speed: V_cmd, or lower while robots behind close a gap.

        A gap (a lost robot, a rejoined one closing up) closes at the offsets' slew rate
        (``spacing_rate_mps``, at least ``close_rate_mps``): the line slows to leave the closing
        robots that much speed above it plus ``close_reserve_mps`` to catch up their own
        tracking errors. The speed changes at ``line_accel_mps2`` at most (no jump).
        ``close_rate_mps = 0``: the line never slows.
        """
        v_cmd = self.v_cmd_mps
        target = v_cmd
        if closing_limits and self.cfg.close_rate_mps > 0.0:
            rate = self.cfg.propagation.spacing_rate_mps
            room = min(closing_limits) - rate - self.cfg.close_reserve_mps
            target = min(v_cmd, max(0.0, room))
        if self._v_line is None and target >= v_cmd:
            return v_cmd  # not waiting: teleop speed changes apply as they come
        prev = v_cmd if self._v_line is None else self._v_line
        step = self.cfg.line_accel_mps2 * dt_s
        v = min(v_cmd, prev + float(np.clip(target - prev, -step, step)))
        # Back at V_cmd (or stopped by teleop): no longer waiting.
        self._v_line = None if v >= v_cmd or v_cmd == 0.0 else v
        return v

    def _line_speed_now(self) -> float:
        return self.v_cmd_mps if self._v_line is None else self._v_line

    def _speed_limits_ahead(self) -> list[float]:
        """Per robot of the line: the fastest it can drive on the path just ahead of it."""
        order = self._prop.order
        if not order:
            return []
        ahead = np.linspace(0.0, _CLOSE_LOOKAHEAD_M, 11)
        s = np.array(self._prop.s_ref_m)[:, None] + ahead[None, :]
        kappa = np.max(np.abs(self._path.curvature(s)), axis=1)
        return [
            self.cfg.speed_limit_mps(rid, float(k)) for rid, k in zip(order, kappa, strict=True)
        ]

    def _hold(self) -> list[RobotReference]:
        """Estop: every reference at the robot's measured s, at rest.

        The propagation state follows the held references (offsets from the measured gaps, via
        reorder), so after release the references start where the robots are, without a jump.
        """
        order = self._prop.order
        if not order:
            return []
        s_hold = self._path.clip_s([self._s_meas[rid] for rid in order])
        held = replace(
            self._prop,
            s_ref_m=tuple(float(v) for v in s_hold),
            u_ref_mps=tuple(0.0 for _ in order),
        )
        self._prop = reorder(held, order, self._s_meas)
        pts = self._path.evaluate(s_hold)
        return [
            RobotReference(
                robot_id=rid,
                index=i,
                s_m=float(s_hold[i]),
                x_m=float(pts.x_m[i]),
                y_m=float(pts.y_m[i]),
                theta_rad=float(pts.theta_rad[i]),
                kappa_per_m=float(pts.kappa_per_m[i]),
                u_mps=0.0,
                omega_radps=0.0,
                guarded=False,
            )
            for i, rid in enumerate(order)
        ]

    def _keep_ahead(self) -> None:
        if not self._order:
            return
        s_lead = self._prop.s_ref_m[0]
        for _ in range(_MAX_STRAIGHT_EXTENSIONS):
            if self._path.s_end_m - s_lead >= self.cfg.keep_ahead_m:
                return
            self._path = extend_straight(self._path, self.cfg.goal_m)

    def _prune(self) -> None:
        if not self._order:
            return
        s_tail = min(min(self._prop.s_ref_m), min(self._s_meas[rid] for rid in self._order))
        pruned = self._path.pruned(s_tail - self.cfg.prune_behind_m)
        if len(pruned.segments) != len(self._path.segments):
            self._path = pruned

    def _describe_path(self) -> str:
        p = self._path
        return (
            f"path {self._path_id}: s {p.s_start_m:.3f}..{p.s_end_m:.3f} m, "
            f"{len(p.segments)} segments"
        )

    def _drop(self, reason: str) -> None:
        self._dropped[reason] = self._dropped.get(reason, 0) + 1
