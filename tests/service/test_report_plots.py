"""The report's plots: each robot in the viewer's colour (its end marker too), and the gaps plot."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest
from matplotlib import colors as mcolors

from conga import entities
from conga.scenario import Scenario, load
from services.report import plots
from services.report.extract import robot_series, steering_events
from services.telemetry import RecordingData
from services.telemetry.blueprint import robot_color

ROOT = pathlib.Path(__file__).resolve().parents[2]
N = 500


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return load(ROOT / "deploy" / "scenarios" / "tb3_conga.toml")


@pytest.fixture(scope="module")
def rec(scenario: Scenario) -> RecordingData:
    """Four robots driving along +x at 0.18 m/s for 10 s, their gaps wobbling around 1 m."""
    t_ns = np.arange(N, dtype=np.int64) * 20_000_000
    rng = np.random.default_rng(5)
    series: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for i, rid in enumerate(scenario.robot_ids):
        x = 0.18 * t_ns * 1e-9 - i * 1.0
        y = 0.2 * np.sin(t_ns * 1e-9) * (i + 1)
        for group, dx in (("truth", 0.001), ("reference", 0.0)):
            cols = {"x": x + dx, "y": y, "theta": np.zeros(N)}
            if group == "reference":
                cols["s"] = x + 4.0
            for name, v in cols.items():
                series[entities.robot_series(rid, group, name)] = (t_ns, v)  # type: ignore[arg-type]
        if i:
            series[entities.spacing(rid)] = (t_ns, 1.0 + 0.01 * rng.normal(size=N))
    return RecordingData(
        path=pathlib.Path("synthetic.rrd"),
        application_id="robot_conga",
        recording_id="synthetic",
        has_blueprint=False,
        entities=frozenset(series),
        series_by_entity=series,
        events=(),
    )


def _rgb(color: object) -> tuple[float, float, float]:
    return mcolors.to_rgb(color)  # type: ignore[arg-type]


def test_plot_writes_errors_gaps_and_xy(
    rec: RecordingData, scenario: Scenario, tmp_path: pathlib.Path
) -> None:
    written = plots.plot(rec, scenario, tmp_path)
    assert [p.name for p in written] == ["errors.png", "gaps.png", "xy.png"]
    for p in written:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000


def test_gap_plot_shows_each_followers_gap_in_its_colour(
    rec: RecordingData, scenario: Scenario
) -> None:
    fig = plots.gaps_figure(rec, scenario, steering_events(rec))
    (ax,) = fig.axes
    lines = {line.get_label(): line for line in ax.get_lines()}
    followers = scenario.robot_ids[1:]
    assert set(followers) <= set(lines) and scenario.robot_ids[0] not in lines
    for rid in followers:
        t_ns, gap = rec.series(entities.spacing(rid))
        np.testing.assert_allclose(lines[rid].get_xdata(), t_ns * 1e-9)
        np.testing.assert_array_equal(lines[rid].get_ydata(), gap)
        index = scenario.robot_ids.index(rid)
        assert _rgb(lines[rid].get_color()) == pytest.approx(
            tuple(c / 255 for c in robot_color(index))
        )
    np.testing.assert_array_equal(lines["spacing"].get_ydata(), [scenario.fleet.spacing_m] * 2)


def test_xy_end_markers_have_their_robots_line_colour(
    rec: RecordingData, scenario: Scenario
) -> None:
    series = {rid: robot_series(rec, rid) for rid in scenario.robot_ids}
    fig = plots.xy_figure(series, scenario)
    (ax,) = fig.axes
    lines = ax.get_lines()
    seen = []
    for rid in scenario.robot_ids:
        s = series[rid]
        assert s is not None
        (path,) = [ln for ln in lines if ln.get_label() == rid]
        ends = [
            ln
            for ln in lines
            if ln.get_marker() == "o" and np.allclose(ln.get_xydata(), [s.truth[-1, :2]])  # type: ignore[call-overload]
        ]
        assert len(ends) == 1, rid
        assert _rgb(ends[0].get_color()) == _rgb(path.get_color())
        assert _rgb(path.get_color()) == _rgb(plots.color_of(scenario, rid))
        seen.append(_rgb(path.get_color()))
    assert len(set(seen)) == len(seen)  # four robots, four colours


def test_error_lines_take_the_robot_colours(rec: RecordingData, scenario: Scenario) -> None:
    series = {rid: robot_series(rec, rid) for rid in scenario.robot_ids}
    fig = plots.errors_figure(series, scenario, [])
    for ax in fig.axes:
        by_label = {ln.get_label(): _rgb(ln.get_color()) for ln in ax.get_lines()}
        assert by_label == {rid: _rgb(plots.color_of(scenario, rid)) for rid in scenario.robot_ids}
