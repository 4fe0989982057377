"""Benchmark 8: the agents' liveliness lease under CPU load: false losses.

A hung agent is seen only when its liveliness lease runs out, so the lease should be short; too
short, and an agent that is merely starved of CPU misses its keep-alives and is declared lost
although nothing is wrong (a false loss: the line promotes, detours round it, and it rejoins at the
tail). The 4-TurtleBot3 demo line runs lockstep with the launcher's agent lease (500 ms) next to 0,
2, 4 and 8 busy-loop processes ("hogs", same priority as the fleet, started and killed by PID
here), then with 250 and 200 ms leases next to the most hogs. No fault is injected: every robot
the coordinator declared lost is a false loss.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager

from services.bench import fleet
from services.bench.context import Context, options
from services.bench.fleet import FleetResult
from services.bench.procstat import MACHINE
from services.bench.table import Row, Table, load_text
from services.launch import AGENT_LEASE_MS as LAUNCHER_LEASE_MS

NAME = "lease"
_HOG = "while True:\n    pass\n"


@contextmanager
def hogs(count: int) -> Iterator[list[int]]:
    """``count`` busy-loop processes for the duration of the block (killed by PID after it)."""
    procs = [
        subprocess.Popen([sys.executable, "-c", _HOG], stdin=subprocess.DEVNULL)
        for _ in range(count)
    ]
    try:
        yield [p.pid for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
            p.wait()


def run_one(ctx: Context, n_hogs: int, lease_ms: int, duration_s: float) -> tuple[FleetResult, str]:
    data = fleet.with_robots(fleet.load_template(), 4)
    opts = options("lockstep", duration_s, agent_args=(f"--lease-ms={lease_ms}",))
    with hogs(n_hogs):
        result = ctx.fleet(f"lease{lease_ms}-hogs{n_hogs}", data, opts)
        load = load_text()
    return result, load


def row(n_hogs: int, lease_ms: int, result: FleetResult, load_end: str) -> Row:
    machine = result.usage.get(MACHINE)
    sim_s = result.mocap.get("sim_end_s")
    return {
        "hogs": n_hogs,
        "lease ms": lease_ms,
        "false losses": len(result.losses) if result.ok else None,
        "lost": " ".join(sorted(set(result.losses))) or "-",
        "sim s": sim_s if result.ok else None,
        "sim s / wall s": result.speed,
        "machine CPU %": machine.cpu_pct if machine else None,
        "load at end (1 min)": float(load_end.split()[1]),
        "status": result.status,
    }


def run(ctx: Context) -> Table:
    duration_s = ctx.pick(15.0, 4.0)
    plan = [(h, LAUNCHER_LEASE_MS) for h in ctx.pick((0, 2, 4, 8), (0, 4))]
    most = plan[-1][0]
    plan += [(most, lease) for lease in ctx.pick((250, 200), ())]
    rows = []
    for n_hogs, lease_ms in plan:
        result, load = run_one(ctx, n_hogs, lease_ms, duration_s)
        rows.append(row(n_hogs, lease_ms, result, load))
    return Table(
        name=NAME,
        title="8. Liveliness lease under CPU load: false losses (4 TB3, lockstep, no faults)",
        columns=tuple(rows[0]),
        rows=rows,
        notes=[
            f"hogs: busy-loop Python processes on the same {os.cpu_count()} cores, at the fleet's "
            "priority; a false loss is a robot the coordinator declared lost although no fault "
            "was injected",
            f"{duration_s:g} s simulated per row; the launcher's agent lease is "
            f"{LAUNCHER_LEASE_MS} ms (the coordinator sees a hung agent within it)",
        ],
    )
