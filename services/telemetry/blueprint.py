"""The default Rerun blueprint of a run's recording, and where its map looks.

Left: the map, seen from straight above (a 3D view with a top-down eye: the map's entities are 3D,
which a 2D view does not draw), following the line (it tracks the middle robot, framed to the
line's length plus a margin ahead and behind); under it a small map of the whole run (the path's
extent, or the robots' whole motion when the frame comes from a recording), the event log on
simulation time and the latency and deadline counters. Right: tracking errors
per robot, progress (each robot's reference s and measured s) and the gaps, the line and
commanded speeds with each robot's u, and omega. Series take their robot's colour
(:data:`PALETTE`, the colours of the map and of the report's plots).

Map styles (set by the writer's ``log_scene``): ground truth is the solid box in the robot's
colour (the only label), the measured pose a thin pale arrow, the reference a wide translucent
arrow; the path is white, each robot's trail behind it in its colour.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Final

import rerun as rr
import rerun.blueprint as rrb

from conga import entities
from conga.scenario import Scenario, initial_path
from services.telemetry.recordings import RecordingData

SIM_TIMELINE: Final = "sim_time"
PALETTE: Final = ((230, 80, 60), (60, 140, 230), (70, 180, 90), (230, 170, 40), (160, 90, 200))
MAP_NAME: Final = (
    "Map, follows the line (box: truth · thin pale arrow: measured · wide arrow: reference)"
)
OVERVIEW_NAME: Final = "Whole run"
MARGIN_M: Final = 1.0
"""Shown ahead of the leader and behind the last robot, and around the whole run."""
VIEW_SPAN_PER_HEIGHT: Final = 1.0
"""How many metres the 3D view shows across its shorter side per metre of eye height (rerun's
vertical field of view is about 53°, 2 tan(26.5°) ≈ 1.0)."""
MIN_SPAN_M: Final = 2.0
MAP_ASPECT: Final = 1.25
"""The follow view is landscape in the layout (about 1.5:1 or wider): the line, mostly across it,
may take this many times its height."""


def robot_color(index: int) -> tuple[int, int, int]:
    """The colour of the robot at ``index`` in the line (the map, the series, the report)."""
    return PALETTE[index % len(PALETTE)]


@dataclass(frozen=True, kw_only=True)
class MapFrame:
    """Where the map looks: the robots' start positions in line order (leader first), the line's
    heading there, and the extent of the whole run (x_min, x_max, y_min, y_max)."""

    line_xy: tuple[tuple[float, float], ...]
    heading_rad: float
    extent: tuple[float, float, float, float]
    track: entities.WorldLeaf = "truth"
    """The map entity the follow view tracks ("measured" on a site without a simulator)."""

    def __post_init__(self) -> None:
        if not self.line_xy:
            raise ValueError("MapFrame.line_xy must hold at least one robot position")
        values = [v for xy in self.line_xy for v in xy] + [self.heading_rad, *self.extent]
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"MapFrame values must be finite, got {self}")
        x0, x1, y0, y1 = self.extent
        if x1 < x0 or y1 < y0:
            raise ValueError(
                f"MapFrame.extent must be (x_min, x_max, y_min, y_max), got {self.extent}"
            )
        if self.track not in ("truth", "measured"):
            raise ValueError(f"MapFrame.track must be 'truth' or 'measured', got {self.track!r}")

    @property
    def line_span_m(self) -> float:
        """The largest distance between two robots of the line at the start."""
        pts = self.line_xy
        return max(math.dist(a, b) for a in pts for b in pts)


def extent_of(
    points_xy: Iterable[tuple[float, float]], margin_m: float = MARGIN_M
) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the points grown by ``margin_m`` on every side."""
    pts = list(points_xy)
    if not pts:
        raise ValueError("extent_of needs at least one point")
    xs, ys = [p[0] for p in pts], [p[1] for p in pts]
    return (min(xs) - margin_m, max(xs) + margin_m, min(ys) - margin_m, max(ys) + margin_m)


def straight_line_frame(robot_count: int, *, spacing_m: float = 1.0) -> MapFrame:
    """A line standing at the origin heading +x, ``spacing_m`` apart (no scenario at hand)."""
    line = tuple((-i * spacing_m, 0.0) for i in range(max(1, robot_count)))
    return MapFrame(line_xy=line, heading_rad=0.0, extent=extent_of(line))


def _eye(
    look_xy: tuple[float, float], span_m: float, heading_rad: float, tracking: str | None = None
) -> rrb.EyeControls3D:
    """Straight above ``look_xy``, high enough to show ``span_m`` across, the heading to the
    right (screen right = look x up), following ``tracking`` if given."""
    height = max(span_m, MIN_SPAN_M) / VIEW_SPAN_PER_HEIGHT
    x, y = look_xy
    return rrb.EyeControls3D(
        kind=rrb.Eye3DKind.Orbital,
        position=[x, y, height],
        look_target=[x, y, 0.0],
        eye_up=[-math.sin(heading_rad), math.cos(heading_rad), 0.0],
        tracking_entity=tracking,
    )


def follow_eye(robot_ids: Sequence[str], frame: MapFrame) -> rrb.EyeControls3D:
    """The follow view's eye: above the middle robot, tracking it, the line and a margin in view."""
    middle = max(0, min(len(frame.line_xy), len(robot_ids)) - 1) // 2 if robot_ids else 0
    track = entities.world_robot(robot_ids[middle], frame.track) if robot_ids else None
    span_m = (frame.line_span_m + 2 * MARGIN_M) / MAP_ASPECT
    return _eye(frame.line_xy[middle], span_m, frame.heading_rad, track)


def overview_eye(frame: MapFrame) -> rrb.EyeControls3D:
    x0, x1, y0, y1 = frame.extent
    # the larger side: the view may be square
    return _eye(((x0 + x1) / 2, (y0 + y1) / 2), max(x1 - x0, y1 - y0), 0.0)


def _series_style(
    names: Sequence[str], visible: Sequence[bool], color: tuple[int, int, int]
) -> rr.SeriesLines:
    return rr.SeriesLines(
        names=list(names), visible_series=list(visible), colors=[color] * len(names)
    )


def map_views(
    robot_ids: Sequence[str], frame: MapFrame
) -> tuple[rrb.Spatial3DView, rrb.Spatial3DView]:
    """The map that follows the line, and the whole run (side by side: a 3D view that starts
    hidden in a tab does not take its eye from the blueprint)."""
    follow = rrb.Spatial3DView(
        origin=entities.WORLD,
        name=MAP_NAME,
        eye_controls=follow_eye(robot_ids, frame),
        line_grid=rrb.LineGrid3D(visible=True, spacing=1.0),
    )
    whole = rrb.Spatial3DView(
        origin=entities.WORLD,
        name=OVERVIEW_NAME,
        eye_controls=overview_eye(frame),
        line_grid=rrb.LineGrid3D(visible=True, spacing=1.0),
    )
    return follow, whole


def progress_view(robot_ids: Sequence[str]) -> rrb.TimeSeriesView:
    """Each robot's reference s (the reference group's fourth series) and measured s."""
    contents, overrides = [], {}
    for i, rid in enumerate(robot_ids):
        ref, meas = entities.robot_group(rid, "reference"), entities.s_measured(rid)
        contents += [ref, meas]
        color = robot_color(i)
        overrides[ref] = _series_style(
            ["x", "y", "theta", f"{rid} reference s"], [False, False, False, True], color
        )
        overrides[meas] = _series_style([f"{rid} measured s"], [True], _pale(color))
    return rrb.TimeSeriesView(
        origin="/",
        contents=contents,
        overrides=overrides,
        name="Progress s (m): reference, measured",
    )


def _pale(color: tuple[int, int, int]) -> tuple[int, int, int]:
    r, g, b = color
    return ((r + 255) // 2, (g + 255) // 2, (b + 255) // 2)


def _per_robot(
    robot_ids: Sequence[str], entity_of: Callable[[str], str], label: str
) -> tuple[list[str], dict[str, rr.SeriesLines]]:
    contents, overrides = [], {}
    for i, rid in enumerate(robot_ids):
        entity = entity_of(rid)
        contents.append(entity)
        overrides[entity] = _series_style([f"{rid} {label}".strip()], [True], robot_color(i))
    return contents, overrides


def default_blueprint(robot_ids: Sequence[str], frame: MapFrame | None = None) -> rrb.Blueprint:
    """The replay layout; ``frame`` says where the map looks (default: a straight line at the
    origin, 1 m apart)."""
    ids = list(robot_ids)
    for rid in ids:
        entities.part(rid, "robot id")
    if frame is None:
        frame = straight_line_frame(len(ids))
    errors = [
        rrb.TimeSeriesView(
            origin=entities.robot_group(rid, "errors"), name=f"{rid} errors (m, m, rad)"
        )
        for rid in ids
    ]
    gap_contents, gap_styles = _per_robot(ids[1:], entities.spacing, "gap")
    u_contents, u_styles = _per_robot(ids, lambda r: entities.robot_series(r, "cmd", "u"), "u")
    w_contents, w_styles = _per_robot(
        ids, lambda r: entities.robot_series(r, "cmd", "omega"), "omega"
    )
    line = {
        entities.V_LINE: _series_style(["line speed"], [True], (240, 240, 240)),
        entities.V_CMD: _series_style(["commanded speed"], [True], (150, 150, 150)),
    }
    speeds = rrb.TimeSeriesView(
        origin="/",
        contents=[entities.V_LINE, entities.V_CMD, *u_contents],
        overrides={**line, **u_styles},
        name="Speeds (m/s): line, commanded, each u",
    )
    latency = rrb.TimeSeriesView(
        origin="/",
        contents=[entities.LATENCY, entities.LOC_AGE],
        overrides={
            entities.LATENCY: _series_style(["pose to command"], [True], (230, 170, 40)),
            entities.LOC_AGE: _series_style(["frame age"], [True], (60, 140, 230)),
        },
        name="Latency (ms)",
    )
    misses = rrb.TimeSeriesView(
        origin="/",
        contents=[entities.DEADLINE_MISSES, entities.LOST_COMMANDS],
        overrides={
            entities.DEADLINE_MISSES: rr.SeriesPoints(
                names=["deadline misses"], colors=[(230, 80, 60)], marker_sizes=[6.0]
            ),
            entities.LOST_COMMANDS: rr.SeriesPoints(
                names=["lost commands"], colors=[(160, 90, 200)], marker_sizes=[6.0]
            ),
        },
        name="Deadline misses, lost commands (count at the end)",
    )
    follow, whole = map_views(ids, frame)
    left = rrb.Vertical(
        follow,
        rrb.Horizontal(
            whole,
            rrb.TextLogView(origin=entities.EVENTS_PREFIX.rstrip("/"), name="Events"),
            rrb.Tabs(latency, misses),
            column_shares=[2, 3, 2],
        ),
        row_shares=[2, 1],
    )
    right = rrb.Vertical(
        rrb.Tabs(*errors, name="Tracking errors"),
        rrb.Horizontal(
            progress_view(ids),
            rrb.TimeSeriesView(
                origin="/", contents=gap_contents, overrides=gap_styles, name="Gaps (m)"
            ),
        ),
        rrb.Horizontal(
            speeds,
            rrb.TimeSeriesView(
                origin="/", contents=w_contents, overrides=w_styles, name="omega (rad/s)"
            ),
        ),
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[3, 2]),
        rrb.TimePanel(timeline=SIM_TIMELINE, state="collapsed"),
        collapse_panels=True,
    )


def frame_from_scenario(scenario: Scenario) -> MapFrame:
    """The line where the scenario stands it (behind the leader on the initial path), and the
    initial path's extent."""
    path, s_leader = initial_path(scenario)
    n = len(scenario.robots)
    s_robots = [s_leader - i * scenario.fleet.spacing_m for i in range(n)]
    robots = path.evaluate_few(s_robots)
    samples = path.evaluate_few([path.s_start_m + k * path.length_m / 64 for k in range(65)])
    return MapFrame(
        line_xy=tuple((x, y) for x, y, _, _ in robots),
        heading_rad=robots[0][2],
        extent=extent_of([(x, y) for x, y, _, _ in samples]),
    )


def frame_from_recording(rec: RecordingData, robot_ids: Sequence[str]) -> MapFrame:
    """The line where the recording's robots stood first (ground truth, else the measurement),
    heading from the last robot to the leader, and the extent of all their motion."""
    have = set(rec.series_entities())
    track: entities.WorldLeaf = "truth"
    if not any(entities.robot_series(r, "truth", "x") in have for r in robot_ids):
        track = "measured"
    starts: list[tuple[float, float]] = []
    everywhere: list[tuple[float, float]] = []
    for rid in robot_ids:
        group: entities.SeriesGroup = "truth" if track == "truth" else "measured"
        xs, ys = (entities.robot_series(rid, group, c) for c in ("x", "y"))
        if xs not in have or ys not in have:
            continue
        (_, x), (_, y) = rec.series(xs), rec.series(ys)
        if len(x) == 0 or len(x) != len(y):
            continue
        starts.append((float(x[0]), float(y[0])))
        step = max(1, len(x) // 200)
        everywhere += list(zip(x[::step].tolist(), y[::step].tolist(), strict=True))
        everywhere.append((float(x[-1]), float(y[-1])))
    if not starts:
        return straight_line_frame(len(robot_ids))
    (xl, yl), (xb, yb) = starts[0], starts[-1]
    heading = math.atan2(yl - yb, xl - xb) if len(starts) > 1 else 0.0
    return MapFrame(
        line_xy=tuple(starts), heading_rad=heading, extent=extent_of(everywhere), track=track
    )
