"""Benchmark 7: the paper's law (with its per-robot frame change) against the Frenet law.

Kinematic (``conga.sim``, 4 TurtleBot3s at 50 Hz, one lap): a circle of radius 2 m and a
figure-eight, every robot starting 5 cm to the left of its reference so there is something to
settle. The real fleet (PyBullet, lockstep): the demo scenario (turns and speed changes), and the
mixed fleet. Per row: RMS position error, settle time (every robot within
2 cm / 0.05 rad for 1 s; for the fleet, the worst steering event), and command effort: RMS of ω
and the total variation of the commands, sum(|du| + |dω|) per robot per second.
"""

from __future__ import annotations

import math

import numpy as np

from conga import sim
from conga.metrics import rms, settle_time
from conga.path import Path
from conga.sim import SimConfig, SimRobot
from services.bench import fleet
from services.bench.context import Context, lockstep
from services.bench.fleet import FleetResult
from services.bench.lockstep import MIXED, MIXED_S, TB3_S, mixed_run, tb3_run
from services.bench.table import Row, Table
from services.telemetry import TelemetryError, read_recording

NAME = "laws"
LAWS = ("paper", "frenet")
V_MPS = 0.18
SPACING_M = 1.0
OFFSET_M = 0.05
_A = np.linspace(0.0, 2.0 * np.pi, 97)[:-1]
SHAPES = {
    "circle r=2 m": [[2.0 * math.cos(a), 2.0 * math.sin(a)] for a in _A[::4]],
    "figure-eight": np.column_stack([2.5 * np.sin(_A), 2.5 * np.sin(_A) * np.cos(_A)]).tolist(),
}


def effort(t_s: np.ndarray, u: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """(RMS ω, sum(|du| + |dω|) per second) of one robot's command series."""
    span = float(t_s[-1] - t_s[0]) if len(t_s) > 1 else math.nan
    tv = float(np.abs(np.diff(u)).sum() + np.abs(np.diff(w)).sum())
    return rms(w), tv / span


def kinematic_row(shape: str, law: str) -> Row:
    path = Path.from_waypoints(SHAPES[shape], closed=True, laps=3)
    lap_m = path.length_m / 3
    ids = [f"r{i}" for i in range(4)]
    robots = [SimRobot(robot_id=r, law=law) for r in ids]
    s0 = (len(ids) - 1) * SPACING_M + 0.5
    at = path.evaluate(np.array([s0 - i * SPACING_M for i in range(len(ids))]))
    offsets = [(-OFFSET_M * math.sin(th), OFFSET_M * math.cos(th), 0.0) for th in at.theta_rad]
    cfg = SimConfig(duration_s=lap_m / V_MPS, dt_s=0.02, v_cmd_mps=V_MPS)
    res = sim.run(path, robots, cfg, s_leader0_m=s0, initial_offset=offsets)
    ok = (res.pos_err_m <= 0.02).all(axis=1) & (res.heading_err_rad <= 0.05).all(axis=1)
    efforts = [effort(res.t_s, res.u_mps[:, i], res.omega_radps[:, i]) for i in range(len(ids))]
    return {
        "case": f"{shape} (kinematic)",
        "law": law,
        "pos RMS cm": 100 * rms(res.pos_err_m.ravel()),
        "pos max cm (after 10 s)": 100 * float(res.pos_err_m[res.t_s >= 10.0].max()),
        "settle s": settle_time(res.t_s, ok, 0.0, hold_s=1.0),
        "RMS w rad/s": float(np.mean([e[0] for e in efforts])),
        "TV du+dw per s": float(np.mean([e[1] for e in efforts])),
    }


def fleet_row(label: str, result: FleetResult | None, law: str) -> Row:
    row: Row = {"case": label, "law": law}
    if result is None or not result.ok:
        where = "" if result is None else f" (exit {result.returncode}, {result.run_dir})"
        row["pos RMS cm"] = None
        row["case"] = f"{label}: run failed{where}"
        return row
    m = result.metrics
    robots = m["robots"].values()
    row["pos RMS cm"] = 100 * float(np.mean([r["pos_err_rms_m"] for r in robots]))
    row["pos max cm (after 10 s)"] = None
    settles = [e["settle_s"] for e in m["steering_events"]]
    row["settle s"] = None if None in settles or not settles else max(settles)
    try:
        rec = read_recording(result.run_dir / "recording.rrd")
    except TelemetryError:
        return row
    efforts = []
    for rid in m["robots"]:
        ent_u, ent_w = f"robots/{rid}/cmd/u", f"robots/{rid}/cmd/omega"
        if ent_u in rec.series_entities() and ent_w in rec.series_entities():
            t, u = rec.series(ent_u)
            _, w = rec.series(ent_w)
            keep = t * 1e-9 >= 2.0
            efforts.append(effort(t[keep] * 1e-9, u[keep], w[keep]))
    if efforts:
        row["RMS w rad/s"] = float(np.mean([e[0] for e in efforts]))
        row["TV du+dw per s"] = float(np.mean([e[1] for e in efforts]))
    return row


def run(ctx: Context) -> Table:
    rows = [kinematic_row(shape, law) for shape in SHAPES for law in LAWS]
    notes = [
        "kinematic: one lap at 0.18 m/s, 1 m spacing, each robot 5 cm off its reference at t=0 "
        "(RMS includes that transient); paper = the paper's law with the per-robot frame change",
    ]
    if ctx.quick:
        notes.append("quick mode: kinematic rows only")
    else:
        # The paper-law runs are the lockstep benchmark's (the scenarios' default law is paper).
        demo = fleet.with_robots(fleet.load_template(), 4)
        runs = {"tb3": {"paper": tb3_run(ctx)}}
        runs["mixed"] = {"paper": mixed_run(ctx)}
        mixed = fleet.with_law(fleet.load_template(MIXED), "frenet")
        jobs = [
            ("laws-tb3-frenet", fleet.with_law(demo, "frenet"), lockstep(TB3_S)),
            ("laws-mixed-frenet", mixed, lockstep(MIXED_S)),
        ]
        ctx.many(jobs, batch=len(jobs))
        for kind, what in (
            ("tb3", f"tb3_conga, {TB3_S:.0f} s"),
            ("mixed", f"mixed_conga, {MIXED_S:.0f} s"),
        ):
            runs[kind]["frenet"] = ctx.runs[f"laws-{kind}-frenet"]
            for law in LAWS:
                rows.append(fleet_row(f"{what} (PyBullet fleet)", runs[kind][law], law))
        notes.append(
            "fleet: errors are ground truth vs reference after 2 s; settle = the slowest steering "
            "event (2 cm / 0.05 rad for TB3, 5 cm / 0.1 rad for Laikago, held 1 s)"
        )
    return Table(
        name=NAME,
        title="7. Laws: paper (with frame change) vs Frenet",
        columns=tuple(rows[0]),
        rows=rows,
        notes=notes,
    )
