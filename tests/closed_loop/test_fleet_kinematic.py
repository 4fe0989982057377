"""Closed-loop acceptance with unicycle kinematics (no processes): 4 TurtleBot3s, spacing 1.0 m."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conga.control import Limits
from conga.kinds import KINDS, MIXED_GAINS
from conga.metrics import settle_time
from conga.path import Path
from conga.propagation import PropagationConfig
from conga.sim import SimConfig, SimResult, SimRobot, Stall, Turn, run

IDS = ("r0", "r1", "r2", "r3")
SPACING = 1.0
V_CMD = 0.18


def tb3_fleet(**kw: object) -> list[SimRobot]:
    return [SimRobot(robot_id=r, **kw) for r in IDS]  # type: ignore[arg-type]


def straight_run(duration_s: float, **kw: object) -> SimResult:
    path = Path.straight([0.0, 0.0], 0.0, 6.0)
    return run(path, tb3_fleet(), SimConfig(duration_s=duration_s), s_leader0_m=3.0, **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("turn_rad", [0.3, -0.3])
def test_turn_settles_within_one_second(turn_rad: float) -> None:
    res = straight_run(30.0, events=[Turn(t_s=4.0, turn_rad=turn_rad)])
    ok = (res.pos_err_m <= 0.02).all(axis=1) & (res.heading_err_rad <= 0.05).all(axis=1)
    settle = settle_time(res.t_s, ok, 4.0, hold_s=1.0)
    assert settle is not None and settle <= 1.0
    # The line really turned: every robot ends heading ~turn_rad along the new path.
    assert np.allclose(res.theta_rad[-1], turn_rad, atol=0.02)
    after = res.t_s > 2.0
    assert res.pos_err_m[after].max() < 0.02


def test_leader_stall_spatial_keeps_gaps_time_baseline_collides() -> None:
    stall = [Stall(robot_id="r0", t_start_s=4.0, duration_s=3.0)]
    spatial = straight_run(12.0, stalls=stall)
    gap_err = spatial.gaps_m[spatial.t_s > 2.0] - SPACING
    assert np.abs(gap_err).max() <= 0.03

    timed = run(
        Path.straight([0.0, 0.0], 0.0, 6.0),
        tb3_fleet(),
        SimConfig(duration_s=12.0, propagation=PropagationConfig(spacing_m=SPACING, mode="time")),
        s_leader0_m=3.0,
        stalls=stall,
    )
    closed_by = SPACING - timed.gaps_m.min()
    assert closed_by > 0.5  # the paper's claim: time parameterisation drives followers into a stall


def test_leader_does_not_surge_after_stall() -> None:
    res = straight_run(12.0, stalls=[Stall(robot_id="r0", t_start_s=4.0, duration_s=3.0)])
    assert res.u_mps[:, 0].max() <= 0.22 + 1e-9
    # Anti-windup: the leader is never more than lead_max behind its reference along the path.
    assert res.pos_err_m[:, 0].max() <= PropagationConfig(spacing_m=SPACING).lead_max_m + 1e-6


def test_middle_robot_stall_nobody_closer_than_d_min() -> None:
    cfg = PropagationConfig(spacing_m=SPACING)
    res = straight_run(14.0, stalls=[Stall(robot_id="r1", t_start_s=4.0, duration_s=3.0)])
    assert res.gaps_m.min() >= cfg.guard_m
    # The robots behind the stalled one really were held back (the guard acted) ...
    assert res.gaps_m[:, 1].min() < 0.8
    # ... and the ones ahead kept going.
    assert res.gaps_m[:, 0].max() > 1.5


R = 2.0
CIRCLE = [[R * math.cos(a), R * math.sin(a)] for a in np.linspace(0, 2 * np.pi, 73)[:-1]]
_A = np.linspace(0, 2 * np.pi, 97)[:-1]
EIGHT = np.column_stack([2.5 * np.sin(_A), 2.5 * np.sin(_A) * np.cos(_A)])


def two_laps(points: object, law: str, frame_change: bool = True) -> SimResult:
    path = Path.from_waypoints(points, closed=True, laps=3)  # type: ignore[arg-type]
    lap = path.length_m / 3
    robots = tb3_fleet(law=law, frame_change=frame_change)
    # 50 Hz keeps this test quick; the 120 Hz behaviour is covered by the straight-line tests.
    cfg = SimConfig(duration_s=2 * lap / V_CMD, dt_s=0.02)
    return run(path, robots, cfg, s_leader0_m=(len(IDS) - 1) * SPACING + 0.5)


@pytest.mark.parametrize("shape", ["circle", "eight"])
@pytest.mark.parametrize("law", ["paper", "frenet"])
def test_two_laps_without_diverging(shape: str, law: str) -> None:
    res = two_laps(CIRCLE if shape == "circle" else EIGHT, law)
    lap = res.path.length_m / 3
    assert res.s_measured_m[-1, -1] - res.s_measured_m[0, -1] >= 2 * lap - 0.05
    assert res.pos_err_m[res.t_s > 2.0].max() < 0.05
    # Both laps crossed +-90 deg of heading many times.
    assert np.any(np.abs(np.abs(res.theta_rad) - np.pi / 2) < 0.05)


def test_paper_law_without_frame_change_fails_near_90_degrees() -> None:
    res = two_laps(CIRCLE, "paper", frame_change=False)
    err = res.pos_err_m[res.t_s > 2.0]
    assert err.max() > 0.5  # (the same run with the frame change stays under 5 cm, above)


QUAD_LIMITS = Limits(u_max_mps=0.5, omega_max_radps=1.5)


def lagged_run(gains: str, law: str, heading: float, frame_change: bool) -> float:
    """Worst error after 10 s for a 5 cm lateral offset with a 0.3 s first-order actuator lag."""
    path = Path.straight([0.0, 0.0], heading, 30.0)
    robots = [
        SimRobot(
            robot_id=f"q{i}",
            law=law,
            gains=MIXED_GAINS if gains == "mixed" else KINDS[gains].gains,
            limits=QUAD_LIMITS,
            actuator_tau_s=0.3,
            frame_change=frame_change,
        )
        for i in range(2)
    ]
    off = (-0.05 * math.sin(heading), 0.05 * math.cos(heading), 0.0)
    res = run(
        path,
        robots,
        SimConfig(duration_s=25.0, dt_s=0.01),
        s_leader0_m=3.0,
        initial_offset=[off, off],
    )
    return float(res.pos_err_m[res.t_s > 10.0].max())


def test_actuator_lag_paper_law_needs_the_frame_change_frenet_does_not() -> None:
    """With a 0.3 s lag (quadruped-like) the paper law with mixed gains diverges at 69 deg of
    working-frame heading; the frame change (|heading - frame| <= 45 deg here) and the frenet law both
    keep it stable. Measured figures are in the README."""
    heading = 1.2
    assert lagged_run("mixed", "paper", heading, frame_change=False) > 0.5
    assert lagged_run("mixed", "paper", heading, frame_change=True) < 0.01
    assert lagged_run("mixed", "frenet", heading, frame_change=False) < 0.01
    assert lagged_run("laikago", "frenet", heading, frame_change=False) < 0.01
