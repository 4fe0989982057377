"""The agent's defences, without Zenoh: input order, the estop latch, lost coordinator, bad mocap.

Replays and duplicates are dropped (:class:`AgentInputs`, :mod:`conga.freshness`), a forged
message far ahead is never adopted, replays cannot lift an estop, a vanished coordinator stops the
robot at the next frame, odometry jumps are not dead-reckoned, and the closed loop (agent core +
the simulator's mocap model as frames + unicycle kinematics) rides through dropped, delayed and
outlier frames, and stops on a pose stale beyond the stale limit.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import msgspec.structs as structs
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from conga.agent import AgentConfig, AgentCore
from conga.agent.estop import MAX_PENDING, OLD_RELEASE, REPLAY, EstopLatch
from conga.control import ZERO, Command
from conga.geometry import Pose2D
from conga.kinds import TURTLEBOT3
from conga.kinematics import unicycle_step
from conga.messages import (
    BodyPose,
    Frame,
    PathMessage,
    References,
    RobotRef,
    RobotState,
    Role,
    Roster,
    Segment,
    Status,
    TeleopCommand,
    TeleopKind,
)
from conga.pose_filter import FilterConfig
from services.common.runner import parse_common
from services.robot_agent.app import build_parser
from services.robot_agent.inputs import (
    AHEAD_MESSAGE,
    MAX_AHEAD,
    NOT_MINE,
    OLD_MESSAGE,
    OTHER_COORDINATOR,
    AgentInputs,
)
from services.simulation.frames import FrameMaker
from services.simulation.noise import Measurement, MocapModel, NoiseConfig

RID = "tb0"
DT_NS = round(1e9 / 120)
SOURCE = "mocap_sim"
COORDINATOR = 5  # the coordinator's epoch


def config(**changes: object) -> AgentConfig:
    cfg = AgentConfig(
        robot_id=RID, kind="turtlebot3", law="paper", gains=TURTLEBOT3.gains,
        limits=TURTLEBOT3.limits,
    )  # fmt: skip
    return replace(cfg, **changes)  # type: ignore[arg-type]


def body(x: float = 0.0, y: float = 0.0, th: float = 0.0, robot: str = RID) -> BodyPose:
    return BodyPose(robot, x, y, th, True)


def frame(k: int, x: float = 0.0, *, epoch: int = 1, stamp_ns: int | None = None) -> Frame:
    stamp = k * DT_NS if stamp_ns is None else stamp_ns
    return Frame(
        seq=k, stamp_ns=stamp, source=SOURCE, epoch=epoch, frame=k, sent_ns=stamp, wall_ns=1,
        bodies=(body(x), body(9.0, robot="tb1")),
    )  # fmt: skip


def robot_ref(x: float = 0.0, u: float = 0.15, robot: str = RID) -> RobotRef:
    return RobotRef(robot, 0, Role.LEADER, x, x, 0.0, 0.0, u, 0.0, 0.0, body(x, robot=robot))


def refs(
    k: int,
    x: float = 0.0,
    *,
    seq: int | None = None,
    epoch: int = COORDINATOR,
    stamp_ns: int | None = None,
    robot: str = RID,
) -> References:
    stamp = k * DT_NS if stamp_ns is None else stamp_ns
    return References(
        seq=k if seq is None else seq, stamp_ns=stamp, epoch=epoch, frame_source=SOURCE,
        frame_epoch=1, frame=k, frame_sent_ns=stamp, frame_wall_ns=2, path_id=0, v_cmd_mps=0.15,
        v_line_mps=0.15, estop=False, refs=(robot_ref(x, robot=robot),),
    )  # fmt: skip


def teleop(kind: TeleopKind, stamp_ns: int, seq: int, source: str = "keyboard") -> TeleopCommand:
    return TeleopCommand(seq=seq, stamp_ns=stamp_ns, kind=kind, value=0.0, source=source)


# --- the order of frames ---------------------------------------------------------------------------


def test_frames_drop_replays_and_duplicates() -> None:
    inputs = AgentInputs(RID)
    verdicts = [inputs.offer_frame(frame(k), wall_s=0.01 * i) for i, k in enumerate(
        (5, 6, 6, 3, 7, 20, 8, 21)
    )]  # fmt: skip
    assert verdicts == [
        None, None, "frame_old", "frame_old", None, None, "frame_old", None,
    ]  # fmt: skip
    assert inputs.frame is not None and inputs.frame.frame.frame == 21
    assert inputs.frames_seen == 5


def test_a_forged_frame_far_ahead_is_never_adopted() -> None:
    """Was: a forged future tick was taken, and three real ones in a row took the clock back.
    Now the forgery is dropped outright and every real frame is used."""
    inputs = AgentInputs(RID)
    assert inputs.offer_frame(frame(100), 0.0) is None
    assert inputs.offer_frame(frame(10**12, stamp_ns=101 * DT_NS), 0.001) == "frame_ahead"
    assert inputs.offer_frame(frame(101, stamp_ns=10**15), 0.002) == "frame_ahead"  # stamp
    assert [inputs.offer_frame(frame(k), 0.01 * k) for k in (101, 102, 103, 104)] == [None] * 4
    assert inputs.frame is not None and inputs.frame.frame.frame == 104


@given(st.lists(st.integers(min_value=0, max_value=999), max_size=60))
def test_replayed_frames_never_move_the_clock_back(replays: list[int]) -> None:
    """Old frames of the followed source are dropped, even in runs and after a long silence."""
    inputs = AgentInputs(RID)
    assert inputs.offer_frame(frame(1000), 0.0) is None
    accepted = [inputs.offer_frame(frame(k), 10.0 + i) for i, k in enumerate(replays)]
    assert all(a == "frame_old" for a in accepted)
    assert inputs.frame is not None and inputs.frame.frame.frame == 1000


def test_a_restarted_frame_source_is_followed_after_the_silence() -> None:
    inputs = AgentInputs(RID)
    for k in range(100, 110):
        assert inputs.offer_frame(frame(k), 0.01 * k) is None
    # a new epoch from 0 is not taken while the old source is alive (a stranger)...
    for k in range(110, 120):
        assert inputs.offer_frame(frame(k - 110, epoch=2), 0.01 * k) == "frame_other_epoch"
        assert inputs.offer_frame(frame(k), 0.01 * k + 0.001) is None
    # ...but once that has been silent 0.3 s, three consecutive frames make the new stream
    got = [inputs.offer_frame(frame(k, epoch=2), 1.5 + 0.01 * k) for k in range(5)]
    assert got == ["frame_other_epoch", "frame_other_epoch", None, None, None]
    held = inputs.frame
    assert held is not None and (held.frame.epoch, held.frame.frame) == (2, 4)
    assert inputs.offer_frame(frame(120), 1.6) == "frame_other_epoch"  # the old one is old now


# --- AgentInputs: references, path, roster ---------------------------------------------------------


def test_inputs_keep_the_newest_of_this_robot_only() -> None:
    inputs = AgentInputs(RID)
    assert inputs.offer_frame(frame(10, x=1.0), 0.0) is None
    assert inputs.offer_frame(frame(9, x=9.0), 0.0) == "frame_old"  # a replay
    assert inputs.offer_frame(frame(10, x=9.0), 0.0) == "frame_old"  # a duplicate
    assert inputs.offer_references(refs(10, x=2.0), 0.0) is None
    assert inputs.offer_references(refs(11, x=9.0, robot="tb1"), 0.0) == NOT_MINE
    assert inputs.offer_references(refs(4, x=9.0), 0.0) == "references_old"
    assert inputs.offer_references(refs(10, x=9.0), 0.0) == "references_old"
    assert inputs.frame is not None and inputs.frame.frame.body(RID) == body(1.0)
    held = inputs.references
    assert held is not None and held.mine.x_m == 2.0 and held.references == refs(10, x=2.0)


def test_a_forged_future_reference_is_never_adopted() -> None:
    """Was: a forged reference far ahead was held until the next real one replaced it. Now it is
    dropped outright (seq or stamp too far ahead), and the real stream goes on."""
    inputs = AgentInputs(RID)
    inputs.offer_frame(frame(10), 0.0)
    assert inputs.offer_references(refs(10, x=1.0), 0.0) is None
    assert inputs.offer_references(refs(11, x=50.0, seq=2**62), 0.001) == "references_ahead"
    far = refs(11, x=50.0, stamp_ns=11 * DT_NS + 10**12)  # the next seq, stamped 1000 s ahead
    assert inputs.offer_references(far, 0.001) == "references_ahead"
    assert inputs.offer_references(refs(11, x=1.1), 0.008) is None
    held = inputs.references
    assert held is not None and held.references.frame == 11 and held.mine.x_m == 1.1
    # the next one is kept against an older one that comes late
    assert inputs.offer_references(refs(12, x=1.2), 0.016) is None
    assert inputs.offer_references(refs(11, x=1.1), 0.017) == "references_old"


def path_msg(epoch: int, path_id: int, seq: int) -> PathMessage:
    line = Segment(
        kind="line", k=1, periodic=False, knots=(0.0, 0.0, 1.0, 1.0),
        coeffs=((0.0, 0.0), (1.0, 0.0)), u_lo=0.0, u_hi=1.0, s0_m=0.0, length_m=1.0,
    )  # fmt: skip
    return PathMessage(
        seq=seq, stamp_ns=0, epoch=epoch, path_id=path_id, s_start_m=0.0, s_end_m=1.0,
        segments=(line,), samples_xy=((0.0, 0.0), (1.0, 0.0)),
    )  # fmt: skip


def roster_msg(epoch: int, seq: int) -> Roster:
    return Roster(
        seq=seq, stamp_ns=0, epoch=epoch, order=(RID,), leader=RID,
        states={RID: RobotState.LEADER}, spacing_m=1.0, speed_mps=0.18,
    )  # fmt: skip


def test_path_and_roster_replays_drop_until_a_coordinator_comes_back() -> None:
    """Per coordinator epoch, newest first; a restarted coordinator (a new epoch, counting from 0
    again) is taken once its references are followed, and the old one's are then strangers."""
    inputs = AgentInputs(RID)
    assert inputs.offer_references(refs(1000, seq=50), 0.0) is None
    assert inputs.offer_path(path_msg(COORDINATOR, 3, seq=1)) is None
    assert inputs.offer_path(path_msg(COORDINATOR, 3, seq=2)) is None  # the 1 s republish
    assert inputs.offer_path(path_msg(COORDINATOR, 2, seq=3)) == OLD_MESSAGE  # an older path
    assert inputs.offer_path(path_msg(COORDINATOR, 3, seq=1)) == OLD_MESSAGE  # a replay
    assert inputs.offer_roster(roster_msg(COORDINATOR, 5)) is None
    assert inputs.offer_roster(roster_msg(COORDINATOR, 4)) == OLD_MESSAGE
    restarted = COORDINATOR + 1
    assert inputs.offer_path(path_msg(restarted, 0, seq=0)) == OTHER_COORDINATOR  # not yet
    # the coordinator restarts: its references are followed after the old ones' silence
    assert inputs.offer_references(refs(1100, seq=0, epoch=restarted), 1.0) == (
        "references_other_epoch"
    )
    assert inputs.offer_references(refs(1101, seq=1, epoch=restarted), 1.01) is None
    assert inputs.path is None and inputs.roster is None  # the old coordinator's: forgotten
    assert inputs.offer_path(path_msg(restarted, 0, seq=0)) is None
    assert inputs.offer_roster(roster_msg(restarted, 0)) is None
    assert inputs.offer_path(path_msg(COORDINATOR, 3, seq=1)) == OTHER_COORDINATOR  # once only
    assert inputs.offer_roster(roster_msg(COORDINATOR, 6)) == OTHER_COORDINATOR
    assert inputs.path is not None and (inputs.path.epoch, inputs.path.path_id) == (restarted, 0)


def test_a_forged_path_or_roster_far_ahead_is_not_kept_over_the_genuine_ones() -> None:
    """A well-formed roster (or path) of the followed coordinator with a seq 10^12 ahead would be
    kept and every genuine one after it dropped as old, and served to a restarted coordinator:
    it is dropped instead, and the genuine ones go on."""
    inputs = AgentInputs(RID)
    assert inputs.offer_references(refs(1000, seq=50), 0.0) is None
    assert inputs.offer_roster(roster_msg(COORDINATOR, 5)) is None
    assert inputs.offer_path(path_msg(COORDINATOR, 3, seq=1)) is None
    assert inputs.offer_roster(roster_msg(COORDINATOR, 10**12)) == AHEAD_MESSAGE
    assert inputs.offer_path(path_msg(COORDINATOR, 3, seq=10**12)) == AHEAD_MESSAGE
    assert inputs.offer_path(path_msg(COORDINATOR, 10**9, seq=2)) == AHEAD_MESSAGE
    assert inputs.offer_roster(roster_msg(COORDINATOR, 6)) is None
    assert inputs.offer_path(path_msg(COORDINATOR, 4, seq=2)) is None
    assert inputs.roster is not None and inputs.roster.seq == 6
    assert inputs.path is not None and (inputs.path.path_id, inputs.path.seq) == (4, 2)
    # a step of MAX_AHEAD is still taken (an agent that missed many republishes)
    assert inputs.offer_roster(roster_msg(COORDINATOR, 6 + MAX_AHEAD)) is None


# --- the estop latch -------------------------------------------------------------------------------


def test_replays_cannot_lift_an_estop() -> None:
    latch = EstopLatch(RID)
    estop1, release1 = teleop(TeleopKind.ESTOP, 100, 0), teleop(TeleopKind.RELEASE, 200, 1)
    estop2 = teleop(TeleopKind.ESTOP, 300, 2)
    for cmd in (estop1, release1, estop2):
        assert latch.offer(cmd) is None
    assert [latch.update(t) for t in (100, 200, 300)] == [True, False, True]
    assert latch.offer(release1) == REPLAY  # the same message again
    assert latch.offer(structs.replace(release1, seq=99)) == OLD_RELEASE  # older than the stop
    assert latch.update(10_000) is True
    late_estop = teleop(TeleopKind.ESTOP, 250, 3)  # an estop is never too old: it applies at once
    assert latch.offer(teleop(TeleopKind.RELEASE, 400, 4)) is None
    assert latch.update(400) is False
    assert latch.offer(late_estop) is None
    assert latch.update(401) is True


def test_a_far_future_command_does_not_hold_up_an_estop() -> None:
    latch = EstopLatch(RID)
    assert latch.offer(teleop(TeleopKind.RELEASE, 10**18, 0, source="forger")) is None
    for i in range(MAX_PENDING + 5):  # a flood of future releases...
        latch.offer(teleop(TeleopKind.RELEASE, 10**17 + i, i, source="flood"))
    assert latch.pending == MAX_PENDING
    assert latch.offer(teleop(TeleopKind.ESTOP, 5 * DT_NS, 1)) is None  # ...cannot push this out
    assert latch.update(5 * DT_NS) is True


# --- the core: estop, lost coordinator, implausible inputs ----------------------------------------


def x_at(k: int) -> float:
    return 0.15 * k * DT_NS * 1e-9


def drive(core: AgentCore, k: int, **kw: object) -> tuple[Command, Status]:
    """Robot on its reference at x = 0.15 t, moving at 0.15 m/s: its odometry, then frame k."""
    core.on_odometry(k * DT_NS, (x_at(k), 0.0, 0.0))
    args: dict[str, object] = {
        "stamp_ns": k * DT_NS, "measured": body(x_at(k)), "reference": robot_ref(x_at(k)),
        "reference_stamp_ns": k * DT_NS,
    }  # fmt: skip
    cmd, status, _ = core.on_frame(**{**args, **kw})  # type: ignore[arg-type]
    return cmd, status


@pytest.mark.parametrize("source", ["keyboard", "script"])
def test_estop_zeroes_the_next_frame_and_latches_until_release(source: str) -> None:
    """Keyboard: stamped with the frame its sender saw (k=50), it arrives after the agent
    answered that frame: zero from frame 51, one control period. Script: due at frame 50, sent
    early: zero at frame 50 itself."""
    core = AgentCore(config())
    zero_from: dict[Status, int] = {}
    for k in range(200):
        if source == "keyboard" and k == 51:
            core.teleop(teleop(TeleopKind.ESTOP, 50 * DT_NS, 0))
        if source == "script" and k == 0:
            core.teleop(teleop(TeleopKind.ESTOP, 50 * DT_NS, 0, source="script"))
            core.teleop(teleop(TeleopKind.RELEASE, 150 * DT_NS, 1, source="script"))
        if source == "keyboard" and k == 150:
            core.teleop(teleop(TeleopKind.RELEASE, 149 * DT_NS, 1))
        cmd, status = drive(core, k)
        zero_from.setdefault(status, k)
        if status is Status.ESTOP:
            assert (cmd.u_mps, cmd.omega_radps) == (0.0, 0.0)
        else:
            assert cmd.u_mps == pytest.approx(0.15)
    estop_frame = 50
    assert zero_from[Status.ESTOP] - estop_frame <= 1
    assert zero_from[Status.ESTOP] == (51 if source == "keyboard" else 50)
    # latched for the whole 100 frames in between, tracking again once released
    assert core.estopped is False


def test_a_gone_coordinator_stops_the_robot_at_once_and_fresh_references_resume() -> None:
    core = AgentCore(config())
    for k in range(20):
        assert drive(core, k)[1] is Status.TRACKING
    # the token went between frames 19 and 20: the references of frame 19 are only 1 frame old
    cmd, status = drive(
        core, 20, reference=robot_ref(x_at(19)), reference_stamp_ns=19 * DT_NS,
        coordinator_alive=False,
    )  # fmt: skip
    assert status is Status.STALE_REFERENCE and (cmd.u_mps, cmd.omega_radps) == (0.0, 0.0)
    # a coordinator is back with fresh references: tracking at once
    cmd, status = drive(core, 21)
    assert status is Status.TRACKING and cmd.u_mps == pytest.approx(0.15)


def test_messages_from_the_future_are_not_used() -> None:
    """References stamped beyond stale_s after the frame are not real: zero. A frame that far
    ahead of the stream never reaches the core (AgentInputs drops it), so the estimate holds."""
    core = AgentCore(config())
    drive(core, 10)
    far = 10 + 30  # 0.25 s ahead: beyond the 0.2 s stale limit
    cmd, status = drive(core, 11, reference=robot_ref(5.0), reference_stamp_ns=far * DT_NS)
    assert status is Status.STALE_REFERENCE and cmd.u_mps == 0.0
    inputs = AgentInputs(RID)
    for k in range(13):
        assert inputs.offer_frame(frame(k, x_at(k)), k * 0.008) is None
    forged = frame(13, x=3.0, stamp_ns=13 * DT_NS + 10**13)
    assert inputs.offer_frame(forged, 0.105) == "frame_ahead"
    held = inputs.frame
    assert held is not None
    drive(core, 12, measured=held.frame.body(RID))
    assert core.estimate is not None
    assert core.estimate.x_m == pytest.approx(x_at(12), abs=1e-9)


def test_an_odometry_jump_is_not_dead_reckoned() -> None:
    """Odometry teleports 2 m in one step (a forgery, a reset base): the estimate does not move."""
    core = AgentCore(config(filter=FilterConfig.for_noise(0.05)))  # blended: a jump would stick
    for k in range(10):
        drive(core, k)
    x9 = x_at(9)
    core.on_odometry(10 * DT_NS, (x9 + 2.0, 0.0, 0.0))
    assert core.odometry_jumps == 1
    assert core.estimate is not None and core.estimate.x_m == pytest.approx(x9, abs=1e-9)
    # the next, consistent step is used again
    core.on_odometry(11 * DT_NS, (x9 + 2.001, 0.0, 0.0))
    assert core.estimate.x_m == pytest.approx(x9 + 0.001, abs=1e-9)
    assert core.odometry_jumps == 1


def test_a_restarted_base_odometry_is_a_new_frame_not_a_jump() -> None:
    """A restarted driver announces a new odometry epoch (its frame restarts at the origin)."""
    core = AgentCore(config(filter=FilterConfig.for_noise(0.05)))
    for k in range(10):
        drive(core, k)
    x9 = x_at(9)
    core.on_odometry(10 * DT_NS, (0.0, 0.0, 0.0), epoch=1)
    core.on_odometry(11 * DT_NS, (0.001, 0.0, 0.0), epoch=1)
    assert core.odometry_jumps == 0
    assert core.estimate is not None and core.estimate.x_m == pytest.approx(x9 + 0.001, abs=1e-9)


# --- mocap degradation in the closed loop ----------------------------------------------------------

SPEED = 0.15


def closed_loop(
    model: MocapModel, ticks: int, filter_cfg: FilterConfig, robots: tuple[str, ...] = (RID,)
) -> tuple[np.ndarray, list[tuple[int, Status]], AgentCore]:
    """A unicycle driven by the agent core along y = 0 at 0.15 m/s, measured by ``model`` into
    frames as mocap_sim makes them; the references of each frame are the point of the line at the
    frame's stamp (a coordinator computes them from the frame). The agent computes when a frame
    comes (none: the base keeps its command); odometry is the base's, every tick.

    Returns the distance of the robot to the reference of the current tick, per tick; the
    (tick, status) of each frame; and the core.
    """
    core = AgentCore(config(filter=filter_cfg))
    maker = FrameMaker(robots, dt_ns=DT_NS, epoch=1)
    truth = Pose2D(x_m=0.0, y_m=0.0, theta_rad=0.0)
    cmd = ZERO
    errors, statuses = [], []
    for k in range(ticks):
        core.on_odometry(k * DT_NS, truth)
        others = {r: (5.0, 5.0, 0.0) for r in robots if r != RID}
        for f in maker.frames(
            k, model.step(k, {RID: (truth.x_m, truth.y_m, truth.theta_rad), **others})
        ):
            x_ref = SPEED * f.stamp_ns * 1e-9
            cmd, status, _ = core.on_frame(
                stamp_ns=f.stamp_ns,
                measured=f.body(RID),
                reference=robot_ref(x_ref, u=SPEED),
                reference_stamp_ns=f.stamp_ns,
            )
            statuses.append((k, status))
        errors.append(math.hypot(truth.x_m - SPEED * k * DT_NS * 1e-9, truth.y_m))
        truth = unicycle_step(truth, cmd, DT_NS * 1e-9)
    return np.array(errors), statuses, core


class Faulty(MocapModel):
    """The simulator's mocap model with fault windows switched on at given ticks."""

    def __init__(self, cfg: NoiseConfig, faults: dict[int, tuple[str, float, float]]) -> None:
        super().__init__(cfg, [RID], dt_ns=DT_NS)
        self.faults = faults
        self.published: list[tuple[int, int]] = []  # (measured tick, published tick)

    def step(self, tick: int, truths):  # type: ignore[no-untyped-def]
        if tick in self.faults:
            kind, value, until_s = self.faults[tick]
            if kind == "dropout":
                self.set_dropout(RID, until_s)
            else:
                self.set_extra_delay(value, until_s)
        out: list[Measurement] = super().step(tick, truths)
        self.published += [(f.tick, tick) for f in out]
        return out


def degraded_run() -> tuple[np.ndarray, list[tuple[int, Status]], AgentCore, Faulty]:
    """On top of 5 % random dropouts and 1-1.5 m outliers in 5 % of the frames: 0.15 s without
    frames at t = 2 s, 80 ms of extra latency for 1 s at t = 4 s."""
    cfg = NoiseConfig(
        noise_std_m=0.001, noise_std_rad=0.002, seed=4, dropout_prob=0.05, outlier_prob=0.05,
        outlier_min_m=1.0, outlier_max_m=1.5,
    )  # fmt: skip
    model = Faulty(cfg, {240: ("dropout", 0.0, 2.15), 480: ("delay", 80.0, 5.0)})
    errors, statuses, core = closed_loop(model, 840, FilterConfig())
    return errors, statuses, core, model


def test_dropped_and_outlier_frames_are_ridden_through() -> None:
    """The robot tracks within 2 mm through the dropouts and outliers (0.3 mm measured)."""
    errors, statuses, core, model = degraded_run()
    assert {s for _, s in statuses} == {Status.TRACKING}
    assert float(np.max(errors[60:480])) < 0.002  # (0.23 mm measured)
    assert core.rejected >= 20  # the outliers were there, and gated out
    late = {measured: published - measured for measured, published in model.published}
    assert not set(late) & set(range(240, 258))  # nothing measured in the dropout window
    assert {late[k] for k in range(480, 600) if k in late} == {10}  # 80 ms: 10 ticks late
    assert {late[k] for k in range(0, 480) if k in late} == {0}
    assert [m for m, _ in model.published] == sorted(late)  # in order, none twice


def test_delayed_frames_are_ridden_through() -> None:
    """The 80 ms of extra latency (t = 4..5 s) and after: still within 2 mm (0.3 mm before)."""
    errors, statuses, _, _ = degraded_run()
    assert {s for _, s in statuses} == {Status.TRACKING}
    assert float(np.max(errors[480:])) < 0.002


def test_a_pose_stale_beyond_the_limit_stops_the_robot() -> None:
    """tb0 is not seen for 1 s (tb1 is: the frames go on, tb0's body marked lost in them)."""

    class Dropout(MocapModel):
        def step(self, tick: int, truths):  # type: ignore[no-untyped-def]
            if tick == 240:
                self.set_dropout(RID, until_s=3.0)  # 1 s without tb0
            return super().step(tick, truths)

    robots = (RID, "tb1")
    model = Dropout(NoiseConfig(noise_std_m=0.001, seed=4), robots, dt_ns=DT_NS)
    errors, statuses, _ = closed_loop(model, 960, FilterConfig(), robots)
    assert [k for k, _ in statuses] == list(range(960))  # a frame every tick
    by_tick = dict(statuses)
    stale = [k for k, s in statuses if s is Status.STALE_POSE]
    back = next(k for k in range(240, 600) if k * DT_NS >= 3_000_000_000)  # first frame again
    # tb0's last measurement is of tick 239: stale once > 0.2 s old (25 frames later)
    assert stale == list(range(239 + 25, back))
    assert by_tick[back] is Status.TRACKING
    assert errors[back - 1] > 0.1  # it stood still while the reference moved on...
    assert float(np.max(errors[-120:])) < 0.01  # ...and caught up within 5 s


def test_the_agent_runs_with_the_short_lease_it_is_given() -> None:
    """A hung agent is noticed after its transport lease: the launcher passes 250 ms."""
    scenario = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "tb3_conga.toml"
    ns = build_parser().parse_args([str(scenario), "--robot", "tb0", "--lease-ms", "250"])
    bus = parse_common("robot_agent_tb0", ns).bus
    assert bus.lease_ms == 250
    assert bus.to_zenoh().get_json("transport/link/tx/lease") == "250"
