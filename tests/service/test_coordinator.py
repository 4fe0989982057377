"""Coordinator: the zenoh-free core (references, teleop timing, estop, path upkeep, drops) and one
small round trip over real Zenoh sessions on loopback."""

from __future__ import annotations

import itertools
import math
import queue
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path as FsPath

import numpy as np
import pytest

from conga import keys
from conga.messages import (
    Odometry,
    PathMessage,
    Pose,
    Reference,
    RobotState,
    Role,
    Roster,
    TeleopCommand,
    TeleopKind,
    Tick,
)
from conga.path import Path
from conga.pose_filter import FilterConfig
from conga.scenario import Scenario, parse
from conga.telemetry import Telemetry, read_recording
from services.common.bus import BusConfig, endpoint, free_ports, open_session
from services.coordinator.core import CoordinatorCore, TickOutput
from services.coordinator.loop import CoordinatorLoop

IDS = ("tb0", "tb1", "tb2", "tb3")
SPACING_M = 1.0
V_CMD_MPS = 0.18
DT_NS = 8_333_333  # 120 Hz
S_LEADER0_M = 4.0  # initial_path: (robots - 1) * spacing + 1 m of straight behind the start
FLEET = "coordtest"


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


def tick(k: int, dt_ns: int = DT_NS) -> Tick:
    return Tick(seq=k, stamp_ns=k * dt_ns, tick=k, dt_ns=dt_ns)


_TELEOP_SEQ = itertools.count(1)


def teleop(
    kind: TeleopKind, value: float = 0.0, *, due_ns: int, seq: int | None = None
) -> TeleopCommand:
    seq = next(_TELEOP_SEQ) if seq is None else seq
    return TeleopCommand(seq=seq, stamp_ns=due_ns, kind=kind, value=value, source="test")


def pose_at(core: CoordinatorCore, rid: str, s_m: float, k: int, sent_ns: int = 0) -> Pose:
    p = core.path.evaluate(s_m)
    return Pose(
        seq=k,
        stamp_ns=k * DT_NS,
        robot_id=rid,
        x_m=float(p.x_m),
        y_m=float(p.y_m),
        theta_rad=float(p.theta_rad),
        tick=k,
        sent_wall_ns=sent_ns,
    )


def step_on_references(core: CoordinatorCore, k: int, dt_ns: int = DT_NS) -> TickOutput:
    """Every robot tracked perfectly: it stands on its last reference when tick k is measured."""
    s_ref = core.s_reference_m
    p = core.path.evaluate(list(s_ref.values()))  # one evaluation for the whole line
    for i, rid in enumerate(s_ref):
        pose = Pose(
            seq=k,
            stamp_ns=k * dt_ns,
            robot_id=rid,
            x_m=float(p.x_m[i]),
            y_m=float(p.y_m[i]),
            theta_rad=float(p.theta_rad[i]),
            tick=k,
            sent_wall_ns=0,
        )
        assert core.on_pose(pose)
    out = core.on_tick(tick(k, dt_ns))
    assert out is not None
    return out


def by_id(out: TickOutput) -> dict[str, Reference]:
    return {r.robot_id: r for r in out.references}


# --- references ----------------------------------------------------------------------------------


def test_references_before_first_poses_are_the_initial_intervals() -> None:
    core = new_core()
    out = core.on_tick(tick(0))
    assert out is not None
    refs = by_id(out)
    assert [refs[rid].s_m for rid in IDS[1:]] == pytest.approx([3.0, 2.0, 1.0], abs=1e-12)
    assert refs["tb0"].s_m == pytest.approx(S_LEADER0_M + V_CMD_MPS * DT_NS * 1e-9, abs=1e-12)
    assert all(r.pose_sent_wall_ns == 0 for r in out.references)


def test_followers_are_spaced_behind_the_measured_leader() -> None:
    core = new_core()
    # The leader is 0.2 m ahead of its start; followers are off their places by up to 0.25 m.
    measured = {"tb0": 4.2, "tb1": 3.25, "tb2": 2.1, "tb3": 1.3}
    for i, (rid, s_m) in enumerate(measured.items()):
        assert core.on_pose(pose_at(core, rid, s_m, 7, sent_ns=1000 + i))
    out = core.on_tick(tick(7))
    assert out is not None
    refs = by_id(out)
    for i, rid in enumerate(IDS):
        ref = refs[rid]
        assert (ref.tick, ref.stamp_ns, ref.index, ref.pose_sent_wall_ns) == (
            7,
            7 * DT_NS,
            i,
            1000 + i,
        )
        assert ref.role is (Role.LEADER if i == 0 else Role.FOLLOWER)
        assert out.s_measured_m[rid] == pytest.approx(measured[rid], abs=1e-9)
        # The reference is a point of the path at its s, heading along it.
        xy = core.path.position(ref.s_m)
        assert (ref.x_m, ref.y_m) == pytest.approx((xy[0], xy[1]), abs=1e-12)
    # Followers: measured leader s minus i * spacing (not their own measured s).
    for i, rid in enumerate(IDS[1:], start=1):
        assert refs[rid].s_m == pytest.approx(4.2 - i * SPACING_M, abs=1e-9)
    # Leader: its reference advances at V_cmd from where it was (4.0).
    assert refs["tb0"].s_m == pytest.approx(4.0 + V_CMD_MPS * DT_NS * 1e-9, abs=1e-9)
    assert out.gaps_m == pytest.approx({"tb1": 0.95, "tb2": 1.15, "tb3": 0.8}, abs=1e-9)


def test_reference_rate_uses_the_tick_gap() -> None:
    core = new_core()
    step_on_references(core, 0)
    s0 = core.s_reference_m["tb0"]
    step_on_references(core, 3)  # ticks 1 and 2 never arrived: dt is 3 ticks
    assert core.s_reference_m["tb0"] - s0 == pytest.approx(3 * V_CMD_MPS * DT_NS * 1e-9, abs=1e-9)


# --- teleop ----------------------------------------------------------------------------------------


def test_turn_is_applied_exactly_at_its_tick() -> None:
    core = new_core()
    core.on_teleop(teleop(TeleopKind.TURN, 0.3, due_ns=10 * DT_NS))
    paths = {}
    for k in range(10):
        out = step_on_references(core, k)
        assert not any(e.category == "teleop" for e in out.events)
        paths[k] = core.path
    assert all(p is paths[0] for p in paths.values())  # nothing changed before tick 10
    old = core.path
    s_from = core.s_reference_m["tb0"]  # the leader's reference when tick 10 starts
    out = step_on_references(core, 10)
    assert [e.text for e in out.events if e.category == "teleop"] == ["turn 0.3"]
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
    rebuilt = Path.from_dicts(decoded.segments)
    s_all = np.linspace(new.s_start_m, new.s_end_m, 3001)
    assert np.array_equal(rebuilt.position(s_all), new.position(s_all))
    assert (decoded.s_start_m, decoded.s_end_m) == (new.s_start_m, new.s_end_m)
    assert len(decoded.samples_xy) >= 2
    # Later ticks: no second application.
    for k in range(11, 20):
        out = step_on_references(core, k)
        assert not out.path_changed and not out.events


def test_commands_apply_at_first_tick_at_or_after_their_stamp_in_arrival_order() -> None:
    core = new_core()
    core.on_teleop(teleop(TeleopKind.SPEED, 0.05, due_ns=8 * DT_NS))
    core.on_teleop(teleop(TeleopKind.SPEED, 0.10, due_ns=3 * DT_NS + DT_NS // 2))  # between ticks
    core.on_teleop(teleop(TeleopKind.SPEED, 0.12, due_ns=4 * DT_NS))
    v = {}
    applied = {}
    for k in range(10):
        out = step_on_references(core, k)
        v[k] = out.v_cmd_mps
        applied[k] = [e.text for e in out.events if e.category == "teleop"]
    # 3.5 ticks -> tick 4; the later-stamped first command does not block them; same-tick
    # commands apply in arrival order (0.10 then 0.12).
    assert applied[4] == ["speed 0.1", "speed 0.12"]
    assert applied[8] == ["speed 0.05"]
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
    assert out.v_cmd_mps == 0.1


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


def test_estop_holds_every_reference_until_release() -> None:
    core = new_core()
    core.on_teleop(teleop(TeleopKind.ESTOP, due_ns=5 * DT_NS))
    core.on_teleop(teleop(TeleopKind.RELEASE, due_ns=20 * DT_NS))
    rosters: dict[int, Roster] = {}
    for k in range(30):
        # Robots brake a little after the estop: they are measured 1 cm past their references.
        for rid, s_m in core.s_reference_m.items():
            core.on_pose(pose_at(core, rid, s_m + (0.01 if 5 <= k < 8 else 0.0), k))
        out = core.on_tick(tick(k))
        assert out is not None
        if out.roster is not None:
            rosters[k] = out.roster
        held = 5 <= k < 20
        for ref in out.references:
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
            followers = out.references[1:]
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
    core = new_core()
    core.on_teleop(teleop(TeleopKind.TURN, 3.5, due_ns=2 * DT_NS))  # beyond (-pi, pi)
    before = core.path
    for k in range(4):
        out = step_on_references(core, k)
    assert core.path is before and core.path_id == 0
    assert core.dropped == {"replan_failed": 1}
    assert out is not None


# --- path upkeep over a long run -----------------------------------------------------------------


def test_path_kept_ahead_and_pruned_behind_over_60_s() -> None:
    dt_ns = 100_000_000  # 10 Hz: the upkeep does not depend on the rate, the test time does
    core = new_core()
    turns = {10.0: 0.3, 25.0: -0.5, 40.0: 0.4}
    for t_s, turn in turns.items():
        core.on_teleop(teleop(TeleopKind.TURN, turn, due_ns=round(t_s * 1e9)))
    path_stamps, roster_stamps, path_ids = [], [], set()
    max_segments = 0
    ticks = 601  # 0 .. 60 s
    for k in range(ticks):
        out = step_on_references(core, k, dt_ns)
        path, refs = core.path, by_id(out)
        tail_s = min(min(out.s_measured_m.values()), min(r.s_m for r in refs.values()))
        assert path.s_end_m - refs["tb0"].s_m >= 1.0
        assert path.segments[0].s1_m > tail_s - 2.0  # nothing kept that ends 2 m behind the tail
        assert path.s_start_m <= tail_s - 2.0 or path.s_start_m == 0.0  # ... nor more pruned
        max_segments = max(max_segments, len(path.segments))
        if out.path is not None:
            path_stamps.append(out.stamp_ns)
            path_ids.add(out.path.path_id)
            assert (out.path.s_start_m, out.path.s_end_m) == (path.s_start_m, path.s_end_m)
        if out.roster is not None:
            roster_stamps.append(out.stamp_ns)
    lead_s = core.s_reference_m["tb0"]
    # Every robot stood on its reference, so the leader's reference ran at V_cmd all along.
    assert lead_s == pytest.approx(S_LEADER0_M + V_CMD_MPS * ticks * dt_ns * 1e-9, abs=1e-6)
    assert core.path.s_start_m > 5.0  # the start-up straight (s 0..6 m) was pruned
    assert max_segments <= 10
    assert core.path_id == len(path_ids) - 1 >= 3 + 4  # three turns and straight extensions
    for stamps in (path_stamps, roster_stamps):
        assert max(np.diff(stamps)) <= 1_000_000_000  # republished at least every 1 s
        assert len(stamps) >= 60
    # The line really turned: the leader heads 0.3 - 0.5 + 0.4 = 0.2 rad at the end.
    assert float(core.path.heading(lead_s)) == pytest.approx(0.2, abs=1e-6)


# --- drops -----------------------------------------------------------------------------------------


def test_unknown_robot_old_pose_and_old_tick_are_dropped_and_counted() -> None:
    core, clean = new_core(), new_core()
    for c in (core, clean):
        for rid in IDS:
            assert c.on_pose(pose_at(c, rid, c.s_reference_m[rid] + 0.1, 5))
    assert not core.on_pose(pose_at(core, "zz", 3.0, 5))
    stale = pose_at(core, "tb0", 1.0, 4)  # older than the tb0 pose already held
    assert not core.on_pose(stale)
    out, ref = core.on_tick(tick(5)), clean.on_tick(tick(5))
    assert out is not None and ref is not None
    assert out.references == ref.references  # the dropped poses changed nothing
    assert core.on_tick(tick(5)) is None and core.on_tick(tick(3)) is None
    assert core.dropped == {"unknown_robot": 1, "old_pose": 1, "old_tick": 2}


def test_replayed_teleop_commands_are_dropped_per_source() -> None:
    core, clean = new_core(), new_core()
    speed = teleop(TeleopKind.SPEED, 0.05, due_ns=2 * DT_NS, seq=100)
    stop = teleop(TeleopKind.STOP, due_ns=3 * DT_NS, seq=101)
    resume = teleop(TeleopKind.RESUME, due_ns=6 * DT_NS, seq=102)
    for c in (core, clean):
        assert c.on_teleop(speed) and c.on_teleop(stop) and c.on_teleop(resume)
    # a replay of the stop (same seq) and an old one (lower seq) from the same source drop;
    # another source's numbering is its own
    assert not core.on_teleop(stop)
    assert not core.on_teleop(teleop(TeleopKind.STOP, due_ns=8 * DT_NS, seq=50))
    other = TeleopCommand(
        seq=1, stamp_ns=9 * DT_NS, kind=TeleopKind.SPEED, value=0.05, source="keyboard"
    )
    assert core.on_teleop(other) and clean.on_teleop(other)
    for k in range(12):
        out, ref = core.on_tick(tick(k)), clean.on_tick(tick(k))
        assert out is not None and ref is not None
        assert out.references == ref.references and out.v_cmd_mps == ref.v_cmd_mps
    assert core.v_cmd_mps == 0.05  # the replayed stop at 8 ticks did not stop the line
    assert core.dropped == {"old_teleop": 2}
    # an emergency stop is taken whatever its seq (the safe side of a replay)
    assert core.on_teleop(teleop(TeleopKind.ESTOP, due_ns=12 * DT_NS, seq=1))
    assert core.on_tick(tick(12)) is not None and core.estopped


def _uwb_run(*, profile: str, seconds: float = 6.0) -> np.ndarray:
    """Robots exactly on their references, measured with UWB noise (sigma 0.1 m) and exact
    odometry; the follower tb1's reference s per tick."""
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
        for i, rid in enumerate(s_ref):
            truth = (float(p.x_m[i]), float(p.y_m[i]), float(p.theta_rad[i]))
            common = {"seq": k, "stamp_ns": k * DT_NS, "robot_id": rid, "tick": k}
            assert core.on_odometry(
                Odometry(**common, x_m=truth[0], y_m=truth[1], theta_rad=truth[2], v_mps=0.0,
                         omega_radps=0.0)
            )  # fmt: skip
            noisy = (truth[0] + rng.normal(0, 0.1), truth[1] + rng.normal(0, 0.1), truth[2])
            assert core.on_pose(
                Pose(**common, x_m=noisy[0], y_m=noisy[1], theta_rad=noisy[2], sent_wall_ns=0)
            )
        out = core.on_tick(tick(k))
        assert out is not None
        s_tb1.append(by_id(out)["tb1"].s_m)
    return np.array(s_tb1)


def test_uwb_poses_are_filtered_with_odometry_before_they_move_the_references() -> None:
    # the follower's reference advances V_cmd * dt per tick; UWB noise on the leader's measured s
    # shakes it by centimetres per tick unless the coordinator filters like the agents do
    jitter = {}
    for profile in ("raw", "filtered"):
        steps = np.diff(_uwb_run(profile=profile)[240:])  # after 2 s
        jitter[profile] = float(np.std(steps))
    assert jitter["filtered"] < 0.05 * jitter["raw"]  # measured: 1.7 mm vs 141 mm per tick
    assert jitter["filtered"] < 0.003  # m per tick (V_cmd * dt = 1.5 mm)


def test_time_propagation_mode_is_passed_through() -> None:
    core = new_core(propagation="time")
    for rid in IDS:  # nobody moves: time-parameterised references advance anyway
        core.on_pose(pose_at(core, rid, core.s_reference_m[rid], 0))
    for k in range(10):
        out = core.on_tick(tick(k))
    assert out is not None
    for i, ref in enumerate(out.references):
        assert ref.s_m == pytest.approx(S_LEADER0_M - i + 10 * V_CMD_MPS * DT_NS * 1e-9, abs=1e-9)


# --- over real zenoh -----------------------------------------------------------------------------


def _wait(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


def test_tick_and_poses_in_reference_out_over_zenoh(tmp_path: FsPath) -> None:
    coord_port, test_port = free_ports(2)
    coord_bus = BusConfig(listen=(endpoint(coord_port),))
    test_bus = BusConfig(listen=(endpoint(test_port),), connect=(endpoint(coord_port),))
    rrd = tmp_path / "coordinator.rrd"
    telemetry = Telemetry(run_id="coord-test", process="coordinator", rrd_path=rrd)
    refs: queue.Queue[Reference] = queue.Queue()
    alive: list[str] = []
    with open_session(coord_bus) as coord_session, open_session(test_bus) as test:
        sub = test.declare_subscriber(
            keys.all_references(FLEET), lambda s: refs.put(Reference.decode(s.payload.to_bytes()))
        )
        token_sub = test.liveliness().declare_subscriber(
            keys.coordinator_alive(FLEET), lambda s: alive.append(str(s.kind)), history=True
        )
        core = CoordinatorCore.from_scenario(scenario())
        loop = CoordinatorLoop(core=core, session=coord_session, telemetry=telemetry, fleet=FLEET)
        loop.start()
        try:
            pose_pubs = {rid: test.declare_publisher(keys.pose(FLEET, rid)) for rid in IDS}
            tick_pub = test.declare_publisher(keys.tick(FLEET))
            pubs = [tick_pub, *pose_pubs.values()]
            _wait(lambda: all(p.matching_status.matching for p in pubs), 10.0, "subscribers")
            _wait(lambda: bool(alive), 10.0, "the coordinator's liveliness token")
            pose_pubs["tb0"].put(b"\x93not a message")
            test.put(keys.pose(FLEET, "zz"), pose_at(core, "zz", 3.0, 0).encode())
            # tb1's pose on tb0's key (a mis-wired publisher, a forgery): dropped, not taken as tb1's
            pose_pubs["tb0"].put(pose_at(core, "tb1", 9.0, 0).encode())
            got: dict[str, Reference] = {}
            for k in range(20):  # retried with fresh ticks until the reference route is up
                sent = {rid: time.time_ns() + i for i, rid in enumerate(IDS)}
                placed = {rid: s_m + 0.05 for rid, s_m in core.s_reference_m.items()}
                for rid in IDS:
                    pose = pose_at(core, rid, placed[rid], k, sent_ns=sent[rid])
                    pose_pubs[rid].put(pose.encode())
                tick_pub.put(tick(k).encode())
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline and len(got) < len(IDS):
                    loop.step(0.02)
                    while not refs.empty():
                        ref = refs.get_nowait()
                        if ref.tick == k:
                            got[ref.robot_id] = ref
                if len(got) == len(IDS):
                    break
                got.clear()
            assert set(got) == set(IDS)
            for i, rid in enumerate(IDS):
                assert got[rid].tick == k and got[rid].stamp_ns == k * DT_NS
                assert got[rid].pose_sent_wall_ns == sent[rid]
                assert got[rid].index == i
            counts = loop.problem_counts()
            assert counts["decode"] == 1 and counts["unknown_robot"] == 1
            assert counts["key_mismatch"] == 1
            # A burst of ticks, each after its poses: every reference carries the stamp of its
            # own tick's pose, so the coordinator saw each tick's poses before the tick itself.
            burst = range(k + 1, k + 11)
            burst_sent = {}
            for j in burst:
                burst_sent[j] = {rid: 10_000 * j + i for i, rid in enumerate(IDS)}
                for rid in IDS:
                    pose = pose_at(core, rid, placed[rid], j, sent_ns=burst_sent[j][rid])
                    pose_pubs[rid].put(pose.encode())
                tick_pub.put(tick(j).encode())
            seen: dict[tuple[int, str], int] = {}
            last_ref: dict[str, Reference] = {}
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline and len(seen) < len(burst) * len(IDS):
                loop.step(0.02)
                while not refs.empty():
                    ref = refs.get_nowait()
                    seen[ref.tick, ref.robot_id] = ref.pose_sent_wall_ns
                    last_ref[ref.robot_id] = ref
            assert seen == {(j, rid): burst_sent[j][rid] for j in burst for rid in IDS}
        finally:
            loop.close()
            sub.undeclare()
            token_sub.undeclare()
    telemetry.close()
    rec = read_recording(rrd)
    assert "world/path" in rec.entities
    _, v_cmd = rec.series("teleop/v_cmd")
    assert len(v_cmd) == loop.ticks_processed and np.all(v_cmd == V_CMD_MPS)
    _, s_ref = rec.series("robots/tb1/reference/s")
    assert last_ref["tb1"].tick == burst[-1]
    assert s_ref[-1] == pytest.approx(last_ref["tb1"].s_m, abs=1e-12)
    _, gap = rec.series("spacing/tb1")
    assert gap[-1] == pytest.approx(placed["tb0"] - placed["tb1"], abs=1e-9)
    assert math.isfinite(rec.series("robots/tb3/s_measured")[1][-1])
    assert any(e[1] == "events/roster" for e in rec.text_events())
