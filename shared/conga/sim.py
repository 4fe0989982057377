"""In-process closed-loop fleet simulation: propagation + tracking laws + unicycle kinematics.

Deterministic, no processes, no Zenoh. Used by the closed-loop tests, the kinematic demo and the
"distributed vs in-process" benchmark. Robots can be stalled (their wheels blocked) and can have a
first-order actuator lag (a quadruped-like follower).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from conga.control import (
    GAINS,
    TURTLEBOT3_LIMITS,
    ZERO,
    Command,
    Gains,
    Limits,
    Pose2D,
    RefState,
    get_law,
    select_frame,
)
from conga.kinematics import lag_step, unicycle_step
from conga.path import FloatArray, Path
from conga.propagation import PropagationConfig, initial_state, propagate
from conga.replan import Method, extend, extend_straight


@dataclass(frozen=True, kw_only=True)
class SimRobot:
    robot_id: str
    gains: Gains = GAINS["turtlebot3"]
    limits: Limits = TURTLEBOT3_LIMITS
    law: str = "paper"
    frame_change: bool = True
    frame_step_rad: float = math.pi / 4
    frame_switch_rad: float = math.pi / 3
    actuator_tau_s: float = 0.0


@dataclass(frozen=True, kw_only=True)
class Stall:
    robot_id: str
    t_start_s: float
    duration_s: float


@dataclass(frozen=True, kw_only=True)
class Turn:
    t_s: float
    turn_rad: float


@dataclass(frozen=True, kw_only=True)
class SpeedChange:
    t_s: float
    speed_mps: float


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    duration_s: float
    v_cmd_mps: float = 0.18
    dt_s: float = 1.0 / 120.0
    propagation: PropagationConfig = field(default_factory=lambda: PropagationConfig(spacing_m=1.0))
    goal_m: float = 2.0
    bend_m: float | None = None
    method: Method = "bspline"
    keep_ahead_m: float = 1.0
    projection_window_m: float = 0.5


@dataclass(frozen=True, kw_only=True)
class SimResult:
    """Time series, one row per step; per-robot arrays are ``(steps, robots)`` in fleet order."""

    robot_ids: tuple[str, ...]
    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    theta_rad: FloatArray
    ref_x_m: FloatArray
    ref_y_m: FloatArray
    ref_theta_rad: FloatArray
    s_measured_m: FloatArray
    u_mps: FloatArray
    omega_radps: FloatArray
    path: Path
    event_times_s: tuple[float, ...]

    @property
    def pos_err_m(self) -> FloatArray:
        out: FloatArray = np.hypot(self.x_m - self.ref_x_m, self.y_m - self.ref_y_m)
        return out

    @property
    def heading_err_rad(self) -> FloatArray:
        out: FloatArray = np.abs(
            (self.theta_rad - self.ref_theta_rad + np.pi) % (2 * np.pi) - np.pi
        )
        return out

    @property
    def gaps_m(self) -> FloatArray:
        """Arc-length gap from each robot to the one ahead, ``(steps, robots - 1)``."""
        out: FloatArray = self.s_measured_m[:, :-1] - self.s_measured_m[:, 1:]
        return out

    @property
    def separation_m(self) -> FloatArray:
        """Euclidean distance from each robot to the one ahead, ``(steps, robots - 1)``."""
        out: FloatArray = np.hypot(
            self.x_m[:, :-1] - self.x_m[:, 1:], self.y_m[:, :-1] - self.y_m[:, 1:]
        )
        return out


def run(
    path: Path,
    robots: Sequence[SimRobot],
    cfg: SimConfig,
    *,
    s_leader0_m: float | None = None,
    events: Sequence[Turn | SpeedChange] = (),
    stalls: Sequence[Stall] = (),
    initial_offset: Sequence[tuple[float, float, float]] | None = None,
) -> SimResult:
    """Simulate the fleet; robots start on their references (plus ``initial_offset`` if given)."""
    ids = tuple(r.robot_id for r in robots)
    prop = cfg.propagation
    s_lead = (
        path.s_start_m + (len(ids) - 1) * prop.spacing_m if s_leader0_m is None else s_leader0_m
    )
    state = initial_state(ids, s_lead, prop)
    start = path.evaluate(np.array(state.s_ref_m))
    poses = [
        Pose2D(
            x_m=float(start.x_m[i]), y_m=float(start.y_m[i]), theta_rad=float(start.theta_rad[i])
        )
        for i in range(len(ids))
    ]
    if initial_offset is not None:
        poses = [
            Pose2D(x_m=p.x_m + o[0], y_m=p.y_m + o[1], theta_rad=p.theta_rad + o[2])
            for p, o in zip(poses, initial_offset, strict=True)
        ]
    s_meas = dict(zip(ids, state.s_ref_m, strict=True))
    frames = [select_frame(float(th), 0.0) for th in start.theta_rad]
    actual = [ZERO for _ in ids]
    laws = [get_law(r.law) for r in robots]
    pending = sorted(events, key=lambda e: e.t_s)
    v_cmd = cfg.v_cmd_mps
    steps = round(cfg.duration_s / cfg.dt_s)
    rec = {
        k: np.empty((steps, len(ids))) for k in ("x", "y", "th", "rx", "ry", "rth", "s", "u", "w")
    }
    t_axis: FloatArray = np.arange(steps, dtype=float) * cfg.dt_s
    for k in range(steps):
        t = k * cfg.dt_s
        while pending and pending[0].t_s <= t:
            ev = pending.pop(0)
            if isinstance(ev, Turn):
                path = extend(
                    path,
                    state.s_ref_m[0],
                    ev.turn_rad,
                    cfg.goal_m,
                    method=cfg.method,
                    bend_m=cfg.bend_m,
                )
            else:
                v_cmd = ev.speed_mps
        if path.s_end_m - state.s_ref_m[0] < cfg.keep_ahead_m:
            path = extend_straight(path, cfg.goal_m)
        projected = path.project_many(
            [(p.x_m, p.y_m) for p in poses],
            s_guess_m=[s_meas[rid] for rid in ids],
            window_m=cfg.projection_window_m,
        )
        s_meas = dict(zip(ids, (float(v) for v in projected), strict=True))
        state, refs = propagate(state, path, s_meas, v_cmd_mps=v_cmd, dt_s=cfg.dt_s, cfg=prop)
        for i, (robot, ref) in enumerate(zip(robots, refs, strict=True)):
            rs = RefState(
                x_m=ref.x_m,
                y_m=ref.y_m,
                theta_rad=ref.theta_rad,
                u_mps=ref.u_mps,
                omega_radps=ref.omega_radps,
            )
            if robot.law == "paper" and robot.frame_change:
                frames[i] = select_frame(
                    ref.theta_rad,
                    frames[i],
                    step_rad=robot.frame_step_rad,
                    switch_rad=robot.frame_switch_rad,
                )
            frame = frames[i] if robot.frame_change else 0.0
            out = laws[i](poses[i], rs, robot.gains, robot.limits, frame_rad=frame)
            actual[i] = lag_step(actual[i], out.sent, robot.actuator_tau_s, cfg.dt_s)
            moving = actual[i]
            if any(
                st.robot_id == robot.robot_id and st.t_start_s <= t < st.t_start_s + st.duration_s
                for st in stalls
            ):
                moving = Command(u_mps=0.0, omega_radps=0.0)
            row = (
                poses[i].x_m,
                poses[i].y_m,
                poses[i].theta_rad,
                ref.x_m,
                ref.y_m,
                ref.theta_rad,
                s_meas[robot.robot_id],
                out.sent.u_mps,
                out.sent.omega_radps,
            )
            for key, value in zip(rec, row, strict=True):
                rec[key][k, i] = value
            poses[i] = unicycle_step(poses[i], moving, cfg.dt_s)
    return SimResult(
        robot_ids=ids,
        t_s=t_axis,
        x_m=rec["x"],
        y_m=rec["y"],
        theta_rad=rec["th"],
        ref_x_m=rec["rx"],
        ref_y_m=rec["ry"],
        ref_theta_rad=rec["rth"],
        s_measured_m=rec["s"],
        u_mps=rec["u"],
        omega_radps=rec["w"],
        path=path,
        event_times_s=tuple(e.t_s for e in sorted(events, key=lambda e: e.t_s)),
    )
