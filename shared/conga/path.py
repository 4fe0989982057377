"""Planar paths parameterised by arc length.

A :class:`Path` is a chain of segments, each a parametric B-spline ``r(u)`` with its own arc-length
table. Arc length ``s`` is absolute and never resets: pruning the tail or re-planning the head keeps the
``s`` of every point that survives, so a robot's arc-length position stays meaningful across re-plans.

Why a chain and not one spline: a steering re-plan must keep the driven part bit-identical (the robots
behind the leader drive the exact path the leader drove). Truncating a segment only lowers its usable
length; its spline and table are untouched, so every ``s`` below the cut evaluates to the same floats.

Why arc length and not ``y = g(x)`` (the paper's form): ``g`` breaks on steep and closed paths.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import BSpline, make_interp_spline

from conga.geometry import wrap_angle

FloatArray = NDArray[np.float64]

_GL_X, _GL_W = np.polynomial.legendre.leggauss(5)
_TABLE_STEP_M = 0.01  # arc length between table nodes; u(s) Hermite error is <~1e-8 m at this size
_MIN_POINT_GAP_M = 1e-9


class PathError(ValueError):
    """A path could not be built or used as asked."""


@dataclass(frozen=True, kw_only=True, eq=False)
class Segment:
    """One parametric B-spline piece of a path, with its arc-length table.

    ``s0_m`` is the absolute arc length at ``u_lo``; ``length_m`` the usable length (``<=`` the table's).
    """

    kind: str
    spline: BSpline
    u_lo: float
    u_hi: float
    s0_m: float
    length_m: float
    table_u: FloatArray = field(repr=False)
    table_s: FloatArray = field(repr=False)
    table_duds: FloatArray = field(repr=False)
    d1: BSpline = field(repr=False)
    d2: BSpline = field(repr=False)
    hermite: FloatArray = field(repr=False)  # per table cell: u = c0 + c1 t + c2 t^2 + c3 t^3

    @classmethod
    def build(cls, spline: BSpline, *, kind: str, s0_m: float, u_lo: float, u_hi: float) -> Segment:
        if not u_hi > u_lo:
            raise PathError(f"segment parameter range is empty: [{u_lo}, {u_hi}]")
        d1 = spline.derivative(1)
        d2 = spline.derivative(2) if spline.k >= 2 else _zero_like(spline)
        table_u, table_s, table_duds = _arc_length_table(d1, u_lo, u_hi)
        return cls(
            kind=kind,
            spline=spline,
            u_lo=u_lo,
            u_hi=u_hi,
            s0_m=s0_m,
            length_m=float(table_s[-1]),
            table_u=table_u,
            table_s=table_s,
            table_duds=table_duds,
            d1=d1,
            d2=d2,
            hermite=_hermite_coefficients(table_s, table_u, table_duds),
        )

    @property
    def s1_m(self) -> float:
        return self.s0_m + self.length_m

    def u_of_s(self, s_rel: FloatArray) -> FloatArray:
        """Parameter at arc length ``s_rel`` from the segment start (cubic Hermite on the table)."""
        s = np.minimum(np.maximum(s_rel, 0.0), self.table_s[-1])
        i = np.searchsorted(self.table_s, s, side="right") - 1
        i = np.minimum(np.maximum(i, 0), len(self.table_s) - 2)
        c = self.hermite[i]
        t = s - self.table_s[i]
        u: FloatArray = c[..., 0] + t * (c[..., 1] + t * (c[..., 2] + t * c[..., 3]))
        return u

    def truncated(self, length_m: float) -> Segment:
        return replace(self, length_m=float(np.clip(length_m, 0.0, self.length_m)))

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "k": int(self.spline.k),
            "periodic": int(self.spline.extrapolate == "periodic"),
            "knots": [float(v) for v in self.spline.t],
            "coeffs": [[float(a), float(b)] for a, b in np.asarray(self.spline.c)],
            "u_lo": self.u_lo,
            "u_hi": self.u_hi,
            "s0_m": self.s0_m,
            "length_m": self.length_m,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Segment:
        try:
            extrapolate: bool | str = "periodic" if d["periodic"] else True
            spline = BSpline(
                np.asarray(d["knots"], dtype=float),
                np.asarray(d["coeffs"], dtype=float),
                int(d["k"]),
                extrapolate=extrapolate,
            )
            seg = cls.build(
                spline,
                kind=str(d["kind"]),
                s0_m=float(d["s0_m"]),
                u_lo=float(d["u_lo"]),
                u_hi=float(d["u_hi"]),
            )
            return seg.truncated(float(d["length_m"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise PathError(f"bad segment description: {exc}") from exc


def _hermite_coefficients(s: FloatArray, u: FloatArray, duds: FloatArray) -> FloatArray:
    """Monomial coefficients of the cubic Hermite interpolant of u(s) on every table cell."""
    h = np.diff(s)
    du = np.diff(u)
    m0, m1 = duds[:-1], duds[1:]
    c2 = (3 * du / h - 2 * m0 - m1) / h
    c3 = (m0 + m1 - 2 * du / h) / (h * h)
    out: FloatArray = np.column_stack([u[:-1], m0, c2, c3])
    return out


def _zero_like(spline: BSpline) -> BSpline:
    return BSpline(spline.t, np.zeros_like(spline.c), spline.k, extrapolate=spline.extrapolate)


def _arc_length_table(d1: BSpline, u_lo: float, u_hi: float) -> tuple[FloatArray, ...]:
    """Nodes ``u_k``, cumulative arc length ``s_k`` (5-point Gauss-Legendre per cell) and du/ds."""
    coarse = np.linspace(u_lo, u_hi, 257)
    speed_coarse = np.linalg.norm(_eval(d1, coarse), axis=1)
    rough_length = float(np.trapezoid(speed_coarse, coarse))
    n_cells = int(np.clip(np.ceil(rough_length / _TABLE_STEP_M), 16, 2_000_000))
    u = np.linspace(u_lo, u_hi, n_cells + 1)
    half = 0.5 * np.diff(u)
    mid = 0.5 * (u[:-1] + u[1:])
    gauss_u = mid[:, None] + half[:, None] * _GL_X[None, :]
    speeds = np.linalg.norm(_eval(d1, gauss_u.ravel()), axis=1).reshape(gauss_u.shape)
    cell = half * (speeds @ _GL_W)
    s = np.concatenate([[0.0], np.cumsum(cell)])
    node_speed = np.linalg.norm(_eval(d1, u), axis=1)
    if np.any(node_speed < 1e-12):
        raise PathError("path has a cusp (zero parametric speed); check the waypoints")
    return u, s, 1.0 / node_speed


def _eval(spline: BSpline, u: FloatArray) -> FloatArray:
    out: FloatArray = np.asarray(spline(u), dtype=float)
    return out


@dataclass(frozen=True, kw_only=True)
class PathPoint:
    """Path quantities at arc length ``s_m`` (arrays when evaluated at several s)."""

    s_m: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    theta_rad: FloatArray
    kappa_per_m: FloatArray


@dataclass(frozen=True, eq=False)
class Path:
    """A planar path made of segments contiguous in arc length."""

    segments: tuple[Segment, ...]
    _starts: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.segments:
            raise PathError("a path needs at least one segment")
        for a, b in zip(self.segments, self.segments[1:], strict=False):
            if abs(a.s1_m - b.s0_m) > 1e-9:
                raise PathError(f"segments are not contiguous in s: {a.s1_m} then {b.s0_m}")
        object.__setattr__(self, "_starts", np.array([seg.s0_m for seg in self.segments]))

    # --- construction -------------------------------------------------------------------------

    @classmethod
    def from_waypoints(
        cls, points: ArrayLike, *, s_start_m: float = 0.0, closed: bool = False, laps: int = 1
    ) -> Path:
        """Cubic B-spline through waypoints (chord-length parameterised).

        ``closed=True`` makes a periodic spline through the points (the first point is not repeated)
        and lets the path run ``laps`` times around it, with ``s`` growing on every lap.
        """
        pts = validate_waypoints(points, closed=closed)
        if laps < 1 or (laps > 1 and not closed):
            raise PathError(f"laps must be >= 1 and needs closed=True for > 1, got {laps}")
        if closed:
            pts = np.vstack([pts, pts[:1]])
        u = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        if closed:
            spline = make_interp_spline(u, pts, k=3, bc_type="periodic")
            spline.extrapolate = "periodic"
            u_hi = float(u[-1]) * laps
        else:
            k = 3 if len(pts) >= 4 else len(pts) - 1
            spline = make_interp_spline(u, pts, k=k)
            u_hi = float(u[-1])
        seg = Segment.build(spline, kind="bspline", s0_m=s_start_m, u_lo=0.0, u_hi=u_hi)
        return cls((seg,))

    @classmethod
    def straight(
        cls, start_xy: ArrayLike, heading_rad: float, length_m: float, *, s_start_m: float = 0.0
    ) -> Path:
        return cls((line_segment(start_xy, heading_rad, length_m, s0_m=s_start_m),))

    # --- bounds -------------------------------------------------------------------------------

    @property
    def s_start_m(self) -> float:
        return self.segments[0].s0_m

    @property
    def s_end_m(self) -> float:
        return self.segments[-1].s1_m

    @property
    def length_m(self) -> float:
        return self.s_end_m - self.s_start_m

    def clip_s(self, s: ArrayLike) -> FloatArray:
        out: FloatArray = np.minimum(
            np.maximum(np.asarray(s, dtype=float), self.s_start_m), self.s_end_m
        )
        return out

    # --- evaluation ---------------------------------------------------------------------------

    def _derivatives(self, s: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        s_arr = self.clip_s(s)
        flat = np.atleast_1d(s_arr).ravel()
        shape = (*np.shape(s_arr), 2)
        if len(self.segments) == 1:
            seg = self.segments[0]
            u = seg.u_of_s(flat - seg.s0_m)
            return (
                _eval(seg.spline, u).reshape(shape),
                _eval(seg.d1, u).reshape(shape),
                _eval(seg.d2, u).reshape(shape),
            )
        idx = np.searchsorted(self._starts, flat, side="right") - 1
        idx = np.minimum(np.maximum(idx, 0), len(self.segments) - 1)
        pos = np.empty((flat.size, 2))
        d1 = np.empty((flat.size, 2))
        d2 = np.empty((flat.size, 2))
        for k in np.unique(idx):
            seg = self.segments[int(k)]
            mask = idx == k
            u = seg.u_of_s(flat[mask] - seg.s0_m)
            pos[mask] = _eval(seg.spline, u)
            d1[mask] = _eval(seg.d1, u)
            d2[mask] = _eval(seg.d2, u)
        return pos.reshape(shape), d1.reshape(shape), d2.reshape(shape)

    def position(self, s: ArrayLike) -> FloatArray:
        return self._derivatives(s)[0]

    def heading(self, s: ArrayLike) -> FloatArray:
        _, d1, _ = self._derivatives(s)
        out: FloatArray = np.arctan2(d1[..., 1], d1[..., 0])
        return out

    def curvature(self, s: ArrayLike) -> FloatArray:
        """Signed curvature (positive turning left), 1/m."""
        _, d1, d2 = self._derivatives(s)
        return signed_curvature(d1, d2)

    def evaluate(self, s: ArrayLike) -> PathPoint:
        pos, d1, d2 = self._derivatives(s)
        return PathPoint(
            s_m=self.clip_s(s),
            x_m=pos[..., 0],
            y_m=pos[..., 1],
            theta_rad=np.arctan2(d1[..., 1], d1[..., 0]),
            kappa_per_m=signed_curvature(d1, d2),
        )

    def samples(self, step_m: float = 0.05) -> FloatArray:
        """Display polyline, ``(N, 2)``, including both ends."""
        n = max(2, int(np.ceil(self.length_m / step_m)) + 1)
        return self.position(np.linspace(self.s_start_m, self.s_end_m, n))

    # --- projection ---------------------------------------------------------------------------

    def project(
        self, point: ArrayLike, *, s_guess_m: float | None = None, window_m: float | None = None
    ) -> float:
        """Arc length of the path point nearest ``point``.

        With ``s_guess_m`` and ``window_m`` only ``[s_guess - window, s_guess + window]`` is searched,
        so a closed loop or a self-crossing path projects onto the branch the robot is on.
        """
        p = np.asarray(point, dtype=float)
        if p.shape != (2,):
            raise PathError(f"project() needs an (x, y) point, got {point!r}")
        guess = None if s_guess_m is None else np.array([s_guess_m])
        return float(self.project_many(p[None, :], s_guess_m=guess, window_m=window_m)[0])

    def project_many(
        self,
        points: ArrayLike,
        *,
        s_guess_m: ArrayLike | None = None,
        window_m: float | None = None,
        grid_step_m: float = 0.02,
    ) -> FloatArray:
        """:meth:`project` for ``(N, 2)`` points at once (one robot each), vectorised."""
        pts = np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
            raise PathError(f"project() needs finite (x, y) points, got shape {pts.shape}")
        n = len(pts)
        if s_guess_m is None or window_m is None:
            lo = np.full(n, self.s_start_m)
            hi = np.full(n, self.s_end_m)
        else:
            guess = np.broadcast_to(np.asarray(s_guess_m, dtype=float), (n,))
            if not np.all(np.isfinite(guess)):
                raise PathError("project(): s_guess_m must be finite")
            lo = self.clip_s(guess - window_m)
            hi = self.clip_s(guess + window_m)
        m = max(3, int(np.ceil(float(np.max(hi - lo)) / grid_step_m)) + 1)
        frac = np.linspace(0.0, 1.0, m)
        grid = lo[:, None] + (hi - lo)[:, None] * frac[None, :]
        d2 = np.sum(np.square(self.position(grid) - pts[:, None, :]), axis=2)
        s = grid[np.arange(n), np.argmin(d2, axis=1)]
        for _ in range(4):
            pos, d1, dd = self._derivatives(s)
            speed = np.hypot(d1[:, 0], d1[:, 1])
            t = d1 / speed[:, None]
            kappa = signed_curvature(d1, dd)
            r = pos - pts
            f = np.sum(r * t, axis=1)
            fp = 1.0 + kappa * (r[:, 1] * t[:, 0] - r[:, 0] * t[:, 1])
            step = np.where(fp > 1e-6, f / np.maximum(fp, 1e-6), 0.0)
            s = np.minimum(np.maximum(s - step, lo), hi)
            if float(np.max(np.abs(step))) < 1e-12:
                break
        out: FloatArray = s
        return out

    # --- editing (returns new paths; the original is untouched) -------------------------------

    def truncated(self, s_end_m: float) -> Path:
        """The path up to ``s_end_m``; everything at ``s < s_end_m`` evaluates bit-identically.

        At ``s_end_m`` itself too, unless it is a segment boundary: there the cut path ends on the
        segment before it (the left limit) while the original reads the segment after it.
        """
        s_end = float(self.clip_s(s_end_m))
        kept: list[Segment] = []
        for seg in self.segments:
            if seg.s1_m <= s_end:
                kept.append(seg)
            else:
                if s_end > seg.s0_m or not kept:
                    kept.append(seg.truncated(s_end - seg.s0_m))
                break
        return Path(tuple(kept))

    def pruned(self, s_keep_from_m: float) -> Path:
        """Drop whole segments that end before ``s_keep_from_m`` (s of what remains is unchanged)."""
        kept = tuple(seg for seg in self.segments if seg.s1_m > s_keep_from_m)
        return Path(kept or self.segments[-1:])

    def appended(self, *segments: Segment) -> Path:
        return Path(self.segments + tuple(segments))

    # --- serialisation ------------------------------------------------------------------------

    def to_dicts(self) -> list[dict[str, Any]]:
        return [seg.to_dict() for seg in self.segments]

    @classmethod
    def from_dicts(cls, dicts: Sequence[dict[str, Any]]) -> Path:
        return cls(tuple(Segment.from_dict(d) for d in dicts))


def signed_curvature(d1: FloatArray, d2: FloatArray) -> FloatArray:
    """Signed curvature (+ left) from first and second derivatives of a planar curve."""
    cross = d1[..., 0] * d2[..., 1] - d1[..., 1] * d2[..., 0]
    speed = np.hypot(d1[..., 0], d1[..., 1])
    out: FloatArray = cross / speed**3
    return out


def line_segment(
    start_xy: ArrayLike, heading_rad: float, length_m: float, *, s0_m: float
) -> Segment:
    """A straight segment (a degree-1 B-spline, unit parametric speed)."""
    if not (np.isfinite(length_m) and length_m > 0):
        raise PathError(f"line length must be positive and finite, got {length_m}")
    p0 = np.asarray(start_xy, dtype=float)
    if p0.shape != (2,) or not np.all(np.isfinite(p0)) or not np.isfinite(heading_rad):
        raise PathError(f"line start must be a finite (x, y) and heading, got {start_xy!r}")
    p1 = p0 + length_m * np.array([np.cos(heading_rad), np.sin(heading_rad)])
    spline = BSpline(np.array([0.0, 0.0, length_m, length_m]), np.vstack([p0, p1]), 1)
    return Segment.build(spline, kind="line", s0_m=s0_m, u_lo=0.0, u_hi=length_m)


def validate_waypoints(points: ArrayLike, *, closed: bool = False) -> FloatArray:
    """``(N, 2)`` finite waypoints, no consecutive duplicates, at least 2 distinct (3 if closed)."""
    try:
        pts = np.asarray(points, dtype=float)
    except (TypeError, ValueError) as exc:
        raise PathError(f"waypoints must be numbers: {exc}") from exc
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise PathError(f"waypoints must have shape (N, 2), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        bad = int(np.argwhere(~np.isfinite(pts))[0][0])
        raise PathError(f"waypoint {bad} is not finite: {pts[bad].tolist()}")
    if closed and len(pts) > 1 and np.linalg.norm(pts[-1] - pts[0]) < _MIN_POINT_GAP_M:
        pts = pts[:-1]
    gaps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    dup = np.flatnonzero(gaps < _MIN_POINT_GAP_M)
    if dup.size:
        i = int(dup[0])
        raise PathError(
            f"duplicate consecutive waypoints at index {i} and {i + 1}: {pts[i].tolist()}"
        )
    need = 3 if closed else 2
    if len(pts) < need:
        raise PathError(f"need at least {need} distinct waypoints, got {len(pts)}")
    return pts


def heading_error(a_rad: ArrayLike, b_rad: ArrayLike) -> FloatArray:
    """``a - b`` wrapped to [-pi, pi)."""
    return wrap_angle(np.asarray(a_rad, dtype=float) - np.asarray(b_rad, dtype=float))
