"""The report's text table (what `conga launch` and `conga report` print)."""

from __future__ import annotations

import math
from typing import Any


def json_safe(value: Any) -> Any:
    """NaN/inf (e.g. an RMS over an empty window of a run stopped early) become null."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


def format_table(metrics: dict[str, Any]) -> str:
    def f(v: Any, scale: float = 1.0, digits: int = 3) -> str:
        return "-" if v is None else f"{v * scale:.{digits}f}"

    lines = [
        f"scenario {metrics['scenario']}  clock {metrics['clock']}  "
        f"sim {metrics['sim_duration_s']:.1f} s",
        f"{'robot':<8} {'kind':<11} {'role':<9} {'pos rms cm':>10} {'pos max cm':>10} "
        f"{'head rms deg':>12} {'xtrack max cm':>13}",
    ]
    for rid, r in metrics["robots"].items():
        lines.append(
            f"{rid:<8} {r['kind']:<11} {r['final_role']:<9} {f(r.get('pos_err_rms_m'), 100, 2):>10} "
            f"{f(r.get('pos_err_max_m'), 100, 2):>10} "
            f"{f(r.get('heading_err_rms_rad'), 180 / math.pi, 2):>12} "
            f"{f(r.get('cross_track_max_m'), 100, 2):>13}"
        )
    for rid, r in metrics["robots"].items():
        if r.get("fell"):
            at = r.get("fell_at_s")
            lines.append(
                f"FAILURE: {rid} ({r['kind']}) fell" + ("" if at is None else f" at {at:.2f} s")
            )
    sp = metrics["spacing"]
    lines.append(
        f"gap error (target {sp['target_m']} m): rms {f(sp['gap_err_rms_m'], 100, 2)} cm, "
        f"min {f(sp['gap_err_min_m'], 100, 2)} cm, max {f(sp['gap_err_max_m'], 100, 2)} cm; "
        f"min separation {f(metrics['min_separation_m'], 1, 3)} m"
    )
    settles = [
        f"{e['kind']}@{e['t_s']:.1f}s:{f(e['settle_s'], 1, 2)}" for e in metrics["steering_events"]
    ]
    lines.append("settle [s]: " + (", ".join(settles) or "no steering events"))
    for fault in metrics["faults"]:
        lines.append(
            f"fault {fault['kind']} {fault.get('robot', '')} @{fault['t_s']:.1f}s: "
            f"detected {f(fault['detected_s'], 1, 3)} s, recovered {f(fault['recovered_s'], 1, 2)} s, "
            f"gaps closed {f(fault.get('gap_closed_s'), 1, 2)} s"
        )
    if metrics.get("min_distance_to_lost_m") is not None:
        lines.append(f"min distance to a lost robot {metrics['min_distance_to_lost_m']:.3f} m")
    lat = metrics["latency_ms"]
    lines.append(
        f"pose->cmd latency p50 {f(lat['pose_to_cmd_p50'], 1, 2)} ms, "
        f"p99 {f(lat['pose_to_cmd_p99'], 1, 2)} ms; deadline misses {metrics['deadline_misses']}"
    )
    return "\n".join(lines)
