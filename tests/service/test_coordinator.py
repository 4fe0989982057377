"""Coordinator: the zenoh-free core (references, teleop timing, estop, path upkeep, drops) and one
small round trip over real Zenoh sessions on loopback.

The core computes on localisation frames: each test frame carries every robot's body (a
``BodyPose``), and ``on_frame`` answers with one References message for the whole line.
"""

from __future__ import annotations

import itertools
import math
import queue
import time
from collections.abc import Callable, Iterable
from dataclasses import replace
from pathlib import Path as FsPath

import msgspec
import numpy as np
import pytest

from conga import entities, events, keys
from conga.coordinator import CoordinatorCore, FrameOutput
from conga.messages import (
    BodyPose,
    Frame,
    Odometry,
    PathMessage,
    References,
    RobotRef,
    RobotState,
    Role,
    Roster,
    TeleopCommand,
    TeleopKind,
)
from conga.path import Path
from conga.pose_filter import FilterConfig
from conga.scenario import Scenario, parse
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session
from services.coordinator.loop import CoordinatorLoop
from services.telemetry import Telemetry, read_recording

IDS = ("tb0", "tb1", "tb2", "tb3")
SPACING_M = 1.0
V_CMD_MPS = 0.18
DT_NS = 8_333_333  # 120 Hz
S_LEADER0_M = 4.0  # initial_path: (robots - 1) * spacing + 1 m of straight behind the start
FLEET = "coordtest"
SOURCE = "testmocap"
FRAME_EPOCH = 7


def scenario(**fleet: object) -> Scenario:
    return parse(
        {
            "fleet": {"spacing_m": SPACING_M, "speed_mps": V_CMD_MPS, **fleet},
            "robots": [{"id": rid} for rid in IDS],
            "path": {"goal_m": 2.0, "bend_m": 1.0},
        },
        name="coordinator_test",
    )


def new_core(**fleet: object) -> CoordinatorCore:
    return CoordinatorCore.from_scenario(scenario(**fleet))


def frame(
    k: int, bodies: Iterable[BodyPose] = (), *, dt_ns: int = DT_NS, wall_ns: int = 0
) -> Frame:
    """Localisation frame k: measured at k * dt, published at once."""
    stamp = k * dt_ns
    return Frame(
        seq=k,
        stamp_ns=stamp,
        source=SOURCE,
        epoch=FRAME_EPOCH,
        frame=k,
        sent_ns=stamp,
        wall_ns=wall_ns,
        bodies=tuple(bodies),
    )


_TELEOP_SEQ = itertools.count(1)


def teleop(
    kind: TeleopKind, value: float = 0.0, *, due_ns: int, seq: int | None = None
) -> TeleopCommand:
    seq = next(_TELEOP_SEQ) if seq is None else seq
    return TeleopCommand(seq=seq, stamp_ns=due_ns, kind=kind, value=value, source="test")


def body_at(core: CoordinatorCore, rid: str, s_m: float) -> BodyPose:
    p = core.path.evaluate(s_m)
    return BodyPose(rid, float(p.x_m), float(p.y_m), float(p.theta_rad), True)


def bodies_on_references(core: CoordinatorCore) -> list[BodyPose]:
    """Every robot tracked perfectly: it stands on its last reference."""
    s_ref = core.s_reference_m
    p = core.path.evaluate(list(s_ref.values()))  # one evaluation for the whole line
    return [
        BodyPose(rid, float(p.x_m[i]), float(p.y_m[i]), float(p.theta_rad[i]), True)
        for i, rid in enumerate(s_ref)
    ]


def step_on_references(core: CoordinatorCore, k: int, dt_ns: int = DT_NS) -> FrameOutput:
    """Frame k, with every robot standing on its last reference when it is measured."""
    out = core.on_frame(frame(k, bodies_on_references(core), dt_ns=dt_ns))
    assert out.references.frame == k
    return out


def by_id(out: FrameOutput) -> dict[str, RobotRef]:
    return {r.robot_id: r for r in out.references.refs}


def applied(out: FrameOutput) -> list[tuple[str, float]]:
    """(kind, value) of the teleop commands this frame applied (not rejected)."""
    got = []
    for e in out.events:
        if e.category != events.TELEOP:
            continue
        cmd = events.parse_teleop(e.text)
        assert cmd is not None
        if cmd.rejected is None:
            got.append((cmd.kind, cmd.value))
    return got


# --- references ----------------------------------------------------------------------------------


def test_references_before_first_poses_are_the_initial_intervals() -> None:
    core = new_core()
    out = core.on_frame(frame(0))  # a frame in which nobody is tracked yet
    refs = by_id(out)
    assert [refs[rid].s_m for rid in IDS[1:]] == pytest.approx([3.0, 2.0, 1.0], abs=1e-12)
    # the first frame has no interval behind it: the leader's reference has not moved yet
    assert refs["tb0"].s_m == pytest.approx(S_LEADER0_M, abs=1e-5)
    # nobody was measured in that frame: every reference says so
    assert all(not r.measured.valid for r in out.references.refs)
    assert out.references.frame_wall_ns == 0
    # the next frame is 1/120 s later: the leader's reference advances V_cmd * dt
    step_on_references(core, 1)
    assert core.s_reference_m["tb0"] == pytest.approx(
        S_LEADER0_M + V_CMD_MPS * DT_NS * 1e-9, abs=1e-5
    )


def test_followers_are_spaced_behind_the_measured_leader() -> None:
    core = new_core()
    step_on_references(core, 6)  # the leader's reference stands at 4.0 after the first frame
    s_lead0 = core.s_reference_m["tb0"]
    # The leader is 0.2 m ahead of its start; followers are off their places by up to 0.25 m.
    measured = {"tb0": 4.2, "tb1": 3.25, "tb2": 2.1, "tb3": 1.3}
    bodies = [body_at(core, rid, s_m) for rid, s_m in measured.items()]
    out = core.on_frame(frame(7, bodies, wall_ns=1_000_000_123))
    msg = out.references
    assert (msg.stamp_ns, msg.frame, msg.frame_source, msg.frame_epoch) == (
        7 * DT_NS,
        7,
        SOURCE,
        FRAME_EPOCH,
    )
    assert (msg.frame_sent_ns, msg.frame_wall_ns, msg.epoch) == (7 * DT_NS, 1_000_000_123, 0)
    assert (msg.v_cmd_mps, msg.v_line_mps, msg.estop) == (V_CMD_MPS, V_CMD_MPS, False)
    refs = by_id(out)
    assert list(refs) == list(IDS)
    for i, rid in enumerate(IDS):
        ref = refs[rid]
        assert ref.index == i and ref.measured == bodies[i]  # the pose it was computed from
        assert ref.role is (Role.LEADER if i == 0 else Role.FOLLOWER)
        assert out.s_measured_m[rid] == pytest.approx(measured[rid], abs=1e-9)
        # The reference is a point of the path at its s, heading along it.
        xy = core.path.position(ref.s_m)
        assert (ref.x_m, ref.y_m) == pytest.approx((xy[0], xy[1]), abs=1e-12)
    # Followers: measured leader s minus i * spacing (not their own measured s).
    for i, rid in enumerate(IDS[1:], start=1):
        assert refs[rid].s_m == pytest.approx(4.2 - i * SPACING_M, abs=1e-9)
    # Leader: its reference advances at V_cmd from where it was (the frame gap is 1 frame).
    assert refs["tb0"].s_m == pytest.approx(s_lead0 + V_CMD_MPS * DT_NS * 1e-9, abs=1e-9)
    assert out.gaps_m == pytest.approx({"tb1": 0.95, "tb2": 1.15, "tb3": 0.8}, abs=1e-9)


def test_reference_rate_uses_the_frame_gap() -> None:
    core = new_core()
    step_on_references(core, 0)
    s0 = core.s_reference_m["tb0"]
    step_on_references(core, 3)  # frames 1 and 2 never arrived: dt is 3 frame periods
    assert core.s_reference_m["tb0"] - s0 == pytest.approx(3 * V_CMD_MPS * DT_NS * 1e-9, abs=1e-9)


# --- teleop ----------------------------------------------------------------------------------------


def test_turn_is_applied_exactly_at_its_frame() -> None:
    core = new_core()
    assert core.on_teleop(teleop(TeleopKind.TURN, 0.3, due_ns=10 * DT_NS)) is None
    paths = {}
    for k in range(10):
        out = step_on_references(core, k)
        assert not applied(out)
        paths[k] = core.path
    assert all(p is paths[0] for p in paths.values())  # nothing changed before frame 10
    old = core.path
    s_from = core.s_reference_m["tb0"]  # the leader's reference when frame 10 starts
    out = step_on_references(core, 10)
    assert applied(out) == [("turn", 0.3)]
    assert out.path_changed and out.path is not None and out.path.path_id == core.path_id == 1
    new = core.path
    # The driven part, behind the leader's reference, is bit-identical; the joint itself is read
    # from the new segment (its start point equals the old one to rounding).
    s = np.linspace(new.s_start_m, s_from, 2001, endpoint=False)
    assert np.array_equal(new.position(s), old.position(s))
    assert np.array_equal(new.heading(s), old.heading(s))
    assert new.position(s_from) == pytest.approx(old.position(s_from), abs=1e-12)
    assert float(new.heading(s_from)) == pytest.approx(float(old.heading(s_from)), abs=1e-12)
    # ... and the new head turns by 0.3 rad, goal_m ahead of the joint.
    assert new.s_end_m == pytest.approx(s_from + 2.0, abs=1e-6)
    assert float(new.heading(new.s_end_m)) == pytest.approx(0.3, abs=1e-9)
    # The message rebuilds the same path on the other side.
    decoded = PathMessage.decode(out.path.encode())
    rebuilt = Path.from_dicts([seg.to_dict() for seg in decoded.segments])
    s_all = np.linspace(new.s_start_m, new.s_end_m, 3001)
    assert np.array_equal(rebuilt.position(s_all), new.position(s_all))
    assert (decoded.s_start_m, decoded.s_end_m) == (new.s_start_m, new.s_end_m)
    assert len(decoded.samples_xy) >= 2
    # Later frames: no second application.
    for k in range(11, 20):
        out = step_on_references(core, k)
        assert not out.path_changed and not out.events


def test_commands_apply_at_first_frame_at_or_after_their_stamp_in_arrival_order() -> None:
    core = new_core()
    core.on_teleop(teleop(TeleopKind.SPEED, 0.05, due_ns=8 * DT_NS))
    core.on_teleop(teleop(TeleopKind.SPEED, 0.10, due_ns=3 * DT_NS + DT_NS // 2))  # between frames
    core.on_teleop(teleop(TeleopKind.SPEED, 0.12, due_ns=4 * DT_NS))
    v = {}
    done = {}
    for k in range(10):
        out = step_on_references(core, k)
        v[k] = out.v_cmd_mps
        done[k] = applied(out)
    # 3.5 frames -> frame 4; the later-stamped first command does not block them; same-frame
    # commands apply in arrival order (0.10 then 0.12).
    assert done[4] == [("speed", 0.1), ("speed", 0.12)]
    assert done[8] == [("speed", 0.05)]
    assert [v[k] for k in range(10)] == [0.18] * 4 + [0.12] * 4 + [0.05] * 2
    assert core.pending_teleop == 0


def test_speed_changes_v_cmd_and_the_leader_rate() -> None:
    core = new_core()
    core.on_teleop(teleop(TeleopKind.SPEED, 0.1, due_ns=5 * DT_NS))
    s_prev = None
    for k in range(12):
        out = step_on_references(core, k)
        s_lead = by_id(out)["tb0"].s_m
        if s_prev is not None:
            expected = (0.1 if k >= 5 else V_CMD_MPS) * DT_NS * 1e-9
            assert s_lead - s_prev == pytest.approx(expected, abs=1e-9)
        s_prev = s_lead
    assert out.v_cmd_mps == 0.1 and out.references.v_cmd_mps == 0.1


def test_stop_and_resume_restores_the_last_speed() -> None:
    core = new_core()
    for kind, value, k in [
        (TeleopKind.STOP, 0.0, 5),
        (TeleopKind.SPEED, 0.15, 8),  # while stopped: remembered, not driven
        (TeleopKind.RESUME, 0.0, 12),
    ]:
        core.on_teleop(teleop(kind, value, due_ns=k * DT_NS))
    v, step = {}, {}
    s_prev = core.s_reference_m["tb0"]
    for k in range(16):
        out = step_on_references(core, k)
        v[k] = out.v_cmd_mps
        step[k] = by_id(out)["tb0"].s_m - s_prev
        s_prev = by_id(out)["tb0"].s_m
    assert [v[k] for k in range(16)] == [0.18] * 5 + [0.0] * 7 + [0.15] * 4
    assert all(step[k] == 0.0 for k in range(5, 12))  # the leader's reference stands still
    assert step[12] == pytest.approx(0.15 * DT_NS * 1e-9, abs=1e-12)
    assert core.stopped is False


def test_estop_holds_every_reference_until_release() -> None:
    core = new_core()
    core.on_teleop(teleop(TeleopKind.ESTOP, due_ns=5 * DT_NS))
    core.on_teleop(teleop(TeleopKind.RELEASE, due_ns=20 * DT_NS))
    rosters: dict[int, Roster] = {}
    for k in range(30):
        # Robots brake a little after the estop: they are measured 1 cm past their references.
        past = 0.01 if 5 <= k < 8 else 0.0
        bodies = [body_at(core, rid, s_m + past) for rid, s_m in core.s_reference_m.items()]
        out = core.on_frame(frame(k, bodies))
        if out.roster is not None:
            rosters[k] = out.roster
        held = 5 <= k < 20
        assert out.references.estop is held and core.estopped is held
        for ref in out.references.refs:
            if held:
                assert ref.role is Role.HOLD
                assert (ref.u_mps, ref.omega_radps) == (0.0, 0.0)
                assert ref.s_m == pytest.approx(out.s_measured_m[ref.robot_id], abs=1e-12)
            else:
                assert ref.role is (Role.LEADER if ref.index == 0 else Role.FOLLOWER)
        if k == 20:  # after release: no jump, the leader moves on from where it stands
            lead = by_id(out)["tb0"]
            assert lead.s_m - out.s_measured_m["tb0"] == pytest.approx(
                V_CMD_MPS * DT_NS * 1e-9, abs=1e-9
            )
            followers = out.references.refs[1:]
            assert all(abs(r.s_m - out.s_measured_m[r.robot_id]) < 1e-3 for r in followers)
            # The followers' reference speed starts from rest, not from the pre-estop speed.
            assert all(0.0 <= r.u_mps < 0.02 for r in followers)
    assert set(rosters) == {0, 5, 20}  # start, estop, release (the 1 s republish is later)
    assert set(rosters[5].states.values()) == {RobotState.HOLD}
    assert rosters[20].states == {
        "tb0": RobotState.LEADER,
        **{rid: RobotState.FOLLOWER for rid in IDS[1:]},
    }
    assert rosters[20].order == IDS and rosters[20].leader == "tb0"


def test_turn_that_cannot_be_planned_is_counted_and_ignored() -> None:
    # A turn beyond (-pi, pi) is not even a message any more (the schema refuses it) ...
    with pytest.raises(ValueError, match="within ±π"):
        teleop(TeleopKind.TURN, 3.5, due_ns=0)
    # ... so take one the re-planner refuses: the barycentric method needs |turn| < pi/2.
    sc = parse(
        {
            "fleet": {"spacing_m": SPACING_M, "speed_mps": V_CMD_MPS},
            "robots": [{"id": rid} for rid in IDS],
            "path": {"goal_m": 2.0, "bend_m": 1.0, "replan": "barycentric"},
        },
        name="barycentric",
    )
    core = CoordinatorCore.from_scenario(sc)
    core.on_teleop(teleop(TeleopKind.TURN, 2.0, due_ns=2 * DT_NS))
    before = core.path
    texts = []
    for k in range(4):
        out = step_on_references(core, k)
        texts += [e.text for e in out.events if e.category == events.TELEOP]
        assert not out.path_changed or k == 0
    assert core.path is before and core.path_id == 0
    assert core.dropped == {"replan_failed": 1}
    (text,) = texts  # the event says it was rejected, and why
    cmd = events.parse_teleop(text)
    assert cmd is not None and cmd.kind == "turn" and cmd.rejected is not None
    assert "barycentric" in cmd.rejected


# --- path upkeep over a long run -----------------------------------------------------------------


def test_path_kept_ahead_and_pruned_behind_over_60_s() -> None:
    dt_ns = 100_000_000  # 10 Hz: the upkeep does not depend on the rate, the test time does
    core = new_core()
    # Offered 1 s before they are due, as a script sends them (one stamped more than 10 s ahead
    # of the frame clock is dropped: "teleop_ahead").
    turns = {10.0: 0.3, 25.0: -0.5, 40.0: 0.4}
    path_stamps, roster_stamps, path_ids = [], [], set()
    max_segments = 0
    frames = 601  # 0 .. 60 s
    for k in range(frames):
        for t_s, turn in turns.items():
            if k == round((t_s - 1.0) * 1e9 / dt_ns):
                assert (
                    core.on_teleop(teleop(TeleopKind.TURN, turn, due_ns=round(t_s * 1e9))) is None
                )
        out = step_on_references(core, k, dt_ns)
        path, refs = core.path, by_id(out)  # the path this frame's references were computed on
        if out.path is not None:
            path_stamps.append(out.stamp_ns)
            path_ids.add(out.path.path_id)
            assert (out.path.s_start_m, out.path.s_end_m) == (path.s_start_m, path.s_end_m)
            assert out.references.path_id == out.path.path_id
        if out.roster is not None:
            roster_stamps.append(out.stamp_ns)
        core.after_frame()  # as the service does once the frame's references are out
        path = core.path  # ... the path the next frame starts from
        tail_s = min(min(out.s_measured_m.values()), min(r.s_m for r in refs.values()))
        assert path.s_end_m - refs["tb0"].s_m >= 1.0
        assert path.segments[0].s1_m > tail_s - 2.0  # nothing kept that ends 2 m behind the tail
        assert path.s_start_m <= tail_s - 2.0 or path.s_start_m == 0.0  # ... nor more pruned
        max_segments = max(max_segments, len(path.segments))
    lead_s = core.s_reference_m["tb0"]
    # Every robot stood on its reference, so the leader's reference ran at V_cmd all along (from
    # the first frame: there is no interval before it).
    assert lead_s == pytest.approx(S_LEADER0_M + V_CMD_MPS * (frames - 1) * dt_ns * 1e-9, abs=1e-5)
    assert core.path.s_start_m > 5.0  # the start-up straight (s 0..6 m) was pruned
    assert max_segments <= 10
    assert core.path_id == len(path_ids) - 1 >= 3 + 4  # three turns and straight extensions
    for stamps in (path_stamps, roster_stamps):
        assert max(np.diff(stamps)) <= 1_000_000_000  # republished at least every 1 s
        assert len(stamps) >= 60
    # The line really turned: the leader heads 0.3 - 0.5 + 0.4 = 0.2 rad at the end.
    assert float(core.path.heading(lead_s)) == pytest.approx(0.2, abs=1e-6)


def test_after_frame_does_the_next_frames_path_work_with_the_same_numbers() -> None:
    """A turn due at the next frame is re-planned in after_frame (the gap after this frame's
    references), road kept ahead and pruned there: the references of every frame are the same as
    a core's that does it all at the start of each frame (no after_frame calls), and the path a
    frame's references were computed on is the one announced with them."""
    eager, lazy = new_core(), new_core()
    dt_ns = 100_000_000
    turns = {3.0: 0.4, 3.05: -0.2, 7.0: -0.6}  # the second one between two frames
    replans = 0
    for k in range(121):
        for core in (eager, lazy):
            for t_s, turn in turns.items():
                if k == round((t_s - 1.0) * 1e9 / dt_ns):
                    core.on_teleop(teleop(TeleopKind.TURN, turn, due_ns=round(t_s * 1e9)))
        bodies = list(bodies_on_references(eager))  # the same frame for both
        a = eager.on_frame(frame(k, bodies, dt_ns=dt_ns))
        b = lazy.on_frame(frame(k, bodies, dt_ns=dt_ns))
        assert a.references == b.references
        assert applied(a) == applied(b)
        assert a.references.path_id == eager.path_id
        before = eager.path
        eager.after_frame()
        eager.after_frame()  # a second call before the next frame does nothing
        if eager.path is not before:
            replans += 1
            assert eager.path_id == a.references.path_id  # announced with the next frame
            # The path the references ran on is kept up to the leader's reference (a truncated
            # segment's end is re-tabled: 1e-16 m).
            s_lead = by_id(a)["tb0"].s_m
            s = np.linspace(max(before.s_start_m, eager.path.s_start_m), s_lead, 50)
            np.testing.assert_allclose(eager.path.position(s), before.position(s), atol=1e-12)
    assert replans >= 3  # the three turns (3.05 s due between two frames: re-planned at 3.0 s)
    assert eager.path_id == lazy.path_id
    assert eager.s_reference_m == lazy.s_reference_m
    heading = float(eager.path.heading(eager.s_reference_m["tb0"]))
    assert heading == float(lazy.path.heading(lazy.s_reference_m["tb0"])) < -0.3  # it turned


# --- drops -----------------------------------------------------------------------------------------


def test_unknown_lost_out_of_site_and_old_bodies_are_dropped_and_counted() -> None:
    core, clean = new_core(), new_core()
    placed = {rid: s_m + 0.1 for rid, s_m in core.s_reference_m.items()}
    bodies = [body_at(core, rid, s_m) for rid, s_m in placed.items()]
    stranger = BodyPose("zz", 3.0, 0.0, 0.0, True)
    out, ref = core.on_frame(frame(5, [*bodies, stranger])), clean.on_frame(frame(5, bodies))
    assert out.references == ref.references  # the stranger's body changed nothing
    # tb3 lost by the localisation (valid False), then seen outside the site: neither is a
    # measurement, so the line goes on as if tb3 were simply not in those frames
    lost = BodyPose("tb3", 0.0, 0.0, 0.0, False)
    away = msgspec.structs.replace(bodies[3], x_m=500.0)  # the site is +-100 m by default
    for k, tb3 in ((6, lost), (7, away)):
        out = core.on_frame(frame(k, [*bodies[:3], tb3]))
        ref = clean.on_frame(frame(k, bodies[:3]))
        assert out.s_measured_m == ref.s_measured_m
        assert [r.s_m for r in out.references.refs] == [r.s_m for r in ref.references.refs]
    # a frame stamped before the last one: its bodies are older than those held (a replay)
    core.on_frame(frame(4, bodies[:1]))
    assert core.s_measured_m["tb0"] == pytest.approx(placed["tb0"], abs=1e-9)
    assert core.dropped == {"unknown_body": 1, "invalid_body": 1, "out_of_bounds": 1, "old_pose": 1}
    assert clean.dropped == {}


def test_replayed_teleop_commands_are_dropped_per_source() -> None:
    core, clean = new_core(), new_core()
    speed = teleop(TeleopKind.SPEED, 0.05, due_ns=2 * DT_NS, seq=100)
    stop = teleop(TeleopKind.STOP, due_ns=3 * DT_NS, seq=101)
    resume = teleop(TeleopKind.RESUME, due_ns=6 * DT_NS, seq=102)
    for c in (core, clean):
        assert c.on_teleop(speed) is None and c.on_teleop(stop) is None
        assert c.on_teleop(resume) is None
    # a replay of the stop (same seq) and an old one (lower seq) from the same source drop;
    # another source's numbering is its own
    assert core.on_teleop(stop) == "old_teleop"
    assert core.on_teleop(teleop(TeleopKind.STOP, due_ns=8 * DT_NS, seq=50)) == "old_teleop"
    other = TeleopCommand(
        seq=1, stamp_ns=9 * DT_NS, kind=TeleopKind.SPEED, value=0.05, source="keyboard"
    )
    assert core.on_teleop(other) is None and clean.on_teleop(other) is None
    for k in range(12):
        out, ref = core.on_frame(frame(k)), clean.on_frame(frame(k))
        assert out.references == ref.references and out.v_cmd_mps == ref.v_cmd_mps
    assert core.v_cmd_mps == 0.05  # the replayed stop at 8 frames did not stop the line
    assert core.dropped == {"old_teleop": 2}
    # an emergency stop is taken whatever its seq (the safe side of a replay)
    assert core.on_teleop(teleop(TeleopKind.ESTOP, due_ns=12 * DT_NS, seq=1)) is None
    assert core.on_frame(frame(12)).references.estop and core.estopped


def _uwb_run(*, profile: str, seconds: float = 6.0) -> np.ndarray:
    """Robots exactly on their references, measured with UWB noise (sigma 0.1 m) and exact
    odometry; the follower tb1's reference s per frame."""
    data = {
        "fleet": {"spacing_m": SPACING_M, "speed_mps": V_CMD_MPS},
        "robots": [{"id": rid} for rid in IDS],
        "mocap": {"profile": "uwb"},
    }
    core = CoordinatorCore.from_scenario(parse(data, name="uwb"))
    if profile == "raw":  # the same run with the optical filter: poses projected as they come
        core = CoordinatorCore.from_scenario(
            parse(data, name="uwb"), replace(core.cfg, pose_filter=FilterConfig())
        )
    assert core.cfg.filters_poses == (profile == "filtered")
    rng = np.random.default_rng(5)
    s_tb1 = []
    for k in range(round(seconds / (DT_NS * 1e-9))):
        s_ref = core.s_reference_m
        p = core.path.evaluate(list(s_ref.values()))
        bodies = []
        for i, rid in enumerate(s_ref):
            truth = (float(p.x_m[i]), float(p.y_m[i]), float(p.theta_rad[i]))
            assert core.on_odometry(
                Odometry(seq=k, stamp_ns=k * DT_NS, robot_id=rid, epoch=1, x_m=truth[0],
                         y_m=truth[1], theta_rad=truth[2], v_mps=0.0, omega_radps=0.0)
            )  # fmt: skip
            noisy = (truth[0] + rng.normal(0, 0.1), truth[1] + rng.normal(0, 0.1), truth[2])
            bodies.append(BodyPose(rid, *noisy, True))
        out = core.on_frame(frame(k, bodies))
        s_tb1.append(by_id(out)["tb1"].s_m)
    assert core.dropped == {}
    return np.array(s_tb1)


def test_uwb_poses_are_filtered_with_odometry_before_they_move_the_references() -> None:
    # the follower's reference advances V_cmd * dt per frame; UWB noise on the leader's measured s
    # shakes it by centimetres per frame unless the coordinator filters like the agents do
    jitter = {}
    for profile in ("raw", "filtered"):
        steps = np.diff(_uwb_run(profile=profile)[240:])  # after 2 s
        jitter[profile] = float(np.std(steps))
    assert jitter["filtered"] < 0.05 * jitter["raw"]  # measured: 1.7 mm vs 141 mm per frame
    assert jitter["filtered"] < 0.003  # m per frame (V_cmd * dt = 1.5 mm)


def test_time_propagation_mode_is_passed_through() -> None:
    core = new_core(propagation="time")
    still = [body_at(core, rid, s_m) for rid, s_m in core.s_reference_m.items()]
    for k in range(11):  # nobody moves: time-parameterised references advance anyway
        out = core.on_frame(frame(k, still))
    for i, ref in enumerate(out.references.refs):
        assert ref.s_m == pytest.approx(S_LEADER0_M - i + 10 * V_CMD_MPS * DT_NS * 1e-9, abs=1e-5)


# --- over real zenoh -----------------------------------------------------------------------------


def _wait(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def test_frames_in_references_out_over_zenoh(tmp_path: FsPath) -> None:
    coord_port, test_port = free_ports(2)
    coord_bus = BusConfig(listen=(endpoint(coord_port),))
    test_bus = BusConfig(listen=(endpoint(test_port),), connect=(endpoint(coord_port),))
    rrd = tmp_path / "coordinator.rrd"
    telemetry = Telemetry(run_id="coord-test", process="coordinator", rrd_path=rrd)
    refs: queue.Queue[References] = queue.Queue()
    alive: list[str] = []
    with open_session(coord_bus) as coord_session, open_session(test_bus) as test:
        sub = test.declare_subscriber(
            keys.references(FLEET), lambda s: refs.put(References.decode(s.payload.to_bytes()))
        )
        token_sub = test.liveliness().declare_subscriber(
            keys.coordinator_alive(FLEET), lambda s: alive.append(str(s.kind)), history=True
        )
        core = CoordinatorCore.from_scenario(scenario())
        loop = CoordinatorLoop(
            core=core,
            session=coord_session,
            telemetry=telemetry,
            fleet=FLEET,
            query=lambda *_: {},  # no agents to ask
        )
        loop.start()
        try:
            frame_pub = test.declare_publisher(keys.frames(FLEET))
            _wait(lambda: frame_pub.matching_status.matching, 10.0, "the frame subscriber")
            _wait(lambda: bool(alive), 10.0, "the coordinator's liveliness token")
            frame_pub.put(b"\x93not a message")
            got: References | None = None
            placed: dict[str, float] = {}
            sent: Frame | None = None
            for k in range(20):  # retried with fresh frames until the reference route is up
                placed = {rid: s_m + 0.05 for rid, s_m in core.s_reference_m.items()}
                stranger = BodyPose("zz", 3.0, 0.0, 0.0, True)
                bodies = [body_at(core, rid, s_m) for rid, s_m in placed.items()]
                sent = frame(k, [*bodies, stranger], wall_ns=time.time_ns())
                frame_pub.put(sent.encode())
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline and got is None:
                    loop.step(0.02)
                    while not refs.empty():
                        msg = refs.get_nowait()
                        if msg.frame == k:
                            got = msg
                if got is not None:
                    break
            assert got is not None and sent is not None
            assert (got.stamp_ns, got.frame_source, got.frame_epoch) == (
                k * DT_NS,
                SOURCE,
                FRAME_EPOCH,
            )
            assert got.frame_wall_ns == sent.wall_ns and got.frame_sent_ns == sent.sent_ns
            assert [(r.robot_id, r.index) for r in got.refs] == [
                (rid, i) for i, rid in enumerate(IDS)
            ]
            assert all(r.measured == sent.body(r.robot_id) for r in got.refs)
            # every frame taken so far carried the stranger's body: each was counted
            before_burst = loop.frames_processed
            counts = loop.problem_counts()
            assert counts["decode"] == 1 and counts["unknown_body"] == before_burst >= 1
            # A burst of frames: one References message per frame, in order, each naming its
            # frame and carrying that frame's wall stamp.
            burst = range(k + 1, k + 11)
            burst_wall = {j: 10_000 * j for j in burst}
            bodies = [body_at(core, rid, s_m) for rid, s_m in placed.items()]
            for j in burst:
                frame_pub.put(frame(j, bodies, wall_ns=burst_wall[j]).encode())
            seen: list[tuple[int, int]] = []
            last: References | None = None
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and len(seen) < len(burst):
                loop.step(0.02)
                while not refs.empty():
                    last = refs.get_nowait()
                    seen.append((last.frame, last.frame_wall_ns))
                    assert [r.robot_id for r in last.refs] == list(IDS)
            assert seen == [(j, burst_wall[j]) for j in burst]
            assert loop.frames_processed == before_burst + len(burst)
        finally:
            loop.close()
            sub.undeclare()
            token_sub.undeclare()
    telemetry.close()
    assert last is not None
    rec = read_recording(rrd)
    assert entities.PATH in rec.entities
    _, v_cmd = rec.series(entities.V_CMD)
    assert len(v_cmd) == loop.frames_processed and np.all(v_cmd == V_CMD_MPS)
    _, s_ref = rec.series(entities.robot_series("tb1", "reference", "s"))
    assert last.frame == burst[-1]
    tb1 = last.of("tb1")
    assert tb1 is not None and s_ref[-1] == pytest.approx(tb1.s_m, abs=1e-12)
    _, gap = rec.series(entities.spacing("tb1"))
    assert gap[-1] == pytest.approx(placed["tb0"] - placed["tb1"], abs=1e-9)
    assert math.isfinite(rec.series(entities.s_measured("tb3"))[1][-1])
    assert any(e[1] == entities.event(events.ROSTER) for e in rec.text_events())
