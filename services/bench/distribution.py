"""Benchmark 5: the cost of distribution per tick, against all logic in one process.

Three ways to run one tick of the same 4-TurtleBot3 scenario:

* in-process, kinematic: :func:`services.sim.run_scenario` (``conga.sim``: the coordinator and
  agent cores over unicycle kinematics; no physics, no Zenoh, no telemetry);
* PyBullet only: mocap_sim's world and its 4 TurtleBot3 bodies stepped as mocap_sim steps them
  (physics_hz / rate_hz steps per tick, wheel targets set, truth read), nothing else;
* the distributed lockstep fleet (the lockstep benchmark's run): 7 processes over Zenoh, PyBullet,
  filters, telemetry.

So distributed - (physics + in-process logic) is what processes, Zenoh and the recording cost.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from conga.scenario import load
from services import sim
from services.bench import fleet, lockstep
from services.bench.context import Context
from services.bench.table import Row, Table

NAME = "distribution"


def time_in_process(scenario_path: Path, duration_s: float, repeats: int) -> tuple[float, float]:
    """Median (wall, CPU) seconds of a whole in-process run."""
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        sim.run_scenario(scenario_path, duration_s=duration_s)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return float(np.median(walls)), float(np.median(cpus))


def time_physics(scenario_path: Path, ticks: int, repeats: int) -> tuple[float, float]:
    """Median (wall, CPU) seconds per tick of stepping mocap_sim's world alone."""
    from services.simulation.robots import SPAWNERS, spawn_poses
    from services.simulation.world import World

    scenario = load(scenario_path)
    per_tick = round(scenario.run.physics_hz / scenario.mocap.rate_hz)
    walls, cpus = [], []
    for _ in range(repeats):
        with World(dt_s=1.0 / scenario.run.physics_hz) as world:
            poses = spawn_poses(scenario)
            bodies = []
            for r in scenario.robots:
                body, _ = SPAWNERS[r.kind](world, r.robot_id, poses[r.robot_id])
                world.add(body)
                bodies.append(body)
            world.step(round(0.2 * scenario.run.physics_hz))
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(ticks):
                for b in bodies:
                    b.set_wheel_targets(5.0, 5.2)
                world.step(per_tick)
                for b in bodies:
                    b.truth()
            walls.append((time.perf_counter() - t0) / ticks)
            cpus.append((time.process_time() - c0) / ticks)
    return float(np.median(walls)), float(np.median(cpus))


def run(ctx: Context) -> Table:
    repeats = ctx.pick(3, 2)
    sim_s = ctx.pick(15.0, 4.0)
    if ctx.quick:
        scenario = ctx.scenario("ls4", fleet.with_robots(fleet.load_template(), 4))
        dist = None
    else:
        dist = lockstep.tb3_run(ctx)
        scenario = ctx.work_dir / "scenarios" / "ls4.toml"
        sim_s = dist.mocap.get("sim_end_s", sim_s)
    rate_hz = load(scenario).mocap.rate_hz
    ticks = round(sim_s * rate_hz)
    inproc = [1e6 * v / ticks for v in time_in_process(scenario, sim_s, repeats)]
    physics = [1e6 * v for v in time_physics(scenario, min(ticks, 1200), repeats)]
    rows: list[Row] = [
        {"variant": "in-process, kinematic (conga.sim)", "physics": "none (unicycles)",
         "processes": 1, "wall us/tick": inproc[0], "CPU us/tick": inproc[1]},
        {"variant": "PyBullet stepping only", "physics": "PyBullet",
         "processes": 1, "wall us/tick": physics[0], "CPU us/tick": physics[1]},
    ]  # fmt: skip
    floor_cpu = inproc[1] + physics[1]
    notes = [
        "the in-process run has NO physics (kinematic unicycles); the physics-only row is "
        "mocap_sim's world alone, so physics + logic is the single-process lower bound; CPU time "
        "(process_time, /proc for the fleet) is the comparison, wall time suffers from the load",
    ]
    if dist is not None and dist.ok:
        wall_ms, cpu_ms = lockstep.per_tick_ms(dist)
        rows.append(
            {"variant": "distributed lockstep fleet (Zenoh)", "physics": "PyBullet",
             "processes": 7, "wall us/tick": 1e3 * wall_ms, "CPU us/tick": 1e3 * cpu_ms}
        )  # fmt: skip
        notes.append(
            f"distribution costs {1e3 * cpu_ms - floor_cpu:.0f} us of CPU per tick beyond physics "
            f"+ logic ({1e3 * cpu_ms / floor_cpu:.1f}x the single-process lower bound); "
            f"{dist.load_before} at the fleet run's start"
        )
    else:
        notes.append("quick mode: no fleet run (the distributed row needs the lockstep run)")
    base = rows[0]["CPU us/tick"]
    for r in rows:
        r["CPU x in-process"] = r["CPU us/tick"] / base if base and math.isfinite(base) else None
    return Table(
        name=NAME,
        title=f"5. Distributed vs in-process, per tick ({ticks} ticks of 4 TurtleBot3s)",
        columns=(
            "variant",
            "physics",
            "processes",
            "wall us/tick",
            "CPU us/tick",
            "CPU x in-process",
        ),
        rows=rows,
        notes=notes,
    )
