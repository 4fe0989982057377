"""What the report takes out of a recording: per-robot pose and reference series, and the events
(steering, roster changes, falls) decoded by :mod:`conga.events`."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from conga import entities, events
from conga.metrics import align, tracking_errors
from conga.scenario import Scenario
from services.telemetry import UNTIMED_NS, RecordingData

NS = 1e-9


class ReportError(RuntimeError):
    """The run directory lacks what a report needs."""


@dataclass(frozen=True, kw_only=True)
class RobotSeries:
    t_s: np.ndarray
    truth: np.ndarray
    """(N, 3) x, y, theta: ground truth, or the localisation's measurement without a simulator."""
    ref: np.ndarray  # (N, 3)
    pos_err: np.ndarray
    head_err: np.ndarray
    cross: np.ndarray
    source: str
    """Where ``truth`` came from: "truth" (the simulator) or "measured" (the localisation)."""


def xyt(
    rec: RecordingData, robot_id: str, group: entities.SeriesGroup
) -> tuple[np.ndarray, np.ndarray]:
    series = [rec.series(entities.robot_series(robot_id, group, c)) for c in ("x", "y", "theta")]
    t = series[0][0]
    for tc, _ in series[1:]:
        if len(tc) != len(t) or not np.array_equal(tc, t):
            raise ReportError(
                f"{entities.robot_group(robot_id, group)}: x, y, theta are not logged at the "
                "same stamps"
            )
    return t, np.column_stack([v for _, v in series])


def pose_source(rec: RecordingData, robot_id: str) -> str | None:
    """Which pose series a robot has: "truth", else "measured", else None."""
    have = set(rec.series_entities())
    for group in ("truth", "measured"):
        if entities.robot_series(robot_id, group, "x") in have:  # type: ignore[arg-type]
            return group
    return None


def robot_series(rec: RecordingData, robot_id: str) -> RobotSeries | None:
    source = pose_source(rec, robot_id)
    if source is None or entities.robot_series(robot_id, "reference", "x") not in set(
        rec.series_entities()
    ):
        return None
    t_truth, truth = xyt(rec, robot_id, source)  # type: ignore[arg-type]
    t_ref, ref = xyt(rec, robot_id, "reference")
    ia, ib = align(t_truth, t_ref)
    truth, ref = truth[ia], ref[ib]
    pos, head, cross = tracking_errors(truth, ref)
    return RobotSeries(
        t_s=t_truth[ia] * NS,
        truth=truth,
        ref=ref,
        pos_err=pos,
        head_err=head,
        cross=cross,
        source=source,
    )


def event_texts(rec: RecordingData, category: str) -> list[tuple[float, str]]:
    entity = entities.event(category)
    return [(t * NS, text) for t, ent, text in rec.text_events() if ent == entity]


def steering_events(rec: RecordingData) -> list[tuple[float, str, float]]:
    """(t_s, kind, value) of teleop commands as the coordinator applied them."""
    return [(t, c.kind, c.value) for t, c in events.steering(event_texts(rec, events.TELEOP))]


def rosters(rec: RecordingData) -> list[tuple[float, events.RosterChange]]:
    """(t_s, change) of every roster change the coordinator logged."""
    out = []
    for t, text in event_texts(rec, events.ROSTER):
        change = events.parse_roster(text)
        if change is not None:
            out.append((t, change))
    return out


def final_order(rec: RecordingData, scenario: Scenario) -> list[str]:
    """The line order of the last roster change (the scenario's order if it never changed)."""
    order = list(scenario.robot_ids)
    for _, change in rosters(rec):
        order = list(change.order)
    return order


def final_roles(rec: RecordingData, scenario: Scenario) -> dict[str, str]:
    roles = {rid: ("leader" if i == 0 else "follower") for i, rid in enumerate(scenario.robot_ids)}
    for _, change in rosters(rec):
        for rid, state in change.states.items():
            if rid in roles:
                roles[rid] = {"leader": "leader", "lost": "lost"}.get(state, "follower")
    return roles


def falls(rec: RecordingData, robot_ids: tuple[str, ...]) -> dict[str, float]:
    """Time of each robot's fall (mocap_sim logs one event per fall; robots that stood: absent)."""
    out: dict[str, float] = {}
    for t, text in event_texts(rec, events.FALL):
        fall = events.parse_fall(text)
        if fall is not None and fall.robot_id in robot_ids:
            out.setdefault(fall.robot_id, t)
    return out


def lost_intervals(rec: RecordingData) -> dict[str, list[tuple[float, float]]]:
    """Per robot, the [start, end) intervals during which the roster said it was lost."""
    spans: dict[str, list[tuple[float, float]]] = {}
    open_at: dict[str, float] = {}
    for t, change in rosters(rec):
        for rid, state in change.states.items():
            if state == "lost" and rid not in open_at:
                open_at[rid] = t
            elif state != "lost" and rid in open_at:
                spans.setdefault(rid, []).append((open_at.pop(rid), t))
    for rid, t in open_at.items():
        spans.setdefault(rid, []).append((t, math.inf))
    return spans


def lost_times(rec: RecordingData) -> dict[str, float]:
    """First time each robot was declared lost (roster events)."""
    return {rid: spans[0][0] for rid, spans in lost_intervals(rec).items()}


def poses_all(rec: RecordingData, ids: tuple[str, ...]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Every robot's pose series (ground truth, else measured)."""
    out = {}
    for rid in ids:
        source = pose_source(rec, rid)
        if source is not None:
            out[rid] = xyt(rec, rid, source)  # type: ignore[arg-type]
    return out


def normalised(rec: RecordingData) -> RecordingData:
    """The recording with its times counted from the run's start: the first reference the
    coordinator sent (a simulated run starts at 0 anyway; a real site's clock is UNIX time)."""
    starts = [
        int(rec.series_by_entity[e][0][0])
        for e in rec.series_by_entity
        if "/reference/" in e and len(rec.series_by_entity[e][0])
    ]
    origin = min(starts, default=0)
    if origin == 0:
        return rec
    series = {e: (t - origin, v) for e, (t, v) in rec.series_by_entity.items()}
    events = tuple((t - origin if t != UNTIMED_NS else t, e, x) for t, e, x in rec.events)
    return dataclasses.replace(rec, series_by_entity=series, events=events)
