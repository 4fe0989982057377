"""`conga sim`: a scenario run in one process with kinematic unicycles (conga.sim), no zenoh.

The quick look at a scenario's geometry and the "all logic in one process" side of the
distributed-vs-in-process comparison. Turns and speed changes of the teleop script are applied;
``stop``/``resume`` become speed changes; faults are ignored (they need processes).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from conga.kinds import TURTLEBOT3
from conga.metrics import rms, settle_time
from conga.propagation import PropagationConfig
from conga.scenario import Scenario, initial_path, load
from conga.sim import SimConfig, SimRobot, SpeedChange, Turn, run


def events_of(scenario: Scenario) -> list[Turn | SpeedChange]:
    events: list[Turn | SpeedChange] = []
    speed = scenario.fleet.speed_mps
    for step in scenario.teleop:
        if step.kind == "turn":
            events.append(Turn(t_s=step.t_s, turn_rad=step.value))
        elif step.kind == "speed":
            speed = step.value
            events.append(SpeedChange(t_s=step.t_s, speed_mps=speed))
        elif step.kind in ("stop", "estop"):
            events.append(SpeedChange(t_s=step.t_s, speed_mps=0.0))
        elif step.kind in ("resume", "release"):
            events.append(SpeedChange(t_s=step.t_s, speed_mps=speed))
    return events


def run_scenario(path: str | Path, *, duration_s: float | None = None) -> dict[str, Any]:
    scenario = load(path)
    if any(r.kind != "turtlebot3" for r in scenario.robots):
        raise SystemExit("conga sim models TurtleBot3 kinematics only")
    start, s_leader = initial_path(scenario)
    robots = [
        SimRobot(robot_id=r.robot_id, gains=r.gains, law=r.law, limits=TURTLEBOT3.limits)
        for r in scenario.robots
    ]
    cfg = SimConfig(
        duration_s=duration_s or scenario.run.duration_s,
        v_cmd_mps=scenario.fleet.speed_mps,
        dt_s=1.0 / scenario.mocap.rate_hz,
        propagation=PropagationConfig(
            spacing_m=scenario.fleet.spacing_m,
            mode="time" if scenario.fleet.propagation == "time" else "spatial",
            d_min_m=scenario.fleet.d_min_m,
            lead_max_m=scenario.fleet.lead_max_m,
        ),
        goal_m=scenario.path.goal_m,
        bend_m=scenario.path.bend_m,
        method="barycentric" if scenario.path.replan == "barycentric" else "bspline",
    )
    events = events_of(scenario)
    res = run(start, robots, cfg, s_leader0_m=s_leader, events=events)
    after = res.t_s >= 2.0
    ok = (res.pos_err_m <= 0.02).all(axis=1) & (res.heading_err_rad <= 0.05).all(axis=1)
    times = [e.t_s for e in events]
    settles = [
        settle_time(res.t_s, ok, t, t_next_event_s=times[k + 1] if k + 1 < len(times) else None)
        for k, t in enumerate(times)
    ]
    return {
        "scenario": scenario.name,
        "pos_err_rms_m": {rid: rms(res.pos_err_m[after, i]) for i, rid in enumerate(res.robot_ids)},
        "gap_err_max_abs_m": float(np.abs(res.gaps_m[after] - scenario.fleet.spacing_m).max()),
        "min_separation_m": float(res.separation_m.min()),
        "settle_s": settles,
    }
