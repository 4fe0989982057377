"""In-process closed-loop fleet simulation: the real coordinator and agent cores over unicycle
kinematics.

Deterministic, no processes, no Zenoh. Each step is one localisation frame (every robot measured
exactly), the coordinator core's references for it (:class:`conga.coordinator.CoordinatorCore`),
each robot's agent core (:class:`conga.agent.AgentCore`) and one step of unicycle kinematics. Used
by the closed-loop tests, ``conga sim`` and the benchmarks. Robots can be stalled (their wheels
blocked) and can have a first-order actuator lag (a quadruped-like follower).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from conga.agent import AgentConfig, AgentCore
from conga.control import Command, Gains, Limits
from conga.coordinator import CoordinatorConfig, CoordinatorCore
from conga.geometry import Pose2D
from conga.kinds import TURTLEBOT3
from conga.kinematics import lag_step, unicycle_step
from conga.messages import BodyPose, Frame, TeleopCommand, TeleopKind
from conga.path import FloatArray, Path
from conga.propagation import PropagationConfig, initial_state
from conga.replan import Method

SOURCE = "kinematic"
_NS_PER_S = 1_000_000_000


@dataclass(frozen=True, kw_only=True)
class SimRobot:
    robot_id: str
    gains: Gains = TURTLEBOT3.gains
    limits: Limits = TURTLEBOT3.limits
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
    start = path.evaluate(np.array(initial_state(ids, s_lead, prop).s_ref_m))
    poses = [
        Pose2D(float(start.x_m[i]), float(start.y_m[i]), float(start.theta_rad[i]))
        for i in range(len(ids))
    ]
    if initial_offset is not None:
        poses = [
            Pose2D(p.x_m + o[0], p.y_m + o[1], p.theta_rad + o[2])
            for p, o in zip(poses, initial_offset, strict=True)
        ]
    coordinator = CoordinatorCore(_coordinator_config(ids, robots, cfg), path, s_lead)
    for rid in ids:
        coordinator.on_alive(rid, True)
    for i, ev in enumerate(sorted(events, key=lambda e: e.t_s)):
        coordinator.on_teleop(_teleop(i, ev))
    agents = [AgentCore(_agent_config(r)) for r in robots]
    actual = [Command(u_mps=0.0, omega_radps=0.0) for _ in ids]
    steps = round(cfg.duration_s / cfg.dt_s)
    rec = {
        k: np.empty((steps, len(ids))) for k in ("x", "y", "th", "rx", "ry", "rth", "s", "u", "w")
    }
    t_axis: FloatArray = np.arange(steps, dtype=float) * cfg.dt_s
    for k in range(steps):
        t = k * cfg.dt_s
        stamp_ns = round(t * _NS_PER_S)
        bodies = tuple(
            BodyPose(rid, p.x_m, p.y_m, p.theta_rad, True)
            for rid, p in zip(ids, poses, strict=True)
        )
        frame = Frame(
            seq=k,
            stamp_ns=stamp_ns,
            source=SOURCE,
            epoch=0,
            frame=k,
            sent_ns=stamp_ns,
            wall_ns=0,
            bodies=bodies,
        )
        out = coordinator.on_frame(frame)
        refs = {r.robot_id: r for r in out.references.refs}
        for i, (robot, agent) in enumerate(zip(robots, agents, strict=True)):
            ref = refs[robot.robot_id]
            cmd, _, _ = agent.on_frame(
                stamp_ns=stamp_ns,
                measured=bodies[i],
                reference=ref,
                reference_stamp_ns=out.references.stamp_ns,
            )
            actual[i] = lag_step(actual[i], cmd, robot.actuator_tau_s, cfg.dt_s)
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
                out.s_measured_m.get(robot.robot_id, math.nan),
                cmd.u_mps,
                cmd.omega_radps,
            )
            for key, value in zip(rec, row, strict=True):
                rec[key][k, i] = value
            poses[i] = unicycle_step(poses[i], moving, cfg.dt_s)
        coordinator.after_frame()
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
        path=coordinator.path,
        event_times_s=tuple(e.t_s for e in sorted(events, key=lambda e: e.t_s)),
    )


def _coordinator_config(
    ids: tuple[str, ...], robots: Sequence[SimRobot], cfg: SimConfig
) -> CoordinatorConfig:
    return CoordinatorConfig(
        robot_ids=ids,
        propagation=cfg.propagation,
        speed_mps=cfg.v_cmd_mps,
        replan=cfg.method,
        goal_m=cfg.goal_m,
        bend_m=cfg.goal_m / 2 if cfg.bend_m is None else cfg.bend_m,  # extend()'s default
        keep_ahead_m=cfg.keep_ahead_m,
        prune_behind_m=1.0e6,  # keep the whole path: results report it
        window_m=cfg.projection_window_m,
        limits={r.robot_id: r.limits for r in robots},
    )


def _agent_config(robot: SimRobot) -> AgentConfig:
    return AgentConfig(
        robot_id=robot.robot_id,
        kind="kinematic",
        law=robot.law,
        gains=robot.gains,
        limits=robot.limits,
        frame_step_rad=robot.frame_step_rad,
        frame_switch_rad=robot.frame_switch_rad,
        frame_change=robot.frame_change,
    )


def _teleop(seq: int, ev: Turn | SpeedChange) -> TeleopCommand:
    stamp_ns = round(ev.t_s * _NS_PER_S)
    if isinstance(ev, Turn):
        kind, value = TeleopKind.TURN, ev.turn_rad
    else:
        kind, value = TeleopKind.SPEED, ev.speed_mps
    return TeleopCommand(seq=seq, stamp_ns=stamp_ns, kind=kind, value=value, source=SOURCE)
