"""Fault metrics of the report from a synthetic recording: when faults were detected (roster
events), when the gaps of the line closed; falls, roster changes and steering read back from the
JSON events of conga.events."""

from __future__ import annotations

import math
import pathlib
from collections.abc import Sequence

import numpy as np
import pytest

from conga import entities, events
from conga.scenario import Scenario, parse
from services.report import extract
from services.report.metrics import fault_metrics
from services.telemetry import RecordingData

NS = 1_000_000_000
DT_NS = NS // 10


def recording(
    series: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
    logged: Sequence[tuple[float, events.Event]] = (),
) -> RecordingData:
    series = series or {}
    texts = tuple((round(t_s * NS), entities.event(e.category), e.text) for t_s, e in logged)
    return RecordingData(
        path=pathlib.Path("synthetic.rrd"),
        application_id="conga",
        recording_id="test",
        has_blueprint=False,
        entities=frozenset(series) | {e for _, e, _ in texts},
        series_by_entity=series,
        events=tuple(sorted(texts)),
    )


def roster(order: tuple[str, ...], states: dict[str, str], reason: str = "") -> events.Event:
    leader = order[0] if order else ""
    return events.roster(
        events.RosterChange(order=order, leader=leader, states=states, reason=reason)
    )


def gap_series(t0_s: float, values: list[float]) -> tuple[np.ndarray, np.ndarray]:
    t = round(t0_s * NS) + DT_NS * np.arange(len(values), dtype=np.int64)
    return t, np.array(values, dtype=float)


def fault(t_s: float, kind: str = "kill_agent", robot: str = "b") -> dict[str, object]:
    return {"t_s": t_s, "kind": kind, "robot": robot}


def test_gap_closed_is_when_every_logged_gap_is_within_tolerance_for_a_second() -> None:
    # b is lost at 1 s; c's gap (2 m then) closes linearly to 1 m by 3 s; d keeps 1 m throughout.
    c = [1.0] * 10 + list(np.linspace(2.0, 1.0, 21)) + [1.0] * 20
    rec = recording({"spacing/c": gap_series(0.0, c), "spacing/d": gap_series(0.0, [1.0] * len(c))})
    (out,) = fault_metrics(rec, [fault(1.0)], {}, {}, spacing_m=1.0)
    # within 5 cm from sample 10 + 19 (1.05 m) on: 2.9 s, i.e. 1.9 s after the fault
    assert out["gap_closed_s"] == pytest.approx(1.9, abs=1e-9)


def test_a_gap_that_does_not_close_before_the_end_is_none() -> None:
    rec = recording({"spacing/c": gap_series(0.0, [1.0] * 10 + [1.5] * 30)})
    (out,) = fault_metrics(rec, [fault(1.0)], {}, {}, spacing_m=1.0)
    assert out["gap_closed_s"] is None


def test_one_bad_gap_among_good_ones_keeps_it_open() -> None:
    c = gap_series(0.0, [1.0] * 10 + [1.5] * 10 + [1.0] * 30)  # open from 1.0 s to 2.0 s
    t, v = gap_series(0.0, [1.0] * 50)
    v[30] = 1.2  # d's single excursion at 3.0 s restarts the hold
    rec = recording({"spacing/c": c, "spacing/d": (t, v)})
    (out,) = fault_metrics(rec, [fault(1.0)], {}, {}, spacing_m=1.0)
    assert out["gap_closed_s"] == pytest.approx(2.1, abs=1e-9)  # from 3.1 s, held to 4.9 s


LINE = {"a": "leader", "b": "follower", "c": "follower"}
B_LOST = {"a": "leader", "b": "lost", "c": "follower"}


def test_a_lost_robot_is_detected_at_the_roster_event_that_says_so() -> None:
    rec = recording(
        logged=[
            (0.0, roster(("a", "b", "c"), LINE, "start")),
            (1.2, events.text(events.ROSTER, "not json")),  # a stray line is no roster change
            (1.3, roster(("a", "c"), {"a": "leader", "c": "follower", "d": "lost"}, "lost")),
            (1.4, roster(("a", "c"), B_LOST, "lost")),
        ]
    )
    (out,) = fault_metrics(rec, [fault(1.0)], {}, {}, spacing_m=1.0)
    assert out["detected_s"] == pytest.approx(0.4, abs=1e-9)
    assert extract.lost_times(rec) == pytest.approx({"d": 1.3, "b": 1.4})
    (late,) = fault_metrics(rec, [fault(1.0) | {"executed_s": 1.1}], {}, {}, spacing_m=1.0)
    assert late["detected_s"] == pytest.approx(0.3, abs=1e-9)  # from when it was executed
    (never,) = fault_metrics(rec, [fault(1.0, robot="c")], {}, {}, spacing_m=1.0)
    assert never["detected_s"] is None


def test_a_restarted_agent_is_detected_at_the_next_roster_change() -> None:
    rec = recording(
        logged=[
            (0.5, roster(("a", "b", "c"), LINE, "start")),
            (2.75, roster(("a", "c", "b"), LINE | {"b": "joining"}, "rejoin")),
        ]
    )
    (out,) = fault_metrics(rec, [fault(2.0, kind="restart_agent")], {}, {}, spacing_m=1.0)
    assert out["detected_s"] == pytest.approx(0.75, abs=1e-9)
    assert extract.final_order(rec, _scenario()) == ["a", "c", "b"]


def test_lost_intervals_open_and_close_with_the_roster() -> None:
    rec = recording(
        logged=[
            (1.0, roster(("a", "c"), B_LOST)),
            (2.0, roster(("a", "c"), B_LOST)),  # still lost: the same interval
            (3.0, roster(("a", "c", "b"), LINE)),
            (4.0, roster(("a", "c"), B_LOST)),
        ]
    )
    assert extract.lost_intervals(rec) == {"b": [(1.0, 3.0), (4.0, math.inf)]}
    assert extract.final_roles(rec, _scenario()) == {"a": "leader", "b": "lost", "c": "follower"}


def test_falls_are_read_from_fall_events() -> None:
    rec = recording(
        logged=[
            (2.0, events.fall("b", 1.95)),
            (3.0, events.fall("b", 2.95)),  # only the first fall of a robot counts
            (3.5, events.fall("z", 3.5)),  # not in this run
            (4.0, events.text(events.FALL, "c fell")),  # not a fall event: ignored
            (5.0, events.fall("c", 5.0)),
        ]
    )
    assert extract.falls(rec, ("a", "b", "c")) == pytest.approx({"b": 2.0, "c": 5.0})
    assert extract.falls(recording(), ("a", "b")) == {}


def test_steering_events_are_the_applied_teleop_events() -> None:
    def teleop(kind: str, value: float, rejected: str | None = None) -> events.Event:
        return events.teleop(
            events.TeleopApplied(kind=kind, value=value, source="k", rejected=rejected)
        )

    rec = recording(
        logged=[
            (1.0, teleop("turn", 0.3)),
            (2.0, teleop("speed", 0.2, rejected="old_teleop")),
            (3.0, teleop("speed", 0.1)),
            (4.0, events.text(events.TELEOP, "garbage")),
        ]
    )
    assert extract.steering_events(rec) == [(1.0, "turn", 0.3), (3.0, "speed", 0.1)]


def _scenario() -> Scenario:
    return parse(
        {
            "fleet": {"spacing_m": 1.0, "speed_mps": 0.18},
            "robots": [{"id": "a"}, {"id": "b"}, {"id": "c"}],
        }
    )
