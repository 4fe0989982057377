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

import bisect
import math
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
_FEW = 32  # up to this many points, plain floats beat numpy (its per-call overhead dominates)
_NEWTON_TRUST_M = 0.1
"""Newton from the last s is trusted for a point at most this far from the path: the nearest
point elsewhere in the window would need the path to pass within twice this of itself there. A
robot farther off (standing aside, rejoining, a detour round it) is searched on the grid."""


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
    poly: _Poly = field(repr=False)
    """The spline as polynomial pieces: what every evaluation uses (one formula, numpy or not)."""

    @classmethod
    def build(cls, spline: BSpline, *, kind: str, s0_m: float, u_lo: float, u_hi: float) -> Segment:
        if not u_hi > u_lo:
            raise PathError(f"segment parameter range is empty: [{u_lo}, {u_hi}]")
        d1 = spline.derivative(1)
        d2 = spline.derivative(2) if spline.k >= 2 else _zero_like(spline)
        table_u, table_s, table_duds = _arc_length_table(d1, u_lo, u_hi)
        hermite = _hermite_coefficients(table_s, table_u, table_duds)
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
            hermite=hermite,
            poly=_Poly.of(spline, table_s, hermite),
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

    def eval_py(self, s_rel: float) -> tuple[float, float, float, float, float, float]:
        """(x, y, dx/du, dy/du, d2x/du2, d2y/du2) at ``s_rel`` (plain floats: the small-N path)."""
        return self.poly.eval_py(self.poly.u_of_s(s_rel))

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


@dataclass(frozen=True, eq=False)
class _Poly:
    """A segment's B-spline as polynomial pieces, ``r(u) = sum_j c[j] (u - x_i)^(k - j)`` on
    ``[x_i, x_{i+1})``, and its u(s) table as plain lists: evaluated by the same Horner steps in
    numpy (many points) and in plain floats (a few: the per-frame case, where numpy's per-call
    overhead is most of the cost), so both give the same numbers."""

    x: FloatArray
    c: FloatArray  # (k + 1, pieces, 2)
    periodic: bool
    x_list: list[float]
    c_list: list[tuple[tuple[float, float], ...]]
    table_s: list[float]
    hermite: list[tuple[float, float, float, float]]

    @classmethod
    def of(cls, spline: BSpline, table_s: FloatArray, hermite: FloatArray) -> _Poly:
        k, t = int(spline.k), np.asarray(spline.t, dtype=float)
        lo, hi = t[k], t[len(t) - k - 1]
        x = np.unique(t[(t >= lo) & (t <= hi)])
        left = x[:-1]
        c = np.empty((k + 1, len(left), 2))
        for j in range(k + 1):
            order = k - j
            c[j] = np.asarray(spline(left, nu=order), dtype=float) / math.factorial(order)
        return cls(
            x=x,
            c=c,
            periodic=spline.extrapolate == "periodic",
            x_list=[float(v) for v in x],
            c_list=[
                tuple((float(c[j, i, 0]), float(c[j, i, 1])) for j in range(k + 1))
                for i in range(len(left))
            ],
            table_s=[float(v) for v in table_s],
            hermite=[(float(a), float(b), float(cc), float(d)) for a, b, cc, d in hermite],
        )

    def u_of_s(self, s_rel: float) -> float:
        """:meth:`Segment.u_of_s` for one value, in plain floats."""
        ts = self.table_s
        sv = min(max(s_rel, 0.0), ts[-1])
        i = min(max(bisect.bisect_right(ts, sv) - 1, 0), len(ts) - 2)
        c0, c1, c2, c3 = self.hermite[i]
        t = sv - ts[i]
        return c0 + t * (c1 + t * (c2 + t * c3))

    def eval_np(self, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        x = self.x
        if self.periodic:
            u = x[0] + np.mod(u - x[0], x[-1] - x[0])
        i = np.minimum(np.maximum(np.searchsorted(x, u, side="right") - 1, 0), len(x) - 2)
        dx = (u - x[i])[:, None]
        c = self.c[:, i, :]
        p = c[0]
        d = np.zeros_like(p)
        dd = np.zeros_like(p)
        for j in range(1, c.shape[0]):
            dd = dd * dx + 2.0 * d
            d = d * dx + p
            p = p * dx + c[j]
        return p, d, dd

    def eval_py(self, u: float) -> tuple[float, float, float, float, float, float]:
        xs = self.x_list
        if self.periodic:
            u = xs[0] + math.fmod(u - xs[0], xs[-1] - xs[0])
            if u < xs[0]:
                u += xs[-1] - xs[0]
        i = min(max(bisect.bisect_right(xs, u) - 1, 0), len(xs) - 2)
        dx = u - xs[i]
        coef = self.c_list[i]
        px, py = coef[0]
        dpx = dpy = ddx = ddy = 0.0
        for cx, cy in coef[1:]:
            ddx = ddx * dx + 2.0 * dpx
            ddy = ddy * dx + 2.0 * dpy
            dpx = dpx * dx + px
            dpy = dpy * dx + py
            px = px * dx + cx
            py = py * dx + cy
        return px, py, dpx, dpy, ddx, ddy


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
    _start_list: list[float] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.segments:
            raise PathError("a path needs at least one segment")
        for a, b in zip(self.segments, self.segments[1:], strict=False):
            if abs(a.s1_m - b.s0_m) > 1e-9:
                raise PathError(f"segments are not contiguous in s: {a.s1_m} then {b.s0_m}")
        object.__setattr__(self, "_starts", np.array([seg.s0_m for seg in self.segments]))
        object.__setattr__(self, "_start_list", [float(seg.s0_m) for seg in self.segments])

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
            pos, d1, d2 = seg.poly.eval_np(seg.u_of_s(flat - seg.s0_m))
            return pos.reshape(shape), d1.reshape(shape), d2.reshape(shape)
        idx = np.searchsorted(self._starts, flat, side="right") - 1
        idx = np.minimum(np.maximum(idx, 0), len(self.segments) - 1)
        pos = np.empty((flat.size, 2))
        d1 = np.empty((flat.size, 2))
        d2 = np.empty((flat.size, 2))
        for k in np.unique(idx):
            seg = self.segments[int(k)]
            mask = idx == k
            pos[mask], d1[mask], d2[mask] = seg.poly.eval_np(seg.u_of_s(flat[mask] - seg.s0_m))
        return pos.reshape(shape), d1.reshape(shape), d2.reshape(shape)

    def point(self, s: float) -> tuple[float, float, float, float, float, float]:
        """(x, y, dx, dy, ddx, ddy) at one arc length, in plain floats (derivatives in the
        segment's parameter); the same numbers as the numpy evaluation."""
        sv = min(max(float(s), self.s_start_m), self.s_end_m)
        segs = self.segments
        k = (
            0
            if len(segs) == 1
            else min(max(bisect.bisect_right(self._start_list, sv) - 1, 0), len(segs) - 1)
        )
        seg = segs[k]
        return seg.eval_py(sv - seg.s0_m)

    def evaluate_few(self, s_values: Sequence[float]) -> list[tuple[float, float, float, float]]:
        """(x, y, heading, signed curvature) at a few arc lengths, in plain floats (the
        per-frame case); :meth:`evaluate` for arrays. Both give the same numbers."""
        out = []
        for s in s_values:
            x, y, dx, dy, ddx, ddy = self.point(s)
            speed = math.sqrt(dx * dx + dy * dy)
            out.append((x, y, math.atan2(dy, dx), (dx * ddy - dy * ddx) / (speed * speed * speed)))
        return out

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
        if s_guess_m is not None and window_m is not None:
            # Tracking: each robot moved millimetres since its last s; Newton from there converges
            # in a few steps. A robot it fails for (a jump, a bend folding back, far off the path:
            # _NEWTON_TRUST_M) is searched on the grid.
            if n <= _FEW:
                s, ok = self._newton_few(pts, self.clip_s(guess), lo, hi)
            else:
                s, ok = self._newton(pts, self.clip_s(guess), lo, hi, iterations=6)
            if bool(np.all(ok)):
                out: FloatArray = s
                return out
            bad = ~ok
            s[bad] = self._grid_newton(pts[bad], lo[bad], hi[bad], grid_step_m)
            return s
        return self._grid_newton(pts, lo, hi, grid_step_m)

    def _grid_newton(
        self, pts: FloatArray, lo: FloatArray, hi: FloatArray, grid_step_m: float
    ) -> FloatArray:
        """The nearest point by a grid over [lo, hi], refined by Newton steps."""
        n = len(pts)
        m = max(3, int(np.ceil(float(np.max(hi - lo)) / grid_step_m)) + 1)
        frac = np.linspace(0.0, 1.0, m)
        grid = lo[:, None] + (hi - lo)[:, None] * frac[None, :]
        d2 = np.sum(np.square(self.position(grid) - pts[:, None, :]), axis=2)
        s = grid[np.arange(n), np.argmin(d2, axis=1)]
        s, _ = self._newton(pts, s, lo, hi, iterations=4)
        return s

    def _newton_few(
        self, pts: FloatArray, s0: FloatArray, lo: FloatArray, hi: FloatArray
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """:meth:`_newton` (6 iterations) in plain floats, one point at a time: the per-frame
        case of a few robots, where numpy's call overhead is most of the cost."""
        s_out = np.empty(len(pts))
        ok = np.zeros(len(pts), dtype=bool)
        s_lo, s_hi = self.s_start_m, self.s_end_m
        for j in range(len(pts)):
            px, py = float(pts[j, 0]), float(pts[j, 1])
            a, b = float(lo[j]), float(hi[j])
            sv = float(s0[j])
            x, y, dx, dy, ddx, ddy = self.point(sv)
            start_d2 = (x - px) ** 2 + (y - py) ** 2
            step = math.inf
            for _ in range(6):
                if _ > 0:
                    x, y, dx, dy, ddx, ddy = self.point(sv)
                speed = math.sqrt(dx * dx + dy * dy)
                tx, ty = dx / speed, dy / speed
                kappa = (dx * ddy - dy * ddx) / (speed * speed * speed)
                rx, ry = x - px, y - py
                f = rx * tx + ry * ty
                fp = 1.0 + kappa * (ry * tx - rx * ty)
                step = f / max(fp, 1e-6) if fp > 1e-6 else 0.0
                sv = min(max(sv - step, a), b)
                if abs(step) < 1e-12:
                    break
            x, y, *_rest = self.point(sv)
            d2 = (x - px) ** 2 + (y - py) ** 2
            closer = d2 <= start_d2 + 1e-18
            inside = (sv > a or a <= s_lo) and (sv < b or b >= s_hi)
            s_out[j] = sv
            ok[j] = abs(step) < 1e-9 and closer and inside and d2 <= _NEWTON_TRUST_M**2
        return s_out, ok

    def _newton(
        self, pts: FloatArray, s0: FloatArray, lo: FloatArray, hi: FloatArray, *, iterations: int
    ) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Newton steps on the along-track residual from ``s0``; whether each converged inside
        (lo, hi) to a point no farther than where it started (the nearest one nearby)."""
        s = s0.copy()
        pos0 = None
        step = np.full(len(s), np.inf)
        for _ in range(iterations):
            pos, d1, dd = self._derivatives(s)
            if pos0 is None:
                pos0 = pos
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
        assert pos0 is not None
        end = self.position(s)
        closer = (
            np.sum(np.square(end - pts), axis=1) <= np.sum(np.square(pos0 - pts), axis=1) + 1e-18
        )
        inside = ((s > lo) | (lo <= self.s_start_m)) & ((s < hi) | (hi >= self.s_end_m))
        near = np.sum(np.square(end - pts), axis=1) <= _NEWTON_TRUST_M**2
        ok = (np.abs(step) < 1e-9) & closer & inside & near
        return s, ok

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
    speed = np.sqrt(d1[..., 0] * d1[..., 0] + d1[..., 1] * d1[..., 1])
    out: FloatArray = cross / (speed * speed * speed)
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
