"""Benchmark 0: the real-time targets of issue [3/4], each beside its reference in the same run.

One row per target (the issue's table): realtime commands that missed their frame period at
4 and 8 TurtleBot3s at 120 Hz and 16 at 60 Hz (each fleet run at least twice, the worse run
counts); pose->command latency (p50, p99) over the raw 3-hop Zenoh chain measured just before and
just after the fleet runs; CPU per frame of the distributed fleet over the same scenario in one
process; lockstep speed; recording size per robot-minute; command latency with the recording on
over off; tracking error in realtime over lockstep. The rows also go into ``results.json`` under
``"summary"`` with exactly the keys the README documents (:func:`summary_json`).

Every realtime fleet run uses the launcher's default priority (``--priority auto``: SCHED_FIFO for
the control processes where permitted), and the raw chain's processes get the same.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from conga.scenario import load
from services import priority as priority_lib
from services.bench import fleet, zenoh_floor
from services.bench.context import Context, lockstep, options
from services.bench.fleet import FleetResult, require
from services.bench.procstat import StealMeter
from services.bench.table import BenchError, Row, Table, percentiles
from services.inprocess import fleet as inprocess

NAME = "summary"
MISS_4 = 0.005
MISS_MORE = 0.01
LATENCY_P50_RATIO = 2.0
LATENCY_P99_RATIO = 3.0
CPU_RATIO = 4.0
LOCKSTEP_SPEED = 3.0
RECORDING_MB = 3.0
TELEMETRY_RATIO = 1.1
TRACKING_RATIO = 1.2


@dataclass(frozen=True, kw_only=True)
class FleetSize:
    robots: int
    rate_hz: float


FULL_SIZES = (FleetSize(robots=4, rate_hz=120.0), FleetSize(robots=8, rate_hz=120.0),
              FleetSize(robots=16, rate_hz=60.0))  # fmt: skip
QUICK_SIZES = (FleetSize(robots=4, rate_hz=120.0),)


@dataclass
class Summary:
    """What :func:`summary_json` writes: filled as the rows are measured."""

    realtime: list[dict[str, Any]] = field(default_factory=list)
    latency: dict[str, float] | None = None
    cpu_ratio: float | None = None
    lockstep_speed: float | None = None
    recording_mb: float | None = None
    telemetry_ratio: float | None = None
    tracking_ratio: float | None = None
    steal_pct: float = 0.0
    load_1min: float = 0.0


def summary_json(s: Summary) -> dict[str, Any]:
    """The ``"summary"`` object of results.json (keys fixed by issue [3/4], see the README)."""
    out: dict[str, Any] = {
        "realtime": s.realtime,
        "steal_pct": round(s.steal_pct, 2),
        "load_1min": round(s.load_1min, 2),
    }
    if s.latency is not None:
        out["latency"] = s.latency
    for key, value in (
        ("cpu_ratio_distributed_vs_inprocess", s.cpu_ratio),
        ("lockstep_speed_4tb3", s.lockstep_speed),
        ("recording_mb_per_robot_minute", s.recording_mb),
        ("telemetry_latency_ratio", s.telemetry_ratio),
    ):
        if value is not None and math.isfinite(value):
            out[key] = round(value, 4)
    return out


def _scenario(size: FleetSize) -> dict[str, Any]:
    data = fleet.with_robots(fleet.load_template(), size.robots)
    return fleet.patched(data, mocap={"rate_hz": size.rate_hz})


def _verdict(value: float | None, target: float, *, below: bool = True) -> str:
    if value is None or not math.isfinite(value):
        return "not measured"
    ok = value <= target if below else value >= target
    if ok:
        return "met"
    by = value / target if below else target / value
    return f"NOT met ({by:.1f}x off)"


def _row(figure: str, value: float | None, reference: str, ratio: float | None, target: str,
         verdict: str) -> Row:  # fmt: skip
    return {"figure": figure, "measured": value, "reference (same run)": reference,
            "ratio": ratio, "target": target, "result": verdict}  # fmt: skip


def _worst_rms(result: FleetResult) -> float:
    robots = result.metrics.get("robots", {})
    values = [r.get("pos_err_rms_m") for r in robots.values()]
    values = [v for v in values if isinstance(v, float) and math.isfinite(v)]
    return max(values) if values else math.nan


def _recording_mb_per_robot_minute(result: FleetResult) -> float:
    rrd = result.run_dir / "recording.rrd"
    sim_s = result.mocap.get("sim_end_s", math.nan)
    if not rrd.exists() or not sim_s or not result.robots:
        return math.nan
    return rrd.stat().st_size / 1e6 / result.robots / (sim_s / 60.0)


def _cpu_per_frame_us(result: FleetResult) -> float:
    """Fleet CPU (all its processes, /proc) per frame over the ticking window."""
    ticks = result.tick_count
    if ticks < 2 or not math.isfinite(result.ticking_s):
        return math.nan
    wall_per_frame_us = 1e6 * result.ticking_s / (ticks - 1)
    return wall_per_frame_us * result.fleet_cpu_pct / 100.0


def run(ctx: Context) -> Table:
    steal = StealMeter()
    s = Summary()
    rows: list[Row] = []
    notes: list[str] = []
    duration_s = ctx.pick(20.0, 12.0)
    runs_each = 2
    sizes = ctx.pick(FULL_SIZES, QUICK_SIZES)
    policy = priority_lib.resolve("auto", "realtime")
    samples = ctx.pick(1500, 600)

    # --- the raw chain, then the realtime fleets, then the chain again ----------------------
    before = zenoh_floor.measure(samples=samples, priority=policy)
    results: dict[FleetSize, list[FleetResult]] = {}
    for size in sizes:
        for i in range(runs_each):
            name = f"sum-rt{size.robots}-{size.rate_hz:.0f}hz-{i}"
            results.setdefault(size, []).append(
                ctx.fleet(name, _scenario(size), options("realtime", duration_s, observe=False))
            )
    after = zenoh_floor.measure(samples=samples, priority=policy)
    chain = np.concatenate([before.chain3_ms, after.chain3_ms])
    chain50, chain99 = percentiles(chain, (50, 99))

    for size, got in results.items():
        fracs = [r.miss_fraction() if r.ok else math.nan for r in got]
        worst = max(fracs) if all(math.isfinite(f) for f in fracs) else math.nan
        s.realtime.append({"robots": size.robots, "rate_hz": size.rate_hz,
                           "missed_frac": None if math.isnan(worst) else round(worst, 6),
                           "runs": len(got)})  # fmt: skip
        target = MISS_4 if size.robots <= 4 else MISS_MORE
        runs_text = ", ".join("failed" if math.isnan(f) else f"{100 * f:.2f} %" for f in fracs)
        rows.append(_row(
            f"missed frame period, {size.robots} TB3 @ {size.rate_hz:.0f} Hz (worse of "
            f"{len(got)})", None if math.isnan(worst) else 100 * worst, f"runs: {runs_text}",
            None, f"< {100 * target:g} %", _verdict(worst, target),
        ))  # fmt: skip

    four = [r for r in results.get(sizes[0], []) if r.ok]
    if not four:
        raise BenchError("no 4-robot realtime run finished: nothing to compare")
    fleet_ms = np.concatenate([r.latency_ms for r in four])
    p50, p99 = percentiles(fleet_ms, (50, 99))
    s.latency = {"pose_to_cmd_p50_ms": round(p50, 4), "pose_to_cmd_p99_ms": round(p99, 4),
                 "raw_chain_p50_ms": round(chain50, 4), "raw_chain_p99_ms": round(chain99, 4)}  # fmt: skip
    rows.append(_row("pose->command p50 ms, 4 TB3 realtime", p50,
                     f"raw 3-hop chain p50 {chain50:.2f} ms", p50 / chain50,
                     f"<= {LATENCY_P50_RATIO:g}x", _verdict(p50 / chain50, LATENCY_P50_RATIO)))  # fmt: skip
    rows.append(_row("pose->command p99 ms, 4 TB3 realtime", p99,
                     f"raw 3-hop chain p99 {chain99:.2f} ms", p99 / chain99,
                     f"<= {LATENCY_P99_RATIO:g}x", _verdict(p99 / chain99, LATENCY_P99_RATIO)))  # fmt: skip

    # --- recording size and telemetry cost (4 TB3 realtime, recording off) ------------------
    mb = float(np.median([_recording_mb_per_robot_minute(r) for r in four]))
    s.recording_mb = mb
    rows.append(_row("recording MB per robot-minute @ 120 Hz", mb, "recording.rrd of the runs",
                     None, f"<= {RECORDING_MB:g} MB", _verdict(mb, RECORDING_MB)))  # fmt: skip
    off = ctx.fleet("sum-rt4-norrd", _scenario(sizes[0]),
                    options("realtime", duration_s, no_rrd=True, observe=False))  # fmt: skip
    # mocap_sim's own p50 (frame published -> command in, every command), recorded or not.
    off50 = off.mocap.get("p50", math.nan)
    if off.returncode == 0 and off.mocap.get("n", 0.0) >= 100 and off50 > 0:
        on50 = float(np.median([r.mocap["p50"] for r in four]))
        s.telemetry_ratio = on50 / off50
        rows.append(_row("command latency p50, recording on / off", on50,
                         f"off: {off50:.2f} ms (mocap_sim)", s.telemetry_ratio,
                         f"<= {TELEMETRY_RATIO:g}x", _verdict(s.telemetry_ratio, TELEMETRY_RATIO)))  # fmt: skip
    else:
        notes.append(f"the recording-off run failed (exit {off.returncode}): {off.run_dir}")

    # --- lockstep: speed, CPU per frame against one process, tracking against realtime -------
    ls = require(ctx.fleet("sum-ls4", _scenario(sizes[0]), lockstep(duration_s)))
    s.lockstep_speed = ls.speed
    rows.append(_row("lockstep speed, 4 TB3 (sim s / wall s)", ls.speed, "real time = 1", None,
                     f">= {LOCKSTEP_SPEED:g}x", _verdict(ls.speed, LOCKSTEP_SPEED, below=False)))  # fmt: skip
    scenario_path = ctx.scenario("sum-ls4", _scenario(sizes[0]))
    inproc_us = _inprocess_cpu_per_frame_us(scenario_path, duration_s, ctx.work_dir)
    dist_us = _cpu_per_frame_us(ls)
    s.cpu_ratio = dist_us / inproc_us
    rows.append(_row("CPU per frame us, distributed lockstep fleet", dist_us,
                     f"in one process (same work): {inproc_us:.0f} us", s.cpu_ratio,
                     f"<= {CPU_RATIO:g}x", _verdict(s.cpu_ratio, CPU_RATIO)))  # fmt: skip
    rt_rms = max(_worst_rms(r) for r in four)
    ls_rms = _worst_rms(ls)
    s.tracking_ratio = rt_rms / ls_rms
    rows.append(_row("worst pos RMS cm, realtime (4 TB3)", 100 * rt_rms,
                     f"lockstep {100 * ls_rms:.3f} cm", s.tracking_ratio,
                     f"<= {TRACKING_RATIO:g}x", _verdict(s.tracking_ratio, TRACKING_RATIO)))  # fmt: skip

    s.steal_pct = steal.percent()
    s.load_1min = os.getloadavg()[0]
    ctx.summary = summary_json(s)
    share = priority_lib.rt_share()
    notes += [
        f"CPU steal over this benchmark {s.steal_pct:.1f} %, load {s.load_1min:.2f} (1 min) at "
        f"its end; each realtime size run {runs_each}x for {duration_s:.0f} s",
        f"priority: {policy}"
        + (
            f" (SCHED_FIFO; the kernel keeps {100 * (1 - share):.0f} % for other processes)"
            if policy == "realtime" and share
            else ""
        ),
        f"raw chain: {len(chain)} round trips at 120 Hz before and after the fleet runs, "
        f"payloads {before.sizes}",
        "missed = commands not at the simulated base before the next frame went out, of all "
        "expected (mocap_sim's count)",
    ]
    return Table(
        name=NAME,
        title="0. Real-time targets (issue [3/4]), each with its reference from the same run",
        columns=("figure", "measured", "reference (same run)", "ratio", "target", "result"),
        rows=rows,
        notes=notes,
    )


def _inprocess_cpu_per_frame_us(scenario_path: Any, duration_s: float, work_dir: Any) -> float:
    """CPU per frame of the in-process fleet (physics, localisation model, every core and the
    recording, one process) on the same scenario: the single-process lower bound."""
    scenario = load(scenario_path)
    out = work_dir / "inprocess-sum"
    out.mkdir(parents=True, exist_ok=True)
    metrics = inprocess.run(scenario, scenario_path, out / "recording.rrd", duration_s=duration_s)
    timing = metrics["inprocess"]
    return 1e6 * float(timing["cpu_s"]) / int(timing["frames"])
