from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from conga.path import Path
from conga.propagation import (
    PropagationConfig,
    PropagationError,
    initial_state,
    propagate,
    reorder,
)

IDS = ("a", "b", "c", "d")
DT = 0.01
CFG = PropagationConfig(spacing_m=1.0)
# A left-turning arc: signed curvature +0.5 everywhere.
ARC = Path.from_waypoints(
    [[2 * np.cos(a), 2 * np.sin(a)] for a in np.linspace(-np.pi / 2, np.pi, 60)]
)


def step(state, s_meas, v=0.18, cfg=CFG, path=ARC):  # type: ignore[no-untyped-def]
    return propagate(
        state, path, dict(zip(state.order, s_meas, strict=True)), v_cmd_mps=v, dt_s=DT, cfg=cfg
    )


def test_initial_configuration_is_fixed_arc_length_intervals() -> None:
    st0 = initial_state(IDS, 5.0, CFG)
    assert st0.s_ref_m == (5.0, 4.0, 3.0, 2.0)


def test_followers_follow_measured_leader_not_time() -> None:
    st0 = initial_state(IDS, 5.0, CFG)
    meas = [5.0, 4.0, 3.0, 2.0]
    state, refs = step(st0, meas)
    assert refs[0].s_m == pytest.approx(5.0 + 0.18 * DT)  # leader's reference advances at V_cmd
    # The leader did not move: followers' references stay put.
    assert [r.s_m for r in refs[1:]] == pytest.approx([4.0, 3.0, 2.0])
    state, refs = step(state, [5.3, 4.3, 3.3, 2.3])  # the whole line moved 0.3 m
    assert [r.s_m for r in refs[1:]] == pytest.approx([4.3, 3.3, 2.3])


def test_anti_windup_caps_leader_reference() -> None:
    state = initial_state(IDS, 5.0, CFG)
    for _ in range(500):  # 5 s of a stalled leader
        state, refs = step(state, [5.0, 4.0, 3.0, 2.0])
    assert refs[0].s_m == pytest.approx(5.0 + CFG.lead_max_m)


def test_predecessor_guard() -> None:
    state = initial_state(IDS, 5.0, CFG)
    # b is stuck 0.5 m behind its place: c must not be sent closer than d_min behind b.
    state, refs = step(state, [5.0, 3.5, 3.0, 2.0])
    assert refs[2].s_m == pytest.approx(3.5 - CFG.guard_m - CFG.guard_margin_m)
    assert refs[2].guarded and not refs[1].guarded and not refs[3].guarded


def test_reference_speed_is_measured_leader_speed_and_signed_curvature() -> None:
    state = initial_state(IDS, 5.0, CFG)
    s_lead = 5.0
    for _ in range(300):  # the leader really drives at 0.1 m/s while V_cmd is 0.18
        s_lead += 0.1 * DT
        state, refs = step(state, [s_lead, s_lead - 1, s_lead - 2, s_lead - 3])
    for r in refs[1:]:
        assert r.u_mps == pytest.approx(0.1, abs=1e-3)  # not V_cmd
        assert r.kappa_per_m == pytest.approx(0.5, abs=0.02)  # left turn: positive
        assert r.omega_radps == pytest.approx(r.u_mps * r.kappa_per_m)
    # The leader lags its V_cmd reference, so anti-windup holds it lead_max ahead: rate = 0.1.
    assert refs[0].u_mps == pytest.approx(0.1)
    assert refs[0].s_m == pytest.approx(s_lead + CFG.lead_max_m)


def test_right_turn_has_negative_omega() -> None:
    mirrored = Path.from_waypoints(
        [[2 * np.cos(a), -2 * np.sin(a)] for a in np.linspace(-np.pi / 2, np.pi, 60)]
    )
    state = initial_state(IDS, 5.0, CFG)
    for k in range(100):
        s = 5.0 + 0.18 * DT * k
        state, refs = step(state, [s, s - 1, s - 2, s - 3], path=mirrored)
    assert all(r.omega_radps < 0 for r in refs[1:])


def test_time_baseline_ignores_measurements() -> None:
    cfg = PropagationConfig(spacing_m=1.0, mode="time")
    state = initial_state(IDS, 5.0, cfg)
    for _ in range(100):
        state, refs = step(state, [5.0, 4.0, 3.0, 2.0], cfg=cfg)
    assert [r.s_m for r in refs] == pytest.approx([5.18, 4.18, 3.18, 2.18])
    assert all(r.u_mps == pytest.approx(0.18) for r in refs)


def test_reorder_after_leader_loss_has_no_jump_and_slews_to_spacing() -> None:
    state = initial_state(IDS, 5.0, CFG)
    meas = {"a": 5.0, "b": 4.0, "c": 3.0, "d": 2.0}
    state, before = propagate(state, ARC, meas, v_cmd_mps=0.18, dt_s=DT, cfg=CFG)
    # Leader "a" is lost: b leads, the others keep their references, then close up at <= rate.
    state = reorder(state, ("b", "c", "d"), meas)
    state, after = propagate(state, ARC, meas, v_cmd_mps=0.18, dt_s=DT, cfg=CFG)
    old = {r.robot_id: r.s_m for r in before}
    for r in after:
        assert abs(r.s_m - old[r.robot_id]) <= 0.18 * DT + CFG.spacing_rate_mps * DT + 1e-9
    assert after[0].robot_id == "b" and after[0].index == 0


def test_a_follower_does_not_close_up_on_one_ahead_that_is_not_closing() -> None:
    # b left a 1 m gap behind the leader (a robot was lost) but may not close it yet (say it is in
    # a bend: its own offset target holds); c, 1 m behind b, must not close onto b meanwhile.
    meas = {"a": 5.0, "b": 3.0, "c": 2.0}
    state = reorder(initial_state(("x",), 9.0, CFG), ("a", "b", "c"), meas)  # from where they are
    assert state.offset_m == (0.0, 2.0, 3.0)
    for _ in range(100):
        state, _ = propagate(
            state, ARC, meas, v_cmd_mps=0.0, dt_s=DT, cfg=CFG, offset_targets_m={"b": 2.0}
        )
    assert state.offset_m == (0.0, 2.0, 3.0)
    for _ in range(100):  # b closes now: c follows it, a spacing behind
        state, _ = propagate(state, ARC, meas, v_cmd_mps=0.0, dt_s=DT, cfg=CFG)
    b, c = state.offset_m[1:]
    assert b == pytest.approx(2.0 - 100 * CFG.spacing_rate_mps * DT)
    assert c == pytest.approx(b + 1.0)


def test_a_capped_follower_keeps_its_offset_so_lifting_the_cap_is_no_jump() -> None:
    state = initial_state(IDS, 5.0, CFG)
    s_lead = 5.0
    for _ in range(200):  # 2 s: b is held at s=3.6 (an obstacle ahead) while the line moves on
        s_lead += 0.18 * DT
        meas = dict(zip(IDS, [s_lead, 3.6, 3.0, 2.0], strict=True))
        state, refs = propagate(
            state, ARC, meas, v_cmd_mps=0.18, dt_s=DT, cfg=CFG, caps_m={"b": 3.6}
        )
        assert refs[1].s_m == pytest.approx(3.6) and refs[1].guarded
    assert state.offset_m[1] == pytest.approx(s_lead - 3.6)  # the offset grew with the hold
    state, refs = propagate(state, ARC, meas, v_cmd_mps=0.18, dt_s=DT, cfg=CFG)
    assert refs[1].s_m - 3.6 <= CFG.spacing_rate_mps * DT + 1e-9  # it slews on, no jump


@given(
    s=st.lists(st.floats(0.0, 10.0), min_size=4, max_size=4),
    v=st.floats(0.0, 0.5),
)
def test_references_never_closer_than_guard_behind_measured_predecessor(
    s: list[float], v: float
) -> None:
    state = initial_state(IDS, 8.0, CFG)
    state, refs = step(state, s, v=v)
    for i in range(1, 4):
        assert refs[i].s_m <= max(s[i - 1] - CFG.guard_m, ARC.s_start_m) + 1e-9


def test_bad_input_raises_named_error() -> None:
    state = initial_state(IDS, 5.0, CFG)
    with pytest.raises(PropagationError, match="no measured s for robot 'd'"):
        propagate(state, ARC, {"a": 1.0, "b": 0.5, "c": 0.2}, v_cmd_mps=0.1, dt_s=DT, cfg=CFG)
    with pytest.raises(PropagationError, match="not finite"):
        step(state, [5.0, float("nan"), 3.0, 2.0])
    with pytest.raises(PropagationError, match="v_cmd_mps"):
        step(state, [5.0, 4.0, 3.0, 2.0], v=-1.0)
    with pytest.raises(PropagationError, match="d_min_m"):
        PropagationConfig(spacing_m=1.0, d_min_m=1.5)
    with pytest.raises(PropagationError, match="mode"):
        PropagationConfig(spacing_m=1.0, mode="clock")  # type: ignore[arg-type]
    with pytest.raises(PropagationError, match="duplicate"):
        initial_state(("a", "a"), 1.0, CFG)
