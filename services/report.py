"""`conga report RUN_DIR`: metrics and plots of a run, from its Rerun recording.

Errors are ground truth (mocap_sim's ``robots/<id>/truth/*``) against the references the coordinator
sent (``robots/<id>/reference/*``) at the same simulation stamps, after a convergence window. Gaps come
from the coordinator's measured arc-length positions; separations from ground truth. Writes
``RUN_DIR/metrics.json`` (schema 1) and PNG plots like the paper's figures.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from conga.metrics import align, percentile, rms, settle_time, tracking_errors
from conga.scenario import Scenario, load
from conga.telemetry import RecordingData, read_recording

log = logging.getLogger(__name__)

SCHEMA = 1
CONVERGENCE_S = 2.0
SETTLE_HOLD_S = 1.0
# Settle tolerances per robot kind (a walking body sways: the quadruped issue sets 5 cm / 0.1 rad).
SETTLE_TOL: dict[str, tuple[float, float]] = {"turtlebot3": (0.02, 0.05), "laikago": (0.05, 0.1)}
NS = 1e-9
GAP_TOL_M = 0.05  # a gap counts as closed within this of the spacing (the fleet issue's gap bar)


class ReportError(RuntimeError):
    """The run directory lacks what a report needs."""


@dataclass(frozen=True, kw_only=True)
class RobotSeries:
    t_s: np.ndarray
    truth: np.ndarray  # (N, 3) x, y, theta
    ref: np.ndarray  # (N, 3)
    pos_err: np.ndarray
    head_err: np.ndarray
    cross: np.ndarray


def _xyt(rec: RecordingData, prefix: str) -> tuple[np.ndarray, np.ndarray]:
    series = [rec.series(f"{prefix}/{c}") for c in ("x", "y", "theta")]
    t = series[0][0]
    for tc, _ in series[1:]:
        if len(tc) != len(t) or not np.array_equal(tc, t):
            raise ReportError(f"{prefix}: x, y, theta are not logged at the same stamps")
    return t, np.column_stack([v for _, v in series])


def robot_series(rec: RecordingData, robot_id: str) -> RobotSeries | None:
    entities = set(rec.series_entities())
    if (
        f"robots/{robot_id}/truth/x" not in entities
        or f"robots/{robot_id}/reference/x" not in entities
    ):
        return None
    t_truth, truth = _xyt(rec, f"robots/{robot_id}/truth")
    t_ref, ref = _xyt(rec, f"robots/{robot_id}/reference")
    ia, ib = align(t_truth, t_ref)
    truth, ref = truth[ia], ref[ib]
    pos, head, cross = tracking_errors(truth, ref)
    return RobotSeries(
        t_s=t_truth[ia] * NS, truth=truth, ref=ref, pos_err=pos, head_err=head, cross=cross
    )


def _events(rec: RecordingData, category: str) -> list[tuple[float, str]]:
    return [(t * NS, text) for t, ent, text in rec.text_events() if ent == f"events/{category}"]


def steering_events(rec: RecordingData) -> list[tuple[float, str, float]]:
    """(t_s, kind, value) of teleop commands as the coordinator applied them."""
    out = []
    for t, text in _events(rec, "teleop"):
        parts = text.split()
        if not parts or parts[0] not in ("turn", "speed", "stop", "resume", "estop", "release"):
            continue
        try:
            value = float(parts[1]) if len(parts) > 1 else 0.0
        except ValueError:
            value = 0.0
        out.append((t, parts[0], value))
    return out


def final_order(rec: RecordingData, scenario: Scenario) -> list[str]:
    """The line order of the last roster change (the scenario's order if it never changed)."""
    order = list(scenario.robot_ids)
    for _, roster in _rosters(rec):
        if isinstance(roster.get("order"), list):
            order = [str(r) for r in roster["order"]]
    return order


FELL = "fell"
"""mocap_sim's fault event for a robot that fell over: ``"<robot_id> fell at <t> s ..."``."""


def fall_event(robot_id: str, t_s: float) -> str:
    """The ``fault`` event text mocap_sim logs when a robot falls (what :func:`falls` reads)."""
    return f"{robot_id} {FELL} at {t_s:.3f} s"


def falls(rec: RecordingData, robot_ids: tuple[str, ...]) -> dict[str, float]:
    """Sim time of each robot's fall (mocap_sim logs one event per fall; robots that stood: absent)."""
    out: dict[str, float] = {}
    for t, text in _events(rec, "fault"):
        parts = text.split()
        if len(parts) >= 2 and parts[1] == FELL and parts[0] in robot_ids:
            out.setdefault(parts[0], t)
    return out


def final_roles(rec: RecordingData, scenario: Scenario) -> dict[str, str]:
    roles = {rid: ("leader" if i == 0 else "follower") for i, rid in enumerate(scenario.robot_ids)}
    for _, roster in _rosters(rec):
        for rid, state in roster.get("states", {}).items():
            if rid in roles:
                roles[rid] = {"leader": "leader", "lost": "lost"}.get(state, "follower")
    return roles


def compute_metrics(
    rec: RecordingData,
    scenario: Scenario,
    clock: str,
    faults: list[dict[str, Any]] | None = None,
) -> dict[str, Any]:
    ids = scenario.robot_ids
    series = {rid: robot_series(rec, rid) for rid in ids}
    missing = [rid for rid, s in series.items() if s is None]
    if len(missing) == len(ids):
        raise ReportError("the recording has no truth/reference series for any robot")
    roles = final_roles(rec, scenario)
    kinds = {r.robot_id: r.kind for r in scenario.robots}
    fell = falls(rec, ids)
    robots: dict[str, Any] = {}
    for rid in ids:
        s = series[rid]
        entry: dict[str, Any] = {
            "kind": kinds[rid],
            "final_role": roles[rid],
            "fell": rid in fell,
            "fell_at_s": fell.get(rid),
        }
        if s is not None:
            m = s.t_s >= CONVERGENCE_S
            entry.update(
                pos_err_rms_m=rms(s.pos_err[m]),
                pos_err_max_m=float(np.max(s.pos_err[m], initial=0.0)),
                heading_err_rms_rad=rms(s.head_err[m]),
                cross_track_max_m=float(np.max(np.abs(s.cross[m]), initial=0.0)),
            )
        robots[rid] = entry

    gaps = [
        rec.series(f"spacing/{rid}") for rid in ids[1:] if f"spacing/{rid}" in rec.series_entities()
    ]
    gap_err = (
        np.concatenate([v[t * NS >= CONVERGENCE_S] - scenario.fleet.spacing_m for t, v in gaps])
        if gaps
        else np.zeros(0)
    )

    events = steering_events(rec)
    stamps, ok = _ok_timeline(series, kinds)
    steering = []
    tolerances = _settle_tolerances(kinds)
    for k, (t_ev, kind, value) in enumerate(events):
        t_next = events[k + 1][0] if k + 1 < len(events) else None
        settle = settle_time(stamps, ok, t_ev, hold_s=SETTLE_HOLD_S, t_next_event_s=t_next)
        steering.append(
            {
                "t_s": t_ev,
                "kind": kind,
                "value": value,
                "settle_s": settle,
                "settle_tol": tolerances,
            }
        )
    live_min, lost_min = separations(rec, ids)

    latency = (
        rec.series("latency/pose_to_cmd_ms")[1]
        if "latency/pose_to_cmd_ms" in rec.series_entities()
        else np.zeros(0)
    )
    misses = (
        rec.series("meta/deadline_misses")[1]
        if "meta/deadline_misses" in rec.series_entities()
        else np.zeros(0)
    )
    duration = float(stamps[-1]) if len(stamps) else 0.0
    return {
        "schema": SCHEMA,
        "scenario": scenario.name,
        "clock": clock,
        "sim_duration_s": duration,
        "robots": robots,
        "spacing": {
            "target_m": scenario.fleet.spacing_m,
            "gap_err_rms_m": rms(gap_err) if len(gap_err) else None,
            "gap_err_min_m": float(gap_err.min()) if len(gap_err) else None,
            "gap_err_max_m": float(gap_err.max()) if len(gap_err) else None,
        },
        "final_order": final_order(rec, scenario),
        "min_separation_m": live_min,
        "min_distance_to_lost_m": lost_min,
        "steering_events": steering,
        "faults": fault_metrics(
            rec, faults or [], series, kinds, spacing_m=scenario.fleet.spacing_m
        ),
        "latency_ms": {
            "pose_to_cmd_p50": percentile(latency, 50),
            "pose_to_cmd_p99": percentile(latency, 99),
        },
        "deadline_misses": int(misses[-1]) if len(misses) else 0,
        "missing_robots": missing,
    }


def _ok_timeline(
    series: dict[str, RobotSeries | None], kinds: dict[str, str]
) -> tuple[np.ndarray, np.ndarray]:
    """Union of all stamps, and whether every robot that has a reference at a stamp is in tolerance.

    A robot constrains only the stamps at which the coordinator sent it a reference, so a lost
    robot (no more references) does not hold the others' settle time hostage.
    """
    present = [(rid, s) for rid, s in series.items() if s is not None]
    if not present:
        return np.zeros(0), np.zeros(0, dtype=bool)
    stamps = np.unique(np.concatenate([_ns(s.t_s) for _, s in present]))
    ok = np.ones(len(stamps), dtype=bool)
    for rid, s in present:
        tol_m, tol_rad = _tol(kinds[rid])
        good = (s.pos_err <= tol_m) & (s.head_err <= tol_rad)
        idx = np.searchsorted(stamps, _ns(s.t_s))
        ok[idx[~good]] = False
    return stamps * NS, ok


def _settle_tolerances(kinds: dict[str, str]) -> dict[str, dict[str, float]]:
    """The settle tolerance of each robot kind in the fleet (every robot is held to its kind's)."""
    return {
        kind: dict(zip(("pos_m", "heading_rad"), _tol(kind), strict=True))
        for kind in sorted(set(kinds.values()))
    }


def _tol(kind: str) -> tuple[float, float]:
    return SETTLE_TOL.get(kind, SETTLE_TOL["turtlebot3"])


def _ns(t_s: np.ndarray) -> np.ndarray:
    return np.round(t_s * 1e9).astype(np.int64)


def _rosters(rec: RecordingData) -> list[tuple[float, dict[str, Any]]]:
    """(t_s, roster) of every roster change the coordinator logged (JSON events)."""
    out = []
    for t, text in _events(rec, "roster"):
        try:
            roster = json.loads(text)
        except json.JSONDecodeError:
            continue
        if isinstance(roster, dict):
            out.append((t, roster))
    return out


def lost_times(rec: RecordingData) -> dict[str, float]:
    """First time each robot was declared lost (roster events)."""
    return {rid: spans[0][0] for rid, spans in _lost_intervals(rec).items()}


def _lost_intervals(rec: RecordingData) -> dict[str, list[tuple[float, float]]]:
    """Per robot, the [start, end) intervals during which the roster said it was lost."""
    spans: dict[str, list[tuple[float, float]]] = {}
    open_at: dict[str, float] = {}
    for t, roster in _rosters(rec):
        for rid, state in roster.get("states", {}).items():
            if state == "lost" and rid not in open_at:
                open_at[rid] = t
            elif state != "lost" and rid in open_at:
                spans.setdefault(rid, []).append((open_at.pop(rid), t))
    for rid, t in open_at.items():
        spans.setdefault(rid, []).append((t, math.inf))
    return spans


def _truth_all(
    rec: RecordingData, ids: tuple[str, ...]
) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for rid in ids:
        if f"robots/{rid}/truth/x" in rec.series_entities():
            t, xyt = _xyt(rec, f"robots/{rid}/truth")
            out[rid] = (t, xyt)
    return out


def _is_lost(spans: list[tuple[float, float]], t_s: np.ndarray) -> np.ndarray:
    lost = np.zeros(len(t_s), dtype=bool)
    for a, b in spans:
        lost |= (t_s >= a) & (t_s < b)
    return lost


def separations(rec: RecordingData, ids: tuple[str, ...]) -> tuple[float | None, float | None]:
    """(min separation among live robots, min distance from a live robot to a lost one), truth."""
    truth = _truth_all(rec, ids)
    spans = _lost_intervals(rec)
    live_min, lost_min = math.inf, math.inf
    names = list(truth)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            (ta, pa), (tb, pb) = truth[a], truth[b]
            ia, ib = align(ta, tb)
            if not len(ia):
                continue
            t = ta[ia] * NS
            d = np.hypot(pa[ia, 0] - pb[ib, 0], pa[ia, 1] - pb[ib, 1])
            la, lb = _is_lost(spans.get(a, []), t), _is_lost(spans.get(b, []), t)
            both_live = ~la & ~lb
            one_lost = la ^ lb
            if both_live.any():
                live_min = min(live_min, float(d[both_live].min()))
            if one_lost.any():
                lost_min = min(lost_min, float(d[one_lost].min()))
    return (None if live_min == math.inf else live_min, None if lost_min == math.inf else lost_min)


def fault_metrics(
    rec: RecordingData,
    faults: list[dict[str, Any]],
    series: dict[str, RobotSeries | None],
    kinds: dict[str, str],
    *,
    spacing_m: float,
) -> list[dict[str, Any]]:
    """detected_s (until the roster changed, or for a coordinator loss until every robot's command
    was zero), recovered_s (until every remaining robot is back within the settle tolerance for
    1 s) and gap_closed_s (until every gap of the line is within GAP_TOL_M of the spacing for 1 s)
    per executed fault."""
    lost = lost_times(rec)
    stamps, ok = _ok_timeline(series, kinds)
    gap_stamps, gap_ok = _gap_timeline(rec, spacing_m)
    roster_changes = [t for t, _ in _events(rec, "roster")]
    out = []
    for k, f in enumerate(faults):
        t0 = float(f.get("executed_s", f["t_s"]))
        t_next = (
            float(faults[k + 1].get("executed_s", faults[k + 1]["t_s"]))
            if k + 1 < len(faults)
            else None
        )
        robot = f.get("robot", "")
        detected: float | None = None
        if f["kind"] in ("kill_agent", "hang_agent", "restart_agent", "mocap_dropout"):
            if robot in lost and lost[robot] >= t0 - 1e-9:
                detected = lost[robot] - t0
            elif f["kind"] == "restart_agent":
                later = [t for t in roster_changes if t >= t0]
                detected = later[0] - t0 if later else None
        elif f["kind"] in ("kill_coordinator", "restart_coordinator"):
            detected = _all_stopped_after(rec, kinds, t0)
        recovered = settle_time(stamps, ok, t0, hold_s=SETTLE_HOLD_S, t_next_event_s=t_next)
        closed = settle_time(gap_stamps, gap_ok, t0, hold_s=SETTLE_HOLD_S, t_next_event_s=t_next)
        out.append({**f, "detected_s": detected, "recovered_s": recovered, "gap_closed_s": closed})
    return out


def _gap_timeline(rec: RecordingData, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Per coordinator stamp (s): whether every gap it logged (the followers of the line then)
    was within GAP_TOL_M of the spacing."""
    bad: dict[int, bool] = {}
    for entity in rec.series_entities():
        if not entity.startswith("spacing/"):
            continue
        t_ns, gap = rec.series(entity)
        for t, g in zip(t_ns.tolist(), (np.abs(gap - spacing_m) > GAP_TOL_M).tolist(), strict=True):
            bad[t] = bad.get(t, False) or g
    stamps = sorted(bad)
    return np.array(stamps, dtype=float) * NS, np.array([not bad[t] for t in stamps], dtype=bool)


def _all_stopped_after(rec: RecordingData, kinds: dict[str, str], t0: float) -> float | None:
    """Seconds after ``t0`` until every robot's commanded speed was zero (coordinator loss)."""
    worst = 0.0
    for rid in kinds:
        ent = f"robots/{rid}/cmd/u"
        if ent not in rec.series_entities():
            continue
        t, u = rec.series(ent)
        t = t * NS
        after = (t >= t0) & (np.abs(u) < 1e-9)
        if not after.any():
            return None
        worst = max(worst, float(t[after][0] - t0))
    return worst


def plot(rec: RecordingData, scenario: Scenario, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = {rid: robot_series(rec, rid) for rid in scenario.robot_ids}
    events = steering_events(rec)
    written = []
    fig, (ax_p, ax_h) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for rid, s in series.items():
        if s is None:
            continue
        ax_p.plot(s.t_s, s.pos_err * 100, label=rid, lw=0.8)
        ax_h.plot(s.t_s, np.degrees(s.head_err), label=rid, lw=0.8)
    for t, kind, _ in events:
        for ax in (ax_p, ax_h):
            ax.axvline(t, color="k" if kind == "turn" else "tab:gray", ls="--", lw=0.6)
    ax_p.set_ylabel("position error [cm]")
    ax_h.set_ylabel("heading error [deg]")
    ax_h.set_xlabel("simulation time [s] (dashed: steering commands)")
    ax_p.legend(loc="upper right", ncol=4)
    ax_p.set_title(f"{scenario.name}: tracking error per robot (ground truth vs reference)")
    fig.tight_layout()
    p = out_dir / "errors.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)

    fig, ax = plt.subplots(figsize=(8, 8))
    for rid, s in series.items():
        if s is None:
            continue
        ax.plot(s.ref[:, 0], s.ref[:, 1], "k-", lw=0.5, alpha=0.4)
        ax.plot(s.truth[:, 0], s.truth[:, 1], lw=1.0, label=rid)
        ax.plot(s.truth[-1, 0], s.truth[-1, 1], "o")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend()
    ax.set_title(f"{scenario.name}: XY (thin black: references)")
    fig.tight_layout()
    p = out_dir / "xy.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written


def report(run_dir: Path, *, clock: str | None = None) -> dict[str, Any]:
    rrd = run_dir / "recording.rrd"
    scenario_file = run_dir / "scenario.toml"
    if not rrd.exists():
        raise ReportError(f"{rrd} not found (run `conga launch` first, or merge the .rrd files)")
    if not scenario_file.exists():
        raise ReportError(f"{scenario_file} not found (conga launch copies the scenario there)")
    scenario = load(scenario_file)
    meta_file = run_dir / "run.json"
    meta = json.loads(meta_file.read_text()) if meta_file.exists() else {}
    rec = read_recording(rrd)
    metrics = compute_metrics(
        rec, scenario, clock or meta.get("clock", scenario.run.clock), meta.get("faults", [])
    )
    metrics = json_safe(metrics)
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, allow_nan=False))
    plot(rec, scenario, run_dir)
    return metrics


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
