"""Benchmark 6: the paper's claim, spatial vs time propagation under the same disturbances.

Three disturbances on a straight line of 4 TurtleBot3s (1 m, 0.18 m/s), each in its own run,
starting at t = 2.5 s: the leader stalls 3 s, the leader drives at 50 % speed for 5 s (a teleop
speed command and its undo), the second robot (a middle one) stalls 3 s. A stall blocks the
robot's wheels in PyBullet (FaultEvent ``stall``; its agent keeps commanding). Each runs with
``propagation = "spatial"`` and ``"time"``, in PyBullet (the lockstep fleet) and kinematically
(``conga.sim``, the prediction), from 2 s on: the most negative gap error (the gap closing), the
minimum separation (ground truth, centre to centre) and the largest cross-track error.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from conga import sim
from conga.kinds import TURTLEBOT3
from conga.metrics import tracking_errors
from conga.propagation import PropagationConfig
from conga.scenario import initial_path, parse
from conga.sim import SimConfig, SimRobot, SpeedChange, Stall
from services.bench import fleet
from services.bench.context import Context, lockstep
from services.bench.fleet import FleetResult
from services.bench.table import Row, Table

NAME = "claim"
T0_S = 2.5
STALL_S = 3.0
SLOW_S = 5.0
DURATION_S = 9.0
SETTLED_S = 2.0
IDS = ("tb0", "tb1", "tb2", "tb3")
MODES = ("spatial", "time")
DISTURBANCES: dict[str, dict[str, Any]] = {
    "leader stalls 3 s": {"stall": "tb0"},
    "leader at 50 % for 5 s": {"slow": 0.5},
    "middle robot (tb1) stalls 3 s": {"stall": "tb1"},
}


def _scenario(disturbance: dict[str, Any], mode: str) -> dict[str, Any]:
    data = fleet.with_robots(fleet.load_template(), len(IDS))
    v = float(data["fleet"]["speed_mps"])
    data = fleet.patched(data, fleet={"propagation": mode})
    script: list[dict[str, Any]] = []
    faults: list[dict[str, Any]] = []
    if "slow" in disturbance:
        script = [{"t_s": T0_S, "speed_mps": v * disturbance["slow"]},
                  {"t_s": T0_S + SLOW_S, "speed_mps": v}]  # fmt: skip
    else:
        faults = [{"t_s": T0_S, "kind": "stall", "robot": disturbance["stall"], "for_s": STALL_S}]
    return fleet.patched(data, teleop={"script": script}, faults={"events": faults})


def kinematic(disturbance: dict[str, Any], mode: str, spacing_m: float, v_mps: float) -> Row:
    """The same scenario in conga.sim (the same initial path, gains and limits; no physics)."""
    # (the faults table is the fleet's business: conga.sim takes the stall directly)
    data = fleet.patched(_scenario(disturbance, mode), faults={"events": []})
    scenario = parse(data, name="claim")
    prop = PropagationConfig(spacing_m=spacing_m, mode=mode)  # type: ignore[arg-type]
    robots = [
        SimRobot(robot_id=r.robot_id, gains=r.gains, law=r.law, limits=TURTLEBOT3.limits)
        for r in scenario.robots
    ]
    stalls = []
    events: list[SpeedChange] = []
    if "slow" in disturbance:
        events = [SpeedChange(t_s=T0_S, speed_mps=v_mps * disturbance["slow"]),
                  SpeedChange(t_s=T0_S + SLOW_S, speed_mps=v_mps)]  # fmt: skip
    else:
        stalls = [Stall(robot_id=disturbance["stall"], t_start_s=T0_S, duration_s=STALL_S)]
    path, s_leader = initial_path(scenario)
    cfg = SimConfig(duration_s=DURATION_S, v_cmd_mps=v_mps, propagation=prop)
    res = sim.run(path, robots, cfg, s_leader0_m=s_leader, events=events, stalls=stalls)
    m = res.t_s >= SETTLED_S
    cross = []
    for i in range(len(IDS)):
        truth = np.column_stack([res.x_m[:, i], res.y_m[:, i], res.theta_rad[:, i]])[m]
        ref = np.column_stack([res.ref_x_m[:, i], res.ref_y_m[:, i], res.ref_theta_rad[:, i]])[m]
        cross.append(float(np.abs(tracking_errors(truth, ref)[2]).max()))
    return {
        "gap": float((res.gaps_m[m] - spacing_m).min()),
        "sep": float(res.separation_m[m].min()),
        "xtrack": max(cross),
    }


def measured(result: FleetResult | None) -> Row:
    if result is None or not result.ok:
        return {"gap": None, "sep": None, "xtrack": None}
    m = result.metrics
    xt = [r.get("cross_track_max_m") for r in m["robots"].values()]
    return {
        "gap": m["spacing"].get("gap_err_min_m"),
        "sep": m.get("min_separation_m"),
        "xtrack": max((x for x in xt if x is not None), default=None),
    }


def _cm(v: float | None) -> float | None:
    return None if v is None or not math.isfinite(v) else 100 * v


def run(ctx: Context) -> Table:
    template = fleet.load_template()
    spacing, v = float(template["fleet"]["spacing_m"]), float(template["fleet"]["speed_mps"])
    names = {(d, mode): f"claim-{i}-{mode}" for i, d in enumerate(DISTURBANCES) for mode in MODES}
    if not ctx.quick:
        jobs = [
            (names[d, mode], _scenario(spec, mode), lockstep(DURATION_S))
            for d, spec in DISTURBANCES.items()
            for mode in MODES
        ]
        ctx.many(jobs, batch=len(MODES))  # each disturbance: spatial and time side by side
    rows: list[Row] = []
    for d, spec in DISTURBANCES.items():
        for mode in MODES:
            k = kinematic(spec, mode, spacing, v)
            p = measured(ctx.runs.get(names[d, mode]))
            rows.append(
                {
                    "disturbance": d,
                    "propagation": mode,
                    "min gap err cm (kin)": _cm(k["gap"]),
                    "min gap err cm (PyBullet)": _cm(p["gap"]),
                    "min sep m (kin)": k["sep"],
                    "min sep m (PyBullet)": p["sep"],
                    "max xtrack cm (kin)": _cm(k["xtrack"]),
                    "max xtrack cm (PyBullet)": _cm(p["xtrack"]),
                }
            )
    notes = [
        f"straight line, {len(IDS)} TB3, spacing {spacing} m, {v} m/s; disturbance at "
        f"t = {T0_S} s; figures from t = {SETTLED_S} s to {DURATION_S} s; negative gap error = "
        "the gap closed; TB3 body ~0.14 x 0.18 m, so a separation under ~0.2 m is contact",
    ]
    if ctx.quick:
        notes.append("quick mode: kinematic prediction only (no PyBullet runs)")
    else:
        first = ctx.runs.get(next(iter(names.values())))
        if first is not None:
            notes.append(
                f"PyBullet runs: lockstep, spatial and time of a disturbance at once; "
                f"{first.load_before} at start"
            )
        lost = {
            n: ctx.runs[n].losses for n in names.values() if n in ctx.runs and ctx.runs[n].losses
        }
        if lost:
            notes.append(f"robots falsely declared lost (starved agents): {lost}")
    return Table(
        name=NAME,
        title="6. The paper's claim: spatial vs time propagation under disturbances",
        columns=tuple(rows[0]),
        rows=rows,
        notes=notes,
    )
