"""Benchmark 3: how large a TurtleBot3 line holds real time here, and what limits it.

A. Realtime sweep (120 Hz): 4, 8 (the rate benchmark's runs), then 16, 24, 32 while the previous
   size held; if 4 already fails, 2 and 1. A size holds when < 1 % of commands miss their deadline
   and every gap stays within the fleet issue's bound (5 cm).
B. CPU cost per tick, lockstep (every process computes every tick, so this is the demand, not
   what a starved process managed): 4 and 8 robots, CPU ms per tick per process from /proc, a
   linear fit per process and the line length at which each would need a whole core at 120 Hz
   (8.33 ms per tick), and the fleet both cores. py-spy on mocap_sim, the coordinator and one agent
   of the 8-robot run says on what. Then the same 8-robot line with the agents' recording off
   (``--no-rrd``) and with the 8 agents in 2 processes (:mod:`.agent_host`), in the same batch.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from services.bench import fleet, fleet_child
from services.bench.context import Context, Job, lockstep
from services.bench.fleet import FleetResult, require
from services.bench.lockstep import per_tick_ms, tb3_run
from services.bench.procstat import MACHINE
from services.bench.profile import summarize
from services.bench.rate import duration_s as rate_duration_s
from services.bench.table import Row, Table

NAME = "scale"
UP = (4, 8, 16, 24, 32)
DOWN = (2, 1)
MAX_MISS = 0.01
MAX_GAP_ERR_M = 0.05
COST_SIZES = (4, 8)
PROFILE_RATE_HZ = 100
PROFILED = ("mocap_sim", "coordinator", "robot_agent_tb1")
TICK_MS = 1000.0 / 120.0
COST_SIM_S = 3.0


def gap_err_m(result: FleetResult) -> float:
    sp = result.metrics.get("spacing", {})
    lo, hi = sp.get("gap_err_min_m"), sp.get("gap_err_max_m")
    if lo is None or hi is None:
        return math.nan
    return float(max(abs(lo), abs(hi)))


def holds(result: FleetResult) -> bool:
    """< 1 % of commands missed and every gap within bound (a line of one has no gap)."""
    gap = gap_err_m(result)
    gap_ok = gap <= MAX_GAP_ERR_M or (math.isnan(gap) and result.robots == 1)
    return result.miss_fraction() < MAX_MISS and gap_ok


def _ours(result: FleetResult) -> dict[str, float]:
    return {k: u.cpu_pct for k, u in result.usage.items() if k != MACHINE}


def busiest(result: FleetResult) -> tuple[str, float]:
    ours = _ours(result)
    if not ours:
        return "-", math.nan
    name = max(ours, key=lambda k: ours[k])
    return name, ours[name]


def sweep_row(result: FleetResult) -> Row:
    name, cpu = busiest(result)
    machine = result.usage.get(MACHINE)
    ticks_s = result.mocap.get("ticks", 0) / result.ticking_s if result.ticking_s else math.nan
    return {
        "robots": result.robots,
        "holds": holds(result),
        "missed %": 100 * result.miss_fraction(),
        "overruns %": 100 * result.overrun_fraction(),
        "ticks/s": ticks_s,
        "max gap err cm": 100 * gap_err_m(result),
        "min sep m": result.metrics.get("min_separation_m"),
        "false losses": len(result.losses),
        "fleet CPU %": result.fleet_cpu_pct,
        "machine CPU %": machine.cpu_pct if machine else None,
        "busiest": f"{name} {cpu:.0f} %",
    }


def _line(n: int) -> dict[str, Any]:
    return fleet.with_robots(fleet.load_template(), n)


def realtime_sweep(ctx: Context) -> Table:
    duration_s = ctx.pick(6.0, 4.0)
    tried: list[FleetResult] = []
    for n in UP:
        # 4 and 8 are the rate benchmark's runs (same name: shared, not run twice)
        run_s = rate_duration_s(ctx) if n in (4, 8) else duration_s
        tried.append(require(ctx.realtime(n, run_s)))
        if not holds(tried[-1]):
            break
    if not holds(tried[0]):
        for n in DOWN:
            tried.append(require(ctx.realtime(n, duration_s)))
            if holds(tried[-1]):
                break
    held = [r.robots for r in tried if holds(r)]
    largest = max(held) if held else 0
    failing = sorted(r.robots for r in tried if not holds(r) and r.robots > largest)
    worst = next(r for r in tried if r.robots == (failing[0] if failing else largest))
    name, cpu = busiest(worst)
    machine = worst.usage.get(MACHINE)
    notes = [
        f"largest line that holds real time here: {largest} robots"
        + (f"; {failing[0]} fails" if failing else "; every size tried held"),
        f"at {worst.robots}: busiest process {name} at {cpu:.0f} % of a core, our processes "
        f"{worst.fleet_cpu_pct:.0f} %, the machine "
        f"{machine.cpu_pct if machine else math.nan:.0f} % of 200 % (every process on it, other "
        f"engineers' included); {worst.load_before} at start",
        "false losses: robots the coordinator declared lost in a run without faults (an agent "
        "starved past its 500 ms liveliness lease)",
    ]
    table = Table(
        name=NAME,
        title="3. Scale: TurtleBot3 lines in realtime (120 Hz); holds = < 1 % missed and gaps <= 5 cm",
        columns=tuple(sweep_row(tried[0])),
        rows=[sweep_row(r) for r in sorted(tried, key=lambda r: r.robots)],
        notes=notes,
    )
    return table


def cost_row(label: str, result: FleetResult) -> Row:
    wall_ms, _ = per_tick_ms(result)
    cpu = _ours(result)
    per = {k: wall_ms * v / 100.0 for k, v in cpu.items()}
    agents = [v for k, v in per.items() if k.startswith("robot_agent_")]
    return {
        "line": label,
        "robots": result.robots,
        "sim s / wall s": result.speed,
        "mocap_sim ms": per.get("mocap_sim"),
        "coordinator ms": per.get("coordinator"),
        "per agent ms": float(np.median(agents)) if agents else None,
        "agents ms": sum(agents) if agents else None,
        "teleop ms": per.get("teleop"),
        "all ms": sum(per.values()) if per else None,
    }


def _fit(rows: list[Row], key: str) -> tuple[float, float]:
    """Least-squares a + b * robots of one column."""
    pts = [(r["robots"], r[key]) for r in rows if r.get(key) is not None]
    if len(pts) < 2:
        return math.nan, math.nan
    n, y = np.array(pts, dtype=float).T
    b, a = np.polyfit(n, y, 1)
    return float(a), float(b)


def _saturates_at(a: float, b: float, budget_ms: float) -> float:
    return (budget_ms - a) / b if b > 0 else math.inf


def cost_tables(ctx: Context) -> list[Table]:
    sim_s = ctx.pick(COST_SIM_S, 2.0)
    small, big = COST_SIZES
    profile_s = ctx.pick(6.0, 3.0)
    jobs: list[Job] = [
        (f"cost{big}", _line(big), lockstep(sim_s, profile=PROFILED, profile_s=profile_s)),
        (f"cost{big}-norrd", _line(big), lockstep(sim_s, agent_args=("--no-rrd",))),
        (f"cost{big}-hosts", _line(big), lockstep(sim_s, agent_hosts=2)),
    ]
    # One at a time: concurrent runs inflate each other's CPU per tick (see the notes).
    ctx.many(jobs, batch=1)
    results = {name: require(ctx.runs[name]) for name, _, _ in jobs}
    results[f"cost{small}"] = require(tb3_run(ctx))  # the lockstep benchmark's 4-robot run
    rows = [cost_row(f"{n} TB3", results[f"cost{n}"]) for n in COST_SIZES]
    fits = {k: _fit(rows, k) for k in ("mocap_sim ms", "coordinator ms", "per agent ms", "all ms")}
    base = rows[-1]["all ms"] or math.nan
    further = [
        cost_row(f"{big} TB3, agents --no-rrd", results[f"cost{big}-norrd"]),
        cost_row(f"{big} TB3, agents in 2 processes", results[f"cost{big}-hosts"]),
    ]
    for r in further:
        r["line"] += f" ({100 * ((r['all ms'] or math.nan) / base - 1):+.0f} % CPU)"
    proj = {
        "mocap_sim": _saturates_at(*fits["mocap_sim ms"], TICK_MS),
        "coordinator": _saturates_at(*fits["coordinator ms"], TICK_MS),
        "the 2 cores": _saturates_at(*fits["all ms"], 2 * TICK_MS),
    }
    first = min(proj, key=lambda k: proj[k])
    _, b = fits["all ms"]
    per_agent = rows[-1]["per agent ms"] or math.nan
    notes = [
        "CPU ms per tick from /proc over the ticking window (lockstep, one run at a time; the "
        f"{small}-robot run is the lockstep benchmark's); a loaded machine inflates it (idle work "
        "per second counts more per tick when ticks are slow); at 120 Hz one core is 8.33 ms/tick",
        "fits (ms per tick, N robots): "
        + "; ".join(
            f"{k.removesuffix(' ms')} {fa:.2f} {fb:+.3f} N" for k, (fa, fb) in fits.items()
        ),
        "at 120 Hz on an otherwise idle machine: "
        + ", ".join(f"{k} full at ~{v:.0f} robots" for k, v in proj.items())
        + f" -> {first} saturate first",
        f"every robot adds ~{b:.2f} ms of CPU per tick ({100 * b / TICK_MS:.0f} % of a core at "
        f"120 Hz), {per_agent:.2f} ms of it in its own agent process",
    ]
    cost = Table(
        name="scale_cost",
        title="3b. CPU per tick by process (lockstep: the demand), and what would make it go further",
        columns=tuple(rows[0]),
        rows=rows + further,
        notes=notes,
    )
    return [cost, _profile_table(results[f"cost{big}"], big, profile_s)]


def run(ctx: Context) -> list[Table]:
    sweep = realtime_sweep(ctx)
    return [sweep, *cost_tables(ctx)]


def _profile_table(prof: FleetResult, robots: int, profile_s: float) -> Table:
    rows: list[Row] = []
    wall_ms, _ = per_tick_ms(prof)
    for process in PROFILED:
        path = prof.run_dir / fleet_child.profile_file(process)
        usage = prof.usage.get(process)
        row: Row = {
            "process": process,
            "CPU ms/tick": wall_ms * usage.cpu_pct / 100 if usage else None,
        }
        if not path.exists():
            row["where the time goes"] = "no profile (is py-spy installed?)"
            rows.append(row)
            continue
        s = summarize(path, process=process, rate_hz=PROFILE_RATE_HZ, duration_s=profile_s)
        row["py-spy busy %"] = s.busy_pct
        row["where the time goes"] = ", ".join(
            f"{k} {v:.0f} %" for k, v in list(s.categories.items())[:4]
        )
        row["top functions"] = ", ".join(f"{k} {v:.0f} %" for k, v in s.top_leaves)
        rows.append(row)
    return Table(
        name="scale_profile",
        title=f"3c. Profile at {robots} TurtleBot3s, lockstep (py-spy {PROFILE_RATE_HZ} Hz, {profile_s:.0f} s)",
        columns=("process", "CPU ms/tick", "py-spy busy %", "where the time goes", "top functions"),
        rows=rows,
        notes=[
            "categories by the innermost Python frame outside numpy/scipy, as shares of the busy "
            "samples ('zenoh put': inside a publisher's put; 'callback hand-off': the Mailbox "
            "and its locks); py-spy counts a runnable-but-preempted thread as busy, so on a "
            "loaded machine the shares follow wall time more than CPU time",
        ],
    )
