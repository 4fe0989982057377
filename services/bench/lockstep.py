"""Benchmark 4: lockstep speed, simulated seconds per wall second (4 TurtleBot3s; mixed fleet).

Wall time is the ticking window (mocap_sim's own: frame 0 out to the last frame out; no observer
peer, see :func:`services.bench.context.lockstep`), so process start-up and the report are not in
it. CPU per tick is every fleet process's CPU over that window (less its first second) per tick.
"""

from __future__ import annotations

import math

from services.bench import fleet
from services.bench.context import Context, lockstep
from services.bench.fleet import FleetResult
from services.bench.table import Row, Table

NAME = "lockstep"
MIXED = fleet.SCENARIOS / "mixed_conga.toml"


TB3_S = 10.0
MIXED_S = 8.0


def tb3_run(ctx: Context) -> FleetResult:
    """The 4-TurtleBot3 demo scenario, lockstep (shared with the distribution and laws benchmarks)."""
    data = fleet.with_robots(fleet.load_template(), 4)
    return ctx.fleet("ls4", data, lockstep(ctx.pick(TB3_S, 4.0)))


def mixed_run(ctx: Context) -> FleetResult:
    """The mixed fleet's scenario, lockstep (shared with the laws benchmark)."""
    return ctx.fleet("ls-mixed", fleet.load_template(MIXED), lockstep(ctx.pick(MIXED_S, 3.0)))


def per_tick_ms(result: FleetResult) -> tuple[float, float]:
    """(wall ms per tick, fleet CPU ms per tick) over the ticking window."""
    ticks = result.tick_count
    if ticks < 2 or not math.isfinite(result.ticking_s):
        return math.nan, math.nan
    wall = 1e3 * result.ticking_s / (ticks - 1)
    return wall, wall * result.fleet_cpu_pct / 100.0


def row(label: str, result: FleetResult) -> Row:
    wall_ms, cpu_ms = per_tick_ms(result)
    sim_s = result.mocap.get("sim_end_s", math.nan)
    ok = result.ok
    return {
        "fleet": label,
        "robots": result.robots if ok else None,
        "sim s": sim_s if ok else None,
        "wall s (ticking)": result.ticking_s if ok else None,
        "sim s / wall s": result.speed,
        "wall ms/tick": wall_ms if ok else None,
        "CPU ms/tick": cpu_ms if ok else None,
        "lost cmds": result.mocap.get("lost_commands") if ok else None,
        "status": result.status,
    }


def run(ctx: Context) -> Table:
    rows = [
        row("4 TurtleBot3 (tb3_conga)", tb3_run(ctx)),
        row("mixed (mixed_conga: 2 TB3 + 2 Laikago)", mixed_run(ctx)),
    ]
    notes = [f"{rows[0]['fleet']}: {ctx.runs['ls4'].load_before} at start"]
    return Table(
        name=NAME,
        title="4. Lockstep speed (simulated seconds per wall second)",
        columns=tuple(rows[0]),
        rows=rows,
        notes=notes,
    )
