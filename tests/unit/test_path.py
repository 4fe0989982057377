"""Arc-length B-spline paths: geometry against finite differences, projection, editing, validation,
serialisation.

Tolerances (measured on these strategies; the margin is 5-10x):

* arc length: a polyline with chords of length ``h`` is shorter than the arc by
  ``h^2/24 * integral(kappa^2 ds) + O(h^4)``. After removing that known deficit, what is left is the
  error of the arc-length table: its cumulative drift (Gauss-Legendre per 1 cm cell) measured
  <= 1e-10 per metre, plus the cubic-Hermite inverse u(s) at the two ends of the interval, within
  3e-9 m of the true arc length (checked against adaptive quadrature) but up to 2e-8 m in a table
  cell holding a spline knot (u(s) is only C2 there, so the cubic Hermite is O(cell^3) accurate).
  We allow 5e-8 m + 1e-9 per metre.
* unit speed: ``|dr/ds|`` from a central difference is ``1 - kappa^2 h^2 / 6``; the Hermite u(s)
  table is only C1, its derivative error is O(cell^3 u'''') ~ 6e-6 at curvatures ~10 /m; we allow 2e-5.
* heading: a central difference with h = 1e-4 m has truncation ~ kappa' h^2 / 6 <= 1e-8 rad and
  rounding ~ 1e-12 m / h; measured <= 2e-7 rad; we allow 1e-6 rad.
* curvature: a second difference with h = 1e-4 m has truncation ~ h^2 kappa''' and rounding
  ~ 1e-13 m / h^2 ~ 1e-5 /m; measured <= 1e-5 /m at curvatures up to ~10 /m; we allow 1e-4 /m.
  Within h of a spline knot kappa' jumps and adds h * jump / 6, so those points are left out.
"""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from conga.path import Path, PathError, Segment, heading_error, line_segment, validate_waypoints

FloatArray = NDArray[np.float64]
FAST = settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])

FD_STEP_M = 1e-4
HEADING_TOL_RAD = 1e-6
CURVATURE_TOL_PER_M = 1e-4
SPEED_TOL = 2e-5
ARC_TOL_M = 5e-8
ARC_TOL_PER_M = 1e-9


# --- strategies ---------------------------------------------------------------------------------


@st.composite
def open_waypoints(draw: st.DrawFn) -> FloatArray:
    """A random walk: 2..8 points, steps within a factor ~2.7 of each other, turns <= 1 rad."""
    n = draw(st.integers(2, 8))
    base_m = draw(st.floats(0.5, 3.0))
    steps = np.array(draw(st.lists(st.floats(0.6, 1.6), min_size=n - 1, max_size=n - 1))) * base_m
    turns = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=n - 1, max_size=n - 1)))
    heading = draw(st.floats(-math.pi, math.pi)) + np.cumsum(turns)
    start = np.array([draw(st.floats(-50, 50)), draw(st.floats(-50, 50))])
    moves = steps[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
    return np.vstack([start, start + np.cumsum(moves, axis=0)])


@st.composite
def closed_waypoints(draw: st.DrawFn) -> FloatArray:
    """A star-shaped loop: 3..10 points around a centre, radii within 0.8..1.25 of a mean."""
    n = draw(st.integers(3, 10))
    jitter = np.array(draw(st.lists(st.floats(-0.25, 0.25), min_size=n, max_size=n)))
    angles = 2 * np.pi * (np.arange(n) + jitter) / n
    radius_m = draw(st.floats(1.0, 5.0))
    radii = radius_m * np.array(draw(st.lists(st.floats(0.8, 1.25), min_size=n, max_size=n)))
    centre = np.array([draw(st.floats(-50, 50)), draw(st.floats(-50, 50))])
    pts = centre + radii[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
    out: FloatArray = pts if draw(st.booleans()) else pts[::-1]  # both CCW and CW loops
    return out


@st.composite
def paths(draw: st.DrawFn) -> Path:
    s_start_m = draw(st.floats(-100.0, 100.0))
    if draw(st.booleans()):
        return Path.from_waypoints(draw(open_waypoints()), s_start_m=s_start_m)
    laps = draw(st.integers(1, 2))
    return Path.from_waypoints(
        draw(closed_waypoints()), s_start_m=s_start_m, closed=True, laps=laps
    )


# --- helpers ------------------------------------------------------------------------------------


def interior(path: Path, n: int, rng: np.random.Generator, margin_m: float = 0.01) -> FloatArray:
    out: FloatArray = rng.uniform(path.s_start_m + margin_m, path.s_end_m - margin_m, n)
    return out


def knot_s(path: Path) -> FloatArray:
    """Arc length of every spline knot (periodic knots repeated on every lap)."""
    out = []
    for seg in path.segments:
        t, k = seg.spline.t, seg.spline.k
        if seg.spline.extrapolate == "periodic":
            period = t[-k - 1] - t[k]
            laps = int(np.ceil((seg.u_hi - seg.u_lo) / period)) + 1
            t = (t[k : -k - 1, None] + period * np.arange(laps)[None, :]).ravel()
        u = t[(t >= seg.u_lo) & (t <= seg.u_hi)]
        out.append(seg.s0_m + np.interp(u, seg.table_u, seg.table_s))
    return np.concatenate(out)


def fd_heading_and_curvature(
    path: Path, s: FloatArray, h: float = FD_STEP_M
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Heading, signed curvature and speed |dr/ds| from central differences of position only."""
    before, at, after = path.position(s - h), path.position(s), path.position(s + h)
    d1 = (after - before) / (2 * h)
    d2 = (after - 2 * at + before) / h**2
    speed = np.hypot(d1[:, 0], d1[:, 1])
    kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / speed**3
    return np.arctan2(d1[:, 1], d1[:, 0]), kappa, speed


def polyline_length(path: Path, s: FloatArray) -> float:
    return float(np.sum(np.hypot(*np.diff(path.position(s), axis=0).T)))


def polyline_distance(poly: FloatArray, points: FloatArray) -> FloatArray:
    """Distance from each point to a polyline (exact point-to-segment distances)."""
    a, ab = poly[:-1], np.diff(poly, axis=0)
    ap = points[:, None, :] - a[None, :, :]
    t = np.clip(np.sum(ap * ab, axis=2) / np.sum(ab * ab, axis=1), 0.0, 1.0)
    gap = ap - t[..., None] * ab
    out: FloatArray = np.min(np.hypot(gap[..., 0], gap[..., 1]), axis=1)
    return out


def assert_same_values(a: Path, b: Path, s: FloatArray) -> None:
    pa, pb = a.evaluate(s), b.evaluate(s)
    for name in ("s_m", "x_m", "y_m", "theta_rad", "kappa_per_m"):
        assert np.array_equal(getattr(pa, name), getattr(pb, name)), name


def circle(radius_m: float, n: int, *, ccw: bool) -> Path:
    t = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    pts = radius_m * np.column_stack([np.cos(t), np.sin(t)])
    return Path.from_waypoints(pts if ccw else np.roll(pts[::-1], 1, axis=0), closed=True)


def figure_eight() -> Path:
    """Lemniscate of Gerono through 40 points; the seam is away from the crossing at the origin."""
    t = np.roll(np.linspace(0.0, 2 * np.pi, 40, endpoint=False), -5)
    return Path.from_waypoints(
        np.column_stack([2 * np.sin(t), 2 * np.sin(t) * np.cos(t)]), closed=True
    )


# --- geometry against finite differences --------------------------------------------------------


@FAST
@given(path=paths(), seed=st.integers(0, 2**32 - 1))
def test_polyline_length_converges_to_the_arc_length_difference(path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    a, b = np.sort(rng.uniform(path.s_start_m, path.s_end_m, 2))
    for lo, hi in ((path.s_start_m, path.s_end_m), (a, b)):
        n = int(np.ceil((hi - lo) / 1e-3)) + 1
        s = np.linspace(lo, hi, max(n, 2))
        h = s[1] - s[0]
        deficit = (hi - lo) - polyline_length(path, s)
        expected = h**2 / 24 * float(np.trapezoid(path.curvature(s) ** 2, s))
        tol = ARC_TOL_M + ARC_TOL_PER_M * (hi - lo)
        assert deficit >= -tol  # a chord is never longer than its arc
        assert abs(deficit - expected) <= tol, (deficit, expected)


@FAST
@given(path=paths(), seed=st.integers(0, 2**32 - 1))
def test_heading_curvature_and_unit_speed_match_finite_differences(path: Path, seed: int) -> None:
    s = interior(path, 200, np.random.default_rng(seed))
    theta_fd, kappa_fd, speed = fd_heading_and_curvature(path, s)
    kappa = path.curvature(s)
    assert np.max(np.abs(heading_error(path.heading(s), theta_fd))) <= HEADING_TOL_RAD
    # kappa' jumps at the cubic's knots, which puts h * jump(kappa') / 6 (~2e-4 /m for a jump of
    # 11 /m^2, seen) into a second difference that straddles one; compare away from the knots.
    smooth = np.min(np.abs(s[:, None] - knot_s(path)[None, :]), axis=1) > 2 * FD_STEP_M
    assert np.count_nonzero(smooth) > 150
    assert np.max(np.abs(kappa - kappa_fd)[smooth]) <= CURVATURE_TOL_PER_M
    assert np.max(np.abs(speed - (1 - kappa**2 * FD_STEP_M**2 / 6))) <= SPEED_TOL
    point = path.evaluate(s)
    assert np.array_equal(point.theta_rad, path.heading(s))
    assert np.array_equal(point.kappa_per_m, kappa)
    assert np.array_equal(np.column_stack([point.x_m, point.y_m]), path.position(s))


@pytest.mark.parametrize("radius_m", [0.5, 2.0, 10.0])
def test_circle_curvature_sign_and_size(radius_m: float) -> None:
    ccw, cw = circle(radius_m, 64, ccw=True), circle(radius_m, 64, ccw=False)
    s = np.linspace(0.0, ccw.s_end_m, 500)
    # A periodic cubic through 64 points deviates from the circle by O((2 pi / 64)^2): measured
    # 8.0e-4 relative in curvature and 2.4e-7 relative in radius.
    assert np.max(np.abs(ccw.curvature(s) * radius_m - 1.0)) < 1e-3
    assert np.max(np.abs(cw.curvature(s) * radius_m + 1.0)) < 1e-3
    assert np.max(np.abs(np.hypot(*ccw.position(s).T) / radius_m - 1.0)) < 1e-6
    assert abs(ccw.length_m / (2 * np.pi * radius_m) - 1.0) < 1e-6
    # CCW from (R, 0): the heading points +y; CW from (R, 0): -y.
    assert abs(heading_error(ccw.heading(0.0), np.pi / 2)) < 1e-3
    assert abs(heading_error(cw.heading(0.0), -np.pi / 2)) < 1e-3


def test_straight_line_is_exact() -> None:
    path = Path.straight([1.0, -2.0], 0.7, 5.0, s_start_m=3.0)
    s = np.linspace(3.0, 8.0, 101)
    expected = np.array([1.0, -2.0]) + (s - 3.0)[:, None] * np.array([np.cos(0.7), np.sin(0.7)])
    assert np.max(np.abs(path.position(s) - expected)) < 1e-12
    assert np.max(np.abs(path.heading(s) - 0.7)) < 1e-15
    assert np.array_equal(path.curvature(s), np.zeros_like(s))
    assert path.s_start_m == 3.0
    assert abs(path.s_end_m - 8.0) < 1e-12 and abs(path.length_m - 5.0) < 1e-12


def test_evaluation_clips_s_and_keeps_shape() -> None:
    path = Path.from_waypoints([[0.0, 0.0], [1.0, 0.5], [2.0, 0.0], [3.0, 1.0]], s_start_m=2.0)
    assert path.position(2.0).shape == (2,)
    assert path.heading(2.0).shape == ()
    assert path.position(np.zeros((3, 4))).shape == (3, 4, 2)
    assert np.array_equal(path.position(-10.0), path.position(path.s_start_m))
    assert np.array_equal(path.position(1e6), path.position(path.s_end_m))
    assert np.array_equal(path.position(path.s_start_m), [0.0, 0.0])
    assert np.max(np.abs(path.position(path.s_end_m) - [3.0, 1.0])) < 1e-9
    assert path.evaluate(1e6).s_m == path.s_end_m
    poly = path.samples(0.05)
    assert poly.shape[1] == 2 and len(poly) >= path.length_m / 0.05
    assert np.array_equal(poly[0], path.position(path.s_start_m))


@FAST
@given(pts=closed_waypoints())
def test_closed_path_passes_its_waypoints_and_repeats_every_lap(pts: FloatArray) -> None:
    one = Path.from_waypoints(pts, closed=True)
    two = Path.from_waypoints(pts, closed=True, laps=2)
    again = Path.from_waypoints(np.vstack([pts, pts[:1]]), closed=True)  # repeated first point
    assert abs(two.length_m - 2 * one.length_m) < 1e-9 * two.length_m
    assert np.array_equal(
        again.position(np.linspace(0, one.s_end_m, 50)),
        one.position(np.linspace(0, one.s_end_m, 50)),
    )
    s = np.linspace(0.0, one.length_m, 97)
    # Different tables (one and two laps) of the same spline agree to the table accuracy: the
    # Hermite inverse u(s) is within ~3e-9 m of the true arc length (measured against adaptive
    # quadrature), so the two differ by <~1e-8 m in position and kappa times that in heading.
    assert np.max(np.abs(two.position(s + one.length_m) - one.position(s))) < 5e-8
    assert np.max(np.abs(heading_error(two.heading(s + one.length_m), one.heading(s)))) < 1e-6
    # Continuous across the seam: the end meets the start in position and heading.
    assert np.max(np.abs(one.position(one.s_end_m) - one.position(0.0))) < 1e-9
    assert abs(heading_error(one.heading(one.s_end_m), one.heading(0.0))) < 1e-9
    dense = one.samples(0.001)
    nearest = [np.min(np.hypot(*(dense - p).T)) for p in pts]
    assert max(nearest) < 1e-3  # the loop goes through every waypoint (to the sampling step)


# --- projection ---------------------------------------------------------------------------------


@FAST
@given(path=paths(), seed=st.integers(0, 2**32 - 1))
def test_projection_of_points_on_and_beside_the_path_returns_their_s(path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    s = rng.uniform(path.s_start_m, path.s_end_m, 40)
    guess = s + rng.uniform(-0.25, 0.25, s.size)
    on = path.position(s)
    got = path.project_many(on, s_guess_m=guess, window_m=0.5)
    assert np.max(np.abs(got - s)) < 1e-9
    theta, kappa = path.heading(s), path.curvature(s)
    normal = np.column_stack([-np.sin(theta), np.cos(theta)])
    offset = rng.uniform(-0.05, 0.05, s.size)
    offset = np.where(
        np.abs(offset * kappa) < 0.5, offset, 0.0
    )  # stay inside the osculating circle
    beside = path.project_many(on + offset[:, None] * normal, s_guess_m=guess, window_m=0.5)
    assert np.max(np.abs(beside - s)) < 1e-9
    one = path.project(on[0] + offset[0] * normal[0], s_guess_m=float(guess[0]), window_m=0.5)
    assert abs(one - beside[0]) < 1e-12  # a different grid, the same minimum


@FAST
@given(pts=open_waypoints(), seed=st.integers(0, 2**32 - 1))
def test_projection_without_a_window_finds_the_global_nearest_point(
    pts: FloatArray, seed: int
) -> None:
    path = Path.from_waypoints(pts)
    rng = np.random.default_rng(seed)
    lo, hi = pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0
    points = rng.uniform(lo, hi, (10, 2))
    got = path.project_many(points)
    brute = polyline_distance(path.samples(0.002), points)
    dist = np.hypot(*(path.position(got) - points).T)
    # The polyline with 2 mm chords is within kappa h^2 / 8 <= 1e-5 m of the curve (kappa <= 20).
    assert np.all(np.abs(dist - brute) <= 1e-5)
    assert np.all((got >= path.s_start_m) & (got <= path.s_end_m))


def test_projection_stays_in_the_window_and_clips_the_guess() -> None:
    path = Path.straight([0.0, 0.0], 0.0, 10.0)
    assert path.project([7.0, 1.0], s_guess_m=2.0, window_m=1.0) == 3.0  # window edge
    assert path.project([7.0, 1.0]) == pytest.approx(7.0, abs=1e-12)
    assert path.project([-5.0, 0.0]) == 0.0
    assert path.project([15.0, 0.0], s_guess_m=50.0, window_m=1.0) == path.s_end_m


def test_figure_eight_projects_onto_the_branch_given_by_the_guess() -> None:
    path = figure_eight()
    # The two passes through the origin (a waypoint twice): find both crossing s.
    s_a = path.project([0.0, 0.0])
    other_half = s_a + path.length_m / 2 if s_a < path.length_m / 2 else s_a - path.length_m / 2
    s_b = path.project([0.0, 0.0], s_guess_m=other_half, window_m=path.length_m / 4)
    for s_cross in (s_a, s_b):
        assert np.hypot(*path.position(s_cross)) < 1e-9
    assert abs(abs(s_b - s_a) - path.length_m / 2) < 0.05 * path.length_m
    assert abs(heading_error(path.heading(s_a), path.heading(s_b))) > 1.0  # a real crossing
    for mine, other in ((s_a, s_b), (s_b, s_a)):
        for ds in (-0.04, -0.01, 0.0, 0.02, 0.05):
            q = path.position(mine + ds)
            got = path.project(q, s_guess_m=mine, window_m=0.3)
            assert abs(got - (mine + ds)) < 1e-9
            wrong = path.project(q, s_guess_m=other, window_m=0.3)
            assert abs(wrong - other) <= 0.3 + 1e-12  # stays on the other branch
            assert abs(wrong - (mine + ds)) > 1.0
        assert np.hypot(
            *(path.position(path.project([0.0, 0.0], s_guess_m=mine, window_m=0.3)))
        ) < (1e-9)


def test_projection_on_a_multi_lap_loop_stays_on_the_guessed_lap() -> None:
    one = circle(2.0, 64, ccw=True)
    three = Path.from_waypoints(
        [[2 * np.cos(t), 2 * np.sin(t)] for t in np.linspace(0, 2 * np.pi, 64, endpoint=False)],
        closed=True,
        laps=3,
    )
    s = 1.0 + 2 * one.length_m
    got = three.project(three.position(s), s_guess_m=s + 0.2, window_m=0.5)
    assert abs(got - s) < 1e-9


# --- editing ------------------------------------------------------------------------------------


def multi_segment_path() -> Path:
    """A spline, a line and a second spline, contiguous in s (a stand-in for a re-planned path)."""
    first = Path.from_waypoints([[0.0, 0.0], [2.0, 1.0], [4.0, 0.0], [6.0, 1.5]], s_start_m=5.0)
    end = first.position(first.s_end_m)
    line = line_segment(end, float(first.heading(first.s_end_m)), 2.0, s0_m=first.s_end_m)
    line_end = line.spline(line.u_hi)
    more = Path.from_waypoints(
        [line_end, line_end + [1.0, 1.0], line_end + [2.0, 1.0], line_end + [3.0, 0.0]],
        s_start_m=line.s1_m,
    )
    return first.appended(line, *more.segments)


@FAST
@given(frac=st.floats(-0.2, 1.2), seed=st.integers(0, 2**32 - 1))
def test_truncated_keeps_the_s_of_everything_it_keeps(frac: float, seed: int) -> None:
    path = multi_segment_path()
    cut = path.s_start_m + frac * path.length_m
    short = path.truncated(cut)
    expected_end = float(np.clip(cut, path.s_start_m, path.s_end_m))
    assert short.s_start_m == path.s_start_m
    assert abs(short.s_end_m - expected_end) < 1e-12
    kept = np.random.default_rng(seed).uniform(path.s_start_m, expected_end, 100)
    kept = kept[kept < expected_end]
    assert_same_values(short, path, kept)
    assert all(a is b for a, b in zip(short.segments[:-1], path.segments, strict=False))


@FAST
@given(frac=st.floats(-0.2, 1.2), seed=st.integers(0, 2**32 - 1))
def test_pruned_keeps_the_s_of_everything_it_keeps(frac: float, seed: int) -> None:
    path = multi_segment_path()
    keep_from = path.s_start_m + frac * path.length_m
    pruned = path.pruned(keep_from)
    assert pruned.s_end_m == path.s_end_m
    dropped = len(path.segments) - len(pruned.segments)
    assert all(seg.s1_m <= keep_from for seg in path.segments[:dropped])
    assert pruned.segments == path.segments[dropped:]
    assert pruned.s_start_m <= max(keep_from, path.segments[-1].s0_m)
    s = np.random.default_rng(seed).uniform(pruned.s_start_m, pruned.s_end_m, 100)
    assert_same_values(pruned, path, s)


def test_editing_returns_new_paths_and_leaves_the_original_alone() -> None:
    path = multi_segment_path()
    s = np.linspace(path.s_start_m, path.s_end_m, 333)
    before = path.evaluate(s)
    path.truncated(path.s_start_m + 1.0)
    path.pruned(path.s_end_m - 1.0)
    path.appended(line_segment([0.0, 0.0], 0.0, 1.0, s0_m=path.s_end_m))
    after = path.evaluate(s)
    assert np.array_equal(before.x_m, after.x_m) and np.array_equal(
        before.kappa_per_m, after.kappa_per_m
    )
    assert len(path.segments) == 3
    # Cutting at a segment boundary drops the next segment; cutting at the start leaves a point.
    assert len(path.truncated(path.segments[1].s0_m).segments) == 1
    assert path.truncated(path.s_start_m - 1.0).length_m == 0.0


def test_appended_segment_must_be_contiguous() -> None:
    path = Path.straight([0.0, 0.0], 0.0, 1.0)
    with pytest.raises(PathError, match="not contiguous"):
        path.appended(line_segment([1.0, 0.0], 0.0, 1.0, s0_m=1.5))
    with pytest.raises(PathError, match="at least one segment"):
        Path(())


# --- validation ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("points", "closed", "message"),
    [
        ([[0.0, 0.0]], False, r"at least 2 distinct waypoints, got 1"),
        ([[0.0, 1.0], [0.0, 1.0]], False, r"duplicate consecutive waypoints at index 0 and 1"),
        (
            [[0, 0], [1, 1], [1, 1], [2, 0]],
            False,
            r"duplicate consecutive waypoints at index 1 and 2",
        ),
        ([[0, 0], [1, 0], [0, 0]], True, r"at least 3 distinct waypoints, got 2"),
        ([[0, 0], [1, 0]], True, r"at least 3 distinct waypoints, got 2"),
        ([[0, 0], [math.nan, 1]], False, r"waypoint 1 is not finite"),
        ([[0, 0], [1, 1], [2, math.inf]], False, r"waypoint 2 is not finite"),
        ([[-math.inf, 0], [1, 1]], True, r"waypoint 0 is not finite"),
        ([], False, r"shape \(N, 2\), got \(0,\)"),
        ([0.0, 1.0, 2.0], False, r"shape \(N, 2\), got \(3,\)"),
        ([[0, 1, 2], [3, 4, 5]], False, r"shape \(N, 2\), got \(2, 3\)"),
        (np.zeros((2, 2, 2)), False, r"shape \(N, 2\), got \(2, 2, 2\)"),
        ([["a", "b"], ["c", "d"]], False, r"waypoints must be numbers"),
        ([[0, 0], [1]], False, r"waypoints must be numbers"),
    ],
)
def test_bad_waypoints_raise_path_error_saying_what_is_wrong(
    points: object, closed: bool, message: str
) -> None:
    with pytest.raises(PathError, match=message):
        validate_waypoints(points, closed=closed)  # type: ignore[arg-type]
    with pytest.raises(PathError, match=message):
        Path.from_waypoints(points, closed=closed)  # type: ignore[arg-type]


def test_path_error_is_a_value_error_and_other_bad_arguments_raise_it() -> None:
    assert issubclass(PathError, ValueError)
    pts = [[0, 0], [1, 0], [1, 1]]
    for laps in (0, -1):
        with pytest.raises(PathError, match="laps must be >= 1"):
            Path.from_waypoints(pts, closed=True, laps=laps)
    with pytest.raises(PathError, match="needs closed=True"):
        Path.from_waypoints(pts, laps=2)
    for length in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(PathError, match="line length must be positive"):
            Path.straight([0, 0], 0.0, length)
    for start, heading in (([0, 0, 0], 0.0), ([math.nan, 0], 0.0), ([0, 0], math.inf)):
        with pytest.raises(PathError, match="line start must be a finite"):
            Path.straight(start, heading, 1.0)
    path = Path.straight([0, 0], 0.0, 1.0)
    for bad in ([1.0, 2.0, 3.0], [[1.0, 2.0]], 1.0):
        with pytest.raises(PathError, match=r"needs an \(x, y\) point"):
            path.project(bad)
    with pytest.raises(PathError, match="finite"):
        path.project([math.nan, 0.0])
    with pytest.raises(PathError, match="finite"):
        path.project_many([[0.0, 0.0, 0.0]])
    with pytest.raises(PathError, match="s_guess_m must be finite"):
        path.project([0.0, 0.0], s_guess_m=math.nan, window_m=1.0)


def test_validate_waypoints_returns_the_clean_points() -> None:
    pts = validate_waypoints([[0, 0], [1, 0], [1, 1], [0, 0]], closed=True)
    assert pts.dtype == np.float64 and pts.shape == (3, 2)  # the repeated closing point is dropped
    assert validate_waypoints([(0, 0), (1e-6, 0)]).shape == (2, 2)  # a micrometre is distinct
    # Two points make a line, three a parabola; both still interpolate their ends.
    for pts_in in ([[0, 0], [3, 4]], [[0, 0], [1, 1], [2, 0]]):
        path = Path.from_waypoints(pts_in)
        assert np.max(np.abs(path.position(path.s_end_m) - pts_in[-1])) < 1e-9
    assert Path.from_waypoints([[0, 0], [3, 4]]).length_m == pytest.approx(5.0, abs=1e-12)


def test_bad_segment_descriptions_raise_path_error() -> None:
    good = Path.straight([0, 0], 0.0, 1.0).to_dicts()[0]
    missing = {k: v for k, v in good.items() if k != "knots"}
    with pytest.raises(PathError, match="bad segment description"):
        Path.from_dicts([missing])
    with pytest.raises(PathError, match="bad segment description"):
        Path.from_dicts([{**good, "coeffs": "zz"}])
    with pytest.raises(PathError, match="at least one segment"):
        Path.from_dicts([])
    with pytest.raises(PathError, match="not contiguous"):
        Path.from_dicts([good, {**good, "s0_m": 5.0}])


# --- serialisation ------------------------------------------------------------------------------


def roundtrips(path: Path) -> list[Path]:
    dicts = path.to_dicts()
    json.dumps(dicts)  # plain data: no numpy scalars or arrays inside
    packed = msgpack.unpackb(msgpack.packb(dicts))
    return [Path.from_dicts(dicts), Path.from_dicts(packed)]


def check_roundtrip(path: Path) -> None:
    edges = np.array([seg.s0_m for seg in path.segments] + [path.s_end_m])
    s = np.concatenate(
        [
            np.linspace(path.s_start_m - 1.0, path.s_end_m + 1.0, 1001),
            edges,
            np.nextafter(edges, -1e9),
        ]
    )
    for copy in roundtrips(path):
        assert [seg.kind for seg in copy.segments] == [seg.kind for seg in path.segments]
        assert (copy.s_start_m, copy.s_end_m) == (path.s_start_m, path.s_end_m)
        assert_same_values(copy, path, s)
        assert np.array_equal(
            copy.project_many(path.position(s[:50])), path.project_many(path.position(s[:50]))
        )


@FAST
@given(path=paths(), cut=st.floats(0.1, 1.0))
def test_serialisation_roundtrip_is_bit_identical(path: Path, cut: float) -> None:
    check_roundtrip(path)
    check_roundtrip(path.truncated(path.s_start_m + cut * path.length_m))


def test_serialisation_of_mixed_segments_is_bit_identical() -> None:
    path = multi_segment_path()
    check_roundtrip(path)
    check_roundtrip(path.truncated(path.segments[1].s0_m + 0.5).pruned(path.segments[1].s0_m))
    check_roundtrip(path.truncated(path.s_start_m))  # a zero-length path
    check_roundtrip(figure_eight())


def test_segment_dict_fields() -> None:
    d = Path.from_waypoints([[0, 0], [1, 0], [1, 1]], closed=True, laps=2).to_dicts()[0]
    assert d["kind"] == "bspline" and d["k"] == 3 and d["periodic"] == 1
    assert set(d) == {
        "kind",
        "k",
        "periodic",
        "knots",
        "coeffs",
        "u_lo",
        "u_hi",
        "s0_m",
        "length_m",
    }
    seg = Segment.from_dict(d)
    assert seg.length_m == d["length_m"] and seg.s1_m == d["s0_m"] + d["length_m"]


def test_a_point_far_off_the_path_is_projected_on_the_windows_nearest_not_newtons_local_one() -> (
    None
):
    """Newton from the guess finds the nearest point near the guess; for a point more than
    10 cm off the path that may not be the window's nearest (a robot standing aside of a bend):
    the result is the grid's, as without the shortcut."""
    # a hairpin: out along y=0, round a 0.3 m bend, back along y=0.6
    pts = [[0.0, 0.0], [1.0, 0.0], [1.3, 0.3], [1.0, 0.6], [0.0, 0.6]]
    path = Path.from_waypoints(pts)
    q = [0.9, 0.35]  # between the branches, a bit nearer the returning one
    window = path.length_m  # the whole path
    s_guess = path.project([0.9, 0.0])  # last seen on the outward branch
    got = path.project(q, s_guess_m=s_guess, window_m=window)
    grid = path.project(q)  # the global nearest
    assert got == pytest.approx(grid, abs=1e-9)
    assert path.position(got)[1] > 0.3  # on the returning branch
    # close to the path, Newton's answer is the grid's too
    near = path.position(s_guess + 0.05) + np.array([0.0, 0.02])
    assert path.project(near, s_guess_m=s_guess, window_m=0.5) == pytest.approx(
        path.project(near), abs=1e-9
    )
