"""The shared path, frame by frame: where the robots are on it, turns, lost robots in the way
(detours, caps: :mod:`.obstacles`), road kept ahead of the leader and the part far behind the
tail pruned."""

from __future__ import annotations

import logging
from collections.abc import Mapping

import numpy as np

from conga import events
from conga.coordinator.state import CoreState
from conga.propagation import shifted
from conga.replan import extend, extend_straight

log = logging.getLogger(__name__)

_MAX_STRAIGHT_EXTENSIONS = 16  # per frame; one is enough unless goal_m < keep_ahead_m


class RouteSteps(CoreState):
    def _turn(self, turn_rad: float) -> None:
        if self._prop.order:
            s_from = self._prop.s_ref_m[0]
        elif self._order and self._order[0] in self._s_meas:
            s_from = self._s_meas[self._order[0]]  # resumed, before its first frame: the stored one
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
            self._events.append(events.obstacle(ev.robot_id, ev.x_m, ev.y_m, ev.action))
        self._capped = frozenset(result.caps_m)
        return result.caps_m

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
