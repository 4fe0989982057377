"""The agent's defences, without Zenoh: input order, the estop latch, lost coordinator, bad mocap.

Replays and duplicates are dropped (:class:`TickOrder`, :class:`AgentInputs`), a forged future
message cannot block the real stream, replays cannot lift an estop, a vanished coordinator stops
the robot at the next tick, odometry jumps are not dead-reckoned, and the closed loop (agent core +
the simulator's mocap model + unicycle kinematics) rides through dropped, delayed and outlier
frames, and stops on a pose stale beyond the watchdog.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from conga.control import GAINS, TURTLEBOT3_LIMITS, Command, Pose2D
from conga.kinematics import unicycle_step
from conga.messages import (
    Odometry,
    PathMessage,
    Pose,
    Reference,
    RobotState,
    Role,
    Roster,
    Status,
    TeleopCommand,
    TeleopKind,
    Tick,
)
from conga.pose_filter import FilterConfig
from services.common.bus import TickOrder
from services.common.runner import parse_common
from services.simulation.noise import MocapModel, NoiseConfig
from services.robot_agent.agent import AgentCore
from services.robot_agent.app import build_parser
from services.robot_agent.config import AgentConfig
from services.robot_agent.estop import MAX_PENDING, OLD_RELEASE, REPLAY, EstopLatch
from services.robot_agent.inputs import OLD_MESSAGE, OLD_TICK, UNKNOWN_ROBOT, AgentInputs

RID = "tb0"
DT_NS = round(1e9 / 120)
STALE_NS = 200_000_000


def config(**changes: object) -> AgentConfig:
    cfg = AgentConfig(
        robot_id=RID, kind="turtlebot3", law="paper", gains=GAINS["turtlebot3"],
        limits=TURTLEBOT3_LIMITS,
    )  # fmt: skip
    return replace(cfg, **changes)  # type: ignore[arg-type]


def tick(k: int) -> Tick:
    return Tick(seq=k, stamp_ns=k * DT_NS, tick=k, dt_ns=DT_NS)


def pose(k: int, x: float = 0.0, y: float = 0.0, th: float = 0.0, robot: str = RID) -> Pose:
    return Pose(
        seq=k, stamp_ns=k * DT_NS, robot_id=robot, x_m=x, y_m=y, theta_rad=th, tick=k,
        sent_wall_ns=1,
    )  # fmt: skip


def ref(k: int, x: float = 0.0, u: float = 0.15, robot: str = RID) -> Reference:
    return Reference(
        seq=k, stamp_ns=k * DT_NS, robot_id=robot, tick=k, s_m=x, x_m=x, y_m=0.0, theta_rad=0.0,
        u_mps=u, omega_radps=0.0, kappa_per_m=0.0, index=0, role=Role.LEADER,
        pose_sent_wall_ns=2,
    )  # fmt: skip


def odom(k: int, x: float, th: float = 0.0) -> Odometry:
    return Odometry(
        seq=k, stamp_ns=k * DT_NS, robot_id=RID, x_m=x, y_m=0.0, theta_rad=th, v_mps=0.0,
        omega_radps=0.0, tick=k,
    )  # fmt: skip


def teleop(kind: TeleopKind, stamp_ns: int, seq: int, source: str = "keyboard") -> TeleopCommand:
    return TeleopCommand(seq=seq, stamp_ns=stamp_ns, kind=kind, value=0.0, source=source)


# --- TickOrder -------------------------------------------------------------------------------------


def test_tick_order_drops_replays_and_duplicates() -> None:
    order = TickOrder()
    assert [order.accept(k) for k in (5, 6, 6, 3, 7, 20, 8, 21)] == [
        True, True, False, False, True, True, False, True,
    ]  # fmt: skip
    assert order.last == 21


def test_a_forged_future_tick_is_overcome_by_three_real_ones() -> None:
    order = TickOrder(resync=3)
    assert order.accept(100)
    assert order.accept(10**12)  # a forgery: taken, it is newer
    assert [order.accept(k) for k in (101, 102, 103, 104)] == [False, False, True, True]
    assert order.last == 104


@given(st.lists(st.integers(min_value=0, max_value=999), max_size=60))
def test_scattered_replays_never_move_the_clock_back(replays: list[int]) -> None:
    """Old ticks that never come three in a row, each one more, are all dropped."""
    order = TickOrder(resync=3)
    assert order.accept(1000)
    runs = [b == a + 1 == c - 1 for a, b, c in zip(replays, replays[1:], replays[2:], strict=False)]
    accepted = [order.accept(k) for k in replays]
    if not any(runs):
        assert not any(accepted) and order.last == 1000


# --- AgentInputs -----------------------------------------------------------------------------------


def test_inputs_keep_the_newest_of_this_robot_only() -> None:
    inputs = AgentInputs(RID, future_ns=STALE_NS)
    assert inputs.offer_tick(tick(10)) is None
    assert inputs.offer_pose(pose(10, x=1.0)) is None
    assert inputs.offer_pose(pose(9, x=9.0)) == OLD_TICK  # a replay
    assert inputs.offer_pose(pose(10, x=9.0)) == OLD_TICK  # a duplicate
    assert inputs.offer_pose(pose(11, x=9.0, robot="tb1")) == UNKNOWN_ROBOT
    assert inputs.offer_reference(ref(10, x=2.0)) is None
    assert inputs.offer_reference(ref(4, x=9.0)) == OLD_TICK
    assert inputs.offer_tick(tick(3)) == OLD_TICK
    assert inputs.pose is not None and inputs.pose.x_m == 1.0
    assert inputs.reference is not None and inputs.reference.x_m == 2.0
    assert inputs.tick == tick(10)


def test_a_forged_future_reference_is_replaced_by_the_next_real_one() -> None:
    inputs = AgentInputs(RID, future_ns=STALE_NS)
    inputs.offer_tick(tick(10))
    assert inputs.offer_reference(ref(10, x=1.0)) is None
    assert inputs.offer_reference(ref(10**9, x=50.0)) is None  # newer: held for now...
    assert inputs.offer_reference(ref(11, x=1.1)) is None  # ...but implausible: replaced
    assert inputs.reference is not None and inputs.reference.tick == 11
    # one tick ahead is real (its Tick is on the way): kept against an older one
    assert inputs.offer_reference(ref(12, x=1.2)) is None
    assert inputs.offer_reference(ref(11, x=1.1)) == OLD_TICK


def path_msg(path_id: int, stamp_ns: int) -> PathMessage:
    return PathMessage(
        seq=path_id, stamp_ns=stamp_ns, path_id=path_id, s_start_m=0.0, s_end_m=1.0,
        segments=[{"kind": "line"}], samples_xy=[[0.0, 0.0], [1.0, 0.0]],
    )  # fmt: skip


def roster_msg(stamp_ns: int) -> Roster:
    return Roster(
        seq=0, stamp_ns=stamp_ns, order=[RID], leader=RID, states={RID: RobotState.LEADER},
        spacing_m=1.0, speed_mps=0.18,
    )  # fmt: skip


def test_path_and_roster_replays_drop_until_a_coordinator_comes_back() -> None:
    inputs = AgentInputs(RID, future_ns=STALE_NS)
    inputs.offer_tick(tick(1000))
    assert inputs.offer_path(path_msg(3, 900 * DT_NS)) is None
    assert inputs.offer_path(path_msg(3, 1000 * DT_NS)) is None  # the 1 s republish
    assert inputs.offer_path(path_msg(2, 1000 * DT_NS)) == OLD_MESSAGE  # an older path
    assert inputs.offer_path(path_msg(3, 900 * DT_NS)) == OLD_MESSAGE  # a replay
    assert inputs.offer_roster(roster_msg(1000 * DT_NS)) is None
    assert inputs.offer_roster(roster_msg(500 * DT_NS)) == OLD_MESSAGE
    inputs.coordinator_back()  # a restarted coordinator may count from 0 again
    assert inputs.offer_path(path_msg(0, 1001 * DT_NS)) is None
    assert inputs.offer_roster(roster_msg(1001 * DT_NS)) is None
    assert inputs.offer_path(path_msg(3, 900 * DT_NS)) == OLD_MESSAGE  # once only
    assert inputs.path is not None and inputs.path.path_id == 0


# --- the estop latch -------------------------------------------------------------------------------


def test_replays_cannot_lift_an_estop() -> None:
    latch = EstopLatch(RID)
    estop1, release1 = teleop(TeleopKind.ESTOP, 100, 0), teleop(TeleopKind.RELEASE, 200, 1)
    estop2 = teleop(TeleopKind.ESTOP, 300, 2)
    for cmd in (estop1, release1, estop2):
        assert latch.offer(cmd) is None
    assert [latch.update(t) for t in (100, 200, 300)] == [True, False, True]
    assert latch.offer(release1) == REPLAY  # the same message again
    assert latch.offer(replace(release1, seq=99)) == OLD_RELEASE  # a release older than the stop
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


def drive(core: AgentCore, k: int, **kw: object) -> tuple[Command, Status]:
    """Robot on its reference at x = 0.15 t, moving at 0.15 m/s; one tick."""
    x = 0.15 * k * DT_NS * 1e-9
    args: dict[str, object] = {
        "stamp_ns": k * DT_NS, "pose": pose(k, x), "reference": ref(k, x), "odometry": odom(k, x),
    }  # fmt: skip
    cmd, status, _ = core.on_tick(**{**args, **kw})  # type: ignore[arg-type]
    return cmd, status


@pytest.mark.parametrize("source", ["keyboard", "script"])
def test_estop_zeroes_the_next_tick_and_latches_until_release(source: str) -> None:
    """Keyboard: stamped with the tick its sender saw (k=50), it arrives after the agent answered
    that tick: zero from tick 51, one control period. Script: due at tick 50, sent early: zero at
    tick 50 itself."""
    core = AgentCore(config())
    zero_from = {}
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
    estop_tick = 50
    assert zero_from[Status.ESTOP] - estop_tick <= 1
    assert zero_from[Status.ESTOP] == (51 if source == "keyboard" else 50)
    # latched for the whole 100 ticks in between, tracking again once released
    assert core.estopped is False


def test_a_gone_coordinator_stops_the_robot_at_once_and_fresh_references_resume() -> None:
    core = AgentCore(config())
    for k in range(20):
        assert drive(core, k)[1] is Status.TRACKING
    # the token went between ticks 19 and 20: the reference of tick 19 is only 1 tick old
    last = ref(19, 0.15 * 19 * DT_NS * 1e-9)
    cmd, status = drive(core, 20, reference=last, coordinator_alive=False)
    assert status is Status.STALE_REFERENCE and (cmd.u_mps, cmd.omega_radps) == (0.0, 0.0)
    # a coordinator is back with a fresh reference: tracking at once
    cmd, status = drive(core, 21)
    assert status is Status.TRACKING and cmd.u_mps == pytest.approx(0.15)


def test_messages_from_the_future_are_not_used() -> None:
    core = AgentCore(config())
    drive(core, 10)
    far = 10 + 30  # 0.25 s ahead: beyond the 0.2 s watchdog
    cmd, status = drive(core, 11, reference=ref(far, 5.0))
    assert status is Status.STALE_REFERENCE and cmd.u_mps == 0.0
    est = core.estimate
    drive(core, 12, pose=pose(far, x=3.0))  # not used to correct the estimate either
    assert core.estimate is not None and est is not None
    assert core.estimate.x_m == pytest.approx(0.15 * 12 * DT_NS * 1e-9, abs=1e-9)


def test_an_odometry_jump_is_not_dead_reckoned() -> None:
    """Odometry teleports 2 m in one tick (a forgery, a reset base): the estimate does not move."""
    core = AgentCore(config(filter=FilterConfig.for_noise(0.05)))  # blended: a jump would stick
    for k in range(10):
        drive(core, k)
    x9 = 0.15 * 9 * DT_NS * 1e-9
    core.on_tick(stamp_ns=10 * DT_NS, pose=None, reference=ref(10, x9), odometry=odom(10, x9 + 2.0))
    assert core.odometry_jumps == 1
    assert core.estimate is not None and core.estimate.x_m == pytest.approx(x9, abs=1e-9)
    # the next, consistent step is used again
    core.on_tick(
        stamp_ns=11 * DT_NS, pose=None, reference=ref(11, x9), odometry=odom(11, x9 + 2.001)
    )
    assert core.estimate.x_m == pytest.approx(x9 + 0.001, abs=1e-9)
    assert core.odometry_jumps == 1


# --- mocap degradation in the closed loop ----------------------------------------------------------

SPEED = 0.15


def closed_loop(
    model: MocapModel, ticks: int, filter_cfg: FilterConfig
) -> tuple[np.ndarray, list[Status], AgentCore]:
    """A unicycle driven by the agent core along y = 0 at 0.15 m/s, measured by ``model``.

    Returns the distance of the robot to its reference per tick, the statuses and the core.
    """
    core = AgentCore(config(filter=filter_cfg))
    truth = Pose2D(x_m=0.0, y_m=0.0, theta_rad=0.0)
    latest: Pose | None = None
    errors, statuses = [], []
    for k in range(ticks):
        t_s = k * DT_NS * 1e-9
        for f in model.step(k, {RID: (truth.x_m, truth.y_m, truth.theta_rad)}):
            latest = pose(f.tick, f.x_m, f.y_m, f.theta_rad)
        x_ref = SPEED * t_s
        cmd, status, _ = core.on_tick(
            stamp_ns=k * DT_NS,
            pose=latest,
            reference=ref(k, x_ref, u=SPEED),
            odometry=Odometry(
                seq=k,
                stamp_ns=k * DT_NS,
                robot_id=RID,
                x_m=truth.x_m,
                y_m=truth.y_m,
                theta_rad=truth.theta_rad,
                v_mps=0.0,
                omega_radps=0.0,
                tick=k,
            ),
        )
        errors.append(math.hypot(truth.x_m - x_ref, truth.y_m))
        statuses.append(status)
        truth = unicycle_step(truth, cmd, DT_NS * 1e-9)
    return np.array(errors), statuses, core


class Faulty(MocapModel):
    """The simulator's mocap model with fault windows switched on at given ticks."""

    def __init__(self, cfg: NoiseConfig, faults: dict[int, tuple[str, float, float]]) -> None:
        super().__init__(cfg, [RID], dt_ns=DT_NS)
        self.faults = faults
        self.published: list[tuple[int, int]] = []  # (measured tick, published tick)

    def step(self, tick, truths):  # type: ignore[no-untyped-def]
        if tick in self.faults:
            kind, value, until_s = self.faults[tick]
            if kind == "dropout":
                self.set_dropout(RID, until_s)
            else:
                self.set_extra_delay(value, until_s)
        out = super().step(tick, truths)
        self.published += [(f.tick, tick) for f in out]
        return out


def test_dropped_delayed_and_outlier_frames_are_ridden_through() -> None:
    """On top of 5 % random dropouts and 1-1.5 m outliers in 5 % of the frames: 0.15 s without
    frames at t = 2 s, 80 ms of extra latency for 1 s at t = 4 s. The robot tracks within 1 cm."""
    cfg = NoiseConfig(
        noise_std_m=0.001, noise_std_rad=0.002, seed=4, dropout_prob=0.05, outlier_prob=0.05,
        outlier_min_m=1.0, outlier_max_m=1.5,
    )  # fmt: skip
    model = Faulty(cfg, {240: ("dropout", 0.0, 2.15), 480: ("delay", 80.0, 5.0)})
    errors, statuses, core = closed_loop(model, 840, FilterConfig())
    assert set(statuses) == {Status.TRACKING}
    assert float(np.max(errors[60:])) < 0.002  # (0.3 mm measured)
    assert core.rejected >= 20  # the outliers were there, and gated out
    late = {measured: published - measured for measured, published in model.published}
    assert not set(late) & set(range(240, 258))  # nothing measured in the dropout window
    assert {late[k] for k in range(480, 600) if k in late} == {10}  # 80 ms: 10 ticks late
    assert {late[k] for k in range(0, 480) if k in late} == {0}
    assert [m for m, _ in model.published] == sorted(late)  # in order, none twice


def test_a_pose_stale_beyond_the_watchdog_stops_the_robot() -> None:
    class Dropout(MocapModel):
        def step(self, tick: int, truths):  # type: ignore[no-untyped-def, override]
            if tick == 240:
                self.set_dropout(RID, until_s=3.0)  # 1 s without frames
            return super().step(tick, truths)

    model = Dropout(NoiseConfig(noise_std_m=0.001, seed=4), [RID], dt_ns=DT_NS)
    errors, statuses, _ = closed_loop(model, 960, FilterConfig())
    stale = [k for k, s in enumerate(statuses) if s is Status.STALE_POSE]
    back = next(k for k in range(240, 600) if k * DT_NS >= 3_000_000_000)  # first frame again
    # the last frame is of tick 239: stale once it is > 0.2 s old (25 ticks later), until `back`
    assert stale == list(range(239 + 25, back))
    assert statuses[back] is Status.TRACKING
    assert errors[back - 1] > 0.1  # it stood still while the reference moved on...
    assert float(np.max(errors[-120:])) < 0.01  # ...and caught up within 5 s


def test_the_agent_runs_with_the_short_lease_it_is_given() -> None:
    """A hung agent is noticed after its transport lease: the launcher passes 250 ms."""
    scenario = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "tb3_conga.toml"
    ns = build_parser().parse_args([str(scenario), "--robot", "tb0", "--lease-ms", "250"])
    bus = parse_common("robot_agent_tb0", ns).bus
    assert bus.lease_ms == 250
    assert bus.to_zenoh().get_json("transport/link/tx/lease") == "250"
