from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conga.control import (
    Command,
    ControlError,
    Gains,
    Limits,
    RefState,
    frenet_law,
    get_law,
    paper_law,
    saturate,
    select_frame,
)
from conga.geometry import Pose2D
from conga.kinds import KINDS, LAIKAGO, MIXED_GAINS, TURTLEBOT3, default_gains, line_speed_limit_mps

G = TURTLEBOT3.gains
TURTLEBOT3_LIMITS = TURTLEBOT3.limits
WIDE = Limits(u_max_mps=100.0, omega_max_radps=100.0)


def test_table_ii_gains() -> None:
    assert TURTLEBOT3.gains == Gains(lambda1=4.5, lambda2=7.5, lambda3=2.5)
    assert LAIKAGO.gains == Gains(lambda1=4.5, lambda2=1.5, lambda3=2.5)
    assert Gains(lambda1=5.0, lambda2=1.0, lambda3=1.5) == MIXED_GAINS


def test_kind_registry_defaults() -> None:
    assert set(KINDS) == {"turtlebot3", "laikago"}
    assert default_gains("laikago", ["laikago", "laikago"]) == LAIKAGO.gains
    assert default_gains("laikago", ["turtlebot3", "laikago"]) == MIXED_GAINS
    # A mixed line goes no faster than its slowest robot; a Laikago line has its own limit.
    assert line_speed_limit_mps(["laikago", "turtlebot3"]) == TURTLEBOT3.limits.u_max_mps == 0.22
    assert line_speed_limit_mps(["laikago"]) == LAIKAGO.limits.u_max_mps == 1.0
    assert TURTLEBOT3.settle.pos_m == 0.02 and LAIKAGO.settle.pos_m == 0.05


def test_paper_law_is_the_printed_formula() -> None:
    pose = Pose2D(x_m=1.02, y_m=-0.03, theta_rad=0.35)
    ref = RefState(x_m=1.0, y_m=0.0, theta_rad=0.3, u_mps=0.18, omega_radps=0.05)
    out = paper_law(pose, ref, G, WIDE)
    e1, e2, e3 = 0.02, -0.03, 0.05
    u = (0.18 * math.cos(0.3) - 2.5 * e1) / math.cos(0.3 + e3)
    w = 0.05 - 7.5 * e3 - 4.5 * e2
    assert out.requested.u_mps == pytest.approx(u, abs=1e-12)
    assert out.requested.omega_radps == pytest.approx(w, abs=1e-12)
    assert (out.e1, out.e2, out.e3) == pytest.approx((e1, e2, e3), abs=1e-12)


def test_paper_law_in_rotated_frame_rotates_errors() -> None:
    pose = Pose2D(x_m=0.0, y_m=1.01, theta_rad=math.pi / 2)
    ref = RefState(x_m=0.0, y_m=1.0, theta_rad=math.pi / 2, u_mps=0.18, omega_radps=0.0)
    out = paper_law(pose, ref, G, WIDE, frame_rad=math.pi / 2)
    # In the frame rotated by 90 deg the robot is 1 cm ahead along the frame's x axis.
    assert out.e1 == pytest.approx(0.01)
    assert out.e2 == pytest.approx(0.0, abs=1e-12)
    assert out.requested.u_mps == pytest.approx(0.18 - 2.5 * 0.01)


def test_paper_law_without_frame_change_is_singular_at_90_degrees() -> None:
    ref = RefState(x_m=0.0, y_m=0.0, theta_rad=math.pi / 2 - 1e-3, u_mps=0.18, omega_radps=0.0)
    pose = Pose2D(x_m=0.01, y_m=0.0, theta_rad=math.pi / 2 + 0.002)
    bad = paper_law(pose, ref, G, TURTLEBOT3_LIMITS, frame_rad=0.0)
    assert abs(bad.requested.u_mps) > 10.0 and bad.saturated
    frame = select_frame(ref.theta_rad, 0.0)
    good = paper_law(pose, ref, G, TURTLEBOT3_LIMITS, frame_rad=frame)
    assert abs(good.requested.u_mps - 0.18) < 0.05 and not good.saturated


@given(
    th=st.floats(-math.pi, math.pi),
    e=st.tuples(*(st.floats(-0.02, 0.02) for _ in range(3))),
)
def test_frenet_matches_paper_linearisation_at_heading_zero(
    th: float, e: tuple[float, float, float]
) -> None:
    # At reference heading 0 the two laws agree to first order in the errors.
    ref = RefState(x_m=0.0, y_m=0.0, theta_rad=0.0, u_mps=0.18, omega_radps=0.1)
    pose = Pose2D(x_m=e[0], y_m=e[1], theta_rad=e[2])
    a = paper_law(pose, ref, G, WIDE)
    b = frenet_law(pose, ref, G, WIDE)
    assert a.requested.u_mps == pytest.approx(b.requested.u_mps, abs=2e-3)
    assert a.requested.omega_radps == pytest.approx(b.requested.omega_radps, abs=2e-3)
    del th


@given(th=st.floats(-10.0, 10.0))
def test_frenet_is_frame_invariant(th: float) -> None:
    # Rotating the whole scene changes nothing: no singular heading.
    c, s = math.cos(th), math.sin(th)
    ref = RefState(x_m=0.0, y_m=0.0, theta_rad=th, u_mps=0.18, omega_radps=0.1)
    pose = Pose2D(x_m=0.01 * c - 0.02 * s, y_m=0.01 * s + 0.02 * c, theta_rad=th + 0.03)
    out = frenet_law(pose, ref, G, WIDE)
    assert out.e1 == pytest.approx(0.01) and out.e2 == pytest.approx(0.02)
    assert out.requested.u_mps == pytest.approx(0.18 * math.cos(0.03) - 2.5 * 0.01)
    assert out.requested.omega_radps == pytest.approx(0.1 - 7.5 * math.sin(0.03) - 4.5 * 0.02)


@given(th=st.floats(-20.0, 20.0), current=st.integers(-8, 8))
def test_select_frame_keeps_heading_away_from_90(th: float, current: int) -> None:
    frame = select_frame(th, current * math.pi / 4)
    working = (th - frame + math.pi) % (2 * math.pi) - math.pi
    assert abs(working) <= math.pi / 3 + 1e-9
    assert abs(frame / (math.pi / 4) - round(frame / (math.pi / 4))) < 1e-9


def test_select_frame_hysteresis_and_wrap() -> None:
    assert select_frame(0.9, 0.0) == 0.0  # 51 deg < 60 deg: keep the frame
    assert select_frame(1.1, 0.0) == pytest.approx(math.pi / 4)
    # Crossing +-180 deg keeps working (the paper's code broke at the first crossing).
    f = select_frame(math.pi - 0.01, math.pi)
    assert abs(((math.pi - 0.01 - f) + math.pi) % (2 * math.pi) - math.pi) < 0.1
    assert select_frame(-math.pi + 0.01, f) == f
    with pytest.raises(ControlError):
        select_frame(0.0, 0.0, step_rad=1.0, switch_rad=0.5)


@given(u=st.floats(-5, 5), w=st.floats(-20, 20))
@settings(max_examples=300)
def test_saturation_respects_limits_and_keeps_curvature(u: float, w: float) -> None:
    sent, clipped = saturate(Command(u_mps=u, omega_radps=w), TURTLEBOT3_LIMITS)
    assert abs(sent.u_mps) <= 0.22 + 1e-12
    assert abs(sent.omega_radps) <= 2.84 + 1e-12
    assert abs(sent.u_mps) + abs(sent.omega_radps) * 0.08 <= 0.22 + 1e-12  # each wheel <= 0.22 m/s
    if abs(u) > 1e-6 and abs(sent.u_mps) > 1e-9:
        assert sent.omega_radps / sent.u_mps == pytest.approx(w / u, rel=1e-9, abs=1e-9)
    if not clipped:
        assert (sent.u_mps, sent.omega_radps) == (u, w)


def test_saturation_of_non_finite_is_a_stop() -> None:
    sent, clipped = saturate(Command(u_mps=math.nan, omega_radps=0.0), TURTLEBOT3_LIMITS)
    assert (sent.u_mps, sent.omega_radps, clipped) == (0.0, 0.0, True)


def test_no_reverse_limit() -> None:
    lim = Limits(u_max_mps=0.5, omega_max_radps=1.0, allow_reverse=False)
    sent, _ = saturate(Command(u_mps=-0.3, omega_radps=0.2), lim)
    assert sent.u_mps == 0.0 and sent.omega_radps == pytest.approx(0.2)


def test_bad_inputs_raise_named_error() -> None:
    with pytest.raises(ControlError, match="lambda2"):
        Gains(lambda1=1.0, lambda2=-1.0, lambda3=1.0)
    with pytest.raises(ControlError, match="u_max_mps"):
        Limits(u_max_mps=0.0, omega_max_radps=1.0)
    with pytest.raises(ControlError, match="known: frenet, paper"):
        get_law("pid")
