"""Steering re-plans: the driven part stays bit-identical, the joint is G2 (bspline) or only C0
(barycentric, the paper's alternative), the head lands ``goal_m`` ahead at the commanded heading.

Joint continuity is measured exactly, as one-sided limits (the segment ending at the joint against the
one starting there), so "continuous" means <= 1e-9 and not "small over some finite eps". Measured
(bspline): position <= 4e-15 m, heading <= 4e-14 rad, curvature <= 5e-13 /m.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from conga.geometry import wrap
from conga.path import Path, PathError
from conga.replan import extend, extend_straight, joint_report

FloatArray = NDArray[np.float64]
FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
JOINT_TOL = 1e-9
GOAL_TOL_M = 1e-6
HEADING_TOL_RAD = 1e-6
FD_STEP_M = 1e-4


# --- strategies and helpers ---------------------------------------------------------------------


@st.composite
def base_paths(draw: st.DrawFn) -> Path:
    """A smooth random walk (open) or a star-shaped loop (closed, 1-2 laps), or a straight line."""
    s_start_m = draw(st.floats(-20.0, 20.0))
    kind = draw(st.sampled_from(["open", "closed", "line"]))
    if kind == "line":
        return Path.straight(
            [draw(st.floats(-9, 9)), draw(st.floats(-9, 9))],
            draw(st.floats(-math.pi, math.pi)),
            draw(st.floats(1.0, 10.0)),
            s_start_m=s_start_m,
        )
    if kind == "open":
        n = draw(st.integers(2, 7))
        base_m = draw(st.floats(0.5, 3.0))
        steps = base_m * np.array(
            draw(st.lists(st.floats(0.6, 1.6), min_size=n - 1, max_size=n - 1))
        )
        heading = draw(st.floats(-math.pi, math.pi)) + np.cumsum(
            draw(st.lists(st.floats(-1.0, 1.0), min_size=n - 1, max_size=n - 1))
        )
        moves = steps[:, None] * np.column_stack([np.cos(heading), np.sin(heading)])
        pts = np.vstack([[0.0, 0.0], np.cumsum(moves, axis=0)])
        return Path.from_waypoints(pts, s_start_m=s_start_m)
    n = draw(st.integers(3, 8))
    angles = 2 * np.pi * (np.arange(n) + draw(st.floats(-0.2, 0.2))) / n
    radii = draw(st.floats(1.5, 5.0)) * np.array(
        draw(st.lists(st.floats(0.85, 1.2), min_size=n, max_size=n))
    )
    pts = radii[:, None] * np.column_stack([np.cos(angles), np.sin(angles)])
    laps = draw(st.integers(1, 2))
    return Path.from_waypoints(
        pts if draw(st.booleans()) else pts[::-1], s_start_m=s_start_m, closed=True, laps=laps
    )


def assert_unchanged_below(old: Path, new: Path, s_from_m: float) -> None:
    """``new`` evaluates bit-identically to ``old`` at every s strictly below ``s_from_m``."""
    if s_from_m <= old.s_start_m:
        return
    s = np.concatenate(
        [
            np.linspace(old.s_start_m, s_from_m, 400, endpoint=False),
            [np.nextafter(s_from_m, -np.inf)],
        ]
    )
    s = s[s < s_from_m]  # linspace over a subnormal range rounds some samples up onto s_from
    assert np.array_equal(old.position(s), new.position(s))
    assert np.array_equal(old.heading(s), new.heading(s))
    assert np.array_equal(old.curvature(s), new.curvature(s))


def boundary_jumps(path: Path, s_min_m: float = -np.inf) -> tuple[float, float, float]:
    """Largest (position, heading, curvature) jump over the segment boundaries at s >= s_min_m."""
    worst = [0.0, 0.0, 0.0]
    for left, right in zip(path.segments, path.segments[1:], strict=False):
        if right.s0_m < s_min_m:
            continue
        a = Path((left,)).evaluate(left.s1_m)
        b = Path((right,)).evaluate(right.s0_m)
        jumps = (
            float(np.hypot(b.x_m - a.x_m, b.y_m - a.y_m)),
            abs(wrap(float(b.theta_rad - a.theta_rad))),
            float(abs(b.kappa_per_m - a.kappa_per_m)),
        )
        worst = [max(w, j) for w, j in zip(worst, jumps, strict=True)]
    return worst[0], worst[1], worst[2]


def fd_errors(path: Path, s: FloatArray, h: float) -> tuple[float, float]:
    """Largest heading and curvature error against central differences of position."""
    before, at, after = path.position(s - h), path.position(s), path.position(s + h)
    d1 = (after - before) / (2 * h)
    d2 = (after - 2 * at + before) / h**2
    kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.hypot(d1[:, 0], d1[:, 1]) ** 3
    heading = np.arctan2(d1[:, 1], d1[:, 0])
    dh = np.abs((path.heading(s) - heading + np.pi) % (2 * np.pi) - np.pi)
    return float(np.max(dh)), float(np.max(np.abs(path.curvature(s) - kappa)))


def away_from_boundaries(path: Path, s_lo: float, n: int, margin_m: float) -> FloatArray:
    s = np.linspace(s_lo + margin_m, path.s_end_m - margin_m, n)
    edges = np.array([seg.s0_m for seg in path.segments])
    near = np.min(np.abs(s[:, None] - edges[None, :]), axis=1) < margin_m
    out: FloatArray = s[~near]
    return out


def heading_at_joint(path: Path, s_from_m: float) -> float:
    """Heading of ``path`` at the joint seen from the kept side (the left limit)."""
    return float(path.truncated(s_from_m).heading(s_from_m))


# --- bspline: G2, bit-identical past, goal and heading ------------------------------------------


@FAST
@given(
    path=base_paths(),
    frac=st.floats(0.0, 1.0),
    turn=st.floats(-3.1, 3.1),
    goal=st.floats(0.5, 6.0),
    bend_frac=st.none() | st.floats(0.2, 1.0),
)
def test_bspline_extend_keeps_the_past_and_is_g2_at_the_joint(
    path: Path, frac: float, turn: float, goal: float, bend_frac: float | None
) -> None:
    s0 = path.s_start_m + frac * path.length_m
    bend = None if bend_frac is None else bend_frac * goal
    new = extend(path, s0, turn, goal, bend_m=bend)
    assert_unchanged_below(path, new, s0)
    report = joint_report(path, new, s0)
    assert report["position_jump_m"] <= JOINT_TOL
    assert report["heading_jump_rad"] <= JOINT_TOL
    assert report["curvature_jump_per_m"] <= JOINT_TOL
    assert max(boundary_jumps(new, s0)) <= JOINT_TOL  # also the bend/straight joint
    assert abs(new.s_end_m - (s0 + goal)) <= GOAL_TOL_M
    end_error = wrap(float(new.heading(new.s_end_m)) - heading_at_joint(path, s0) - turn)
    assert abs(end_error) <= HEADING_TOL_RAD
    assert abs(float(new.curvature(new.s_end_m))) <= JOINT_TOL  # arrives straight
    assert new.segments[len(path.truncated(s0).segments)].kind == "bspline"
    # The new part is a proper arc-length path too: heading and curvature match its positions.
    # Short sharp bends have large kappa' (~turn / bend^2), and a central difference's heading is
    # off by h^2 kappa' / 6, so the heading tolerance carries that term.
    s_new = away_from_boundaries(new, s0, 200, 1e-3)
    heading_err, kappa_err = fd_errors(new, s_new, h=FD_STEP_M)
    kappa = new.curvature(s_new)
    dkappa_max = float(np.max(np.abs(np.gradient(kappa, s_new)))) if s_new.size > 1 else 0.0
    assert heading_err <= HEADING_TOL_RAD + FD_STEP_M**2 * dkappa_max / 3
    assert kappa_err <= 1e-4 * (1.0 + float(np.max(np.abs(kappa))))


@FAST
@given(
    path=base_paths(),
    frac=st.floats(0.05, 1.0),
    turn=st.floats(0.05, 1.4),
    sign=st.sampled_from([-1, 1]),
    goal=st.floats(0.5, 5.0),
)
def test_barycentric_extend_is_only_c0_and_jumps_more_in_heading_than_bspline(
    path: Path, frac: float, turn: float, sign: int, goal: float
) -> None:
    s0 = path.s_start_m + frac * path.length_m
    try:
        bary = extend(path, s0, sign * turn, goal, method="barycentric")
    except PathError as exc:
        # y = g(x) needs the point a quarter goal behind to lie behind in the local frame.
        assert "behind" in str(exc)
        assume(False)
    smooth = extend(path, s0, sign * turn, goal, method="bspline")
    assert_unchanged_below(path, bary, s0)
    b, s = joint_report(path, bary, s0), joint_report(path, smooth, s0)
    assert b["position_jump_m"] <= JOINT_TOL
    assert b["heading_jump_rad"] > s["heading_jump_rad"]
    assert abs(bary.s_end_m - (s0 + goal)) <= GOAL_TOL_M
    assert bary.segments[len(path.truncated(s0).segments)].kind == "barycentric"
    assert boundary_jumps(bary, s0)[0] <= JOINT_TOL


def test_interpolation_comparison_paper_fig5() -> None:
    """Joint continuity of both methods for three turns, on a straight and on a curved road."""
    bases = {
        "straight": (Path.straight([0.0, 0.0], 0.0, 10.0), 5.0),
        "curved": (
            Path.from_waypoints([[0.0, 0.0], [2.0, 0.5], [4.0, 0.3], [6.0, 1.2], [8.0, 1.0]]),
            4.0,
        ),
    }
    header = f"{'road':8s} {'turn':>5s} {'method':12s} {'dpos m':>9s} {'dhead rad':>10s} "
    header += f"{'dkappa /m':>10s} {'max|k| /m':>10s} {'end err rad':>11s}"
    print("\n" + header)
    for road, (base, s0) in bases.items():
        for turn in (0.3, 0.6, 1.0):
            rows = {}
            for method in ("bspline", "barycentric"):
                new = extend(base, s0, turn, 3.0, method=method)
                r = joint_report(base, new, s0)
                r["end_error_rad"] = wrap(r["end_heading_rad"] - heading_at_joint(base, s0) - turn)
                rows[method] = r
                print(
                    f"{road:8s} {turn:5.1f} {method:12s} {r['position_jump_m']:9.1e} "
                    f"{r['heading_jump_rad']:10.2e} {r['curvature_jump_per_m']:10.2e} "
                    f"{r['max_abs_curvature_per_m']:10.3f} {r['end_error_rad']:11.2e}"
                )
            smooth, bary = rows["bspline"], rows["barycentric"]
            assert smooth["position_jump_m"] <= JOINT_TOL
            assert smooth["heading_jump_rad"] <= JOINT_TOL
            assert smooth["curvature_jump_per_m"] <= JOINT_TOL
            assert abs(smooth["end_error_rad"]) <= HEADING_TOL_RAD
            assert bary["position_jump_m"] <= JOINT_TOL
            # Measured 3.8e-3 .. 5.6e-2 rad: a visible kink, where bspline has none.
            assert bary["heading_jump_rad"] > max(1e-3, 1e6 * smooth["heading_jump_rad"])
            assert bary["curvature_jump_per_m"] > 1e-3
    # On the straight road the barycentric kink grows with the turn (0.011, 0.024, 0.056 rad).
    straight, s0 = bases["straight"]
    kinks = [
        joint_report(straight, extend(straight, s0, t, 3.0, method="barycentric"), s0)[
            "heading_jump_rad"
        ]
        for t in (0.3, 0.6, 1.0)
    ]
    assert kinks == sorted(kinks)


# --- repeated re-plans --------------------------------------------------------------------------


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    path=base_paths(),
    steps=st.lists(
        st.tuples(st.floats(-1.5, 1.5), st.sampled_from([0.0, 0.3]) | st.floats(0.0, 2.0)),
        min_size=20,
        max_size=20,
    ),
)
def test_twenty_replans_keep_the_path_contiguous_and_every_earlier_part(
    path: Path, steps: list[tuple[float, float]]
) -> None:
    """A leader advancing (sometimes not at all) and steering 20 times, as the coordinator does."""
    history: list[tuple[Path, float]] = []
    s_leader = path.s_start_m + 0.3 * path.length_m
    first_joint = s_leader
    for turn, advance in steps:
        s_leader = min(s_leader + advance, path.s_end_m)
        new = extend(path, s_leader, turn, 3.0)
        assert abs(new.s_end_m - (s_leader + 3.0)) <= GOAL_TOL_M
        end_error = wrap(float(new.heading(new.s_end_m)) - heading_at_joint(path, s_leader) - turn)
        assert abs(end_error) <= HEADING_TOL_RAD
        history.append((path, s_leader))
        path = new
        if path.s_end_m - s_leader < 2.0:
            path = extend_straight(path, 3.0)
    for a, b in zip(path.segments, path.segments[1:], strict=False):
        assert abs(a.s1_m - b.s0_m) <= 1e-9
    assert max(boundary_jumps(path, first_joint)) <= JOINT_TOL
    for earlier, s_from in history:
        assert_unchanged_below(earlier, path, s_from)
    # Dropping the driven tail keeps the s (and values) of what is left.
    keep_from = s_leader - 1.0
    pruned = path.pruned(keep_from)
    dropped = len(path.segments) - len(pruned.segments)
    assert pruned.segments == path.segments[dropped:]
    assert all(seg.s1_m <= keep_from for seg in path.segments[:dropped])
    assert pruned.segments[0].s1_m > keep_from
    s = np.linspace(pruned.s_start_m, pruned.s_end_m, 300)
    assert np.array_equal(pruned.position(s), path.position(s))
    assert np.array_equal(pruned.curvature(s), path.curvature(s))


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    steps=st.lists(
        st.tuples(
            st.floats(-1.2, 1.2),
            st.sampled_from([0.0, 0.5]),
            st.sampled_from(["bspline", "barycentric"]),
        ),
        min_size=20,
        max_size=20,
    )
)
def test_mixed_methods_keep_the_past_and_stay_c0(steps: list[tuple[float, float, str]]) -> None:
    path = Path.straight([0.0, 0.0], 0.0, 5.0)
    s_leader, history = 2.0, []
    for turn, advance, method in steps:
        s_leader += advance
        new = extend(path, s_leader, turn, 3.0, method=method)  # type: ignore[arg-type]
        history.append((path, s_leader))
        assert joint_report(path, new, s_leader)["position_jump_m"] <= JOINT_TOL
        if method == "bspline":
            report = joint_report(path, new, s_leader)
            assert report["heading_jump_rad"] <= JOINT_TOL
            assert report["curvature_jump_per_m"] <= JOINT_TOL
        path = new
    assert boundary_jumps(path)[0] <= JOINT_TOL
    for earlier, s_from in history:
        assert_unchanged_below(earlier, path, s_from)
    copy = Path.from_dicts(msgpack.unpackb(msgpack.packb(path.to_dicts())))
    s = np.linspace(path.s_start_m - 1, path.s_end_m + 1, 2001)
    assert np.array_equal(copy.position(s), path.position(s))
    assert np.array_equal(copy.heading(s), path.heading(s))
    assert np.array_equal(copy.curvature(s), path.curvature(s))


# --- joints at segment boundaries (regressions) -------------------------------------------------


def test_replan_at_a_previous_barycentric_joint_starts_from_the_kept_path() -> None:
    """Two turns at the same s: the second must leave from the kept road, not from the dropped
    barycentric bend (whose heading differs there)."""
    base = Path.from_waypoints([[0, 0], [3, 1], [6, 0], [9, 2]])
    first = extend(base, 5.0, 0.5, 3.0, method="barycentric")
    assert joint_report(base, first, 5.0)["heading_jump_rad"] > 1e-3
    second = extend(first, 5.0, 0.2, 3.0)
    report = joint_report(first, second, 5.0)
    assert max(report["heading_jump_rad"], report["curvature_jump_per_m"]) <= JOINT_TOL
    end_error = wrap(float(second.heading(second.s_end_m)) - float(base.heading(5.0)) - 0.2)
    assert abs(end_error) <= HEADING_TOL_RAD


def test_replan_at_a_straight_extension_joint_keeps_curvature() -> None:
    base = Path.from_waypoints([[0, 0], [3, 1], [6, 0], [9, 2]])
    assert abs(float(base.curvature(base.s_end_m))) > 0.1
    longer = extend_straight(base, 2.0)
    new = extend(longer, base.s_end_m, 0.4, 3.0)
    report = joint_report(longer, new, base.s_end_m)
    assert report["curvature_jump_per_m"] <= JOINT_TOL
    assert report["heading_jump_rad"] <= JOINT_TOL


@pytest.mark.parametrize("turn", [-3.0, -1.5, 1.0, 2.5, 3.1])
def test_a_bend_as_long_as_the_goal_still_ends_goal_ahead(turn: float) -> None:
    """With bend_m == goal_m the quintic used to come out longer than goal_m (the head overshot)."""
    base = Path.from_waypoints([[0.0, 0.0], [2.0, 0.5], [4.0, 0.3], [6.0, 1.2]])
    for goal in (1.0, 3.0):
        new = extend(base, 3.0, turn, goal, bend_m=goal)
        assert abs(new.s_end_m - (3.0 + goal)) <= GOAL_TOL_M
        end_error = wrap(float(new.heading(new.s_end_m)) - float(base.heading(3.0)) - turn)
        assert abs(end_error) <= HEADING_TOL_RAD
        assert max(boundary_jumps(new)) <= JOINT_TOL


def test_s_from_outside_the_path_is_clipped() -> None:
    base = Path.from_waypoints([[0.0, 0.0], [2.0, 0.5], [4.0, 0.3]], s_start_m=10.0)
    ahead = extend(base, 1e3, 0.5, 2.0)
    assert abs(ahead.s_end_m - (base.s_end_m + 2.0)) <= GOAL_TOL_M
    assert_unchanged_below(base, ahead, base.s_end_m)
    behind = extend(base, -1e3, 0.5, 2.0)
    assert behind.s_start_m == base.s_start_m
    assert abs(behind.s_end_m - (base.s_start_m + 2.0)) <= GOAL_TOL_M
    assert max(boundary_jumps(behind)) <= JOINT_TOL


def test_joint_report_with_a_finite_eps_counts_the_travel() -> None:
    base = Path.straight([0.0, 0.0], 0.0, 10.0)
    new = extend(base, 5.0, 0.6, 3.0)
    exact = joint_report(base, new, 5.0)
    wide = joint_report(base, new, 5.0, eps_m=1e-3)
    assert exact["position_jump_m"] <= JOINT_TOL
    assert abs(wide["position_jump_m"] - 2e-3) < 1e-9  # 2 eps of straight travel
    assert exact["end_heading_rad"] == wide["end_heading_rad"]


# --- extend_straight ----------------------------------------------------------------------------


@FAST
@given(path=base_paths(), length=st.floats(0.1, 10.0))
def test_extend_straight_appends_a_line_along_the_end_heading(path: Path, length: float) -> None:
    new = extend_straight(path, length)
    assert_unchanged_below(path, new, path.s_end_m)
    assert abs(new.s_end_m - (path.s_end_m + length)) < 1e-9
    s = np.linspace(path.s_end_m, new.s_end_m, 50)
    end_heading = float(path.heading(path.s_end_m))
    assert np.max(np.abs((new.heading(s) - end_heading + np.pi) % (2 * np.pi) - np.pi)) < 1e-12
    assert np.max(np.abs(new.curvature(s))) == 0.0
    jumps = boundary_jumps(new, path.s_end_m)
    assert jumps[0] <= JOINT_TOL and jumps[1] <= JOINT_TOL  # C1 (curvature drops to 0)
    assert new.segments[-1].kind == "line"


# --- bad arguments ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"turn_rad": math.pi}, r"turn_rad must be finite and within \(-pi, pi\)"),
        ({"turn_rad": -math.pi}, r"turn_rad must be finite and within \(-pi, pi\)"),
        ({"turn_rad": 4.0}, r"turn_rad must be finite"),
        ({"turn_rad": math.nan}, r"turn_rad must be finite"),
        ({"turn_rad": math.inf}, r"turn_rad must be finite"),
        ({"goal_m": 0.0}, r"goal_m must be positive, got 0.0"),
        ({"goal_m": -1.0}, r"goal_m must be positive"),
        ({"goal_m": math.nan}, r"goal_m must be positive"),
        ({"goal_m": math.inf}, r"goal_m must be positive"),
        ({"method": "linear"}, r"method must be one of \('bspline', 'barycentric'\), got 'linear'"),
        ({"method": "BSPLINE"}, r"method must be one of"),
        ({"s_from_m": math.nan}, r"s_from_m must be finite"),
        ({"s_from_m": math.inf}, r"s_from_m must be finite"),
        ({"bend_m": 0.0}, r"bend_m must be in \(0, goal_m\], got 0.0"),
        ({"bend_m": -1.0}, r"bend_m must be in"),
        ({"bend_m": 3.5}, r"bend_m must be in \(0, goal_m\], got 3.5"),
        ({"bend_m": math.nan}, r"bend_m must be in"),
        ({"method": "barycentric", "turn_rad": 1.6}, r"barycentric re-plan needs \|turn\| < pi/2"),
        ({"method": "barycentric", "s_from_m": 0.0}, r"needs a point of the old path behind"),
    ],
)
def test_bad_extend_arguments_raise_path_error(kwargs: dict[str, object], message: str) -> None:
    path = Path.from_waypoints([[0.0, 0.0], [2.0, 0.5], [4.0, 0.3], [6.0, 1.2]])
    args: dict[str, object] = {"s_from_m": 3.0, "turn_rad": 0.5, "goal_m": 3.0, **kwargs}
    with pytest.raises(PathError, match=message):
        extend(path, **args)  # type: ignore[arg-type]


def test_other_bad_arguments_raise_path_error() -> None:
    path = Path.straight([0.0, 0.0], 0.0, 4.0)
    for length in (0.0, -1.0, math.nan):
        with pytest.raises(PathError, match="line length must be positive"):
            extend_straight(path, length)
    for eps in (-1e-3, math.nan):
        with pytest.raises(PathError, match="eps_m must be finite and >= 0"):
            joint_report(path, path, 2.0, eps_m=eps)
