"""How fast the line goes: V_cmd, slower while a gap closes; and the estop hold.

A gap (a lost robot, a rejoined one closing up) closes at the offsets' slew rate
(``spacing_rate_mps``, at least ``close_rate_mps``): the line slows to leave the closing robots that
much speed above it plus ``close_reserve_mps`` to catch up their own tracking errors. The speed
changes at ``line_accel_mps2`` at most (no jump). ``close_rate_mps = 0``: the line never slows.

Elsewhere a gap closes only as fast as the path just ahead lets the robot go faster than the line
(a TurtleBot3's wheel limit: u <= 0.22 / (1 + 0.08 |kappa|)), else it falls behind; a joining
robot keeps the gap it joined with until it follows.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from dataclasses import replace

import numpy as np

from conga.coordinator.config import CoordinatorConfig
from conga.path import Path
from conga.propagation import PropagationState, RobotReference, reorder

_CLOSE_LOOKAHEAD_M = 0.5  # offsets stop slewing when the path this far ahead bends tightly
_CLOSE_MARGIN_MPS = 0.005
CLOSE_TOL_M = 0.02
"""A follower this much further back than its place makes the line wait."""


class LinePace:
    """The leader's reference speed over time (the line waits for gaps to close)."""

    def __init__(self, cfg: CoordinatorConfig) -> None:
        self._cfg = cfg
        self.waiting_mps: float | None = None
        """The leader's reference speed while the line waits for a gap (None: not waiting)."""

    def now(self, v_cmd_mps: float) -> float:
        return v_cmd_mps if self.waiting_mps is None else self.waiting_mps

    def targets(
        self,
        prop: PropagationState,
        path: Path,
        *,
        joining: Collection[str],
        v_cmd_mps: float,
        dt_s: float,
    ) -> tuple[float, dict[str, float]]:
        """This step's line speed and the offsets the robots slew to (only those that differ
        from the default ``index * spacing``)."""
        cfg = self._cfg
        spacing, targets = cfg.propagation.spacing_m, {}
        order, offsets = prop.order, prop.offset_m
        # Only a robot away from its place needs its speed limit (the curvature ahead of it).
        resting = all(off == i * spacing for i, off in enumerate(offsets))
        limits = [math.inf] * len(order) if resting else self._limits_ahead(prop, path)
        closing = [
            i
            for i in range(1, len(order))
            if order[i] not in joining and offsets[i] - i * spacing > CLOSE_TOL_M
        ]
        # The line waits for the closing robots' straight-road speed; a bend they are in only
        # slows their closing for a while (the clamp below), not the whole line.
        v_line = self._speed(dt_s, v_cmd_mps, [cfg.speed_limit_mps(order[i], 0.0) for i in closing])
        for i, (rid, off, top) in enumerate(zip(order, offsets, limits, strict=True)):
            rate = max(0.0, top - v_line - _CLOSE_MARGIN_MPS)
            if rid in joining:
                targets[rid] = off
            elif rate < cfg.propagation.spacing_rate_mps:
                step = rate * dt_s
                targets[rid] = off + float(np.clip(i * spacing - off, -step, step))
        return v_line, targets

    def _speed(self, dt_s: float, v_cmd: float, closing_limits: Sequence[float]) -> float:
        cfg = self._cfg
        target = v_cmd
        if closing_limits and cfg.close_rate_mps > 0.0:
            rate = cfg.propagation.spacing_rate_mps
            room = min(closing_limits) - rate - cfg.close_reserve_mps
            target = min(v_cmd, max(0.0, room))
        if self.waiting_mps is None and target >= v_cmd:
            return v_cmd  # not waiting: teleop speed changes apply as they come
        prev = v_cmd if self.waiting_mps is None else self.waiting_mps
        step = cfg.line_accel_mps2 * dt_s
        v = min(v_cmd, prev + float(np.clip(target - prev, -step, step)))
        # Back at V_cmd (or stopped by teleop): no longer waiting.
        self.waiting_mps = None if v >= v_cmd or v_cmd == 0.0 else v
        return v

    def _limits_ahead(self, prop: PropagationState, path: Path) -> list[float]:
        """Per robot of the line: the fastest it can drive on the path just ahead of it."""
        order = prop.order
        if not order:
            return []
        ahead = np.linspace(0.0, _CLOSE_LOOKAHEAD_M, 11)
        s = np.array(prop.s_ref_m)[:, None] + ahead[None, :]
        kappa = np.max(np.abs(path.curvature(s)), axis=1)
        return [
            self._cfg.speed_limit_mps(rid, float(k)) for rid, k in zip(order, kappa, strict=True)
        ]


def estop_hold(
    prop: PropagationState, path: Path, s_measured: Mapping[str, float]
) -> tuple[PropagationState, list[RobotReference]]:
    """Estop: every reference at the robot's measured s, at rest.

    The propagation state follows the held references (offsets from the measured gaps, via
    reorder), so after release the references start where the robots are, without a jump.
    """
    order = prop.order
    if not order:
        return prop, []
    s_hold = path.clip_s([s_measured[rid] for rid in order])
    held = replace(
        prop, s_ref_m=tuple(float(v) for v in s_hold), u_ref_mps=tuple(0.0 for _ in order)
    )
    pts = path.evaluate(s_hold)
    refs = [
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
    return reorder(held, order, s_measured), refs
