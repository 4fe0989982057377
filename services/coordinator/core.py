"""The coordinator's logic without Zenoh: the shared path, the roster, reference propagation, the
teleop queue and the estop latch.

The loop feeds it decoded messages (``on_pose``, ``on_teleop``) and, on every ``Tick``, calls
``on_tick``, which returns everything to publish and log for that tick (:class:`TickOutput`). All
times are simulation time taken from message stamps, so a lockstep run is deterministic.

Per tick, in this order: apply the teleop commands that are due (stamp <= tick stamp, in arrival
order), project every robot's latest measured pose onto the path, propagate the references (or hold
them under estop), keep road ahead of the leader's reference, prune segments far behind the tail.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, cast

import numpy as np

from conga.messages import (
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
    Mode,
    PropagationConfig,
    PropagationState,
    RobotReference,
    initial_state,
    propagate,
    reorder,
)
from conga.replan import Method, extend, extend_straight
from conga.scenario import Scenario, initial_path

log = logging.getLogger(__name__)

_NS_PER_S = 1_000_000_000
_MAX_DISPLAY_SAMPLES = 2000
_MAX_STRAIGHT_EXTENSIONS = 16  # per tick; one is enough unless goal_m < keep_ahead_m


class CoordinatorError(ValueError):
    """A coordinator configuration or request that cannot be carried out."""


@dataclass(frozen=True, kw_only=True)
class CoordinatorConfig:
    """Everything the coordinator needs from the scenario, plus its own tuning."""

    robot_ids: tuple[str, ...]
    propagation: PropagationConfig
    speed_mps: float
    replan: Method = "bspline"
    goal_m: float = 2.0
    bend_m: float = 1.0
    keep_ahead_m: float = 1.0
    prune_behind_m: float = 2.0
    window_m: float = 0.5
    republish_s: float = 1.0
    sample_step_m: float = 0.05

    def __post_init__(self) -> None:
        if not self.robot_ids:
            raise CoordinatorError("robot_ids: need at least one robot (the first one leads)")
        if len(set(self.robot_ids)) != len(self.robot_ids):
            raise CoordinatorError(f"robot_ids: duplicates in {list(self.robot_ids)}")
        if not (math.isfinite(self.speed_mps) and self.speed_mps >= 0.0):
            raise CoordinatorError(f"speed_mps: must be finite and >= 0, got {self.speed_mps}")
        for name in (
            "goal_m",
            "bend_m",
            "keep_ahead_m",
            "prune_behind_m",
            "window_m",
            "republish_s",
            "sample_step_m",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise CoordinatorError(f"{name}: must be positive and finite, got {value}")
        if self.bend_m > self.goal_m:
            raise CoordinatorError(f"bend_m: must be <= goal_m ({self.goal_m}), got {self.bend_m}")

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> CoordinatorConfig:
        fleet = scenario.fleet
        return cls(
            robot_ids=scenario.robot_ids,
            propagation=PropagationConfig(
                spacing_m=fleet.spacing_m,
                mode=cast(Mode, fleet.propagation),
                d_min_m=fleet.d_min_m,
                lead_max_m=fleet.lead_max_m,
            ),
            speed_mps=fleet.speed_mps,
            replan=cast(Method, scenario.path.replan),
            goal_m=scenario.path.goal_m,
            bend_m=scenario.path.bend_m,
        )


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


class CoordinatorCore:
    """Path, roster, propagation state, V_cmd, teleop queue and estop latch of one fleet."""

    def __init__(self, cfg: CoordinatorConfig, path: Path, s_leader_m: float) -> None:
        self.cfg = cfg
        self._path = path
        self._path_id = 0
        self._path_cache: dict[str, Any] = {}
        self._known = frozenset(cfg.robot_ids)
        start = initial_state(cfg.robot_ids, s_leader_m, cfg.propagation)
        self._prop = PropagationState(order=(), s_ref_m=(), offset_m=(), u_ref_mps=())
        self._s_meas: dict[str, float] = dict(zip(start.order, start.s_ref_m, strict=True))
        self._poses: dict[str, Pose] = {}
        self._order: tuple[str, ...] = ()
        self._states: dict[str, RobotState] = {}
        self._speed_mps = cfg.speed_mps
        self._stopped = False
        self._estop = False
        self._queue: deque[TeleopCommand] = deque()
        self._last_tick: int | None = None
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
        self.set_order(cfg.robot_ids)

    @classmethod
    def from_scenario(
        cls, scenario: Scenario, cfg: CoordinatorConfig | None = None
    ) -> CoordinatorCore:
        path, s_leader = initial_path(scenario)
        return cls(cfg or CoordinatorConfig.from_scenario(scenario), path, s_leader)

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
    def dropped(self) -> Mapping[str, int]:
        """Inputs dropped so far, by reason (unknown_robot, old_pose, old_tick, replan_failed)."""
        return dict(self._dropped)

    @property
    def pending_teleop(self) -> int:
        return len(self._queue)

    # --- membership --------------------------------------------------------------------------------

    def set_order(self, order: Sequence[str]) -> None:
        """The one place the line order changes (start-up now; liveliness later).

        References of robots that stay do not jump (:func:`conga.propagation.reorder`); robots of
        the scenario that are not in ``order`` are marked lost.
        """
        ids = tuple(order)
        unknown = [rid for rid in ids if rid not in self._known]
        if unknown:
            known = ", ".join(self.cfg.robot_ids)
            raise CoordinatorError(f"robot ids {unknown} are not in the scenario; known: {known}")
        if ids == self._order:
            return
        try:
            self._prop = reorder(self._prop, ids, self._s_meas)
        except ValueError as exc:
            raise CoordinatorError(f"cannot reorder to {list(ids)}: {exc}") from exc
        self._order = ids
        self._update_states()

    def _update_states(self) -> None:
        states: dict[str, RobotState] = {rid: RobotState.LOST for rid in self.cfg.robot_ids}
        for i, rid in enumerate(self._order):
            if self._estop:
                states[rid] = RobotState.HOLD
            else:
                states[rid] = RobotState.LEADER if i == 0 else RobotState.FOLLOWER
        if states != self._states:
            self._states = states
            self._roster_dirty = True
            text = " ".join(f"{rid}:{states[rid]}" for rid in self._order) or "empty"
            self._events.append(Event(category="roster", text=text))

    # --- inputs --------------------------------------------------------------------------------

    def on_pose(self, pose: Pose) -> bool:
        """Keep the newest measured pose of a known robot; False (and counted) if dropped."""
        if pose.robot_id not in self._known:
            self._drop("unknown_robot")
            return False
        last = self._poses.get(pose.robot_id)
        if last is not None and pose.tick < last.tick:
            self._drop("old_pose")
            return False
        self._poses[pose.robot_id] = pose
        return True

    def on_teleop(self, cmd: TeleopCommand) -> None:
        """Queue a command; it is applied at the first tick whose stamp is >= its ``stamp_ns``."""
        self._queue.append(cmd)

    def on_tick(self, tick: Tick) -> TickOutput | None:
        """Compute this tick's references; None (and counted) for a tick not newer than the last."""
        if self._last_tick is not None and tick.tick <= self._last_tick:
            self._drop("old_tick")
            return None
        steps = 1 if self._last_tick is None else tick.tick - self._last_tick
        dt_s = steps * tick.dt_ns / _NS_PER_S
        self._last_tick = tick.tick
        self._now_ns = tick.stamp_ns
        path_before = self._path
        self._apply_due_teleop(tick.stamp_ns)
        self._project()
        refs = self._hold() if self._estop else self._propagate(dt_s)
        self._keep_ahead()
        self._prune()
        if self._path is not path_before:
            self._path_id += 1
            self._path_dirty = True
            self._path_cache = {}
            self._events.append(Event(category="path", text=self._describe_path()))
        events, self._events = tuple(self._events), []
        path_changed, roster_changed = self._path_dirty, self._roster_dirty
        return TickOutput(
            tick=tick.tick,
            stamp_ns=tick.stamp_ns,
            references=tuple(self._reference(r, tick) for r in refs),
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

    def _reference(self, r: RobotReference, tick: Tick) -> Reference:
        seq = self._ref_seq[r.robot_id] = self._ref_seq.get(r.robot_id, 0) + 1
        pose = self._poses.get(r.robot_id)
        role = Role.HOLD if self._estop else (Role.LEADER if r.index == 0 else Role.FOLLOWER)
        return Reference(
            seq=seq,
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
        elif kind is TeleopKind.STOP:
            self._stopped = True
        elif kind is TeleopKind.RESUME:
            self._stopped = False
        elif kind is TeleopKind.ESTOP or kind is TeleopKind.RELEASE:
            self._estop = kind is TeleopKind.ESTOP
        self._events.append(Event(category="teleop", text=text))
        if self._estop != estop_before:
            self._update_states()

    def _turn(self, turn_rad: float) -> None:
        s_from = self._prop.s_ref_m[0] if self._order else self._path.s_end_m
        self._path = extend(
            self._path,
            s_from,
            turn_rad,
            self.cfg.goal_m,
            method=self.cfg.replan,
            bend_m=self.cfg.bend_m,
        )

    def _project(self) -> None:
        ids = [rid for rid in self._order if rid in self._poses]
        if not ids:
            return
        points = np.array([(self._poses[rid].x_m, self._poses[rid].y_m) for rid in ids])
        s = self._path.project_many(
            points,
            s_guess_m=np.array([self._s_meas[rid] for rid in ids]),
            window_m=self.cfg.window_m,
        )
        self._s_meas.update(zip(ids, (float(v) for v in s), strict=True))

    def _propagate(self, dt_s: float) -> list[RobotReference]:
        self._prop, refs = propagate(
            self._prop,
            self._path,
            self._s_meas,
            v_cmd_mps=self.v_cmd_mps,
            dt_s=dt_s,
            cfg=self.cfg.propagation,
        )
        return refs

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
