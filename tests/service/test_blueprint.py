"""The default blueprint: a top-down map framing the line, and views of series the writer logs."""

from __future__ import annotations

import math
import pathlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import rerun.blueprint as rrb

import services.telemetry as tm
from conga import entities
from conga.scenario import load
from services.telemetry import blueprint as bp

ROOT = pathlib.Path(__file__).resolve().parents[2]
IDS = ("tb0", "tb1", "tb2", "tb3")
RUN_ID = "blueprint-run"


def _views(container: Any) -> Iterator[Any]:
    for part in container.contents:
        if hasattr(part, "class_identifier"):
            yield part
        else:
            yield from _views(part)


def _by_name(blueprint: rrb.Blueprint) -> dict[str, Any]:
    return {str(v.name): v for v in _views(blueprint.root_container)}


def _values(batch: Any) -> list[Any]:
    return list(batch.as_arrow_array().to_pylist())


def _eye(view: Any) -> dict[str, Any]:
    eye = view.properties["EyeControls3D"]
    out = {
        "position": _values(eye.position)[0],
        "look_target": _values(eye.look_target)[0],
        "eye_up": _values(eye.eye_up)[0],
    }
    out["tracking"] = _values(eye.tracking_entity)[0] if eye.tracking_entity is not None else None
    return out


def _contents(view: Any) -> list[str]:
    return [view.contents] if isinstance(view.contents, str) else list(view.contents)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tm.RecordingData:
    """Every series the services log, through the writer's own calls, into one merged recording;
    the line drives 6 m along +x from where tb3_conga.toml stands it."""
    run_dir = tmp_path_factory.mktemp("run")
    tel = tm.Telemetry(run_id=RUN_ID, process="all", rrd_path=run_dir / "all.rrd")
    tel.log_scene({rid: "turtlebot3" for rid in IDS})
    for k in range(300):
        tel.set_time(k * 20_000_000)
        x_lead = 0.02 * k
        for i, rid in enumerate(IDS):
            x = x_lead - i * 1.0
            tel.log_truth(rid, x, 0.001 * i, 0.0)
            tel.log_measured_pose(rid, x, 0.0, 0.0)
            tel.log_reference(rid, x, 0.0, 0.0, 4.0 + x)
            tel.log_errors(rid, 0.0, 0.001, 0.0)
            tel.log_command(rid, 0.18, 0.0)
            tel.log_scalar(entities.s_measured(rid), 4.0 + x)
            if i:
                tel.log_gap(rid, 1.0)
        tel.log_scalar(entities.V_CMD, 0.18)
        tel.log_scalar(entities.V_LINE, 0.17)
        tel.log_scalar(entities.LATENCY, 4.0)
        tel.log_scalar(entities.LOC_AGE, 3.0)
    tel.log_scalar(entities.DEADLINE_MISSES, 0)
    tel.log_scalar(entities.LOST_COMMANDS, 0)
    tel.log_event("teleop", "turn 0.3")
    tel.close()
    tm.merge_recordings([run_dir / "all.rrd"], run_dir / "recording.rrd")
    return tm.read_recording(run_dir / "recording.rrd")


def test_every_time_series_view_shows_entities_the_writer_logs(
    recording: tm.RecordingData,
) -> None:
    views = _by_name(tm.default_blueprint(IDS))
    logged = recording.entities
    series_views = [v for v in views.values() if v.class_identifier == "TimeSeries"]
    assert len(series_views) == len(IDS) + 6  # errors per robot, progress, gaps, speeds, omega, 2
    for view in series_views:
        named = [c for c in _contents(view) if "*" not in c]
        targets = named or [str(view.origin)]
        missing = [e for e in targets if e not in logged]
        assert not missing, f"view {view.name!r} shows unlogged {missing}"
    progress = views["Progress s (m): reference, measured"]
    expected = [
        e for rid in IDS for e in (entities.robot_group(rid, "reference"), entities.s_measured(rid))
    ]
    assert _contents(progress) == expected
    # the reference group holds x, y, theta, s: only s is shown, in the robot's colour
    ref_style = progress.visualizer_overrides[entities.robot_group("tb2", "reference")]
    assert ref_style is not None
    gaps = views["Gaps (m)"]
    assert _contents(gaps) == [entities.spacing(rid) for rid in IDS[1:]]
    speeds = views["Speeds (m/s): line, commanded, each u"]
    assert _contents(speeds)[:2] == [entities.V_LINE, entities.V_CMD]
    assert _contents(speeds)[2:] == [entities.robot_series(r, "cmd", "u") for r in IDS]
    assert _contents(views["Latency (ms)"]) == [entities.LATENCY, entities.LOC_AGE]
    misses = views["Deadline misses, lost commands (count at the end)"]
    assert _contents(misses) == [entities.DEADLINE_MISSES, entities.LOST_COMMANDS]
    errors = [v for v in series_views if str(v.name).endswith("errors (m, m, rad)")]
    assert [str(v.origin) for v in errors] == [entities.robot_group(r, "errors") for r in IDS]
    events = views["Events"]
    assert events.class_identifier == "TextLog"
    assert entities.event("teleop").startswith(str(events.origin) + "/")


def test_the_map_looks_straight_down_on_the_line_and_follows_it() -> None:
    scenario = load(ROOT / "deploy" / "scenarios" / "tb3_conga.toml")
    frame = bp.frame_from_scenario(scenario)
    # tb3_conga: the leader at the origin heading +x, the others 1 m apart behind it
    np.testing.assert_allclose(frame.line_xy, [(-i * 1.0, 0.0) for i in range(4)], atol=1e-6)
    assert frame.heading_rad == pytest.approx(0.0, abs=1e-9)
    assert frame.line_span_m == pytest.approx(3.0, abs=1e-6)
    x0, x1, y0, y1 = frame.extent
    assert x0 <= -3.0 - bp.MARGIN_M + 1e-6 and x1 >= 0.0 + bp.MARGIN_M
    assert y0 <= -bp.MARGIN_M + 1e-9 and y1 >= bp.MARGIN_M - 1e-9
    assert x1 - x0 < 12.0  # the robots' region, not the 20 x 20 m ground
    views = _by_name(tm.default_blueprint(IDS, frame))
    follow = _eye(views[bp.MAP_NAME])
    assert views[bp.MAP_NAME].class_identifier == "3D"
    # above the middle robot, tracking it, high enough for the line and a margin either side
    assert follow["tracking"] == entities.world_robot("tb1", "truth")
    assert follow["look_target"] == pytest.approx([-1.0, 0.0, 0.0], abs=1e-6)
    px, py, pz = follow["position"]
    assert (px, py) == pytest.approx((-1.0, 0.0), abs=1e-6)
    span = pz * bp.VIEW_SPAN_PER_HEIGHT * bp.MAP_ASPECT  # across the landscape view
    assert 3.0 + 2 * bp.MARGIN_M - 1e-6 <= span <= 8.0
    assert follow["eye_up"] == pytest.approx([0.0, 1.0, 0.0], abs=1e-9)  # heading to the right
    whole = _eye(views[bp.OVERVIEW_NAME])
    assert whole["tracking"] is None
    cx, cy, h = whole["position"]
    assert (cx, cy) == pytest.approx(((x0 + x1) / 2, (y0 + y1) / 2))
    assert h * bp.VIEW_SPAN_PER_HEIGHT >= max(x1 - x0, y1 - y0) - 1e-9
    assert h * bp.VIEW_SPAN_PER_HEIGHT < 20.0  # not the whole ground


def test_a_turned_line_keeps_its_heading_to_the_right() -> None:
    heading = math.radians(90.0)
    line = tuple((0.0, -float(i)) for i in range(3))
    frame = bp.MapFrame(line_xy=line, heading_rad=heading, extent=bp.extent_of(line))
    eye = _eye(_by_name(tm.default_blueprint(["a", "b", "c"], frame))[bp.MAP_NAME])
    # looking down -z with up = (-1, 0, 0): screen right = (-z) x up = +y, the line's heading
    assert eye["eye_up"] == pytest.approx([-1.0, 0.0, 0.0], abs=1e-9)
    assert eye["tracking"] == entities.world_robot("b", "truth")


def test_the_frame_from_a_recording_covers_the_robots_motion(
    recording: tm.RecordingData,
) -> None:
    frame = bp.frame_from_recording(recording, IDS)
    np.testing.assert_allclose(frame.line_xy, [(-i, 0.001 * i) for i in range(4)], atol=1e-9)
    assert frame.heading_rad == pytest.approx(math.atan2(-0.003, 3.0))
    x0, x1, y0, y1 = frame.extent
    # the leader ends at x = 5.98, the last robot started at -3
    assert x0 == pytest.approx(-3.0 - bp.MARGIN_M) and x1 == pytest.approx(5.98 + bp.MARGIN_M)
    assert y0 == pytest.approx(-bp.MARGIN_M) and y1 == pytest.approx(0.003 + bp.MARGIN_M)
    assert frame.track == "truth"


def test_the_scene_styles_tell_truth_measured_and_reference_apart(
    recording: tm.RecordingData,
) -> None:
    from rerun.chunk import RrdReader

    static: dict[str, dict[str, Any]] = {}
    for chunk in RrdReader(recording.path).stream():
        if chunk.is_static and chunk.entity_path.startswith("/world/robots/tb1/"):
            batch = chunk.to_record_batch()
            row = {n: batch.column(n).to_pylist()[0] for n in batch.schema.names}
            static.setdefault(chunk.entity_path.rsplit("/", 1)[1], {}).update(row)
    truth, measured, reference = static["truth"], static["measured"], static["reference"]
    color = bp.robot_color(1)
    packed = (color[0] << 24) | (color[1] << 16) | (color[2] << 8) | 0xFF
    assert truth["Boxes3D:colors"] == [packed]
    assert truth["Boxes3D:labels"] == ["tb1"]
    # labels only on the box: the arrows carry none
    assert not any(k.endswith(":labels") for k in (*measured, *reference))
    m_color, r_color = measured["Arrows3D:colors"][0], reference["Arrows3D:colors"][0]
    assert m_color != packed and r_color != packed and m_color != r_color
    assert reference["Arrows3D:radii"][0] > 2 * measured["Arrows3D:radii"][0]


def test_bad_frames_and_ids_fail_with_the_field_named() -> None:
    with pytest.raises(entities.EntityError, match="robot id 'bad/id'"):
        tm.default_blueprint(["bad/id"])
    with pytest.raises(ValueError, match=r"MapFrame\.extent"):
        bp.MapFrame(line_xy=((0.0, 0.0),), heading_rad=0.0, extent=(1.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match=r"MapFrame\.line_xy"):
        bp.MapFrame(line_xy=(), heading_rad=0.0, extent=(0.0, 1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="finite"):
        bp.MapFrame(line_xy=((math.nan, 0.0),), heading_rad=0.0, extent=(0.0, 1.0, 0.0, 1.0))
    assert _by_name(tm.default_blueprint([]))[bp.MAP_NAME] is not None
