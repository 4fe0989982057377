"""Detours around a lost robot: plan a G2 bypass, splice it into the path, re-base what follows.

A lost robot stays where it stopped, usually on the path the line drives. The coordinator plans a
detour: the path leaves the old route at ``s_start`` with the old position, tangent and curvature
(G2), swings round the obstacle keeping ``clearance_m`` from it, and rejoins the old route at
``s_end`` again with its position, tangent and curvature. The piece ``[s_start, s_end]`` is replaced
by one quintic B-spline segment; the path before ``s_start`` stays bit-identical (the robots behind
keep their exact references) and every segment after ``s_end`` is re-based by ``shift_m`` (the
detour is longer than the piece it replaces), so a robot ahead keeps its exact position at its old
``s + shift_m``.

Why a detour and not a stop: a stop in front of a lost *leader* halts the whole line for good (the
lost robot never moves again), and a stop behind a lost *follower* cuts the line in two. A detour
keeps the line moving; the stop stays as the fallback. When there is not enough room to leave the
path smoothly (the robot behind is already too close, or the robot ahead has not yet cleared the
stretch after the obstacle), :func:`plan_detour` raises :class:`DetourError`, the coordinator
holds the robots behind at a stand-off from the obstacle and tries again as room appears.

The shape: the spline interpolates the two joints and a few guide points on a circle of radius
``r >= clearance`` round the obstacle (a capsule, when the robot was still coasting), on the side
that needs the least curvature. Several radii and guide-point spreads are tried and the candidate
with the smallest peak curvature that keeps the clearance (checked on dense samples of the spline
itself, then on the spliced path) wins; so the guarantee is on the final geometry, not on a model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import BSpline, make_interp_spline

from conga.path import FloatArray, Path, PathError, Segment, signed_curvature

_RADIUS_FACTORS = (1.06, 1.15, 1.3)
_SPREADS_DEG: tuple[tuple[float, ...], ...] = (
    (120.0, 90.0, 60.0),
    (135.0, 90.0, 45.0),
    (150.0, 120.0, 90.0, 60.0, 30.0),
    (90.0,),
)
_CHECK_STEP_M = 0.002  # dense sampling for the final clearance check
_SCORE_STEP_M = 0.005  # sampling of each candidate (curvature peak, clearance)
_GUIDE_MARGIN_M = 0.1  # guide points stay this far inside (s_start, s_end)
_MIN_SPEED_RATIO = 0.2  # a candidate whose parametric speed dips below this is rejected (a kink)


class DetourError(PathError):
    """No detour fits the room and limits given (the caller should hold and retry)."""


@dataclass(frozen=True, kw_only=True)
class Obstacle:
    """A stopped robot as a capsule: every point within ``clearance`` of the segment is off limits.

    ``end_xy`` is where a coasting robot is predicted to stop (equal to ``start_xy`` for a still one).
    """

    start_xy: tuple[float, float]
    end_xy: tuple[float, float]

    def __post_init__(self) -> None:
        for name in ("start_xy", "end_xy"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (2,) or not np.all(np.isfinite(v)):
                raise DetourError(f"Obstacle.{name}: must be a finite (x, y), got {v!r}")

    @classmethod
    def point(cls, xy: ArrayLike) -> Obstacle:
        x, y = (float(v) for v in np.asarray(xy, dtype=float))
        return cls(start_xy=(x, y), end_xy=(x, y))

    @property
    def mid_xy(self) -> FloatArray:
        out: FloatArray = 0.5 * (np.asarray(self.start_xy) + np.asarray(self.end_xy))
        return out

    @classmethod
    def spanning(cls, obstacles: Sequence[Obstacle]) -> Obstacle:
        """One capsule through the two farthest-apart ends of several (robots lost close
        together are passed in one detour)."""
        ends = np.array([e for o in obstacles for e in (o.start_xy, o.end_xy)], dtype=float)
        d = np.hypot(*(ends[:, None, :] - ends[None, :, :]).transpose(2, 0, 1))
        i, j = np.unravel_index(int(np.argmax(d)), d.shape)
        a, b = ends[i], ends[j]
        return cls(start_xy=(float(a[0]), float(a[1])), end_xy=(float(b[0]), float(b[1])))

    @property
    def half_length_m(self) -> float:
        return 0.5 * float(np.hypot(*(np.asarray(self.end_xy) - np.asarray(self.start_xy))))

    def distance_m(self, points: ArrayLike) -> FloatArray:
        """Distance from each ``(N, 2)`` point to the capsule's core segment."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        a, b = np.asarray(self.start_xy), np.asarray(self.end_xy)
        ab = b - a
        denom = float(ab @ ab)
        t = np.zeros(len(p)) if denom < 1e-18 else np.clip((p - a) @ ab / denom, 0.0, 1.0)
        out: FloatArray = np.hypot(*(p - (a + t[:, None] * ab)).T)
        return out


@dataclass(frozen=True, kw_only=True)
class Detour:
    """A spliced path and where it differs from the old one."""

    path: Path
    s_start_m: float
    """Where the detour leaves the old route (the same s on both paths)."""
    s_end_old_m: float
    """Where it rejoins, in the old path's arc length."""
    s_end_new_m: float
    """The same point in the new path's arc length."""
    side: int
    """+1: passes left of the obstacle (seen along the path), -1: right."""
    min_clearance_m: float
    max_curvature_per_m: float

    @property
    def shift_m(self) -> float:
        """Added to every old ``s >= s_end_old_m`` to get the same point on the new path."""
        return self.s_end_new_m - self.s_end_old_m


def min_distance_m(
    path: Path, obstacle: Obstacle, s_lo_m: float, s_hi_m: float, step_m: float = _CHECK_STEP_M
) -> float:
    """Smallest distance from the path, sampled on ``[s_lo, s_hi]``, to the obstacle's core."""
    lo, hi = (float(v) for v in path.clip_s([s_lo_m, s_hi_m]))
    n = max(2, int(np.ceil((hi - lo) / step_m)) + 1)
    return float(np.min(obstacle.distance_m(path.position(np.linspace(lo, hi, n)))))


def _check_window_m(obstacle: Obstacle, clearance_m: float) -> float:
    """How far either side of an obstacle (arc length) the path is checked for clearance."""
    return clearance_m + obstacle.half_length_m + 0.5


def blocks(
    path: Path, obstacle: Obstacle, *, s_obstacle_m: float, clearance_m: float, tol_m: float = 1e-3
) -> bool:
    """Whether the path comes closer than ``clearance_m - tol_m`` to the obstacle near its s."""
    w = _check_window_m(obstacle, clearance_m)
    d = min_distance_m(path, obstacle, s_obstacle_m - w, s_obstacle_m + w, step_m=0.005)
    return d < clearance_m - tol_m


def plan_detour(
    path: Path,
    obstacle: Obstacle,
    *,
    s_obstacle_m: float,
    s_min_start_m: float,
    s_max_end_m: float | None = None,
    clearance_m: float = 0.5,
    approach_m: float = 1.5,
    max_curvature_per_m: float = 6.0,
    also_clear: Sequence[Obstacle] = (),
) -> Detour:
    """The smoothest detour round ``obstacle`` starting at or after ``s_min_start_m``.

    The detour leaves the path at ``max(s_min_start, s_obstacle - approach)`` and rejoins it at
    ``min(s_max_end, path end, s_obstacle + approach)``. Raises :class:`DetourError` when no
    candidate keeps ``clearance_m`` (from ``obstacle`` and from every one of ``also_clear``) with
    a peak curvature of at most ``max_curvature_per_m``.
    """
    for name, value in (
        ("clearance_m", clearance_m),
        ("approach_m", approach_m),
        ("max_curvature_per_m", max_curvature_per_m),
    ):
        if not (np.isfinite(value) and value > 0):
            raise DetourError(f"{name} must be positive and finite, got {value}")
    s_o = float(path.clip_s(s_obstacle_m))
    s_a = max(float(s_min_start_m), s_o - approach_m)
    s_b = min(path.s_end_m, s_o + approach_m)
    if s_max_end_m is not None:
        s_b = min(s_b, float(s_max_end_m))
    if not path.s_start_m + 1e-6 < s_a < s_o < s_b:
        raise DetourError(
            f"no room: the detour must start after {s_min_start_m:.3f} and end by {s_b:.3f} "
            f"round an obstacle at s={s_o:.3f} (path {path.s_start_m:.3f}..{path.s_end_m:.3f})"
        )
    start = _joint(path.truncated(s_a), s_a)
    end = _joint(path, s_b)
    at = path.evaluate(s_o)
    t_o = np.array([np.cos(float(at.theta_rad)), np.sin(float(at.theta_rad))])
    n_o = np.array([-t_o[1], t_o[0]])
    mid = obstacle.mid_xy
    x_a, x_b = float((start[0] - mid) @ t_o), float((end[0] - mid) @ t_o)

    best: tuple[float, BSpline, float, int] | None = None
    for side in (1, -1):
        for factor in _RADIUS_FACTORS:
            r = factor * clearance_m
            for spread in _SPREADS_DEG:
                guides = _guide_points(mid, t_o, side * n_o, r, obstacle.half_length_m, spread)
                local_x = (guides - mid) @ t_o
                if np.any(local_x <= x_a + _GUIDE_MARGIN_M) or np.any(
                    local_x >= x_b - _GUIDE_MARGIN_M
                ):
                    continue
                fit = _fit(start, guides, end)
                if fit is None:
                    continue
                spline, u_end = fit
                kappa, clearance = _score(spline, u_end, (obstacle, *also_clear))
                if clearance < clearance_m or kappa > max_curvature_per_m:
                    continue
                if best is None or kappa < best[0]:
                    best = (kappa, spline, u_end, side)
    if best is None:
        raise DetourError(
            f"no detour keeps {clearance_m} m clearance within {max_curvature_per_m} 1/m "
            f"curvature between s={s_a:.3f} and s={s_b:.3f} (obstacle at s={s_o:.3f})"
        )
    kappa, spline, u_end, side = best
    seg = Segment.build(spline, kind="detour", s0_m=s_a, u_lo=0.0, u_hi=u_end)
    new = splice(path, s_a, seg, s_b)
    w = _check_window_m(obstacle, clearance_m)
    clearance = min(min_distance_m(new, o, s_a - w, seg.s1_m + w) for o in (obstacle, *also_clear))
    if clearance < clearance_m:
        raise DetourError(f"spliced path passes {clearance:.3f} m from the obstacle")
    return Detour(
        path=new,
        s_start_m=s_a,
        s_end_old_m=s_b,
        s_end_new_m=seg.s1_m,
        side=side,
        min_clearance_m=clearance,
        max_curvature_per_m=kappa,
    )


def splice(path: Path, s_start_m: float, segment: Segment, s_end_m: float) -> Path:
    """``path`` up to ``s_start``, then ``segment`` (which must start there), then the old path
    from ``s_end`` on, re-based to continue where ``segment`` ends."""
    if abs(segment.s0_m - s_start_m) > 1e-9:
        raise DetourError(f"segment starts at s={segment.s0_m}, not at the joint {s_start_m}")
    if not s_start_m < s_end_m:
        raise DetourError(f"splice range is empty: [{s_start_m}, {s_end_m}]")
    kept = path.truncated(s_start_m)
    return kept.appended(segment, *rebased_tail(path, s_end_m, segment.s1_m))


def rebased_tail(path: Path, s_from_m: float, s0_m: float) -> tuple[Segment, ...]:
    """The path from ``s_from_m`` on, with ``s_from_m`` moved to ``s0_m``.

    Whole segments keep their spline and table (``dataclasses.replace(segment, s0_m=...)``), so
    they evaluate bit-identically at their re-based s (up to the rounding of ``s - s0``). A segment
    cut at ``s_from_m`` gets a new table over its remaining parameter range (u(s) agrees to the
    table's accuracy, ~1e-8 m); its usable length is kept exact so the shift is the same for all.
    """
    out: list[Segment] = []
    for seg in path.segments:
        if seg.s1_m <= s_from_m:
            continue
        if seg.s0_m >= s_from_m:
            s0 = out[-1].s1_m if out else s0_m + (seg.s0_m - s_from_m)
            out.append(replace(seg, s0_m=s0))
            continue
        remaining = seg.s1_m - s_from_m
        u_from = float(seg.u_of_s(np.array([s_from_m - seg.s0_m]))[0])
        u_to = float(seg.u_of_s(np.array([seg.length_m]))[0])
        if remaining < 1e-9 or u_to - u_from < 1e-12:
            continue
        cut = Segment.build(seg.spline, kind=seg.kind, s0_m=s0_m, u_lo=u_from, u_hi=u_to)
        out.append(replace(cut, length_m=remaining))
    return tuple(out)


# --- geometry helpers ----------------------------------------------------------------------------

Joint = tuple[FloatArray, FloatArray, FloatArray]  # position, unit tangent, curvature vector


def _joint(path: Path, s_m: float) -> Joint:
    at = path.evaluate(s_m)
    p = np.array([float(at.x_m), float(at.y_m)])
    t = np.array([np.cos(float(at.theta_rad)), np.sin(float(at.theta_rad))])
    n = np.array([-t[1], t[0]])
    return p, t, float(at.kappa_per_m) * n


def _guide_points(
    mid: FloatArray,
    t: FloatArray,
    n_side: FloatArray,
    r: float,
    half_length_m: float,
    spread_deg: tuple[float, ...],
) -> FloatArray:
    """Points on the stadium of radius ``r`` round the capsule, on the ``n_side`` half."""
    rows = []
    for deg in spread_deg:
        a = np.radians(deg)
        along = r * np.cos(a)
        along += np.sign(along) * half_length_m if abs(along) > 1e-9 else 0.0
        rows.append(mid + along * t + r * np.sin(a) * n_side)  # 0 deg is ahead, 180 behind
    return np.array(rows)


def _fit(start: Joint, guides: FloatArray, end: Joint) -> tuple[BSpline, float] | None:
    """Quintic through start, guides, end; unit tangent and the curvature vector at both ends."""
    pts = np.vstack([start[0], guides, end[0]])
    gaps = np.hypot(*np.diff(pts, axis=0).T)
    if np.any(gaps < 1e-3):
        return None
    u = np.concatenate([[0.0], np.cumsum(gaps)])
    try:
        spline = make_interp_spline(
            u,
            pts,
            k=5,
            bc_type=([(1, start[1]), (2, start[2])], [(1, end[1]), (2, end[2])]),
        )
    except (ValueError, np.linalg.LinAlgError):
        return None
    return BSpline(spline.t, spline.c, spline.k), float(u[-1])


def _score(spline: BSpline, u_end: float, obstacles: Sequence[Obstacle]) -> tuple[float, float]:
    """Peak |curvature| and the clearance to the nearest obstacle, on dense samples."""
    n = max(200, int(np.ceil(u_end / _SCORE_STEP_M)))
    u = np.linspace(0.0, u_end, n)
    d1 = np.asarray(spline(u, nu=1))
    d2 = np.asarray(spline(u, nu=2))
    speed = np.hypot(d1[:, 0], d1[:, 1])
    if float(np.min(speed)) < _MIN_SPEED_RATIO:
        return np.inf, 0.0
    kappa = np.abs(signed_curvature(d1, d2))
    points = np.asarray(spline(u))
    clearance = min(float(np.min(o.distance_m(points))) for o in obstacles)
    return float(np.max(kappa)), clearance
