"""Coordinator faults, closed loop: the real CoordinatorCore drives a kinematic TurtleBot3 fleet
(paper law, unicycle, TB3 limits) at 30 Hz of localisation frames, no processes; one test over
Zenoh.

Measured (4 robots, 1 m apart, 0.18 m/s unless said; clearance 0.5 m, detours planned 0.55 m):
* leader killed: lost at the frame the token goes; tb1 leads on at >= 0.175 m/s (no stop); the
  line passes the lost robot at >= 0.576 m; live robots >= 0.906 m apart; no reference moves more
  than (V + spacing rate) dt = 0.208 m/s x dt in a frame;
* follower killed (0.12 m/s): the gap, 2.57 m along the path (2 m plus the detour's 0.57 m),
  closes to 1.13 m in 25 s (slower through the detour's bends: a TurtleBot3 cannot go much
  faster than V there); nobody within 0.58 m of the lost robot, live robots >= 0.815 m apart;
* rejoin (0.12 m/s): waits until tb3 passed it (14.4 s), then a follower (on its reference
  within 0.1 m for 0.5 s) 28.2 s after the restart: it stood 0.55 m beside the detour, and the
  paper law's gains close a lateral error with a time constant of ~1 / (0.6 u);
* pose timeout: lost 1.03 s after the last pose; stuck: a follower 6.7 s after its wheels block
  (its reference first has to run 0.3 m ahead), the leader 4.9 s (5 s since it was last 5 cm
  away); a 3 s stall is not a loss;
* coordinator restart: references continue with steps <= (V + rate) dt and equal those of a
  never-killed coordinator within 3e-8 after 1.5 s; during a closing gap they trail it by <= V dt.
"""

from __future__ import annotations

import json
import math
import queue
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path as FsPath
from typing import Any

import numpy as np
import pytest
import zenoh

from conga import events, keys
from conga.agent_state import AgentSnapshot, replies
from conga.control import ZERO, Command, RefState, get_law, select_frame
from conga.coordinator import CoordinatorConfig, CoordinatorCore, FrameOutput
from conga.coordinator.restore import from_snapshots
from conga.geometry import Pose2D
from conga.kinds import TURTLEBOT3
from conga.kinematics import unicycle_step
from conga.messages import (
    AgentStatus,
    BodyPose,
    Frame,
    Message,
    PathMessage,
    References,
    RobotRef,
    RobotState,
    Role,
    Roster,
    Status,
    TeleopCommand,
    TeleopKind,
    decode_any,
)
from conga.scenario import Scenario, parse
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session
from services.coordinator.loop import CoordinatorLoop
from services.telemetry import Telemetry, read_recording

IDS = ("tb0", "tb1", "tb2", "tb3")
_PAPER_LAW = get_law("paper")
RATE_HZ = 30
DT_NS = round(1e9 / RATE_HZ)
DT_S = DT_NS * 1e-9
FIRMWARE_TIMEOUT_S = 0.5  # a dead agent's robot keeps its last command this long
AGENT_STALE_S = 0.2  # an agent without fresh poses commands zero after this
SOURCE = "kinematic"


def scenario(speed_mps: float = 0.18, **fleet: object) -> Scenario:
    return parse(
        {
            "fleet": {"spacing_m": 1.0, "speed_mps": speed_mps, **fleet},
            "robots": [{"id": rid} for rid in IDS],
            "path": {"goal_m": 2.0, "bend_m": 1.0},
        },
        name="coordinator_faults",
    )


@dataclass
class Fleet:
    """Kinematic robots tracking the core's references; faults are injected by the test."""

    core: CoordinatorCore
    poses: dict[str, Pose2D] = field(default_factory=dict)
    frames: dict[str, float] = field(default_factory=dict)
    cmds: dict[str, Command] = field(default_factory=dict)
    killed: dict[str, int] = field(default_factory=dict)  # robot -> frame of the kill
    stalled: set[str] = field(default_factory=set)  # wheels blocked
    blind: dict[str, int] = field(default_factory=dict)  # mocap lost it since frame
    k: int = 0
    outs: list[FrameOutput] = field(default_factory=list)
    history: dict[str, list[tuple[float, float]]] = field(default_factory=dict)

    @classmethod
    def start(cls, core: CoordinatorCore) -> Fleet:
        fleet = cls(core=core)
        s_ref = core.s_reference_m
        pts = core.path.evaluate(list(s_ref.values()))
        for i, rid in enumerate(s_ref):
            th = float(pts.theta_rad[i])
            fleet.poses[rid] = Pose2D(x_m=float(pts.x_m[i]), y_m=float(pts.y_m[i]), theta_rad=th)
            fleet.frames[rid] = select_frame(th, 0.0)
            fleet.cmds[rid] = ZERO
            fleet.history[rid] = []
            core.on_alive(rid, True)
        return fleet

    @property
    def t_s(self) -> float:
        return self.k * DT_S

    def kill(self, rid: str) -> None:
        self.killed[rid] = self.k
        self.core.on_alive(rid, False)

    def restart(self, rid: str) -> None:
        del self.killed[rid]
        self.core.on_alive(rid, True)

    def frame_msg(self) -> Frame:
        """This frame as the localisation measures it: every robot, a blind one not valid."""
        k = self.k
        bodies = tuple(
            BodyPose(rid, 0.0, 0.0, 0.0, False)
            if rid in self.blind
            else BodyPose(rid, p.x_m, p.y_m, p.theta_rad, True)
            for rid, p in self.poses.items()
        )
        return Frame(
            seq=k,
            stamp_ns=k * DT_NS,
            source=SOURCE,
            epoch=1,
            frame=k,
            sent_ns=k * DT_NS,
            wall_ns=0,
            bodies=bodies,
        )

    def step(self, core: CoordinatorCore | None = None) -> FrameOutput:
        core = core or self.core
        out = core.on_frame(self.frame_msg())
        assert out.references.frame == self.k
        self.move(out.references)
        self.outs.append(out)
        return out

    def move(self, references: References) -> None:
        """Every robot's agent acts on the references of this frame; the robots move one frame."""
        refs = {r.robot_id: r for r in references.refs}
        for rid, pose in self.poses.items():
            self.cmds[rid] = self._command(rid, pose, refs.get(rid))
            move = ZERO if rid in self.stalled else self.cmds[rid]
            self.poses[rid] = unicycle_step(pose, move, DT_S)
            self.history[rid].append((self.poses[rid].x_m, self.poses[rid].y_m))
        self.k += 1

    def _command(self, rid: str, pose: Pose2D, ref: RobotRef | None) -> Command:
        if rid in self.killed:  # the firmware keeps the last command, then its dead-man stops it
            coasting = (self.k - self.killed[rid]) * DT_S <= FIRMWARE_TIMEOUT_S
            return self.cmds[rid] if coasting else ZERO
        if rid in self.blind and (self.k - self.blind[rid]) * DT_S > AGENT_STALE_S:
            return ZERO
        if ref is None:
            return ZERO
        self.frames[rid] = select_frame(ref.theta_rad, self.frames[rid])
        rs = RefState(
            x_m=ref.x_m,
            y_m=ref.y_m,
            theta_rad=ref.theta_rad,
            u_mps=ref.u_mps,
            omega_radps=ref.omega_radps,
        )
        out = _PAPER_LAW(pose, rs, TURTLEBOT3.gains, TURTLEBOT3.limits, frame_rad=self.frames[rid])
        sent: Command = out.sent
        return sent

    def run(self, seconds: float) -> list[FrameOutput]:
        return [self.step() for _ in range(round(seconds * RATE_HZ))]

    def xy(self, rid: str) -> np.ndarray:
        return np.array([self.poses[rid].x_m, self.poses[rid].y_m])


def roster_events(outs: Iterable[FrameOutput]) -> list[tuple[int, dict[str, object]]]:
    """(frame, roster event) of every membership change."""
    return [
        (o.references.frame, json.loads(e.text))
        for o in outs
        for e in o.events
        if e.category == events.ROSTER
    ]


def obstacle_events(outs: Iterable[FrameOutput]) -> list[dict[str, object]]:
    return [json.loads(e.text) for o in outs for e in o.events if e.category == events.OBSTACLE]


def track(outs: list[FrameOutput], rid: str) -> tuple[np.ndarray, np.ndarray]:
    """(frame, (x, y, s)) of one robot's references."""
    rows = [
        (o.references.frame, r.x_m, r.y_m, r.s_m)
        for o in outs
        for r in o.references.refs
        if r.robot_id == rid
    ]
    arr = np.array(rows)
    return arr[:, 0], arr[:, 1:]


def max_step_m(outs: list[FrameOutput], rid: str) -> float:
    """Largest per-frame move of a robot's reference on the ground."""
    frames, xys = track(outs, rid)
    assert np.all(np.diff(frames) == 1)
    return float(np.max(np.hypot(*np.diff(xys[:, :2], axis=0).T)))


def min_distance(fleet: Fleet, a: str, b: str, since: int = 0) -> float:
    pa, pb = np.array(fleet.history[a][since:]), np.array(fleet.history[b][since:])
    return float(np.min(np.hypot(*(pa - pb).T)))


# --- leader lost -----------------------------------------------------------------------------------


def test_leader_killed_next_robot_leads_without_a_stop_or_jump_and_passes_clear() -> None:
    core = CoordinatorCore.from_scenario(scenario())
    cfg = core.cfg
    fleet = Fleet.start(core)
    fleet.run(4.0)
    kill_frame = fleet.k
    fleet.kill("tb0")
    outs = fleet.run(12.0)
    # detected at the very next frame, one roster change: tb1 leads, indices shift
    (at, ev), *rest = roster_events(outs)
    assert at == kill_frame and not rest
    assert ev["reason"] == "liveliness" and ev["robot"] == "tb0" and ev["leader"] == "tb1"
    assert ev["order"] == ["tb1", "tb2", "tb3"]
    assert ev["states"] == {"tb0": "lost", "tb1": "leader", "tb2": "follower", "tb3": "follower"}
    # the obstacle is planned round at once (the lost robot is still rolling: a capsule)
    (obs,) = obstacle_events(outs)
    assert obs["robot"] == "tb0" and obs["action"] == "detour"
    assert outs[0].path_changed and core.path_id >= 1
    # the references of the robots that stay never jump (promotion, reorder, splice)
    bound = (cfg.speed_mps + cfg.propagation.spacing_rate_mps) * DT_S
    for rid in ("tb1", "tb2", "tb3"):
        assert max_step_m(fleet.outs, rid) <= bound * 1.0001
    # tb1 leads on without a stop
    speeds = np.hypot(*np.diff(np.array(fleet.history["tb1"][kill_frame:]), axis=0).T) / DT_S
    assert float(np.min(speeds)) > 0.17
    # nobody comes within the clearance of the lost robot; the live ones keep their distance
    for rid in ("tb1", "tb2", "tb3"):
        assert min_distance(fleet, rid, "tb0", kill_frame) >= cfg.clearance_m
    assert min_distance(fleet, "tb1", "tb2") > 0.85 and min_distance(fleet, "tb2", "tb3") > 0.85
    # past the obstacle the line holds its spacing and follows its references
    last = outs[-1]
    assert last.gaps_m == pytest.approx({"tb2": 1.0, "tb3": 1.0}, abs=0.01)
    assert core.propagation_state.offset_m == pytest.approx((0.0, 1.0, 2.0), abs=1e-12)
    for ref in last.references.refs:
        assert ref.role is (Role.LEADER if ref.robot_id == "tb1" else Role.FOLLOWER)
        assert math.hypot(*(fleet.xy(ref.robot_id) - (ref.x_m, ref.y_m))) < 0.01
    assert {r.robot_id for r in last.references.refs} == {"tb1", "tb2", "tb3"}  # dead: no hold ref


def test_lost_robot_in_the_way_without_room_holds_the_robots_behind_until_there_is() -> None:
    """A follower is lost where the robot behind is already close and the robot ahead is near:
    no detour fits, so the robot behind is held (a stop, not a collision) until one does."""
    core = CoordinatorCore.from_scenario(scenario())
    fleet = Fleet.start(core)
    fleet.run(2.0)
    # Stop the whole line, bring tb2 up close behind tb1 by hand, then lose tb1.
    fleet.stalled = {"tb0", "tb1", "tb2", "tb3"}
    p1 = fleet.poses["tb1"]
    fleet.poses["tb2"] = Pose2D(x_m=p1.x_m - 0.75, y_m=p1.y_m, theta_rad=p1.theta_rad)
    fleet.run(0.1)
    fleet.stalled = set()
    kill_frame = fleet.k
    fleet.kill("tb1")
    outs = fleet.run(8.0)
    actions = [e["action"] for e in obstacle_events(outs)]
    assert actions[0] == "hold" and actions[-1] == "detour"
    assert actions.count("hold") == 1 and actions.count("detour") == 1
    # tb2 never came within the guard of the lost robot while held, nor within clearance after
    assert min_distance(fleet, "tb2", "tb1", kill_frame) >= 0.5
    assert min_distance(fleet, "tb3", "tb1", kill_frame) >= 0.5


# --- follower lost -----------------------------------------------------------------------------------


def test_follower_killed_gap_closes_and_nobody_comes_within_clearance() -> None:
    core = CoordinatorCore.from_scenario(scenario(speed_mps=0.12))
    cfg = core.cfg
    fleet = Fleet.start(core)
    fleet.run(3.0)
    kill_frame = fleet.k
    fleet.kill("tb1")
    outs = fleet.run(25.0)
    (at, ev), *_ = roster_events(outs)
    assert at == kill_frame and ev["order"] == ["tb0", "tb2", "tb3"] and ev["leader"] == "tb0"
    assert [e["action"] for e in obstacle_events(outs)] == ["detour"]
    for rid in ("tb0", "tb2", "tb3"):
        assert max_step_m(fleet.outs, rid) <= (0.22 + cfg.propagation.spacing_rate_mps) * DT_S
        assert min_distance(fleet, rid, "tb1", kill_frame) >= cfg.clearance_m
    assert min_distance(fleet, "tb0", "tb2") > 0.7 and min_distance(fleet, "tb2", "tb3") > 0.7
    # the gap closed to the spacing (it was 2 m, plus the detour's extra length)
    gaps = np.array([[o.gaps_m["tb2"], o.gaps_m["tb3"]] for o in outs])
    assert gaps[0, 0] > 1.9 and gaps[-1, 0] < 1.15 and gaps[-1, 1] == pytest.approx(1.0, abs=0.05)
    assert np.all(np.diff(gaps[:, 0]) < 1e-3)  # closing monotonically (smoothly), no bounce
    for ref in outs[-1].references.refs:  # and on their references all along the way
        assert math.hypot(*(fleet.xy(ref.robot_id) - (ref.x_m, ref.y_m))) < 0.02


def test_at_cruise_speed_the_line_waits_for_a_gap_to_close() -> None:
    # 0.18 m/s leaves a TurtleBot3 0.04 m/s to catch up with: the line slows so the gap closes at
    # the closing rate, then speeds up again, with the speed changing at line_accel at most.
    core = CoordinatorCore.from_scenario(scenario(speed_mps=0.18))
    cfg = core.cfg
    assert cfg.close_rate_mps == 0.08 and cfg.propagation.spacing_rate_mps == 0.08
    fleet = Fleet.start(core)
    fleet.run(3.0)
    kill_frame = fleet.k
    fleet.kill("tb1")
    outs = fleet.run(30.0)
    v_line = np.array([o.v_line_mps for o in outs])
    waiting = 0.22 - cfg.close_rate_mps - cfg.close_reserve_mps
    assert v_line.min() == pytest.approx(waiting, abs=1e-9)
    assert np.max(np.abs(np.diff(v_line))) <= cfg.line_accel_mps2 * DT_S + 1e-12
    assert v_line[-1] == 0.18 and all(o.v_cmd_mps == 0.18 for o in outs)
    gaps = np.array([[o.gaps_m["tb2"], o.gaps_m["tb3"]] for o in outs])
    closed = np.all(np.abs(gaps - 1.0) <= 0.05, axis=1)
    first = int(np.argmax(closed))
    assert closed[first:].all()
    assert first * DT_S < 25.0  # 2.5 m of arc (the detour's included) in under 25 s
    # the line speeds up only once the gap is (nearly) closed
    assert v_line[: max(0, first - round(3.0 / DT_S))].max() < 0.18
    for rid in ("tb0", "tb2", "tb3"):
        assert min_distance(fleet, rid, "tb1", kill_frame) >= cfg.clearance_m


def test_close_rate_zero_never_slows_the_line_and_the_gap_barely_closes() -> None:
    core = CoordinatorCore.from_scenario(scenario(speed_mps=0.18, close_rate_mps=0.0))
    fleet = Fleet.start(core)
    fleet.run(3.0)
    fleet.kill("tb1")
    outs = fleet.run(30.0)
    assert all(o.v_line_mps == 0.18 for o in outs)
    assert outs[-1].gaps_m["tb2"] > 1.5  # ~0.03 m/s of spare speed: 30 s closes under 1 m


def test_two_followers_lost_together_get_one_detour_round_both() -> None:
    core = CoordinatorCore.from_scenario(scenario(speed_mps=0.12))
    fleet = Fleet.start(core)
    fleet.run(3.0)
    kill_frame = fleet.k
    fleet.kill("tb1")
    fleet.kill("tb2")
    outs = fleet.run(14.0)
    assert roster_events(outs)[-1][1]["order"] == ["tb0", "tb3"]
    # one splice (two overlapping ones would undo each other, frame after frame)
    assert [e["action"] for e in obstacle_events(outs)] == ["detour"]
    assert sum(1 for e in core.path.segments if e.kind == "detour") == 1
    for lost in ("tb1", "tb2"):
        assert min_distance(fleet, "tb3", lost, kill_frame) >= core.cfg.clearance_m


def test_lost_tail_needs_no_detour() -> None:
    core = CoordinatorCore.from_scenario(scenario())
    fleet = Fleet.start(core)
    fleet.run(2.0)
    fleet.kill("tb3")
    outs = fleet.run(3.0)
    assert roster_events(outs)[0][1]["order"] == ["tb0", "tb1", "tb2"]
    assert obstacle_events(outs) == [] and not any(o.path_changed for o in outs[1:])


# --- rejoin -----------------------------------------------------------------------------------------


def test_restarted_agent_rejoins_at_the_tail_once_the_line_has_passed() -> None:
    core = CoordinatorCore.from_scenario(scenario(speed_mps=0.12))
    fleet = Fleet.start(core)
    fleet.run(3.0)
    fleet.kill("tb2")
    fleet.run(2.0)
    back_frame = fleet.k
    fleet.restart("tb2")
    outs = fleet.run(31.0)
    changes = roster_events(outs)
    reasons = [(ev["reason"], ev["robot"]) for _, ev in changes]
    assert reasons == [("restarted", "tb2"), ("joined", "tb2"), ("settled", "tb2")]
    assert changes[0][0] == back_frame and changes[0][1]["states"]["tb2"] == "joining"
    assert "tb2" not in changes[0][1]["order"]  # it waits: tb3 still has to pass it
    joined = changes[1][1]
    assert joined["order"] == ["tb0", "tb1", "tb3", "tb2"] and joined["states"]["tb2"] == "joining"
    assert changes[2][1]["states"]["tb2"] == "follower"
    # while waiting it got hold references at the pose where it came back (its agent is alive)
    waiting = [o for o in outs if changes[0][0] <= o.references.frame < changes[1][0]]
    held = [r for o in waiting for r in o.references.refs if r.robot_id == "tb2"]
    assert held and all(r.role is Role.HOLD and r.u_mps == 0.0 for r in held)
    assert len({(r.x_m, r.y_m) for r in held}) == 1
    # tb3 passed it with the clearance; at the end it follows the tail at the spacing
    assert min_distance(fleet, "tb3", "tb2", back_frame) >= 0.5
    assert min_distance(fleet, "tb3", "tb2", changes[1][0]) >= 0.7
    assert core.order == ("tb0", "tb1", "tb3", "tb2")
    assert 0.9 < outs[-1].gaps_m["tb2"] < 1.4  # still closing up at the spacing rate


def test_a_token_lost_and_back_between_two_frames_is_no_loss() -> None:
    """Zenoh re-routes tokens while peers link up: seen as (lost, alive) before one frame, the
    line was re-formed around two robots that never left (a 4-robot realtime start)."""
    core = CoordinatorCore.from_scenario(scenario())
    fleet = Fleet.start(core)
    fleet.run(1.0)
    for rid in ("tb1", "tb0"):
        core.on_alive(rid, False)
    for rid in ("tb0", "tb1"):
        core.on_alive(rid, True)
    outs = fleet.run(2.0)
    assert roster_events(outs) == []
    assert core.order == ("tb0", "tb1", "tb2", "tb3")
    # a loss that lasts to the frame is still a loss, and a return after it a restart
    core.on_alive("tb2", False)
    outs = fleet.run(0.5)
    core.on_alive("tb2", True)
    outs += fleet.run(0.5)
    reasons = [(ev["reason"], ev["robot"]) for _, ev in roster_events(outs)]
    assert reasons[:2] == [("liveliness", "tb2"), ("restarted", "tb2")]


# --- watchdogs ---------------------------------------------------------------------------------------


def test_pose_timeout_declares_lost_and_a_pose_that_comes_back_rejoins() -> None:
    core = CoordinatorCore.from_scenario(scenario())
    fleet = Fleet.start(core)
    fleet.run(3.0)
    last_seen = fleet.k - 1
    fleet.blind["tb3"] = fleet.k
    outs = fleet.run(1.5)
    (at, ev), *_ = roster_events(outs)
    assert ev["reason"] == "pose_timeout" and ev["robot"] == "tb3"
    assert (at - last_seen) * DT_S == pytest.approx(core.cfg.pose_timeout_s, abs=DT_S)
    del fleet.blind["tb3"]
    outs = fleet.run(0.5)
    (_, ev), *_ = roster_events(outs)
    assert ev["reason"] == "pose_back" and ev["states"]["tb3"] == "joining"


def test_a_3_s_stall_is_not_a_loss_but_a_stuck_robot_is() -> None:
    core = CoordinatorCore.from_scenario(scenario())
    fleet = Fleet.start(core)
    fleet.run(2.0)
    fleet.stalled = {"tb0"}  # leader's wheels blocked for 3 s
    fleet.run(3.0)
    fleet.stalled = set()
    fleet.run(2.0)
    fleet.stalled = {"tb2"}  # a follower, for good
    stall_frame = fleet.k
    fleet.run(9.0)
    changes = roster_events(fleet.outs)
    assert [(ev["reason"], ev["robot"]) for _, ev in changes[1:]] == [("stuck", "tb2")]
    lost_after_s = (changes[1][0] - stall_frame) * DT_S
    # its reference must first run stuck_lead_m ahead (~1.7 s at 0.18 m/s), then stuck_s
    assert core.cfg.stuck_s < lost_after_s < core.cfg.stuck_s + 2.5
    assert core.order == ("tb0", "tb1", "tb3")  # tb3, held behind it by the guard, is not stuck


def test_stuck_leader_is_lost_after_stuck_s() -> None:
    core = CoordinatorCore.from_scenario(scenario())
    fleet = Fleet.start(core)
    fleet.run(1.0)
    fleet.stalled = {"tb0"}
    stall_frame = fleet.k
    fleet.run(6.0)
    (at, ev), *_ = roster_events(fleet.outs[stall_frame:])
    assert ev["reason"] == "stuck" and ev["leader"] == "tb1"
    # the clock starts when it was last stuck_move_m away (up to 0.05 / 0.18 s before the stall)
    cfg = core.cfg
    lost_after_s = (at - stall_frame) * DT_S
    assert cfg.stuck_s - cfg.stuck_move_m / cfg.speed_mps - DT_S <= lost_after_s
    assert lost_after_s <= cfg.stuck_s + DT_S


def test_liveliness_of_unknown_robots_is_dropped_and_counted() -> None:
    core = CoordinatorCore.from_scenario(scenario())
    assert not core.on_alive("zz", False)
    assert core.dropped == {"unknown_robot": 1}


# --- estop ------------------------------------------------------------------------------------------


def test_loss_under_estop_keeps_everyone_holding() -> None:
    core = CoordinatorCore.from_scenario(scenario())
    fleet = Fleet.start(core)
    fleet.run(2.0)
    core.on_teleop(
        TeleopCommand(seq=1, stamp_ns=fleet.k * DT_NS, kind=TeleopKind.ESTOP, value=0.0, source="t")
    )
    fleet.run(1.0)
    fleet.kill("tb0")
    outs = fleet.run(2.0)
    _, ev = roster_events(outs)[0]
    assert ev["states"] == {"tb0": "lost", "tb1": "hold", "tb2": "hold", "tb3": "hold"}
    assert all(r.role is Role.HOLD and r.u_mps == 0.0 for o in outs for r in o.references.refs)


# --- coordinator restart -------------------------------------------------------------------------------


def agent_status(
    rid: str, stamp_ns: int, s_m: float, status: Status = Status.TRACKING
) -> AgentStatus:
    return AgentStatus(
        seq=1,
        stamp_ns=stamp_ns,
        robot_id=rid,
        epoch=1,
        kind="turtlebot3",
        driver="sim",
        status=status,
        last_s_m=s_m,
        pose_age_ms=0.0,
        reference_age_ms=0.0,
        watchdog_stops=0,
    )


def snapshots_of(fleet: Fleet, outs: list[FrameOutput]) -> dict[str, AgentSnapshot]:
    """What every live agent holds: the last References with its reference, path and roster."""
    held: dict[str, References] = {}
    path = roster = None
    for o in outs:
        held.update({r.robot_id: o.references for r in o.references.refs})
        path = o.path or path
        roster = o.roster or roster
    out = {}
    for rid, refs in held.items():
        if rid in fleet.killed:
            continue
        own = refs.of(rid)
        assert own is not None
        out[rid] = AgentSnapshot(
            robot_id=rid,
            status=agent_status(rid, refs.stamp_ns, own.s_m),
            references=refs,
            path=path,
            roster=roster,
        )
    return out


Diffs = dict[str, dict[str, float]]
FIELDS = ("s_m", "x_m", "y_m", "theta_rad", "u_mps", "omega_radps")


def restart_and_compare(lose: str | None) -> tuple[list[float], list[Diffs]]:
    """Core A never dies; core B is rebuilt from what the agents hold after A ran 8 s (a turn in
    the path, optionally a lost robot and its detour). Both then see the same robots for 2 s.
    Returns per frame: B's worst reference step, and per robot and field A's value minus B's."""
    sc = scenario()
    a = CoordinatorCore.from_scenario(sc, epoch=1)
    fleet = Fleet.start(a)
    turn = TeleopCommand(seq=1, stamp_ns=2 * 10**9, kind=TeleopKind.TURN, value=0.3, source="t")
    assert a.on_teleop(turn) is None
    fleet.run(3.0)
    if lose is not None:
        fleet.kill(lose)
    fleet.run(5.0)
    resume = from_snapshots(snapshots_of(fleet, fleet.outs), a.cfg)
    assert resume is not None and resume.rejected == ()
    line = tuple(rid for rid in IDS if rid != lose)
    assert resume.order == line and resume.path_id == a.path_id
    b = CoordinatorCore.resumed(CoordinatorConfig.from_scenario(sc), resume, epoch=2)
    for rid in line:
        b.on_alive(rid, True)
    s = np.linspace(a.path.s_start_m, a.path.s_end_m, 3001)
    assert np.array_equal(b.path.position(s), a.path.position(s))
    prev = {r.robot_id: r for r in fleet.outs[-1].references.refs}
    steps, diffs = [], []
    for i in range(2 * RATE_HZ):
        out_a = a.on_frame(fleet.frame_msg())
        out_b = fleet.step(b)
        if i == 0:  # B's first frame: a restored roster, the stored path, B's own stream
            (_, ev), *_ = roster_events([out_b])
            assert ev["reason"] == "restored" and ev["order"] == list(line)
            assert out_b.path is not None and out_b.path.path_id == a.path_id
            assert (out_b.references.epoch, out_b.references.seq) == (2, 1)
            assert b.dropped == {}  # every stored reference was near its robot
        ra = {r.robot_id: r for r in out_a.references.refs}
        assert [r.robot_id for r in out_b.references.refs] == list(ra)
        steps.append(max(abs(r.s_m - prev[r.robot_id].s_m) for r in out_b.references.refs))
        diffs.append(
            {
                r.robot_id: {f: getattr(ra[r.robot_id], f) - getattr(r, f) for f in FIELDS}
                for r in out_b.references.refs
            }
        )
        prev = {r.robot_id: r for r in out_b.references.refs}
    assert b.order == a.order and b.states == a.states and b.path_id == a.path_id
    return steps, diffs


def worst(diffs: list[Diffs], field: str, robots: Iterable[str] | None = None) -> float:
    return max(
        abs(d[rid][field]) for d in diffs for rid in (d if robots is None else robots) if rid in d
    )


def test_restarted_coordinator_continues_the_line_exactly() -> None:
    steps, diffs = restart_and_compare(lose=None)
    cfg = CoordinatorConfig.from_scenario(scenario())
    assert max(steps) <= (cfg.speed_mps + cfg.propagation.spacing_rate_mps) * DT_S
    # B's speed filter starts from the stored speeds and a re-anchored offset; after 1.5 s the
    # followers' references are A's (the difference decays with the 0.1 s speed filter: measured
    # 1e-9 then) ...
    late = diffs[3 * RATE_HZ // 2 :]
    for f in FIELDS:
        assert worst(late, f, ("tb1", "tb2", "tb3")) < 1e-6
    # ... and the leader's trails A's by the one frame interval B could not know: B's first
    # frame has no frame before it, so its leader reference did not advance then (nothing
    # jumps), and it runs at V_cmd from there, exactly as A's
    lead = [d["tb0"] for d in diffs]
    assert all(d["s_m"] == pytest.approx(cfg.speed_mps * DT_S, abs=1e-6) for d in lead)
    assert all(
        math.hypot(d["x_m"], d["y_m"]) == pytest.approx(cfg.speed_mps * DT_S, abs=1e-6)
        for d in lead
    )
    for f in ("theta_rad", "u_mps", "omega_radps"):
        assert worst(late, f, ("tb0",)) < 1e-6


def test_restarted_coordinator_after_a_loss_continues_without_a_jump() -> None:
    """Offsets still slewing (the gap of the lost robot closing): B anchors them to where the
    leader is at its first frame, so nothing jumps; it trails A by at most one frame's V dt."""
    steps, diffs = restart_and_compare(lose="tb1")
    cfg = CoordinatorConfig.from_scenario(scenario())
    assert max(steps) <= (cfg.speed_mps + cfg.propagation.spacing_rate_mps) * DT_S
    assert worst(diffs, "s_m") <= (cfg.speed_mps + cfg.propagation.spacing_rate_mps) * DT_S
    # the reference speed differs by one filter step of the slewing rate, then decays
    alpha = 1.0 - math.exp(-DT_S / cfg.propagation.speed_tau_s)
    assert worst(diffs, "u_mps") <= alpha * cfg.speed_mps + 1e-9


def test_restarted_while_the_line_waits_it_resumes_the_commanded_speed_and_takes_a_turn() -> None:
    # The leader's stored reference runs at the slowed line speed while a gap closes; the
    # restarted core must resume V_cmd (from the roster), not that speed, and a turn due before
    # its first frame bends the path from the stored leader reference.
    sc = scenario()
    a = CoordinatorCore.from_scenario(sc)
    fleet = Fleet.start(a)
    fleet.run(3.0)
    fleet.kill("tb1")
    outs = fleet.run(5.0)
    assert outs[-1].v_line_mps < sc.fleet.speed_mps  # waiting for tb2 and tb3 to close up
    resume = from_snapshots(snapshots_of(fleet, fleet.outs), a.cfg)
    assert resume is not None and resume.speed_mps == sc.fleet.speed_mps
    b = CoordinatorCore.resumed(CoordinatorConfig.from_scenario(sc), resume)
    assert b.v_cmd_mps == sc.fleet.speed_mps
    s_lead = resume.references["tb0"].s_m
    turn = TeleopCommand(seq=1, stamp_ns=0, kind=TeleopKind.TURN, value=0.3, source="restart")
    assert b.on_teleop(turn) is None
    for rid in ("tb0", "tb2", "tb3"):
        b.on_alive(rid, True)
    out = fleet.step(b)
    assert out.v_line_mps < sc.fleet.speed_mps  # it goes on waiting, from the stored speed
    bend = b.path.evaluate(s_lead + b.cfg.bend_m + 0.1)
    assert float(bend.theta_rad) == pytest.approx(0.3, abs=1e-6)


def test_restore_without_a_stored_path_is_a_fresh_start() -> None:
    core = CoordinatorCore.from_scenario(scenario())
    assert from_snapshots({}, core.cfg) is None
    fleet = Fleet.start(core)
    out = fleet.step()
    snaps = snapshots_of(fleet, [replace(out, path=None)])
    assert snaps and from_snapshots(snaps, core.cfg) is None


def test_restore_after_estop_stays_latched_and_a_stopped_line_stays_stopped() -> None:
    sc = scenario()
    for kind, expect in ((TeleopKind.ESTOP, RobotState.HOLD), (TeleopKind.STOP, None)):
        a = CoordinatorCore.from_scenario(sc)
        fleet = Fleet.start(a)
        a.on_teleop(TeleopCommand(seq=1, stamp_ns=10**9, kind=kind, value=0.0, source="t"))
        fleet.run(2.0)
        resume = from_snapshots(snapshots_of(fleet, fleet.outs), a.cfg)
        assert resume is not None
        b = CoordinatorCore.resumed(a.cfg, resume)
        assert b.estopped is (kind is TeleopKind.ESTOP)
        assert (b.v_cmd_mps == 0.0) is (kind is TeleopKind.STOP)
        out = fleet.step(b)
        if expect is not None:
            assert set(b.states.values()) == {expect}
            assert out.references.estop
        assert out.references.refs[0].u_mps == pytest.approx(0.0, abs=1e-9)


# --- over real zenoh: liveliness in, restart from the agents' answers -----------------------------


FLEET = "faulttest"


def _wait(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.01)


class FakeAgents:
    """The agents' side of the bus: liveliness tokens and the state queryables (the contract of
    conga.agent_state), answering with whatever they are told to hold."""

    def __init__(self, session: zenoh.Session) -> None:
        self.held: dict[str, tuple[References | None, PathMessage | None, Roster | None]] = {}
        self.queries = 0
        self._session = session
        self._queryables = [
            session.declare_queryable(keys.agent_state(FLEET, rid), self._answerer(rid))
            for rid in IDS
        ]
        # declared after the queryables, as agents do: a token seen is an agent that answers
        self.tokens = {
            rid: session.liveliness().declare_token(keys.agent_alive(FLEET, rid)) for rid in IDS
        }

    def _answerer(self, rid: str) -> Callable[[zenoh.Query], None]:
        def answer(query: zenoh.Query) -> None:
            self.queries += 1
            refs, path, roster = self.held.get(rid, (None, None, None))
            own = None if refs is None else refs.of(rid)
            status = agent_status(
                rid, 0, 0.0 if own is None else own.s_m, status=Status.STALE_REFERENCE
            )
            for payload in replies(status, refs, path, roster):
                query.reply(keys.agent_state(FLEET, rid), payload)

        return answer

    def close(self) -> None:
        for q in self._queryables:
            q.undeclare()
        for token in self.tokens.values():
            token.undeclare()


def test_restart_over_zenoh_and_liveliness_loss(tmp_path: FsPath) -> None:
    coord_port, test_port = free_ports(2)
    sc = scenario()
    got: queue.Queue[Message] = queue.Queue()
    with (
        open_session(BusConfig(listen=(endpoint(coord_port),))) as coord_session,
        open_session(
            BusConfig(listen=(endpoint(test_port),), connect=(endpoint(coord_port),))
        ) as test,
    ):
        agents = FakeAgents(test)
        subs = [
            test.declare_subscriber(k, lambda s: got.put(decode_any(s.payload.to_bytes())))
            for k in (keys.references(FLEET), keys.path(FLEET), keys.roster(FLEET))
        ]
        frame_pub = test.declare_publisher(keys.frames(FLEET))
        try:
            # 1. a fresh start: the agents answer, but hold no path
            tel = Telemetry(run_id="t", process="coordinator", rrd_path=tmp_path / "a.rrd")
            first = CoordinatorLoop(
                core=CoordinatorCore.from_scenario(sc, epoch=1),
                session=coord_session,
                telemetry=tel,
                fleet=FLEET,
            )
            _wait(lambda: _queryables_seen(coord_session), 5.0, "the agents' queryables")
            agents.queries = 0
            first.start()
            assert not first.restored and agents.queries == len(IDS)
            fleet = Fleet.start(first.core)
            _wait(lambda: frame_pub.matching_status.matching, 5.0, "the frame subscriber")
            held = _drive(first, fleet, frame_pub, got, frames=range(0, 20))
            first.close()
            tel.close()
            # 2. the coordinator died; the agents hold what it last sent; a new one starts
            last: References = held["references"]
            agents.held = {rid: (last, held["path"], held["roster"]) for rid in IDS}
            tel = Telemetry(run_id="t", process="coordinator", rrd_path=tmp_path / "b.rrd")
            second = CoordinatorLoop(
                core=CoordinatorCore.from_scenario(sc, epoch=2),
                session=coord_session,
                telemetry=tel,
                fleet=FLEET,
            )
            second.start()
            assert second.restored
            assert second.core.path_id == first.core.path_id and second.core.order == IDS
            after = _drive(second, fleet, frame_pub, got, frames=range(20, 25))
            refs: References = after["references"]
            # continued, not restarted: the next frames, the second coordinator's own stream
            # (its epoch, counting from 1), every reference on from the stored one, no jump
            assert refs.frame == 24 and refs.epoch == 2 != last.epoch
            assert 1 <= refs.seq <= 5
            for rid in IDS:
                now, then = refs.of(rid), last.of(rid)
                assert now is not None and then is not None
                assert abs(now.s_m - then.s_m) < 5 * 0.25 * DT_S
            # 3. an agent's token goes: tb3 is lost at the next frame
            agents.tokens.pop("tb3").undeclare()
            _wait(lambda: _alive_in_inbox(second), 5.0, "the liveliness change")
            _drive(second, fleet, frame_pub, got, frames=range(25, 27))
            assert second.core.order == ("tb0", "tb1", "tb2")
            assert second.core.states["tb3"] is RobotState.LOST
            second.close()
            tel.close()
        finally:
            for sub in subs:
                sub.undeclare()
            agents.close()
    texts = read_recording(tmp_path / "b.rrd").text_events()
    reasons = [json.loads(t)["reason"] for _, e, t in texts if e == "events/roster"]
    assert reasons == ["restored", "liveliness"]


def _queryables_seen(session: zenoh.Session) -> bool:
    replies_seen = list(session.get(keys.all_agent_state(FLEET), timeout=1.0))
    return len(replies_seen) >= len(IDS)


def _alive_in_inbox(loop: CoordinatorLoop) -> bool:
    loop.step(0.01)  # drains the inbox: liveliness changes go to the core
    return bool(loop.core._alive_events) or loop.core._alive.get("tb3") is False


def _drive(
    loop: CoordinatorLoop,
    fleet: Fleet,
    frame_pub: zenoh.Publisher,
    got: queue.Queue[Message],
    *,
    frames: range,
) -> dict[str, Any]:
    """Publish frames, step the loop until each frame's references are back; return the last
    References, path and roster seen."""
    last: dict[str, Any] = {}
    for k in frames:
        fleet.k = k
        deadline = time.monotonic() + 20.0  # generous: a loaded 2-core machine
        seen: References | None = None
        sent_s = -math.inf
        while seen is None and time.monotonic() < deadline:
            if time.monotonic() - sent_s > 1.0:  # (again, if a new subscriber was not routed
                sent_s = time.monotonic()  # yet: the repeat is an old frame, dropped)
                frame_pub.put(fleet.frame_msg().encode())
            loop.step(0.02)
            while not got.empty():
                msg = got.get_nowait()
                if isinstance(msg, References):
                    last["references"] = msg
                    if msg.frame == k:
                        seen = msg
                        for r in msg.refs:  # tracked perfectly
                            fleet.poses[r.robot_id] = Pose2D(r.x_m, r.y_m, r.theta_rad)
                elif isinstance(msg, PathMessage):
                    last["path"] = msg
                elif isinstance(msg, Roster):
                    last["roster"] = msg
        assert seen is not None, f"frame {k}: no references"
        assert {r.robot_id for r in seen.refs} >= set(loop.core.order)
    return last
