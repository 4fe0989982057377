"""Benchmark 2: control rate, jitter, deadline misses, CPU and memory per process (realtime).

Per fleet size (4 and 8 TurtleBot3s, mocap at 120 Hz): the tick rate and tick intervals, and per
agent its command rate and the intervals between its commands, as an extra zenoh peer on the bus
sees them arrive (wall clock); CPU % (100 % = one core) and RSS of every process from /proc over
the ticking window; misses as mocap_sim counts them (a command for tick k not in before tick k+1
went out: late or never sent).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from services.bench.context import Context
from services.bench.fleet import FleetResult, require
from services.bench.procstat import MACHINE
from services.bench.table import Row, Table, percentiles

NAME = "rate"
SIZES = (4, 8)
DURATION_S = 8.0


def duration_s(ctx: Context) -> float:
    """Length of the shared 4- and 8-robot realtime runs (latency, rate and scale use them)."""
    return float(ctx.pick(DURATION_S, 5.0))


COLUMNS = (
    "robots",
    "process",
    "CPU %",
    "RSS MB",
    "rate Hz",
    "interval p50 ms",
    "interval p99 ms",
    "interval max ms",
    "missed %",
)


def intervals(arrivals_ns: np.ndarray, window: tuple[int, int]) -> tuple[float, np.ndarray]:
    """(rate in Hz, intervals in ms) of the arrivals inside ``window``."""
    t = np.sort(arrivals_ns[(arrivals_ns >= window[0]) & (arrivals_ns <= window[1])])
    span_s = (window[1] - window[0]) * 1e-9
    if len(t) < 2 or span_s <= 0:
        return math.nan, np.zeros(0)
    return len(t) / span_s, np.diff(t) * 1e-6


def _arrivals(result: FleetResult, robot: str) -> np.ndarray:
    rows = result.commands.get(robot)
    return rows[:, 0] if rows is not None and len(rows) else np.zeros(0, dtype=np.int64)


def _timing(rate: float, dts: np.ndarray) -> Row:
    p50, p99 = percentiles(dts, (50, 99))
    return {
        "rate Hz": rate,
        "interval p50 ms": p50,
        "interval p99 ms": p99,
        "interval max ms": float(dts.max()) if len(dts) else None,
    }


def rows_for(result: FleetResult) -> list[Row]:
    n = result.robots
    win = result.window_ns
    usage = result.usage
    rows: list[Row] = []

    def usage_row(process: str, names: Sequence[str]) -> Row:
        cpu = [usage[k].cpu_pct for k in names if k in usage]
        rss = [usage[k].rss_mb for k in names if k in usage]
        return {
            "robots": n,
            "process": process,
            "CPU %": float(np.median(cpu)) if cpu else None,
            "RSS MB": float(np.median(rss)) if rss else None,
        }

    tick_rate, tick_dts = intervals(result.tick_wall_ns, win)
    mocap = usage_row("mocap_sim (ticks)", ["mocap_sim"])
    mocap.update(_timing(tick_rate, tick_dts))
    mocap["missed %"] = 100 * result.miss_fraction()
    rows += [mocap, usage_row("coordinator", ["coordinator"])]
    agents = sorted(k for k in usage if k.startswith("robot_agent_"))
    per_agent = [intervals(_arrivals(result, k.removeprefix("robot_agent_")), win) for k in agents]
    med = usage_row(f"robot_agent (median of {len(agents)})", agents)
    rates = [r for r, _ in per_agent if math.isfinite(r)]
    med["rate Hz"] = float(np.median(rates)) if rates else None
    stats = [(*percentiles(d, (50, 99)), float(d.max())) for _, d in per_agent if len(d)]
    worst = usage_row("robot_agent (worst)", agents)
    worst["CPU %"] = max((usage[k].cpu_pct for k in agents), default=None)
    worst["RSS MB"] = max((usage[k].rss_mb for k in agents), default=None)
    worst["rate Hz"] = min(rates, default=None)
    for i, col in enumerate(("interval p50 ms", "interval p99 ms", "interval max ms")):
        if stats:
            med[col] = float(np.median([s[i] for s in stats]))
            worst[col] = max(s[i] for s in stats)
    rows += [med, worst, usage_row("teleop", ["teleop"])]
    ours = [k for k in usage if k != MACHINE]
    total: Row = {
        "robots": n,
        "process": f"all {len(ours)} processes",
        "CPU %": sum(usage[k].cpu_pct for k in ours),
        "RSS MB": sum(usage[k].rss_mb for k in ours),
    }
    if MACHINE in usage:
        total["process"] += f" (machine: {usage[MACHINE].cpu_pct:.0f} %)"
    rows.append(total)
    return rows


def run(ctx: Context) -> Table:
    run_s = duration_s(ctx)
    rows: list[Row] = []
    notes = []
    for n in SIZES:
        result = require(ctx.realtime(n, run_s))
        rows += rows_for(result)
        m = result.mocap
        notes.append(
            f"{n} TB3: {m.get('ticks', 0):.0f} ticks in {result.ticking_s:.1f} s wall, "
            f"lost {m.get('lost_commands', 0):.0f}, of which arrived late "
            f"{m.get('late_commands', 0):.0f}, "
            f"overruns {m.get('overruns', 0):.0f}; {result.load_before} at start"
        )
    notes += [
        "CPU % is of one core (the machine has 2: 200 % is all of it); 'machine' is every "
        "process on it, other engineers' included; rate/intervals: wall time at an observer peer",
        "missed %: commands for tick k not at mocap_sim before tick k+1 went out (late or never "
        "sent: an agent that falls behind computes only the newest tick)",
    ]
    return Table(
        name=NAME,
        title="2. Rate and jitter per process, realtime, mocap 120 Hz",
        columns=COLUMNS,
        rows=rows,
        notes=notes,
    )
