"""Rerun telemetry: one recording stream per process (the only services-side code that writes).

Each process of a run (mocap_sim, coordinator, robot_agent per robot, teleop, launcher) builds one
`Telemetry(run_id=..., process=..., rrd_path=run_dir / f"{process}.rrd")`. Every process uses the
launcher's run id as the Rerun recording id, so all streams are one recording. Time is the
`sim_time` duration timeline (the frame clock), set from message stamps with `set_time(stamp_ns)`.
Entity paths come from :mod:`conga.entities`.

Hot-path calls (truth, measured pose, reference, errors, commands, gaps, scalars) append to
per-entity column buffers; the buffers go out with `send_columns` when `sim_time` has advanced by
`flush_period_s` (0.5 s), when a buffer holds `max_buffered_rows`, and on `flush()`/`close()`.
A period's sends are spread over the first half of the next period, one group per frame (more
only when there are more groups than frames in half a period; at most `max_sends_per_tick` sends
in a frame), and each process's periods start at its own phase (`flush_phase_s`, by default a
hash of the process name), so neither one process's frame nor one frame of the whole fleet pays
for all of them: with every process flushing on the same frames, one realtime frame in 61 (0.5 s
rounded up to whole 8.33 ms frames) missed its deadline for most robots at once. Each
`send_columns` makes one Rerun chunk, whose fixed cost (≈ 0.1–0.6 ms of CPU here) dwarfs its rows:
so a group of series that share their stamps is one entity holding several scalars per row
(`robots/<id>/truth` holds x, y, theta, named by a static `SeriesLines`; the reader in
:mod:`.recordings` splits them back into `robots/<id>/truth/x` ...), and the map's shapes (robot
boxes, arrows), which only a viewer looks at, are logged at most every `visual_period_s` (0.1 s).
Everything the report reads is logged at the full frame rate. Everything runs on the caller's
thread (one Telemetry per thread: the loop's), after the frame's messages went out; rerun's own
batcher adds its usual ~0.2 s before bytes reach the sinks.
"""

from __future__ import annotations

import collections
import logging
import math
import os
import pathlib
import re
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Final, cast

import numpy as np
import numpy.typing as npt
import rerun as rr

from conga import entities
from conga.kinds import KINDS, Shape
from services.telemetry.blueprint import MapFrame, default_blueprint, robot_color
from services.telemetry.errors import TelemetryError

_LOG = logging.getLogger(__name__)

SIM_TIMELINE: Final = "sim_time"
APP_ID: Final = "robot_conga"
ENV_OFF: Final = {"RERUN_ANALYTICS": "0", "RERUN_TELEMETRY_ENABLED": "false"}
GENERIC_SHAPE: Final = Shape(length_m=0.3, width_m=0.3, height_m=0.3)
MEASURED_Z_M: Final = 0.45
"""Arrows above the tallest robot box (Laikago 0.4 m), so the top-down map shows them; the
measured one on top of the reference."""
REFERENCE_Z_M: Final = 0.43


_RERUN_THREADS: Final = ("ChunkBatcher", "RecordingStream", "file_writer", "tokio-rt-worker",
                          "jemalloc_bg_thd")  # fmt: skip
DEMOTED_NICE: Final = 10


def demote_rerun_threads() -> int:
    """Rerun's own threads (batcher, sinks) as ordinary low-priority threads, whatever priority
    the process was given (a realtime run's control processes are SCHED_FIFO: the recording must
    never preempt a command). The number of threads changed."""
    if os.sched_getscheduler(0) == os.SCHED_OTHER and os.getpriority(os.PRIO_PROCESS, 0) >= 0:
        return 0  # an ordinary process: nothing to keep the recording below
    changed = 0
    task_dir = pathlib.Path(f"/proc/{os.getpid()}/task")
    try:
        tids = [int(t.name) for t in task_dir.iterdir()]
    except OSError:
        return 0
    for tid in tids:
        try:
            name = (task_dir / str(tid) / "comm").read_text().strip()
            if name.startswith(_RERUN_THREADS):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                os.setpriority(os.PRIO_PROCESS, tid, DEMOTED_NICE)
                changed += 1
        except (OSError, ValueError):
            continue
    return changed


def shape_for_kind(kind: str) -> Shape:
    known = KINDS.get(kind)
    return GENERIC_SHAPE if known is None else known.shape


Shape = Callable[[npt.NDArray[np.float64]], rr.ComponentColumnList]


def _xyz(rows: npt.NDArray[np.float64], z_m: float) -> npt.NDArray[np.float64]:
    return np.column_stack([rows[:, 0], rows[:, 1], np.full(len(rows), z_m)])


def _pose_columns(rows: npt.NDArray[np.float64]) -> rr.ComponentColumnList:
    half = 0.5 * rows[:, 2]
    zeros = np.zeros(len(rows))
    quat_xyzw = np.column_stack([zeros, zeros, np.sin(half), np.cos(half)])
    return rr.Transform3D.columns(translation=_xyz(rows, 0.0), quaternion=quat_xyzw)


def _arrows(length_m: float, z_m: float) -> Shape:
    def columns(rows: npt.NDArray[np.float64]) -> rr.ComponentColumnList:
        heading = rows[:, 2]
        vectors = np.column_stack(
            [length_m * np.cos(heading), length_m * np.sin(heading), np.zeros(len(rows))]
        )
        return rr.Arrows3D.columns(origins=_xyz(rows, z_m), vectors=vectors)

    return columns


_measured_arrows = _arrows(0.25, MEASURED_Z_M)
_reference_arrows = _arrows(0.32, REFERENCE_Z_M)


@dataclass(slots=True)
class _Trail:
    entity: str
    points: collections.deque[tuple[float, float]]
    t_ns: int | None = None  # stamp of the newest point not yet sent


@dataclass(slots=True)
class _Group:
    """Rows logged by one call: one scalar entity per row element (``scalars``), or one entity
    holding them all (``multi``: entity and the names of its series), plus an optional shape
    (decimated to ``visual_period``)."""

    scalars: tuple[str, ...] = ()
    multi: tuple[str, tuple[str, ...]] | None = None
    shape: tuple[str, Shape] | None = None
    trail: _Trail | None = None
    times_ns: list[int] = field(default_factory=list)
    rows: list[tuple[float, ...]] = field(default_factory=list)
    shape_times_ns: list[int] = field(default_factory=list)
    shape_rows: list[tuple[float, ...]] = field(default_factory=list)
    shape_last_ns: int | None = None
    queued: bool = False
    named: bool = False  # the multi entity's SeriesLines names are logged

    @property
    def sends(self) -> int:
        return (
            len(self.scalars) + (self.multi is not None) + (self.shape is not None)
            + (self.trail is not None)
        )  # fmt: skip

    @property
    def pending(self) -> bool:
        return bool(self.rows or self.shape_rows or (self.trail and self.trail.t_ns is not None))


@dataclass(slots=True)
class _Robot:
    truth: _Group
    measured: _Group
    measured_series: _Group
    reference: _Group
    errors: _Group
    cmd: _Group
    gap: _Group


def _new_robot(rid: str, trail_max_points: int) -> _Robot:
    def multi(group: entities.SeriesGroup, *names: str) -> tuple[str, tuple[str, ...]]:
        for name in names:
            entities.robot_series(rid, group, name)  # checks the names
        return entities.robot_group(rid, group), names

    def series(group: entities.SeriesGroup, *names: str) -> tuple[str, ...]:
        return tuple(entities.robot_series(rid, group, name) for name in names)

    return _Robot(
        truth=_Group(
            multi=multi("truth", "x", "y", "theta"),
            shape=(entities.world_robot(rid, "truth"), _pose_columns),
            trail=_Trail(
                entities.world_robot(rid, "trail"), collections.deque(maxlen=trail_max_points)
            ),
        ),
        measured=_Group(shape=(entities.world_robot(rid, "measured"), _measured_arrows)),
        measured_series=_Group(
            multi=multi("measured", "x", "y", "theta"),
            shape=(entities.world_robot(rid, "measured"), _measured_arrows),
        ),
        reference=_Group(
            multi=multi("reference", "x", "y", "theta", "s"),
            shape=(entities.world_robot(rid, "reference"), _reference_arrows),
        ),
        errors=_Group(multi=multi("errors", "e1", "e2", "e3")),
        # u and omega stay apart: different units, each plotted for the whole line
        cmd=_Group(scalars=series("cmd", "u", "omega")),
        gap=_Group(scalars=(entities.spacing(rid),)),
    )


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
        flush_period_s: float = 0.5,
        flush_phase_s: float | None = None,
        visual_period_s: float = 0.1,
        max_buffered_rows: int = 256,
        max_sends_per_tick: int = 4,
        trail_spacing_m: float = 0.05,
        trail_max_points: int = 200,
        close_timeout_s: float = 5.0,
    ) -> None:
        if not run_id:
            raise TelemetryError("run_id must be a non-empty string")
        if (
            not flush_period_s > 0.0
            or not visual_period_s >= 0.0
            or min(max_buffered_rows, max_sends_per_tick) < 1
        ):
            raise TelemetryError(
                f"flush_period_s={flush_period_s}, max_buffered_rows={max_buffered_rows} and "
                f"max_sends_per_tick={max_sends_per_tick} must be positive, visual_period_s="
                f"{visual_period_s} >= 0"
            )
        if flush_phase_s is not None and not 0.0 <= flush_phase_s < flush_period_s:
            raise TelemetryError(
                f"flush_phase_s={flush_phase_s} must be in [0, flush_period_s={flush_period_s})"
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
        meta_path = entities.process(process)
        self._flush_period_ns = round(flush_period_s * 1e9)
        self._visual_period_ns = round(visual_period_s * 1e9)
        self._max_rows = max_buffered_rows
        self._sends_per_tick = max_sends_per_tick
        self._trail_spacing2 = trail_spacing_m**2
        self._trail_max = trail_max_points
        self._close_timeout_s = close_timeout_s
        self._now_ns: int | None = None
        self._phase_ns = (
            zlib.crc32(process.encode()) % self._flush_period_ns
            if flush_phase_s is None
            else round(flush_phase_s * 1e9)
        )
        # Periods end at phase + k * period on the stamps' own clock (a simulator's from 0, a
        # mocap system's from its epoch): the first one at the phase.
        self._flushed_ns = self._phase_ns - self._flush_period_ns
        self._last_stamp_ns: int | None = None
        self._shared_ns: int | None = None  # the stamp whose share of sends went out
        self._dt_ns = self._flush_period_ns // 60
        self._per_tick = 1
        self._groups: list[_Group] = []
        self._due: collections.deque[_Group] = collections.deque()
        self._robots: dict[str, _Robot] = {}
        self._scalars: dict[str, _Group] = {}
        self._closed = False
        # rerun reads these when a stream or a CLI starts, not when it is imported.
        os.environ.update(ENV_OFF)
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
            demote_rerun_threads()

    # time and flushing

    def set_time(self, stamp_ns: int, *, send: bool = True) -> None:
        """Set `sim_time` for what follows; a negative stamp is rejected (rerun needs >= 0).

        The first call for a new stamp also sends this frame's share of buffered groups; with
        ``send=False`` that waits for a later call for the same stamp (a process that must set
        the time before its frame's messages go out, and sends the share after them)."""
        stamp = int(stamp_ns)
        if stamp < 0:
            raise TelemetryError(f"stamp_ns must be >= 0, got {stamp}")
        last, self._now_ns = self._last_stamp_ns, stamp
        self._last_stamp_ns = stamp
        period = self._flush_period_ns
        if last is not None and 0 < stamp - last < period:
            self._dt_ns = stamp - last  # the frame interval, for spreading a period's sends
        if stamp - self._flushed_ns >= period or stamp < self._flushed_ns:
            # The newest period end at or before this stamp (a jump or a restart included).
            self._flushed_ns = stamp - (stamp - self._phase_ns) % period
            for group in self._groups:
                if group.pending and not group.queued:
                    group.queued = True
                    self._due.append(group)
            # Groups per frame so that they all go out within half a period of frames.
            frames = max(1, (period // 2) // self._dt_ns)
            self._per_tick = max(1, -(-len(self._due) // frames))
        if not send or stamp == self._shared_ns:
            return  # this frame's share goes (or went) out at another call for its stamp
        self._shared_ns = stamp
        # A few groups per frame (at most max_sends_per_tick sends, a group's sends together).
        groups, sends = self._per_tick, 0
        while self._due and groups > 0:
            group = self._due[0]
            if sends and sends + group.sends > self._sends_per_tick:
                break
            self._due.popleft()
            groups -= 1
            sends += group.sends
            self._send(group)

    def flush(self) -> None:
        """Send every buffered row now (rerun still batches before writing to the sinks)."""
        if self._enabled:
            for group in self._groups:
                if group.pending:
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
        if group.shape is not None and group.shape_rows:
            entity, build = group.shape
            stamps = np.array(group.shape_times_ns, dtype=np.int64).astype("timedelta64[ns]")
            shape_rows = np.array(group.shape_rows, dtype=np.float64)
            group.shape_times_ns.clear()
            group.shape_rows.clear()
            self._rec.send_columns(
                entity,
                indexes=[rr.TimeColumn(SIM_TIMELINE, duration=stamps)],
                columns=build(shape_rows),
            )
        if not group.rows:
            return
        # One time column and one array per group: send_columns' fixed cost dominates.
        stamps = np.array(group.times_ns, dtype=np.int64).astype("timedelta64[ns]")
        times = [rr.TimeColumn(SIM_TIMELINE, duration=stamps)]
        rows = np.array(group.rows, dtype=np.float64)
        group.times_ns.clear()
        group.rows.clear()
        if group.multi is not None:
            entity, names = group.multi
            if not group.named:
                group.named = True
                self._rec.log(entity, rr.SeriesLines(names=list(names)), static=True)
            batch = rr.components.ScalarBatch(np.ascontiguousarray(rows[:, : len(names)]).ravel())
            column = rr.ComponentColumn(self._scalar_descriptor, batch)
            self._rec.send_columns(
                entity, indexes=times, columns=[column.partition([len(names)] * len(rows))]
            )
        for i, entity in enumerate(group.scalars):
            batch = rr.components.ScalarBatch(np.ascontiguousarray(rows[:, i]))
            column = rr.ComponentColumn(self._scalar_descriptor, batch)
            self._rec.send_columns(entity, indexes=times, columns=[column])

    def _push(self, group: _Group, row: tuple[float, ...]) -> None:
        now = self._now_ns
        if now is None:
            raise TelemetryError(f"{self.process}: call set_time(stamp_ns) before logging series")
        if group.scalars or group.multi is not None:
            group.times_ns.append(now)
            group.rows.append(row)
        if group.shape is not None:
            last = group.shape_last_ns
            if last is None or not 0 <= now - last < self._visual_period_ns:
                group.shape_last_ns = now
                group.shape_times_ns.append(now)
                group.shape_rows.append(row)
        if len(group.rows) >= self._max_rows or len(group.shape_rows) >= self._max_rows:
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
            self._groups += [robot.truth, robot.measured, robot.measured_series, robot.reference]
            self._groups += [robot.errors, robot.cmd, robot.gap]
        return robot

    # static scene and blueprint

    def log_scene(self, robots: Mapping[str, str], *, ground_half_extent_m: float = 10.0) -> None:
        """Static scene: Z-up world, a ground plane and one box per robot (id -> kind)."""
        if not self._enabled:
            return
        rec = self._rec
        rec.log(entities.WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        ground = rr.Boxes3D(
            half_sizes=[[ground_half_extent_m, ground_half_extent_m, 0.001]],
            centers=[[0.0, 0.0, -0.001]],
            colors=[(90, 90, 90, 80)],
            fill_mode=rr.components.FillMode.Solid,
        )
        rec.log(entities.GROUND, ground, static=True)
        for index, (rid, kind) in enumerate(robots.items()):
            if kind not in KINDS:
                _LOG.warning("robot %s has unknown kind %r; drawing a generic box", rid, kind)
            shape, color = shape_for_kind(kind), robot_color(index)
            box = rr.Boxes3D(
                half_sizes=[[shape.length_m / 2, shape.width_m / 2, shape.height_m / 2]],
                centers=[[0.0, 0.0, shape.height_m / 2]],
                colors=[color],
                labels=[rid],
                fill_mode=rr.components.FillMode.Solid,
            )
            rec.log(entities.world_robot(rid, "truth"), box, static=True)
            # truth solid, measured thin and pale, reference wide and translucent: told apart
            # without the colour, which only says whose they are
            pale = tuple((c + 2 * 255) // 3 for c in color)
            measured = rr.Arrows3D.from_fields(colors=[pale], radii=[0.008])
            rec.log(entities.world_robot(rid, "measured"), measured, static=True)
            reference = rr.Arrows3D.from_fields(colors=[(*color, 150)], radii=[0.03])
            rec.log(entities.world_robot(rid, "reference"), reference, static=True)
            trail = rr.LineStrips3D.from_fields(colors=[color], radii=[0.005])
            rec.log(entities.world_robot(rid, "trail"), trail, static=True)

    def send_blueprint(self, robot_ids: Sequence[str], frame: MapFrame | None = None) -> None:
        """The default layout (:mod:`.blueprint`); ``frame`` says where the map looks."""
        if self._enabled:
            self._rec.send_blueprint(default_blueprint(robot_ids, frame), make_active=True)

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

    def log_measured_pose(
        self, robot_id: str, x_m: float, y_m: float, theta_rad: float, *, series: bool = False
    ) -> None:
        """The localisation's measurement: an arrow on the map, and with ``series`` also the
        ``robots/<id>/measured/*`` scalars (where there is no ground truth to report against)."""
        if self._enabled:
            pose = (float(x_m), float(y_m), float(theta_rad))
            robot = self._robot(robot_id)
            self._push(robot.measured_series if series else robot.measured, pose)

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
            group = self._scalars[entity] = _Group(scalars=(entities.check(entity),))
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
            self._log_at(entities.PATH, self._now_ns, strip)

    def log_event(self, category: str, text: str) -> None:
        """A TextLog at events/<category>; before the first set_time it carries no sim_time."""
        if self._enabled:
            self._log_at(entities.event(category), self._now_ns, rr.TextLog(text))
