"""Rerun telemetry: the one module of `conga` that does I/O and the only one that imports rerun.

Writing. Each process of a run (mocap_sim, coordinator, robot_agent per robot, teleop, launcher)
builds one `Telemetry(run_id=..., process=..., rrd_path=run_dir / f"{process}.rrd")`. Every
process uses the launcher's run id as the Rerun recording id, so all streams are one recording.
Time is the `sim_time` duration timeline, set from message stamps with `set_time(stamp_ns)`.

Hot-path calls (truth, measured pose, reference, errors, commands, gaps, scalars) append to
per-entity column buffers; the buffers go out with `send_columns` when `sim_time` has advanced by
`flush_period_s`, when a buffer holds `max_buffered_rows`, and on `flush()`/`close()`. Everything
runs on the caller's thread (use one Telemetry from one thread, the loop's); rerun's own batcher
adds its usual ~0.2 s before bytes reach the sinks. Batching cuts the cost of a robot's
truth + errors + command per tick several-fold compared with one `rr.log` per value.

Entity paths (built only by the helpers below)::

    world                              view coordinates (static)
    world/ground                       ground plane (static)
    world/path                         the shared path, LineStrips3D
    world/robots/<id>/truth            robot box (static) moved by Transform3D
    world/robots/<id>/trail            bounded ground-truth trail, LineStrips3D
    world/robots/<id>/measured         measured pose, Arrows3D
    world/robots/<id>/reference        reference pose, Arrows3D
    robots/<id>/truth/x|y|theta        Scalars (m, m, rad)
    robots/<id>/reference/x|y|theta|s  Scalars (m, m, rad, m)
    robots/<id>/errors/e1|e2|e3        Scalars (m, m, rad)
    robots/<id>/cmd/u|omega            Scalars (m/s, rad/s)
    spacing/<id>                       Scalars, gap to the robot ahead (m)
    events/<category>                  TextLog
    meta/process/<process>             AnyValues (static): which processes contributed

Live viewing. The launcher runs `start_viewer_server(port)`: a `rerun --serve-grpc` proxy bound
to 127.0.0.1 that buffers the run, and passes `viewer_url(port)` to every process. A person on
the same machine watches with::

    rerun --bind 127.0.0.1 --connect rerun+http://127.0.0.1:PORT/proxy

(`--bind 127.0.0.1` keeps the viewer's own server off other interfaces.) From another machine,
forward the port first (`ssh -L PORT:127.0.0.1:PORT host`), then run the same command.

Reading back. `merge_recordings` runs `rerun rrd merge`; `rerun runs/<id>/recording.rrd` replays
the run. `read_recording` loads a `.rrd` into `RecordingData` (series, text events, processes).
"""

from __future__ import annotations

import collections
import importlib.util
import logging
import math
import os
import pathlib
import re
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import IO, Any, Final, Literal, cast

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

_LOG = logging.getLogger(__name__)

SIM_TIMELINE: Final = "sim_time"
UNTIMED_NS: Final = int(np.iinfo(np.int64).min)
"""Time reported for text events logged before the first `set_time` (it is NaT as int64)."""
LOOPBACK_IP: Final = "127.0.0.1"
APP_ID: Final = "robot_conga"
_ENV_OFF: Final = {"RERUN_ANALYTICS": "0", "RERUN_TELEMETRY_ENABLED": "false"}
_PART_RE: Final = re.compile(r"[A-Za-z0-9_\-]+")
_SCALARS_COL: Final = "Scalars:scalars"
_TEXT_COL: Final = "TextLog:text"


class TelemetryError(Exception):
    """Bad telemetry input, or a rerun CLI/reader failure, described so a person can act on it."""


# --- entity paths ------------------------------------------------------------------------------

WorldLeaf = Literal["truth", "trail", "measured", "reference"]
SeriesGroup = Literal["truth", "reference", "errors", "cmd"]
WORLD_ENTITY: Final = "world"
GROUND_ENTITY: Final = "world/ground"
PATH_ENTITY: Final = "world/path"


def _part(name: str, what: str) -> str:
    if not _PART_RE.fullmatch(name):
        raise TelemetryError(
            f"{what} {name!r} is not usable in an entity path; use letters, digits, '_' or '-'"
        )
    return name


def world_robot_path(robot_id: str, leaf: WorldLeaf) -> str:
    return f"world/robots/{_part(robot_id, 'robot id')}/{leaf}"


def robot_series_path(robot_id: str, group: SeriesGroup, name: str) -> str:
    return f"robots/{_part(robot_id, 'robot id')}/{group}/{_part(name, 'series name')}"


def spacing_path(robot_id: str) -> str:
    return f"spacing/{_part(robot_id, 'robot id')}"


def event_path(category: str) -> str:
    return f"events/{_part(category, 'event category')}"


def process_path(process: str) -> str:
    return f"meta/process/{_part(process, 'process name')}"


def _check_entity(entity: str) -> str:
    for part in entity.split("/"):
        _part(part, f"entity {entity!r} part")
    return entity


# --- robot shapes ------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class RobotShape:
    length_m: float
    width_m: float
    height_m: float


ROBOT_SHAPES: Final[Mapping[str, RobotShape]] = {
    "turtlebot3": RobotShape(length_m=0.14, width_m=0.14, height_m=0.19),
    "laikago": RobotShape(length_m=0.6, width_m=0.3, height_m=0.4),
}
GENERIC_SHAPE: Final = RobotShape(length_m=0.3, width_m=0.3, height_m=0.3)
_PALETTE: Final = ((230, 80, 60), (60, 140, 230), (70, 180, 90), (230, 170, 40), (160, 90, 200))


def shape_for_kind(kind: str) -> RobotShape:
    return ROBOT_SHAPES.get(kind, GENERIC_SHAPE)


# --- row buffers -------------------------------------------------------------------------------

Shape = Callable[[npt.NDArray[np.float64]], rr.ComponentColumnList]


def _xyz(rows: npt.NDArray[np.float64], z_m: float) -> npt.NDArray[np.float64]:
    return np.column_stack([rows[:, 0], rows[:, 1], np.full(len(rows), z_m)])


def _pose_columns(rows: npt.NDArray[np.float64]) -> rr.ComponentColumnList:
    half = 0.5 * rows[:, 2]
    zeros = np.zeros(len(rows))
    quat_xyzw = np.column_stack([zeros, zeros, np.sin(half), np.cos(half)])
    return rr.Transform3D.columns(translation=_xyz(rows, 0.0), quaternion=quat_xyzw)


def _arrow_columns(rows: npt.NDArray[np.float64]) -> rr.ComponentColumnList:
    length_m = 0.25
    heading = rows[:, 2]
    vectors = np.column_stack(
        [length_m * np.cos(heading), length_m * np.sin(heading), np.zeros(len(rows))]
    )
    return rr.Arrows3D.columns(origins=_xyz(rows, 0.02), vectors=vectors)


@dataclass(slots=True)
class _Trail:
    entity: str
    points: collections.deque[tuple[float, float]]
    t_ns: int | None = None  # stamp of the newest point not yet sent


@dataclass(slots=True)
class _Group:
    """Rows logged by one call: one scalar entity per row element, plus an optional shape."""

    scalars: tuple[str, ...]
    shape: tuple[str, Shape] | None = None
    trail: _Trail | None = None
    times_ns: list[int] = field(default_factory=list)
    rows: list[tuple[float, ...]] = field(default_factory=list)
    queued: bool = False

    @property
    def sends(self) -> int:
        return len(self.scalars) + (self.shape is not None) + (self.trail is not None)


@dataclass(slots=True)
class _Robot:
    truth: _Group
    measured: _Group
    reference: _Group
    errors: _Group
    cmd: _Group
    gap: _Group


def _new_robot(rid: str, trail_max_points: int) -> _Robot:
    def series(group: SeriesGroup, *names: str) -> tuple[str, ...]:
        return tuple(robot_series_path(rid, group, name) for name in names)

    return _Robot(
        truth=_Group(
            series("truth", "x", "y", "theta"),
            (world_robot_path(rid, "truth"), _pose_columns),
            _Trail(world_robot_path(rid, "trail"), collections.deque(maxlen=trail_max_points)),
        ),
        measured=_Group((), (world_robot_path(rid, "measured"), _arrow_columns)),
        reference=_Group(
            series("reference", "x", "y", "theta", "s"),
            (world_robot_path(rid, "reference"), _arrow_columns),
        ),
        errors=_Group(series("errors", "e1", "e2", "e3")),
        cmd=_Group(series("cmd", "u", "omega")),
        gap=_Group((spacing_path(rid),)),
    )


def _cli_env() -> dict[str, str]:
    return {**os.environ, **_ENV_OFF}


# --- writing -----------------------------------------------------------------------------------


class Telemetry:
    """One Rerun recording stream per process; see the module docstring for paths and timing."""

    def __init__(
        self,
        *,
        run_id: str,
        process: str,
        rrd_path: pathlib.Path | None,
        viewer_url: str | None = None,
        app_id: str = APP_ID,
        flush_period_s: float = 0.2,
        max_buffered_rows: int = 256,
        max_sends_per_tick: int = 4,
        trail_spacing_m: float = 0.05,
        trail_max_points: int = 200,
        close_timeout_s: float = 5.0,
    ) -> None:
        if not run_id:
            raise TelemetryError("run_id must be a non-empty string")
        if not flush_period_s > 0.0 or min(max_buffered_rows, max_sends_per_tick) < 1:
            raise TelemetryError(
                f"flush_period_s={flush_period_s}, max_buffered_rows={max_buffered_rows} and "
                f"max_sends_per_tick={max_sends_per_tick} must be positive"
            )
        if trail_max_points < 2:
            raise TelemetryError(f"trail_max_points must be >= 2, got {trail_max_points}")
        if viewer_url is not None and not re.fullmatch(
            r"rerun(\+https?)?://[^/]+/proxy", viewer_url
        ):
            raise TelemetryError(
                f"viewer_url {viewer_url!r} must look like rerun+http://127.0.0.1:PORT/proxy"
            )
        self.process = process
        self.run_id = run_id
        meta_path = process_path(process)
        self._flush_period_ns = round(flush_period_s * 1e9)
        self._max_rows = max_buffered_rows
        self._sends_per_tick = max_sends_per_tick
        self._trail_spacing2 = trail_spacing_m**2
        self._trail_max = trail_max_points
        self._close_timeout_s = close_timeout_s
        self._now_ns: int | None = None
        self._flushed_ns = 0
        self._groups: list[_Group] = []
        self._due: collections.deque[_Group] = collections.deque()
        self._robots: dict[str, _Robot] = {}
        self._scalars: dict[str, _Group] = {}
        self._closed = False
        # rerun reads these when a stream or a CLI starts, not when it is imported.
        os.environ.update(_ENV_OFF)
        self._enabled = rrd_path is not None or viewer_url is not None
        self._rec = rr.RecordingStream(app_id, recording_id=run_id, default_enabled=self._enabled)
        self._scalar_descriptor = rr.Scalars.descriptor_scalars()
        sinks: list[rr.FileSink | rr.GrpcSink] = []
        if rrd_path is not None:
            rrd_path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(rrd_path))
        if viewer_url is not None:
            sinks.append(rr.GrpcSink(viewer_url))
        if self._enabled:
            self._rec.set_sinks(*sinks)
            self._rec.log(meta_path, rr.AnyValues(pid=os.getpid()), static=True)

    # time and flushing

    def set_time(self, stamp_ns: int) -> None:
        """Set `sim_time` for what follows; a negative stamp is rejected (rerun needs >= 0)."""
        stamp = int(stamp_ns)
        if stamp < 0:
            raise TelemetryError(f"stamp_ns must be >= 0, got {stamp}")
        self._now_ns = stamp
        if stamp - self._flushed_ns >= self._flush_period_ns or stamp < self._flushed_ns:
            self._flushed_ns = stamp
            for group in self._groups:
                if group.rows and not group.queued:
                    group.queued = True
                    self._due.append(group)
        # Spread a period's sends over several ticks, so no control tick pays for all of them.
        budget = self._sends_per_tick
        while self._due and budget > 0:
            group = self._due.popleft()
            budget -= group.sends
            self._send(group)

    def flush(self) -> None:
        """Send every buffered row now (rerun still batches before writing to the sinks)."""
        if self._enabled:
            for group in self._groups:
                self._send(group)
            self._due.clear()

    def close(self) -> None:
        """Flush buffers, wait (bounded) for the sinks, disconnect. Later calls are no-ops."""
        if self._closed:
            return
        self._closed = True
        if self._enabled:
            self.flush()
            try:
                self._rec.flush(timeout_sec=self._close_timeout_s)
            except RuntimeError as err:  # rerun's flush timeout, e.g. the viewer went away
                _LOG.warning("telemetry flush for %s incomplete: %s", self.process, err)
            self._rec.disconnect()
        self._enabled = False

    def _send(self, group: _Group) -> None:
        group.queued = False
        trail = group.trail
        if trail is not None and trail.t_ns is not None:
            points = np.array([(x, y, 0.01) for x, y in trail.points])
            self._log_at(trail.entity, trail.t_ns, rr.LineStrips3D([points]))
            trail.t_ns = None
        if not group.rows:
            return
        # One time column and one array per group: send_columns' fixed cost dominates.
        stamps = np.array(group.times_ns, dtype=np.int64).astype("timedelta64[ns]")
        times = [rr.TimeColumn(SIM_TIMELINE, duration=stamps)]
        rows = np.array(group.rows, dtype=np.float64)
        group.times_ns.clear()
        group.rows.clear()
        if group.shape is not None:
            entity, build = group.shape
            self._rec.send_columns(entity, indexes=times, columns=build(rows))
        for i, entity in enumerate(group.scalars):
            batch = rr.components.ScalarBatch(np.ascontiguousarray(rows[:, i]))
            column = rr.ComponentColumn(self._scalar_descriptor, batch)
            self._rec.send_columns(entity, indexes=times, columns=[column])

    def _push(self, group: _Group, row: tuple[float, ...]) -> None:
        if self._now_ns is None:
            raise TelemetryError(f"{self.process}: call set_time(stamp_ns) before logging series")
        group.times_ns.append(self._now_ns)
        group.rows.append(row)
        if len(group.rows) >= self._max_rows:
            self._send(group)

    def _log_at(self, entity: str, t_ns: int | None, *archetypes: rr.AsComponents) -> None:
        if t_ns is None:
            self._rec.disable_timeline(SIM_TIMELINE)
        else:
            self._rec.set_time(SIM_TIMELINE, duration=np.timedelta64(t_ns, "ns"))
        self._rec.log(entity, *archetypes)

    def _robot(self, robot_id: str) -> _Robot:
        robot = self._robots.get(robot_id)
        if robot is None:
            robot = self._robots[robot_id] = _new_robot(robot_id, self._trail_max)
            self._groups += [robot.truth, robot.measured, robot.reference]
            self._groups += [robot.errors, robot.cmd, robot.gap]
        return robot

    # static scene and blueprint

    def log_scene(self, robots: Mapping[str, str], *, ground_half_extent_m: float = 10.0) -> None:
        """Static scene: Z-up world, a ground plane and one box per robot (id -> kind)."""
        if not self._enabled:
            return
        rec = self._rec
        rec.log(WORLD_ENTITY, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        ground = rr.Boxes3D(
            half_sizes=[[ground_half_extent_m, ground_half_extent_m, 0.001]],
            centers=[[0.0, 0.0, -0.001]],
            colors=[(90, 90, 90, 80)],
            fill_mode=rr.components.FillMode.Solid,
        )
        rec.log(GROUND_ENTITY, ground, static=True)
        for index, (rid, kind) in enumerate(robots.items()):
            if kind not in ROBOT_SHAPES:
                _LOG.warning("robot %s has unknown kind %r; drawing a generic box", rid, kind)
            shape, color = shape_for_kind(kind), _PALETTE[index % len(_PALETTE)]
            box = rr.Boxes3D(
                half_sizes=[[shape.length_m / 2, shape.width_m / 2, shape.height_m / 2]],
                centers=[[0.0, 0.0, shape.height_m / 2]],
                colors=[color],
                labels=[rid],
                fill_mode=rr.components.FillMode.Solid,
            )
            rec.log(world_robot_path(rid, "truth"), box, static=True)
            for leaf in ("measured", "reference"):
                arrow = rr.Arrows3D.from_fields(colors=[color], radii=[0.01])
                rec.log(world_robot_path(rid, leaf), arrow, static=True)
            trail = rr.LineStrips3D.from_fields(colors=[color], radii=[0.005])
            rec.log(world_robot_path(rid, "trail"), trail, static=True)

    def send_blueprint(self, robot_ids: Sequence[str]) -> None:
        if self._enabled:
            self._rec.send_blueprint(default_blueprint(robot_ids), make_active=True)

    # hot path: append to buffers

    def log_truth(self, robot_id: str, x_m: float, y_m: float, theta_rad: float) -> None:
        if not self._enabled:
            return
        truth = self._robot(robot_id).truth
        x, y = float(x_m), float(y_m)
        self._push(truth, (x, y, float(theta_rad)))
        trail = cast(_Trail, truth.trail)
        last = trail.points[-1] if trail.points else (math.inf, 0.0)
        if (x - last[0]) ** 2 + (y - last[1]) ** 2 >= self._trail_spacing2:
            trail.points.append((x, y))
            trail.t_ns = self._now_ns

    def log_measured_pose(self, robot_id: str, x_m: float, y_m: float, theta_rad: float) -> None:
        if self._enabled:
            pose = (float(x_m), float(y_m), float(theta_rad))
            self._push(self._robot(robot_id).measured, pose)

    def log_reference(
        self, robot_id: str, x_m: float, y_m: float, theta_rad: float, s_m: float
    ) -> None:
        if self._enabled:
            row = (float(x_m), float(y_m), float(theta_rad), float(s_m))
            self._push(self._robot(robot_id).reference, row)

    def log_errors(self, robot_id: str, e1_m: float, e2_m: float, e3_rad: float) -> None:
        if self._enabled:
            self._push(self._robot(robot_id).errors, (float(e1_m), float(e2_m), float(e3_rad)))

    def log_command(self, robot_id: str, u_mps: float, omega_radps: float) -> None:
        if self._enabled:
            self._push(self._robot(robot_id).cmd, (float(u_mps), float(omega_radps)))

    def log_gap(self, robot_id: str, gap_m: float) -> None:
        if self._enabled:
            self._push(self._robot(robot_id).gap, (float(gap_m),))

    def log_scalar(self, entity: str, value: float) -> None:
        if not self._enabled:
            return
        group = self._scalars.get(entity)
        if group is None:
            group = self._scalars[entity] = _Group((_check_entity(entity),))
            self._groups.append(group)
        self._push(group, (float(value),))

    # rare, logged immediately

    def log_path(self, samples_xy: npt.ArrayLike) -> None:
        """The shared path as an (N, 2) array of x, y in metres, at the current time."""
        xy = np.asarray(samples_xy, dtype=np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
            raise TelemetryError(f"samples_xy must have shape (N>=2, 2), got {xy.shape}")
        if self._enabled:
            strip = rr.LineStrips3D([_xyz(xy, 0.005)], colors=[(240, 240, 240)], radii=[0.01])
            self._log_at(PATH_ENTITY, self._now_ns, strip)

    def log_event(self, category: str, text: str) -> None:
        """A TextLog at events/<category>; before the first set_time it carries no sim_time."""
        if self._enabled:
            self._log_at(event_path(category), self._now_ns, rr.TextLog(text))


def default_blueprint(robot_ids: Sequence[str]) -> rrb.Blueprint:
    """Map on the left; errors per robot, commands, gaps and the event log on the right."""
    ids = list(robot_ids)
    for rid in ids:
        _part(rid, "robot id")
    errors = [
        rrb.TimeSeriesView(origin=f"robots/{rid}/errors", name=f"{rid} errors") for rid in ids
    ]
    speed = [f"robots/{rid}/cmd/u" for rid in ids]
    turn = [f"robots/{rid}/cmd/omega" for rid in ids]
    right = rrb.Vertical(
        rrb.Tabs(*errors, name="Tracking errors"),
        rrb.Horizontal(
            rrb.TimeSeriesView(origin="robots", contents=speed, name="u (m/s)"),
            rrb.TimeSeriesView(origin="robots", contents=turn, name="omega (rad/s)"),
        ),
        rrb.TimeSeriesView(origin="spacing", name="Gaps (m)"),
        rrb.TextLogView(origin="events", name="Events"),
    )
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(origin="world", name="Map"), right, column_shares=[3, 2]),
        rrb.TimePanel(timeline=SIM_TIMELINE),
    )


# --- CLI: live viewer server and merging ----------------------------------------------------------


def rerun_cli_command() -> list[str]:
    """The rerun CLI: its real binary when found, so a Popen's pid is the server's own pid."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = pathlib.Path(spec.origin).with_name("rerun")
        if os.access(binary, os.X_OK):
            return [str(binary)]
    script = pathlib.Path(sys.executable).with_name("rerun")
    if os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", "rerun"]


def viewer_url(port: int) -> str:
    return f"rerun+http://{LOOPBACK_IP}:{port}/proxy"


def start_viewer_server(
    port: int,
    *,
    log_file: IO[bytes] | None = None,
    memory_limit: str = "1GiB",
    startup_timeout_s: float = 10.0,
) -> subprocess.Popen[bytes]:
    """Start a `rerun --serve-grpc` proxy bound to 127.0.0.1:port and wait until it listens.

    The caller owns the process: stop it by pid (terminate, wait, kill). Connect processes with
    `Telemetry(viewer_url=viewer_url(port))` and a person with `rerun --bind 127.0.0.1 --connect
    rerun+http://127.0.0.1:PORT/proxy`.
    """
    if not 0 < port < 65536:
        raise TelemetryError(f"viewer port must be in 1..65535, got {port}")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((LOOPBACK_IP, port))
        except OSError as err:
            raise TelemetryError(f"viewer port {port} on {LOOPBACK_IP} is taken: {err}") from err
    cmd = [*rerun_cli_command(), "--serve-grpc", "--bind", LOOPBACK_IP, "--port", str(port)]
    cmd += ["--server-memory-limit", memory_limit]
    out = log_file if log_file is not None else subprocess.DEVNULL
    proc = subprocess.Popen(cmd, stdout=out, stderr=out, stdin=subprocess.DEVNULL, env=_cli_env())
    deadline = time.monotonic() + startup_timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            socket.create_connection((LOOPBACK_IP, port), timeout=0.2).close()
            return proc
        except OSError:
            time.sleep(0.05)
    code = proc.poll()
    if code is None:
        proc.kill()
        proc.wait()
    raise TelemetryError(
        f"rerun viewer server did not listen on {LOOPBACK_IP}:{port} (exit {code})"
    )


def merge_recordings(
    inputs: Sequence[pathlib.Path], output: pathlib.Path, *, timeout_s: float = 300.0
) -> None:
    """`rerun rrd merge inputs -o output`; raises TelemetryError with the CLI's stderr."""
    if not inputs:
        raise TelemetryError("merge_recordings needs at least one input .rrd")
    missing = [str(p) for p in inputs if not p.is_file()]
    if missing:
        raise TelemetryError(f"cannot merge, missing .rrd files: {', '.join(missing)}")
    if any(p.resolve() == output.resolve() for p in inputs):
        raise TelemetryError(f"merge output {output} is also an input")
    cmd = [*rerun_cli_command(), "rrd", "merge", *map(str, inputs), "-o", str(output)]
    try:
        done = subprocess.run(
            cmd, capture_output=True, text=True, env=_cli_env(), timeout=timeout_s, check=False
        )
    except subprocess.TimeoutExpired as err:
        raise TelemetryError(f"rerun rrd merge took longer than {timeout_s} s") from err
    if done.returncode != 0 or not output.is_file():
        raise TelemetryError(
            f"rerun rrd merge failed (exit {done.returncode}): {done.stderr.strip()[-2000:]}"
        )


# --- reading back --------------------------------------------------------------------------------

Series = tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]


@dataclass(frozen=True, kw_only=True)
class RecordingData:
    """What a `.rrd` holds, as numbers: scalar series on sim_time, text events, entities."""

    path: pathlib.Path
    application_id: str
    recording_id: str
    has_blueprint: bool
    entities: frozenset[str]
    series_by_entity: Mapping[str, Series]
    events: tuple[tuple[int, str, str], ...]

    def entity_paths(self) -> list[str]:
        return sorted(self.entities)

    def series_entities(self) -> list[str]:
        return sorted(self.series_by_entity)

    def series(self, entity: str) -> Series:
        """(t_ns int64, values float64) sorted by time; rows without sim_time are left out."""
        found = self.series_by_entity.get(entity)
        if found is None:
            known = ", ".join(self.series_entities()[:20])
            raise TelemetryError(f"no scalar series {entity!r} in {self.path}; known: {known}")
        return found[0].copy(), found[1].copy()

    def text_events(self) -> list[tuple[int, str, str]]:
        """(t_ns, entity, text) sorted by time; untimed events come first with UNTIMED_NS."""
        return list(self.events)

    def processes(self) -> list[str]:
        prefix = "meta/process/"
        return sorted(e[len(prefix) :] for e in self.entities if e.startswith(prefix))


def _times(batch: Any, num_rows: int) -> npt.NDArray[np.int64]:
    if SIM_TIMELINE not in batch.schema.names:
        return np.full(num_rows, UNTIMED_NS, dtype=np.int64)
    column = batch.column(SIM_TIMELINE).to_numpy(zero_copy_only=False)
    return np.asarray(column, dtype="timedelta64[ns]").astype(np.int64)


def _scalars(entity: str, batch: Any, t_ns: npt.NDArray[np.int64]) -> Series:
    column = batch.column(_SCALARS_COL)
    lengths = np.asarray(column.value_lengths().fill_null(0).to_numpy(), dtype=np.int64)
    if np.any(lengths > 1):
        raise TelemetryError(f"{entity}: rows with several scalars are not a single series")
    flat = np.asarray(column.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
    keep = lengths == 1
    t_kept = t_ns[keep]
    timed = t_kept != UNTIMED_NS
    return t_kept[timed], flat[timed]


def read_recording(path: pathlib.Path) -> RecordingData:
    """Load one `.rrd` (one recording id) into numbers; raise TelemetryError when unreadable."""
    if not path.is_file():
        raise TelemetryError(f"recording {path} does not exist")
    try:
        reader = RrdReader(path)
        stores = reader.recordings()
        has_blueprint = bool(reader.blueprints())
    except (OSError, ValueError, RuntimeError) as err:
        raise TelemetryError(f"cannot read {path}: {err}") from err
    ids = sorted({s.recording_id for s in stores})
    if len(ids) != 1:
        raise TelemetryError(f"{path} must hold exactly one recording id (the run id), has {ids}")
    entities: set[str] = set()
    parts: dict[str, list[Series]] = {}
    events: list[tuple[int, str, str]] = []
    for chunk in reader.stream(store=stores[0]):
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            continue
        entities.add(entity)
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if chunk.is_static or chunk.num_rows == 0:
            continue
        t_ns = _times(batch, chunk.num_rows)
        if _SCALARS_COL in names:
            parts.setdefault(entity, []).append(_scalars(entity, batch, t_ns))
        if _TEXT_COL in names:
            for t, texts in zip(t_ns.tolist(), batch.column(_TEXT_COL).to_pylist(), strict=True):
                events.extend((t, entity, text) for text in texts or ())
    series: dict[str, Series] = {}
    for entity, pieces in parts.items():
        t_all = np.concatenate([p[0] for p in pieces])
        v_all = np.concatenate([p[1] for p in pieces])
        order = np.argsort(t_all, kind="stable")
        series[entity] = (t_all[order], v_all[order])
    events.sort(key=lambda e: (e[0], e[1]))
    return RecordingData(
        path=path,
        application_id=stores[0].application_id,
        recording_id=ids[0],
        has_blueprint=has_blueprint,
        entities=frozenset(entities),
        series_by_entity=series,
        events=tuple(events),
    )
