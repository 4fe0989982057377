"""Fault metrics of the report from a synthetic recording: when the gaps of the line closed."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from conga.telemetry import RecordingData
from services import report

NS = 1_000_000_000
DT_NS = NS // 10


def recording(series: dict[str, tuple[np.ndarray, np.ndarray]]) -> RecordingData:
    return RecordingData(
        path=pathlib.Path("synthetic.rrd"),
        application_id="conga",
        recording_id="test",
        has_blueprint=False,
        entities=frozenset(series),
        series_by_entity=series,
        events=(),
    )


def gap_series(t0_s: float, values: list[float]) -> tuple[np.ndarray, np.ndarray]:
    t = round(t0_s * NS) + DT_NS * np.arange(len(values), dtype=np.int64)
    return t, np.array(values, dtype=float)


def fault(t_s: float) -> dict[str, object]:
    return {"t_s": t_s, "kind": "kill_agent", "robot": "b"}


def test_gap_closed_is_when_every_logged_gap_is_within_tolerance_for_a_second() -> None:
    # b is lost at 1 s; c's gap (2 m then) closes linearly to 1 m by 3 s; d keeps 1 m throughout.
    c = [1.0] * 10 + list(np.linspace(2.0, 1.0, 21)) + [1.0] * 20
    rec = recording({"spacing/c": gap_series(0.0, c), "spacing/d": gap_series(0.0, [1.0] * len(c))})
    (out,) = report.fault_metrics(rec, [fault(1.0)], {}, {}, spacing_m=1.0)
    # within 5 cm from sample 10 + 19 (1.05 m) on: 2.9 s, i.e. 1.9 s after the fault
    assert out["gap_closed_s"] == pytest.approx(1.9, abs=1e-9)


def test_a_gap_that_does_not_close_before_the_end_is_none() -> None:
    rec = recording({"spacing/c": gap_series(0.0, [1.0] * 10 + [1.5] * 30)})
    (out,) = report.fault_metrics(rec, [fault(1.0)], {}, {}, spacing_m=1.0)
    assert out["gap_closed_s"] is None


def test_one_bad_gap_among_good_ones_keeps_it_open() -> None:
    c = gap_series(0.0, [1.0] * 10 + [1.5] * 10 + [1.0] * 30)  # open from 1.0 s to 2.0 s
    t, v = gap_series(0.0, [1.0] * 50)
    v[30] = 1.2  # d's single excursion at 3.0 s restarts the hold
    rec = recording({"spacing/c": c, "spacing/d": (t, v)})
    (out,) = report.fault_metrics(rec, [fault(1.0)], {}, {}, spacing_m=1.0)
    assert out["gap_closed_s"] == pytest.approx(2.1, abs=1e-9)  # from 3.1 s, held to 4.9 s
