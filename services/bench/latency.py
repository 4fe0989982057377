"""Benchmark 1: the fleet's pose -> command latency against Zenoh's own floor, in one run.

The floor (:mod:`.zenoh_floor`) is measured just before and just after the fleet run and pooled,
so both see the same machine. The fleet: 4 TurtleBot3s, realtime clock; mocap_sim logs every
command's ``now - pose.sent_wall_ns`` (``latency/pose_to_cmd_ms``). Its chain is 3 hops
(mocap_sim -> coordinator -> agent -> mocap_sim), so it is compared with both the 2-hop ping-pong
(the issue's target) and the 3-hop raw chain.
"""

from __future__ import annotations

import numpy as np

from services.bench import rate, zenoh_floor
from services.bench.context import Context
from services.bench.fleet import FleetResult, require
from services.bench.table import Row, Table, percentiles

NAME = "latency"
TARGET_P50_RATIO = 1.5
TARGET_P99_MS = 2.0
ROBOTS = 4


def _row(what: str, hops: int, ms: np.ndarray, floor_p50: float, chain_p50: float) -> Row:
    p50, p90, p99 = percentiles(ms, (50, 90, 99))
    return {
        "path": what,
        "hops": hops,
        "n": len(ms),
        "p50 ms": p50,
        "p90 ms": p90,
        "p99 ms": p99,
        "max ms": float(ms.max()) if len(ms) else None,
        "p50 / ping-pong": p50 / floor_p50,
        "p50 / 3-hop": p50 / chain_p50,
    }


def stages_ms(result: FleetResult) -> dict[str, np.ndarray]:
    """Per (frame, robot), where the frame -> command time went, on the observer's wall clock:
    mocap_sim (frame stamped for publication -> the frame seen), coordinator (frame -> the
    references), agent (references -> command), and the whole. First arrivals only; a frame
    missing a piece is left out."""
    tick_at: dict[int, int] = {}
    for t_ns, k in zip(result.tick_wall_ns.tolist(), result.tick_numbers.tolist(), strict=True):
        tick_at.setdefault(k, t_ns)
    out: dict[str, list[float]] = {"mocap_sim": [], "coordinator": [], "agent": [], "total": []}
    for rid, cmds in result.commands.items():
        refs = result.references.get(rid)
        if refs is None or not len(refs) or cmds.shape[1] < 3:
            continue
        ref_at: dict[int, int] = {}
        for t_ns, k in refs.tolist():
            ref_at.setdefault(k, t_ns)
        seen: set[int] = set()
        for t_cmd, k, pose_sent in cmds.tolist():
            if k in seen or k not in tick_at or k not in ref_at or pose_sent <= 0:
                continue
            seen.add(k)
            t_tick, t_ref = tick_at[k], ref_at[k]
            out["mocap_sim"].append((t_tick - pose_sent) * 1e-6)
            out["coordinator"].append((t_ref - t_tick) * 1e-6)
            out["agent"].append((t_cmd - t_ref) * 1e-6)
            out["total"].append((t_cmd - pose_sent) * 1e-6)
    return {k: np.array(v) for k, v in out.items()}


def breakdown(result: FleetResult) -> Table:
    parts = stages_ms(result)
    what = {
        "mocap_sim": "mocap_sim: frame stamped -> frame out (odometry, frame; 1 hop)",
        "coordinator": "coordinator: frame -> references (on_frame for the line; 1 hop)",
        "agent": "agent: references -> command (filter, law, put; 1 hop)",
        "total": "frame stamped -> command (the whole)",
    }
    rows = []
    for key, label in what.items():
        ms = parts[key]
        p50, p90, p99 = percentiles(ms, (50, 90, 99))
        rows.append({"stage": label, "n": len(ms), "p50 ms": p50, "p90 ms": p90, "p99 ms": p99})
    return Table(
        name=NAME,
        title=f"1b. Where the fleet's latency goes ({ROBOTS} TB3, realtime, same run)",
        columns=tuple(rows[0]),
        rows=rows,
        notes=[
            "arrival times at one observer peer (the bench's launcher process), per tick and "
            "robot; every stage includes one Zenoh hop and the observer's own callback delay",
        ],
    )


def run(ctx: Context) -> list[Table]:
    samples = ctx.pick(400, 200)
    duration_s = rate.duration_s(ctx)
    before = zenoh_floor.measure(samples=samples)
    rt = require(ctx.realtime(ROBOTS, duration_s))
    after = zenoh_floor.measure(samples=samples)
    pingpong = np.concatenate([before.pingpong_ms, after.pingpong_ms])
    chain = np.concatenate([before.chain3_ms, after.chain3_ms])
    pp50 = float(np.median(pingpong))
    c50 = float(np.median(chain))
    rows = [
        _row("zenoh ping-pong (2 processes)", 2, pingpong, pp50, c50),
        _row("zenoh raw chain (3 processes)", 3, chain, pp50, c50),
        _row(f"fleet pose->cmd ({ROBOTS} TB3, realtime)", 3, rt.latency_ms, pp50, c50),
    ]
    fleet_row = rows[-1]
    ratio, p99 = fleet_row["p50 / ping-pong"], fleet_row["p99 ms"]
    sizes = before.sizes
    notes = [
        f"payloads: Frame of 4 {sizes['pose']} B, References of 4 {sizes['reference']} B, "
        f"VelocityCommand {sizes['command']} B; peer mode, loopback, deploy/zenoh/peer.json5",
        f"target p50 <= {TARGET_P50_RATIO}x raw round trip: {ratio:.1f}x -> "
        + ("met" if ratio <= TARGET_P50_RATIO else f"NOT met (by {ratio / TARGET_P50_RATIO:.1f}x)")
        + f"; against the 3-hop raw chain: {fleet_row['p50 / 3-hop']:.1f}x",
        f"target p99 <= {TARGET_P99_MS} ms: {p99:.2f} ms -> "
        + ("met" if p99 <= TARGET_P99_MS else f"NOT met (by {p99 / TARGET_P99_MS:.1f}x)"),
        f"a raw zenoh echo process spends {np.median([before.echo_cpu_us, after.echo_cpu_us]):.0f}"
        " us of CPU per message it receives and puts (all its threads, /proc); "
        f"fleet run: {rt.mocap.get('ticks', 0):.0f} frames, "
        f"{100 * rt.miss_fraction():.1f} % of commands missed their deadline, "
        f"{100 * rt.overrun_fraction():.1f} % of ticks overran; {rt.load_before} at the fleet run's start",
    ]
    table = Table(
        name=NAME,
        title="1. Latency: fleet pose->command vs Zenoh's floor (same run)",
        columns=tuple(rows[0]),
        rows=rows,
        notes=notes,
    )
    return [table, breakdown(rt)]
