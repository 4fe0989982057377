"""Lost robots as obstacles: where they are, whether the path runs into them, detours and guards.

Each frame, for every lost (or waiting) robot: its capsule (where it was when lost, to where it will
have coasted to a stop, widened if the measured robot rolls further) is located on the path; if the
path passes closer than ``clearance_m`` and a robot of the line still has to pass it, a detour is
planned (:func:`conga.detour.plan_detour`) in the room between the robots behind and the robots
ahead, and spliced in. If none fits yet, the robots behind get a cap on their references: they stop
``standoff_m`` before the obstacle (never closer than the predecessor guard), and planning is
retried every ``detour_retry_s`` as the robots ahead make room. See :mod:`conga.detour` for why a
detour rather than a stop.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from conga.coordinator.config import CoordinatorConfig
from conga.detour import Detour, DetourError, Obstacle, blocks, plan_detour
from conga.path import Path
from conga.replan import extend_straight

log = logging.getLogger(__name__)

DETOUR = "detour"
_LOG_EVERY = 40  # failed detour plans between two log lines (10 s at the default retry)
_CLUSTER_GAP_M = 0.2
HOLD = "hold"
_MAX_EXTENSIONS = 8


@dataclass
class Tracked:
    robot_id: str
    obstacle: Obstacle
    s_m: float | None = None
    holding: bool = False
    next_try_ns: int = 0
    blocking: bool = False
    checked: tuple[Path, Obstacle] | None = None
    """The path and capsule ``s_m`` and ``blocking`` were computed for (skip when unchanged)."""
    failed: int = 0
    """Detour plans that failed since the last one found (the log says the first, then every
    ``_LOG_EVERY``-th: the planner retries every ``detour_retry_s``)."""


@dataclass(frozen=True, kw_only=True)
class ObstacleEvent:
    robot_id: str
    x_m: float
    y_m: float
    action: str


@dataclass(kw_only=True)
class StepResult:
    path: Path
    splices: list[Detour] = field(default_factory=list)
    caps_m: dict[str, float] = field(default_factory=dict)
    events: list[ObstacleEvent] = field(default_factory=list)


class Obstacles:
    """The obstacles of one fleet, keyed by the lost robot's id."""

    def __init__(self, cfg: CoordinatorConfig) -> None:
        self.cfg = cfg
        self._tracked: dict[str, Tracked] = {}

    def __contains__(self, robot_id: object) -> bool:
        return robot_id in self._tracked

    def __len__(self) -> int:
        return len(self._tracked)

    def add(
        self, robot_id: str, xy: Sequence[float], velocity_xy: Sequence[float] = (0.0, 0.0)
    ) -> Tracked:
        """A robot just lost at ``xy``, moving at ``velocity_xy``: it may roll ``coast_s`` more."""
        p = np.asarray(xy, dtype=float)
        end = p + np.asarray(velocity_xy, dtype=float) * self.cfg.coast_s
        obstacle = Obstacle(
            start_xy=(float(p[0]), float(p[1])), end_xy=(float(end[0]), float(end[1]))
        )
        tracked = self._tracked[robot_id] = Tracked(robot_id=robot_id, obstacle=obstacle)
        return tracked

    def remove(self, robot_id: str) -> None:
        self._tracked.pop(robot_id, None)

    def observe(self, robot_id: str, xy: Sequence[float]) -> None:
        """Where a lost robot stands now (a robust estimate): if it rolled out of its capsule by
        more than ``widen_tol_m``, the capsule is stretched to it."""
        tr = self._tracked.get(robot_id)
        if tr is None:
            return
        p = np.asarray(xy, dtype=float)
        if float(tr.obstacle.distance_m(p)[0]) > self.cfg.widen_tol_m:
            start = tr.obstacle.start_xy
            tr.obstacle = Obstacle(start_xy=start, end_xy=(float(p[0]), float(p[1])))

    def shift(self, s_from_m: float, shift_m: float) -> None:
        for tr in self._tracked.values():
            if tr.s_m is not None and tr.s_m >= s_from_m:
                tr.s_m += shift_m
            tr.checked = None

    def step(
        self,
        path: Path,
        *,
        order: Sequence[str],
        s_meas: dict[str, float],
        s_ref: Mapping[str, float],
        advance_m: float,
        guard_m: float,
        now_ns: int,
    ) -> StepResult:
        """Locate, plan and cap for one frame; ``s_meas`` is shifted in place by any splice."""
        out = StepResult(path=path)
        refs = dict(s_ref)
        for tr in self._tracked.values():
            s_o = self._check(out.path, tr)
            if not tr.blocking:
                tr.holding = False
                continue
            behind = [rid for rid in order if s_meas[rid] < s_o]
            if not behind:
                continue  # nobody has to pass it (it is behind the tail)
            if now_ns >= tr.next_try_ns:
                det = self._plan(out, tr, order, s_meas, refs, behind, advance_m)
                if det is not None:
                    self._apply(out, det, s_meas, refs)
                    out.events.append(self._event(tr, DETOUR))
                    tr.holding = False
                    continue
                tr.next_try_ns = now_ns + round(self.cfg.detour_retry_s * 1e9)
            if not tr.holding:
                tr.holding = True
                out.events.append(self._event(tr, HOLD))
            s_back = s_o - tr.obstacle.half_length_m
            for rid in behind:
                near = min(refs.get(rid, s_meas[rid]), s_back - guard_m)
                cap = max(s_back - self.cfg.standoff_m, near)
                out.caps_m[rid] = min(out.caps_m.get(rid, cap), cap)
        return out

    # --- one obstacle ---------------------------------------------------------------------------

    def _check(self, path: Path, tr: Tracked) -> float:
        """Where the obstacle is on ``path`` and whether the path runs into it (cached)."""
        if tr.checked is not None and tr.checked[0] is path and tr.checked[1] is tr.obstacle:
            assert tr.s_m is not None
            return tr.s_m
        mid = tr.obstacle.mid_xy
        if tr.s_m is None:
            tr.s_m = path.project(mid)
        else:
            window = self.cfg.window_m + tr.obstacle.half_length_m
            tr.s_m = path.project(mid, s_guess_m=tr.s_m, window_m=window)
        tr.blocking = blocks(
            path, tr.obstacle, s_obstacle_m=tr.s_m, clearance_m=self.cfg.clearance_m
        )
        tr.checked = (path, tr.obstacle)
        return tr.s_m

    def _plan(
        self,
        out: StepResult,
        tr: Tracked,
        order: Sequence[str],
        s_meas: Mapping[str, float],
        refs: Mapping[str, float],
        behind: Sequence[str],
        advance_m: float,
    ) -> Detour | None:
        cfg = self.cfg
        assert tr.s_m is not None
        s_o = tr.s_m
        margin = cfg.detour_margin_m
        # Robots lost close together: one detour round all of them (two overlapping detours
        # would undo each other).
        reach = 2.0 * (cfg.clearance_m + cfg.track_margin_m) + _CLUSTER_GAP_M
        near = [o.obstacle for o in self._tracked.values() if o is not tr and _gap(o, tr) < reach]
        target = Obstacle.spanning([tr.obstacle, *near]) if near else tr.obstacle
        s_min = max(max(s_meas[r], refs.get(r, s_meas[r]) + advance_m) for r in behind) + margin
        ahead = [r for r in order if s_meas[r] >= s_o]
        s_max = None
        if ahead:
            s_max = min(min(s_meas[r], refs.get(r, s_meas[r])) for r in ahead) - margin
        else:  # the lost robot led: make road to rejoin on
            need = s_o + tr.obstacle.half_length_m + cfg.approach_m
            for _ in range(_MAX_EXTENSIONS):
                if out.path.s_end_m >= need:
                    break
                out.path = extend_straight(out.path, cfg.goal_m)
        try:
            det = plan_detour(
                out.path,
                target,
                s_obstacle_m=s_o
                if not near
                else out.path.project(target.mid_xy, s_guess_m=s_o, window_m=reach + cfg.window_m),
                s_min_start_m=s_min,
                s_max_end_m=s_max,
                clearance_m=cfg.clearance_m + cfg.track_margin_m,
                approach_m=cfg.approach_m + target.half_length_m,
                max_curvature_per_m=cfg.max_curvature_per_m,
                also_clear=near,
            )
        except DetourError as exc:
            tr.failed += 1
            if tr.failed % _LOG_EVERY == 1:
                log.info(
                    "no detour round %s yet (%d tries; the line behind holds): %s",
                    tr.robot_id, tr.failed, exc,
                )  # fmt: skip
            return None
        if tr.failed:
            log.info("detour round %s found after %d failed tries", tr.robot_id, tr.failed)
            tr.failed = 0
        return det

    def _apply(
        self, out: StepResult, det: Detour, s_meas: dict[str, float], refs: dict[str, float]
    ) -> None:
        out.path = det.path
        out.splices.append(det)
        for d in (s_meas, refs):
            for rid, s in d.items():
                if s >= det.s_end_old_m:
                    d[rid] = s + det.shift_m
        self.shift(det.s_end_old_m, det.shift_m)
        for rid, cap in list(out.caps_m.items()):
            if cap >= det.s_end_old_m:
                out.caps_m[rid] = cap + det.shift_m

    @staticmethod
    def _event(tr: Tracked, action: str) -> ObstacleEvent:
        mid = tr.obstacle.mid_xy
        return ObstacleEvent(
            robot_id=tr.robot_id, x_m=float(mid[0]), y_m=float(mid[1]), action=action
        )


def _gap(a: Tracked, b: Tracked) -> float:
    """Distance between two capsules (their ends against each other's core segment)."""
    ends_a = np.array([a.obstacle.start_xy, a.obstacle.end_xy])
    ends_b = np.array([b.obstacle.start_xy, b.obstacle.end_xy])
    return min(
        float(np.min(b.obstacle.distance_m(ends_a))), float(np.min(a.obstacle.distance_m(ends_b)))
    )
