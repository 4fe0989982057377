"""The coordinator's settings: what it takes from the scenario, plus its own fault-handling tuning.

Fault timeouts are in simulation time. They are long on purpose: a robot whose pose is missing for
``pose_timeout_s`` (1 s: five times the agents' 0.2 s stale-pose watchdog) or that does not move for
``stuck_s`` (5 s) while its reference runs ``stuck_lead_m`` ahead is declared lost, so a short mocap
dropout or a 3 s stall is ridden out by the agents' own watchdogs and the predecessor guard.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import cast

from conga.control import Limits
from conga.kinds import kind
from conga.pose_filter import FilterConfig
from conga.propagation import Mode, PropagationConfig
from conga.replan import Method
from conga.scenario import Scenario

# A gap closes no faster than the slowest robot can catch up. Offsets slew at this share of the
# headroom above V_cmd; the rest lets a robot that fell behind its reference (curves slow a
# TurtleBot3: its wheel limit) catch up again.
_SPACING_RATE_MPS = (0.01, 0.1)  # bounds of the rate at which offsets slew to a new spacing
_HEADROOM_SHARE = 0.7
# A standing robot's median position (15 poses) scatters by ~0.3 sigma of the mocap noise.
_WIDEN_TOL_M = 0.03
_WIDEN_NOISE_SHARE = 0.8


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
    status_period_s: float = 0.1
    """How often (frame time) the coordinator publishes its CoordinatorStatus."""
    sample_step_m: float = 0.05
    # --- membership (sim time) ---
    pose_timeout_s: float = 1.0
    stuck_s: float = 5.0
    stuck_lead_m: float = 0.3
    stuck_move_m: float = 0.05
    join_tol_m: float = 0.1
    join_hold_s: float = 0.5
    """A joining robot becomes a follower once within ``join_tol_m`` of its reference this long."""
    # --- obstacles and detours ---
    clearance_m: float = 0.5
    track_margin_m: float = 0.05
    """Detours are planned this much wider than ``clearance_m``: robots cut curves a little."""
    widen_tol_m: float = 0.03
    """A lost robot measured this far outside its obstacle capsule stretches it (mocap noise)."""
    coast_s: float = 0.7
    """How long a lost robot may keep rolling (firmware dead-man 0.5 s plus braking)."""
    approach_m: float = 1.5
    standoff_m: float = 1.0
    """While no detour fits, robots behind a lost one stop advancing this far (arc length) before it
    (never closer than the predecessor guard), so there is room to leave the path when one does."""
    max_curvature_per_m: float = 6.0
    detour_margin_m: float = 0.05
    detour_retry_s: float = 0.25
    # --- restart ---
    restore_timeout_s: float = 2.0
    """Wall time a (re)starting coordinator waits for the agents' state answers."""
    restore_tol_m: float = 0.5
    """A stored reference further than this from where its robot is measured is not resumed."""
    bounds_m: tuple[float, float, float, float] = (-1.0e4, -1.0e4, 1.0e4, 1.0e4)
    """The site (x_min, y_min, x_max, y_max): a body measured outside it is not a measurement."""
    # --- closing a gap ---
    close_rate_mps: float = 0.08
    """How fast a gap (a lost robot) closes: ``from_scenario`` makes the offsets' slew rate
    (``propagation.spacing_rate_mps``) at least this, and while a gap is open the leader slows so
    the closing robots have that rate plus ``close_reserve_mps`` above the line. 0: the line never
    slows; gaps close with the speed the robots have spare above V_cmd (~0.03 m/s for TurtleBot3s
    at 0.18 m/s)."""
    close_reserve_mps: float = 0.03
    """Speed a closing robot keeps in reserve to catch up its own tracking error."""
    line_accel_mps2: float = 0.1
    """How fast the line's speed changes when it slows for a gap and speeds up again."""
    limits: Mapping[str, Limits] = field(default_factory=dict)
    """Each robot's speed limits (by kind), for how fast it can close a gap in a bend."""
    pose_filter: FilterConfig = field(default_factory=FilterConfig)
    """How the coordinator filters each robot's measured pose with its odometry before it
    projects it onto the path (the agents' filter for the scenario's localisation noise). The
    optical default trusts every measurement: the coordinator projects the poses as they come."""

    @property
    def filters_poses(self) -> bool:
        f = self.pose_filter
        return f.position_tau_s > 0.0 or f.heading_tau_s > 0.0

    def speed_limit_mps(self, robot_id: str, kappa_per_m: float) -> float:
        """The fastest a robot can drive on a path of curvature ``kappa`` (inf: unknown kind)."""
        lim = self.limits.get(robot_id)
        if lim is None:
            return math.inf
        u = lim.u_max_mps
        k = abs(kappa_per_m)
        if lim.wheel_separation_m is not None:
            u = min(u, lim.u_max_mps / (1.0 + 0.5 * lim.wheel_separation_m * k))
        return min(u, lim.omega_max_radps / k) if k > 1e-9 else u

    def __post_init__(self) -> None:
        if not self.robot_ids:
            raise CoordinatorError("robot_ids: need at least one robot (the first one leads)")
        if len(set(self.robot_ids)) != len(self.robot_ids):
            raise CoordinatorError(f"robot_ids: duplicates in {list(self.robot_ids)}")
        if not (math.isfinite(self.speed_mps) and self.speed_mps >= 0.0):
            raise CoordinatorError(f"speed_mps: must be finite and >= 0, got {self.speed_mps}")
        skip = {
            "robot_ids",
            "propagation",
            "speed_mps",
            "replan",
            "limits",
            "close_rate_mps",
            "pose_filter",
            "bounds_m",
        }
        if not (math.isfinite(self.close_rate_mps) and self.close_rate_mps >= 0.0):
            raise CoordinatorError(
                f"close_rate_mps: must be finite and >= 0, got {self.close_rate_mps}"
            )
        for f in fields(self):
            if f.name in skip:
                continue
            value = getattr(self, f.name)
            if not (math.isfinite(value) and value > 0.0):
                raise CoordinatorError(f"{f.name}: must be positive and finite, got {value}")
        x0, y0, x1, y1 = self.bounds_m
        if not (x0 < x1 and y0 < y1) or not all(math.isfinite(v) for v in self.bounds_m):
            raise CoordinatorError(
                f"bounds_m: need finite x_min < x_max, y_min < y_max, got {self.bounds_m}"
            )
        if self.bend_m > self.goal_m:
            raise CoordinatorError(f"bend_m: must be <= goal_m ({self.goal_m}), got {self.bend_m}")

    @classmethod
    def from_scenario(cls, scenario: Scenario) -> CoordinatorConfig:
        fleet = scenario.fleet
        top = min(kind(r.kind).max_speed_mps for r in scenario.robots)
        lo, hi = _SPACING_RATE_MPS
        rate = max(
            fleet.close_rate_mps, min(hi, max(lo, _HEADROOM_SHARE * (top - fleet.speed_mps)))
        )
        return cls(
            robot_ids=scenario.robot_ids,
            propagation=PropagationConfig(
                spacing_m=fleet.spacing_m,
                mode=cast(Mode, fleet.propagation),
                d_min_m=fleet.d_min_m,
                lead_max_m=fleet.lead_max_m,
                spacing_rate_mps=rate,
                lead_waits=True,
            ),
            speed_mps=fleet.speed_mps,
            replan=cast(Method, scenario.path.replan),
            goal_m=scenario.path.goal_m,
            bend_m=scenario.path.bend_m,
            clearance_m=fleet.clearance_m,
            close_rate_mps=fleet.close_rate_mps,
            widen_tol_m=_WIDEN_TOL_M + _WIDEN_NOISE_SHARE * scenario.mocap.noise_std_m,
            limits={r.robot_id: kind(r.kind).limits for r in scenario.robots},
            pose_filter=FilterConfig.for_noise(scenario.mocap.noise_std_m),
            bounds_m=scenario.site.bounds_m,
        )
