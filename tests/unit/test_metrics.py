from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

from conga import entities, events
from conga.metrics import align, rms, settle_time, tracking_errors
from conga.scenario import parse
from services.report import compute_metrics
from services.telemetry import RecordingData

T = np.arange(0, 10, 0.01)


def test_settle_time_needs_the_hold() -> None:
    ok = T >= 3.0
    assert settle_time(T, ok, 2.0, hold_s=1.0) == pytest.approx(1.0)
    # A violation later restarts the clock.
    ok2 = ok & ~((T > 3.5) & (T < 3.6))
    assert settle_time(T, ok2, 2.0, hold_s=1.0) == pytest.approx(1.6, abs=0.011)
    assert settle_time(T, np.zeros_like(T, dtype=bool), 2.0) is None


def test_settle_cut_by_next_event_counts_but_not_by_end_of_data() -> None:
    ok = T >= 9.5
    assert settle_time(T, ok, 9.0, hold_s=1.0) is None
    ok = T >= 4.5
    assert settle_time(T, ok, 4.0, hold_s=1.0, t_next_event_s=5.0) == pytest.approx(0.5)


def test_tracking_errors_cross_track_sign() -> None:
    ref = np.array([[0.0, 0.0, np.pi / 2]])
    truth = np.array([[-0.1, 0.0, np.pi / 2 + 0.2]])  # left of a path heading north
    pos, head, cross = tracking_errors(truth, ref)
    assert pos[0] == pytest.approx(0.1) and head[0] == pytest.approx(0.2)
    assert cross[0] == pytest.approx(0.1)


def test_align_and_rms() -> None:
    ia, ib = align(np.array([1, 2, 3, 5]), np.array([2, 3, 4, 5]))
    assert ia.tolist() == [1, 2, 3] and ib.tolist() == [0, 1, 3]
    assert rms(np.array([3.0, -3.0])) == 3.0


# --- the report's metrics from a synthetic recording (services.report) -------------------------


def _recording(offset_m: float) -> RecordingData:
    """Two robots 1 m apart on +x for 6 s at 10 Hz; b's truth is ``offset_m`` left of its
    reference; b falls at 3 s; one turn command at 1 s; then b is lost at 4 s."""
    t_ns = (np.arange(60) * 100_000_000).astype(np.int64)
    x = 0.1 * np.arange(60) * 0.18
    series: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for rid, x0, dy in (("a", 1.0, 0.0), ("b", 0.0, offset_m)):
        for group, y in (("truth", dy), ("reference", 0.0)):
            values = {"x": x + x0, "y": np.full(60, y), "theta": np.zeros(60)}
            for name, v in values.items():
                series[entities.robot_series(rid, group, name)] = (t_ns, v)  # type: ignore[arg-type]
    series[entities.spacing("b")] = (t_ns, np.full(60, 1.02))
    turn = events.teleop(events.TeleopApplied(kind="turn", value=0.3, source="script"))
    lost = events.roster(
        events.RosterChange(
            order=("a",), leader="a", states={"a": "leader", "b": "lost"}, reason="lost"
        )
    )
    logged = [(1.0, turn), (3.0, events.fall("b", 3.0)), (4.0, lost)]
    texts = tuple((round(t * 1e9), entities.event(e.category), e.text) for t, e in logged)
    return RecordingData(
        path=pathlib.Path("synthetic.rrd"),
        application_id="conga",
        recording_id="test",
        has_blueprint=False,
        entities=frozenset(series) | {e for _, e, _ in texts},
        series_by_entity=series,
        events=texts,
    )


def test_report_metrics_of_a_synthetic_run() -> None:
    scenario = parse(
        {"fleet": {"spacing_m": 1.0, "speed_mps": 0.18}, "robots": [{"id": "a"}, {"id": "b"}]}
    )
    out = compute_metrics(_recording(0.01), scenario, "lockstep", [])
    a, b = out["robots"]["a"], out["robots"]["b"]
    assert a["pos_err_rms_m"] == 0.0 and a["fell"] is False and a["fell_at_s"] is None
    assert b["pos_err_rms_m"] == pytest.approx(0.01) and b["cross_track_max_m"] == pytest.approx(
        0.01
    )
    assert b["fell"] is True and b["fell_at_s"] == pytest.approx(3.0)
    assert (a["final_role"], b["final_role"]) == ("leader", "lost")
    assert out["final_order"] == ["a"]
    assert out["spacing"]["gap_err_rms_m"] == pytest.approx(0.02)
    apart_m = math.hypot(1.0, 0.01)
    assert out["min_separation_m"] == pytest.approx(apart_m, abs=1e-12)  # until b was lost
    assert out["min_distance_to_lost_m"] == pytest.approx(apart_m, abs=1e-12)
    (turn,) = out["steering_events"]
    assert (turn["t_s"], turn["kind"], turn["value"]) == (pytest.approx(1.0), "turn", 0.3)
    assert turn["settle_s"] == pytest.approx(0.0)  # within 2 cm of the reference throughout
    far = compute_metrics(_recording(0.05), scenario, "lockstep", [])
    assert far["steering_events"][0]["settle_s"] is None  # b is never within 2 cm
