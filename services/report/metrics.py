"""The run's figures: tracking errors after the convergence window, settle times per steering
event, gaps, separations, latency, and per-fault detection, recovery and gap closing."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from conga import entities
from conga.kinds import KINDS, SettleTolerance
from conga.metrics import align, percentile, rms, settle_time
from conga.scenario import Scenario
from services.report.extract import (
    NS,
    ReportError,
    RobotSeries,
    event_texts,
    falls,
    final_order,
    final_roles,
    lost_intervals,
    lost_times,
    poses_all,
    robot_series,
    steering_events,
)
from services.telemetry import RecordingData

SCHEMA = 1
CONVERGENCE_S = 2.0
SETTLE_HOLD_S = 1.0
GAP_TOL_M = 0.05  # a gap counts as closed within this of the spacing (the fleet issue's gap bar)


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

    have = set(rec.series_entities())
    gaps = [rec.series(entities.spacing(rid)) for rid in ids[1:] if entities.spacing(rid) in have]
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

    latency = rec.series(entities.LATENCY)[1] if entities.LATENCY in have else np.zeros(0)
    misses = (
        rec.series(entities.DEADLINE_MISSES)[1] if entities.DEADLINE_MISSES in have else np.zeros(0)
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
    known = KINDS.get(kind)
    tol = known.settle if known is not None else SettleTolerance(pos_m=0.02, heading_rad=0.05)
    return tol.pos_m, tol.heading_rad


def _ns(t_s: np.ndarray) -> np.ndarray:
    return np.round(t_s * 1e9).astype(np.int64)


def _is_lost(spans: list[tuple[float, float]], t_s: np.ndarray) -> np.ndarray:
    lost = np.zeros(len(t_s), dtype=bool)
    for a, b in spans:
        lost |= (t_s >= a) & (t_s < b)
    return lost


def separations(rec: RecordingData, ids: tuple[str, ...]) -> tuple[float | None, float | None]:
    """(min separation among live robots, min distance from a live robot to a lost one), truth."""
    truth = poses_all(rec, ids)
    spans = lost_intervals(rec)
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
    roster_changes = [t for t, _ in event_texts(rec, "roster")]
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
        if entities.robot_of_spacing(entity) is None:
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
        ent = entities.robot_series(rid, "cmd", "u")
        if ent not in rec.series_entities():
            continue
        t, u = rec.series(ent)
        t = t * NS
        after = (t >= t0) & (np.abs(u) < 1e-9)
        if not after.any():
            return None
        worst = max(worst, float(t[after][0] - t0))
    return worst
