"""Detours round a lost robot: clearance along the whole bypass, G2 at both joints, the path behind
bit-identical, the path ahead re-based exactly; the propagation hooks a detour needs (caps, shift).

Joint continuity is measured as exact one-sided limits (the segment ending at the joint against the
one starting there). Measured on the cases below: entry joint position <= 1e-15 m, heading <= 1e-15
rad, curvature <= 1e-12 /m (G2 by construction: the spline's end conditions are the old path's
tangent and curvature vector); exit joint <= 1e-9 m / 1e-8 rad / 1e-6 /m (the old segment cut there
gets a new arc-length table). Clearance is checked every millimetre of the new path.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path as FilePath

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conga.coordinator.config import CoordinatorConfig
from conga.coordinator.obstacles import Obstacles
from conga.detour import (
    Detour,
    DetourError,
    Obstacle,
    blocks,
    min_distance_m,
    plan_detour,
    rebased_tail,
    splice,
)
from conga.geometry import wrap
from conga.path import Path, line_segment
from conga.propagation import PropagationConfig, initial_state, propagate, shifted
from conga.replan import extend, extend_straight
from conga.scenario import load, parse

SCENARIO = FilePath(__file__).resolve().parents[2] / "deploy" / "scenarios" / "tb3_conga.toml"
FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
CLEARANCE_M = 0.5


def straight() -> Path:
    return Path.straight((0.0, 0.0), 0.0, 10.0)


def curvy() -> Path:
    """A line, a left bend and a straight: three segments, curvature changing along the way."""
    return extend(Path.straight((0.0, 0.0), 0.3, 4.0), 3.0, 0.8, 4.0, bend_m=2.0)


def exit_limits(old: Path, new: Path, det: Detour) -> tuple[float, float, float]:
    """Position, heading and curvature jumps where the detour rejoins (one-sided limits)."""
    before = new.truncated(det.s_end_new_m).evaluate(det.s_end_new_m)
    after = Path(rebased_tail(old, det.s_end_old_m, det.s_end_old_m)).evaluate(det.s_end_old_m)
    return (
        float(np.hypot(before.x_m - after.x_m, before.y_m - after.y_m)),
        abs(wrap(float(before.theta_rad - after.theta_rad))),
        float(abs(before.kappa_per_m - after.kappa_per_m)),
    )


def entry_limits(old: Path, new: Path, s_m: float) -> tuple[float, float, float]:
    before = old.truncated(s_m).evaluate(s_m)
    after = new.evaluate(s_m)  # the detour segment starts at s_m
    return (
        float(np.hypot(before.x_m - after.x_m, before.y_m - after.y_m)),
        abs(wrap(float(before.theta_rad - after.theta_rad))),
        float(abs(before.kappa_per_m - after.kappa_per_m)),
    )


def check_detour(old: Path, obstacle: Obstacle, det: Detour, clearance_m: float) -> None:
    new = det.path
    # 1. clearance along the whole detour and a metre either side, every millimetre
    lo, hi = det.s_start_m - 1.0, det.s_end_new_m + 1.0
    assert min_distance_m(new, obstacle, lo, hi, step_m=0.001) >= clearance_m
    assert not blocks(new, obstacle, s_obstacle_m=0.5 * (lo + hi), clearance_m=clearance_m)
    # 2. G2 at both joints
    pos, head, kappa = entry_limits(old, new, det.s_start_m)
    assert pos < 1e-12 and head < 1e-12 and kappa < 1e-9
    pos, head, kappa = exit_limits(old, new, det)
    assert pos < 1e-7 and head < 1e-6 and kappa < 1e-4
    # 3. behind the start: bit-identical
    s = np.linspace(old.s_start_m, det.s_start_m, 3001, endpoint=False)
    assert np.array_equal(new.position(s), old.position(s))
    assert np.array_equal(new.heading(s), old.heading(s))
    # 4. ahead of the end: the same points at s + shift
    s_ahead = np.linspace(det.s_end_old_m, old.s_end_m, 2001)
    err = np.hypot(*(new.position(s_ahead + det.shift_m) - old.position(s_ahead)).T)
    first_whole = next((g.s0_m for g in old.segments if g.s0_m >= det.s_end_old_m), np.inf)
    whole = s_ahead >= first_whole
    assert float(np.max(err[whole], initial=0.0)) < 1e-12
    assert float(np.max(err)) < 1e-7
    assert new.s_end_m == pytest.approx(old.s_end_m + det.shift_m, abs=1e-9)
    # the peak curvature reported is the segment's
    seg = next(g for g in new.segments if g.kind == "detour")
    ss = np.linspace(seg.s0_m, seg.s1_m, 2000)
    assert float(np.max(np.abs(new.curvature(ss)))) <= det.max_curvature_per_m * 1.01


# --- planning ----------------------------------------------------------------------------------


def test_detour_round_a_robot_on_a_straight_path() -> None:
    old = straight()
    obstacle = Obstacle.point((5.0, 0.02))
    det = plan_detour(old, obstacle, s_obstacle_m=5.0, s_min_start_m=4.05, s_max_end_m=5.95)
    check_detour(old, obstacle, det, CLEARANCE_M)
    assert det.side == -1  # the robot stands 2 cm left of the path: pass it on the right
    assert det.s_start_m == pytest.approx(4.05) and det.s_end_old_m == pytest.approx(5.95)
    # ~0.95 m of room either side: measured peak curvature 2.5 /m, the detour 0.34 m longer
    assert det.max_curvature_per_m < 3.0
    assert 0.2 < det.shift_m < 0.5
    # with more room the bypass is gentler
    roomy = plan_detour(old, obstacle, s_obstacle_m=5.0, s_min_start_m=3.5)
    check_detour(old, obstacle, roomy, CLEARANCE_M)
    assert roomy.max_curvature_per_m < det.max_curvature_per_m
    assert roomy.s_start_m == pytest.approx(3.5) and roomy.s_end_old_m == pytest.approx(6.5)


def test_detour_on_a_curved_multi_segment_path_and_a_coasting_robot() -> None:
    old = curvy()
    s_o = 4.2  # inside the bend
    a, b = old.position(s_o), old.position(s_o + 0.12)
    obstacle = Obstacle(start_xy=(float(a[0]), float(a[1])), end_xy=(float(b[0]), float(b[1])))
    det = plan_detour(old, obstacle, s_obstacle_m=s_o + 0.06, s_min_start_m=3.2)
    check_detour(old, obstacle, det, CLEARANCE_M)
    assert len(det.path.segments) >= 3


@FAST
@given(
    lateral_m=st.floats(-0.3, 0.3),
    room_before_m=st.floats(0.95, 2.0),
    room_after_m=st.floats(0.95, 2.0),
    coast_m=st.floats(0.0, 0.15),
    clearance_m=st.floats(0.3, 0.6),
)
def test_detour_properties_hold_for_any_room_offset_and_clearance(
    lateral_m: float, room_before_m: float, room_after_m: float, coast_m: float, clearance_m: float
) -> None:
    old = straight()
    obstacle = Obstacle(start_xy=(5.0, lateral_m), end_xy=(5.0 + coast_m, lateral_m))
    s_o = 5.0 + coast_m / 2
    det = plan_detour(
        old,
        obstacle,
        s_obstacle_m=s_o,
        s_min_start_m=s_o - room_before_m,
        s_max_end_m=s_o + room_after_m,
        clearance_m=clearance_m,
    )
    check_detour(old, obstacle, det, clearance_m)
    if abs(lateral_m) > 0.1:  # the near side needs less swerve
        assert det.side == -int(math.copysign(1, lateral_m))


def test_no_room_is_a_detour_error() -> None:
    old = straight()
    obstacle = Obstacle.point((5.0, 0.0))
    with pytest.raises(DetourError, match="no detour keeps"):
        plan_detour(old, obstacle, s_obstacle_m=5.0, s_min_start_m=4.4)  # 0.6 m: too sharp
    with pytest.raises(DetourError, match="no room"):
        plan_detour(old, obstacle, s_obstacle_m=5.0, s_min_start_m=5.2)  # already past it
    with pytest.raises(DetourError, match="no room"):
        plan_detour(old, obstacle, s_obstacle_m=5.0, s_min_start_m=4.0, s_max_end_m=4.9)
    with pytest.raises(DetourError, match="clearance_m"):
        plan_detour(old, obstacle, s_obstacle_m=5.0, s_min_start_m=3.0, clearance_m=0.0)
    # a curvature limit that no candidate meets
    with pytest.raises(DetourError):
        plan_detour(old, obstacle, s_obstacle_m=5.0, s_min_start_m=3.0, max_curvature_per_m=0.5)


def test_blocks_sees_a_robot_near_the_path_only() -> None:
    old = straight()
    assert blocks(old, Obstacle.point((5.0, 0.3)), s_obstacle_m=5.0, clearance_m=0.5)
    assert not blocks(old, Obstacle.point((5.0, 0.6)), s_obstacle_m=5.0, clearance_m=0.5)
    d = Obstacle(start_xy=(0.0, 0.0), end_xy=(1.0, 0.0)).distance_m([[0.5, 2.0], [3.0, 0.0]])
    assert d == pytest.approx([2.0, 2.0])


def test_detour_path_survives_the_wire_bit_identically() -> None:
    old = extend_straight(curvy(), 2.0)
    obstacle = Obstacle.point(tuple(old.position(6.0)))
    det = plan_detour(old, obstacle, s_obstacle_m=6.0, s_min_start_m=4.8)
    rebuilt = Path.from_dicts(det.path.to_dicts())
    s = np.linspace(rebuilt.s_start_m, rebuilt.s_end_m, 4001)
    assert np.array_equal(rebuilt.position(s), det.path.position(s))
    assert np.array_equal(rebuilt.curvature(s), det.path.curvature(s))


# --- splicing and re-basing ----------------------------------------------------------------------


def test_rebased_tail_keeps_whole_segments_and_cuts_one_exactly() -> None:
    old = curvy()
    cut_at = old.segments[1].s0_m + 0.7  # inside the bend
    tail = rebased_tail(old, cut_at, 100.0)
    assert tail[0].s0_m == 100.0
    assert tail[0].length_m == pytest.approx(old.segments[1].s1_m - cut_at, abs=0.0)
    assert tail[1].spline is old.segments[2].spline  # whole segments: same spline, same table
    assert tail[1].s0_m == pytest.approx(100.0 + old.segments[2].s0_m - cut_at, abs=1e-12)
    moved = Path(tail)
    s = np.linspace(cut_at, old.s_end_m, 1001)
    err = np.hypot(*(moved.position(s - cut_at + 100.0) - old.position(s)).T)
    assert float(np.max(err)) < 1e-8
    # cut exactly at a boundary: every segment is whole
    tail = rebased_tail(old, old.segments[2].s0_m, 0.0)
    assert len(tail) == 1 and tail[0].table_s is old.segments[2].table_s


def test_splice_checks_its_joint() -> None:
    old = straight()
    seg = line_segment((3.0, 0.0), 0.0, 1.0, s0_m=3.0)
    with pytest.raises(DetourError, match="not at the joint"):
        splice(old, 2.0, seg, 4.0)
    with pytest.raises(DetourError, match="empty"):
        splice(old, 3.0, seg, 3.0)
    new = splice(old, 3.0, seg, 4.0)  # replacing a straight piece by a straight piece
    s = np.linspace(0.0, 10.0, 101)
    assert np.allclose(new.position(s), old.position(s), atol=1e-12)


# --- the propagation hooks a detour uses ---------------------------------------------------------


def test_shifted_state_keeps_every_reference_in_place_on_the_ground() -> None:
    """A follower was lost: the leader is ahead of the detour, the others behind it."""
    cfg = PropagationConfig(spacing_m=2.0, lead_waits=True)
    old = straight()
    state = initial_state(("a", "c", "d"), 9.0, cfg)  # a at 9, c at 7, d at 5; b lost at 8
    assert shifted(state, 0.0, 0.0) == state
    det = plan_detour(
        old, Obstacle.point((8.0, 0.0)), s_obstacle_m=8.0, s_min_start_m=7.05, s_max_end_m=8.95
    )
    moved = shifted(state, det.s_end_old_m, det.shift_m)
    ahead = [s >= det.s_end_old_m for s in state.s_ref_m]
    assert ahead == [True, False, False]
    before = old.position(np.array(state.s_ref_m))
    after = det.path.position(np.array(moved.s_ref_m))
    assert np.allclose(before, after, atol=1e-12)
    # offsets behind the leader's s grew by the shift: the next step does not jump either
    assert moved.offset_m == pytest.approx([0.0, 2.0 + det.shift_m, 4.0 + det.shift_m])
    meas = {"a": moved.s_ref_m[0], "c": moved.s_ref_m[1], "d": moved.s_ref_m[2]}
    _, refs = propagate(moved, det.path, meas, v_cmd_mps=0.18, dt_s=0.01, cfg=cfg)
    step = [r.s_m - s for r, s in zip(refs, moved.s_ref_m, strict=True)]
    assert max(abs(v) for v in step) <= (0.18 + cfg.spacing_rate_mps) * 0.01 + 1e-12


def test_caps_stop_any_robot_short_of_an_obstacle_and_the_leader_waits_not_jumps() -> None:
    cfg = PropagationConfig(spacing_m=1.0, lead_waits=True)
    path = straight()
    state = initial_state(("a", "b"), 5.0, cfg)
    meas = {"a": 5.0, "b": 4.0}
    state, refs = propagate(
        state, path, meas, v_cmd_mps=0.18, dt_s=0.01, cfg=cfg, caps_m={"a": 4.9}
    )
    assert refs[0].s_m == 4.9 and refs[0].guarded and refs[0].u_mps == 0.0
    # a promoted follower that lags its reference by more than lead_max: it waits, no jump back
    state = initial_state(("b",), 4.3, cfg)
    _, refs = propagate(state, path, {"b": 4.0}, v_cmd_mps=0.18, dt_s=0.01, cfg=cfg)
    assert refs[0].s_m == 4.3
    plain = PropagationConfig(spacing_m=1.0)
    _, refs = propagate(state, path, {"b": 4.0}, v_cmd_mps=0.18, dt_s=0.01, cfg=plain)
    assert refs[0].s_m == pytest.approx(4.05)  # the default pulls it back (the paper's sim)


def test_scenario_fleet_clearance_key() -> None:
    base = {"fleet": {"spacing_m": 1.0, "speed_mps": 0.1}, "robots": [{"id": "r0"}]}
    assert parse(base).fleet.clearance_m == 0.5
    base["fleet"]["clearance_m"] = 0.7  # type: ignore[index]
    assert parse(base).fleet.clearance_m == 0.7


def test_one_detour_round_two_robots_lost_close_together() -> None:
    old = straight()
    a, b = Obstacle.point((5.0, 0.05)), Obstacle.point((5.6, -0.05))
    both = Obstacle.spanning([a, b])
    assert {both.start_xy, both.end_xy} == {(5.0, 0.05), (5.6, -0.05)}
    det = plan_detour(old, both, s_obstacle_m=5.3, s_min_start_m=4.1, also_clear=[a, b])
    for o in (a, b):
        assert min_distance_m(det.path, o, 3.0, 9.0, step_m=0.001) >= CLEARANCE_M
        assert not blocks(det.path, o, s_obstacle_m=5.3, clearance_m=CLEARANCE_M)
    # the planner checks every obstacle it is given, not only the one it swerves round
    walls = [Obstacle.point((5.0, 0.75)), Obstacle.point((5.0, -0.75))]  # no 1 m gap either side
    kwargs = {"s_obstacle_m": 5.0, "s_min_start_m": 4.1, "s_max_end_m": 5.9}
    plan_detour(old, a, **kwargs)  # type: ignore[arg-type]
    with pytest.raises(DetourError):
        plan_detour(old, a, also_clear=walls, **kwargs)  # type: ignore[arg-type]


def test_a_detour_that_cannot_be_planned_yet_is_logged_once_per_40_tries_then_when_found(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """The planner retries every ``detour_retry_s`` while the line behind holds: its log says the
    first failure, then one line per 40 tries (10 s), and the try that found it, not 4 a second."""
    cfg = CoordinatorConfig.from_scenario(load(SCENARIO))
    obstacles = Obstacles(cfg)
    obstacles.add("tb0", (5.0, 0.0))
    path, retry_ns = straight(), round(cfg.detour_retry_s * 1e9)

    def step(k: int, s_behind_m: float) -> int:
        out = obstacles.step(
            path, order=("tb1",), s_meas={"tb1": s_behind_m}, s_ref={"tb1": s_behind_m},
            advance_m=0.0, guard_m=0.3, now_ns=k * retry_ns,
        )  # fmt: skip
        return len(out.splices)

    with caplog.at_level(logging.INFO, logger="conga.coordinator.obstacles"):
        assert sum(step(k, 4.5) for k in range(81)) == 0  # 0.5 m behind it: too sharp to swerve
        tries = [r.getMessage() for r in caplog.records]
        assert len(tries) == 3 and all("no detour round tb0 yet" in m for m in tries)
        assert [m.split("(")[1].split(" ")[0] for m in tries] == ["1", "41", "81"]
        caplog.clear()
        assert step(81, 1.0) == 1  # backed off to 4 m: room to swerve
    assert [r.getMessage() for r in caplog.records] == [
        "detour round tb0 found after 81 failed tries"
    ]
