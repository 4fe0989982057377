"""Steering re-plan: bend the path ahead of the leader towards a new heading.

``extend(path, s_from, turn_rad, goal_m)`` keeps the path up to ``s_from`` bit-identical (the robots
behind the leader keep driving exactly what the leader drove) and appends

* ``method="bspline"`` (default): a quintic B-spline bend of length ~``bend_m`` that leaves with the old
  position, tangent *and* curvature (G2) and arrives at heading ``heading(s_from) + turn_rad`` with zero
  curvature, followed by a straight run so that the new head lies ``goal_m`` ahead; or
* ``method="barycentric"``: the paper's alternative, one polynomial ``y = g(x)`` in the frame of the
  current heading through virtual waypoints (a point behind on the old path, the joint, points along the
  intended arc and the goal), built with scipy's barycentric interpolator. It is only C0 in general and
  is kept so the two can be compared (the paper's Fig. 5).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
from scipy.interpolate import BarycentricInterpolator, BSpline, make_interp_spline

from conga.geometry import wrap
from conga.path import FloatArray, Path, PathError, Segment, line_segment

Method = Literal["bspline", "barycentric"]
METHODS: tuple[Method, ...] = ("bspline", "barycentric")
_BEND_FIT_STEPS = 8


def extend(
    path: Path,
    s_from_m: float,
    turn_rad: float,
    goal_m: float,
    *,
    method: Method = "bspline",
    bend_m: float | None = None,
) -> Path:
    """A new path equal to ``path`` up to ``s_from_m`` and bending by ``turn_rad`` after it.

    ``bend_m`` is the length over which the heading changes (default ``goal_m / 2``; the rest of
    ``goal_m`` is straight). Turns are limited to (-pi, pi) per call.
    """
    if method not in METHODS:
        raise PathError(f"method must be one of {METHODS}, got {method!r}")
    if not np.isfinite(turn_rad) or abs(turn_rad) >= np.pi:
        raise PathError(f"turn_rad must be finite and within (-pi, pi), got {turn_rad}")
    if not (np.isfinite(goal_m) and goal_m > 0):
        raise PathError(f"goal_m must be positive, got {goal_m}")
    bend = goal_m / 2 if bend_m is None else bend_m
    if not (np.isfinite(bend) and 0 < bend <= goal_m):
        raise PathError(f"bend_m must be in (0, goal_m], got {bend_m}")
    if not np.isfinite(s_from_m):
        raise PathError(f"s_from_m must be finite, got {s_from_m}")

    s0 = float(path.clip_s(s_from_m))
    kept = path.truncated(s0)
    # The joint state comes from the kept part: at a segment boundary ``path.evaluate(s0)`` would
    # read the segment that starts there, which is dropped (and may differ after a C0 re-plan).
    at = kept.evaluate(s0)
    p0 = np.array([float(at.x_m), float(at.y_m)])
    th0, k0 = float(at.theta_rad), float(at.kappa_per_m)
    if method == "bspline":

        def make(length_m: float) -> Segment:
            return _quintic_bend(p0, th0, k0, turn_rad, length_m, s0)
    else:
        behind = kept.position(max(path.s_start_m, s0 - 0.25 * goal_m))

        def make(length_m: float) -> Segment:
            return _barycentric_bend(p0, th0, behind, turn_rad, length_m, s0)

    bend_seg = _bend_within(make, bend, goal_m)
    end = bend_seg.spline(bend_seg.u_hi)
    tail_heading = _end_heading(bend_seg)
    segments = [bend_seg]
    tail_m = goal_m - bend_seg.length_m
    if tail_m > 1e-6:
        segments.append(line_segment(end, tail_heading, tail_m, s0_m=bend_seg.s1_m))
    return kept.appended(*segments)


def extend_straight(path: Path, length_m: float) -> Path:
    """Append a straight run along the path's end heading (to keep road ahead of the leader)."""
    s_end = path.s_end_m
    end = path.position(s_end)
    return path.appended(line_segment(end, float(path.heading(s_end)), length_m, s0_m=s_end))


def _bend_within(make: Callable[[float], Segment], bend_m: float, goal_m: float) -> Segment:
    """``make(bend_m)``, shortened until its arc length fits in ``goal_m``.

    A bend's arc length is only close to its nominal length (a few per cent longer on sharp turns),
    so with ``bend_m`` near ``goal_m`` the head would land beyond ``goal_m``. The length scales
    almost linearly with the nominal one, so a few rescaling steps suffice.
    """
    seg = make(bend_m)
    for _ in range(_BEND_FIT_STEPS):
        if seg.length_m <= goal_m:
            return seg
        bend_m *= (goal_m / seg.length_m) * (1.0 - 1e-9)
        seg = make(bend_m)
    if seg.length_m > goal_m:
        raise PathError(
            f"could not fit the bend into goal_m={goal_m}: its arc length is {seg.length_m}"
        )
    return seg


def _end_heading(seg: Segment) -> float:
    d = seg.d1(seg.u_of_s(np.array([seg.length_m])))[0]
    return float(np.arctan2(d[1], d[0]))


def _arc_chord(turn_rad: float, length_m: float) -> tuple[float, float]:
    """Chord length and chord direction offset of a circular arc of this turn and length."""
    half = 0.5 * turn_rad
    chord = length_m * (np.sin(half) / half if abs(half) > 1e-9 else 1.0)
    return float(chord), half


def _quintic_bend(
    p0: FloatArray, th0: float, k0: float, turn: float, bend_m: float, s0: float
) -> Segment:
    """G2 quintic from (p0, th0, k0) to heading th0 + turn with zero curvature (unit end speeds)."""
    chord, offset = _arc_chord(turn, bend_m)
    th1 = th0 + turn
    p1 = p0 + chord * np.array([np.cos(th0 + offset), np.sin(th0 + offset)])
    t0 = np.array([np.cos(th0), np.sin(th0)])
    n0 = np.array([-t0[1], t0[0]])
    t1 = np.array([np.cos(th1), np.sin(th1)])
    spline = make_interp_spline(
        [0.0, bend_m],
        np.vstack([p0, p1]),
        k=5,
        bc_type=([(1, t0), (2, k0 * n0)], [(1, t1), (2, np.zeros(2))]),
    )
    return Segment.build(spline, kind="bspline", s0_m=s0, u_lo=0.0, u_hi=bend_m)


def _barycentric_bend(
    p0: FloatArray, th0: float, behind: FloatArray, turn: float, bend_m: float, s0: float
) -> Segment:
    """The paper's method: y = g(x) through virtual waypoints in the frame of heading th0."""
    if abs(turn) >= 0.5 * np.pi:
        raise PathError("barycentric re-plan needs |turn| < pi/2 (y = g(x) in the local frame)")
    c, s = np.cos(th0), np.sin(th0)
    to_local = np.array([[c, s], [-s, c]])
    b = to_local @ (behind - p0)
    if b[0] >= -1e-6:
        raise PathError("barycentric re-plan needs a point of the old path behind s_from")
    # Virtual waypoints along the intended circular arc, as the paper interpolates bot locations.
    fractions = np.array([1.0 / 3.0, 2.0 / 3.0, 1.0])
    arc = []
    for f in fractions:
        chord, offset = _arc_chord(turn * f, bend_m * f)
        arc.append([chord * np.cos(offset), chord * np.sin(offset)])
    nodes = np.vstack([b, [0.0, 0.0], np.array(arc)])
    g = BarycentricInterpolator(nodes[:, 0], nodes[:, 1])
    x_end = float(nodes[-1, 0])
    # Represent g exactly as a single-interval B-spline of the same degree (a polynomial is one).
    deg = len(nodes) - 1
    xs = 0.5 * x_end * (1 - np.cos(np.linspace(0.0, np.pi, deg + 1)))
    local = np.column_stack([xs, g(xs)])
    world = (to_local.T @ local.T).T + p0
    spline = make_interp_spline(xs, world, k=deg)
    spline = BSpline(spline.t, spline.c, spline.k)
    return Segment.build(spline, kind="barycentric", s0_m=s0, u_lo=0.0, u_hi=x_end)


def joint_report(old: Path, new: Path, s_joint_m: float, eps_m: float = 0.0) -> dict[str, float]:
    """Continuity of ``new`` at the joint: position, heading and curvature jumps across it.

    With ``eps_m == 0`` the jumps are exact one-sided limits: ``old`` on its segment ending at the
    joint against ``new`` on its segment starting there. ``eps_m > 0`` compares ``old`` at
    ``s - eps`` with ``new`` at ``s + eps`` instead (which also counts ``2 eps`` of travel).
    Used by the interpolation comparison (paper Fig. 5) and by tests.
    """
    if not (np.isfinite(eps_m) and eps_m >= 0):
        raise PathError(f"eps_m must be finite and >= 0, got {eps_m}")
    before = old.truncated(s_joint_m).evaluate(s_joint_m - eps_m)
    after = new.evaluate(s_joint_m + eps_m)
    tail = new.evaluate(np.linspace(s_joint_m, new.s_end_m, 400))
    return {
        "position_jump_m": float(np.hypot(after.x_m - before.x_m, after.y_m - before.y_m)),
        "heading_jump_rad": abs(wrap(float(after.theta_rad - before.theta_rad))),
        "curvature_jump_per_m": float(abs(after.kappa_per_m - before.kappa_per_m)),
        "max_abs_curvature_per_m": float(np.max(np.abs(tail.kappa_per_m))),
        "end_heading_rad": float(tail.theta_rad[-1]),
    }
