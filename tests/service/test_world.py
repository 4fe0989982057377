"""The simulated world (services/simulation): PyBullet world, TurtleBot3 model, base firmware, and the
Plant that mocap_sim and the in-process fleet both step (headless, DIRECT)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
import pybullet as p
import pytest

from conga.messages import Odometry, checked
from conga.scenario import parse
from services.simulation.firmware import TB3_TICKS_PER_REV, DiffDriveFirmware, FirmwareError, Twist
from services.simulation.plant import Plant
from services.simulation.robots import spawn_poses
from services.simulation.turtlebot3 import TurtleBot3, TurtleBot3Error, TurtleBot3Spec
from services.simulation.world import World, WorldError

DT_S = 1.0 / 240.0
CONTROL_STEPS = 4  # firmware cycle: 60 Hz over a 240 Hz physics step


@dataclass
class Trace:
    """Samples taken once per firmware cycle."""

    t_s: list[float] = field(default_factory=list)
    pose: list[tuple[float, float, float]] = field(default_factory=list)
    twist: list[tuple[float, float]] = field(default_factory=list)
    height_m: list[float] = field(default_factory=list)
    tilt_rad: list[float] = field(default_factory=list)
    odom: list[tuple[float, float, float]] = field(default_factory=list)
    odom_twist: list[tuple[float, float]] = field(default_factory=list)

    def xy(self) -> np.ndarray:
        return np.array([(x, y) for x, y, _ in self.pose])

    def yaw_unwrapped(self) -> np.ndarray:
        return np.unwrap(np.array([th for _, _, th in self.pose]))


class Rig:
    """A world with one TurtleBot3 driven through its firmware, as the mocap sim wires them."""

    def __init__(self, world: World, *, ticks_per_rev: int | None = None) -> None:
        self.world = world
        self.robot = TurtleBot3("r0", world.client_id, 0.0, 0.0, 0.0)
        world.add(self.robot)
        self.firmware = DiffDriveFirmware(ticks_per_rev=ticks_per_rev)
        world.step(48)  # let the contacts settle before anything is measured
        self.firmware.update_odometry(*self.robot.wheel_angles(), world.time_s)

    def run(self, duration_s: float, command: tuple[float, float] | None) -> Trace:
        """Run for duration_s; `command` is re-sent every cycle, None sends nothing."""
        trace = Trace()
        cycles = round(duration_s / (CONTROL_STEPS * DT_S))
        for _ in range(cycles):
            now_s = self.world.time_s
            if command is not None:
                self.firmware.command(*command, now_s)
            self.robot.set_wheel_targets(*self.firmware.wheel_targets(now_s))
            self.world.step(CONTROL_STEPS)
            odom = self.firmware.update_odometry(*self.robot.wheel_angles(), self.world.time_s)
            position, orientation = self.robot.truth_pose3d()
            roll, pitch, _ = p.getEulerFromQuaternion(orientation)
            trace.t_s.append(self.world.time_s)
            trace.pose.append(self.robot.truth())
            trace.twist.append(self.robot.truth_twist())
            trace.height_m.append(position[2])
            trace.tilt_rad.append(max(abs(roll), abs(pitch)))
            trace.odom.append((odom.x_m, odom.y_m, odom.theta_rad))
            trace.odom_twist.append((odom.v_mps, odom.omega_radps))
        return trace


@pytest.fixture
def world() -> Iterator[World]:
    with World(dt_s=DT_S) as w:
        yield w


@pytest.fixture
def rig(world: World) -> Rig:
    return Rig(world)


def fit_circle_radius_m(xy: np.ndarray) -> float:
    """Algebraic least-squares circle fit: x^2 + y^2 = 2 a x + 2 b y + c."""
    a_mat = np.column_stack([2.0 * xy[:, 0], 2.0 * xy[:, 1], np.ones(len(xy))])
    rhs = (xy**2).sum(axis=1)
    (a, b, c), *_ = np.linalg.lstsq(a_mat, rhs, rcond=None)
    return float(math.sqrt(c + a * a + b * b))


# -- tracking --------------------------------------------------------------------------------


def test_straight_drive_covers_one_metre_without_drift(rig: Rig) -> None:
    x0, y0, th0 = rig.robot.truth()
    trace = rig.run(5.0, (0.2, 0.0))
    x1, y1, _ = trace.pose[-1]
    along = (x1 - x0) * math.cos(th0) + (y1 - y0) * math.sin(th0)
    lateral = -(x1 - x0) * math.sin(th0) + (y1 - y0) * math.cos(th0)
    assert along == pytest.approx(1.0, rel=0.01)
    # The shortfall is the motor ramp: reaching u at a = 100 rad/s^2 * r costs u^2 / (2 a).
    ramp_loss_m = 0.2**2 / (2.0 * TurtleBot3Spec().wheel_max_accel_radps2 * 0.033)
    assert along == pytest.approx(1.0 - ramp_loss_m, abs=1e-3)
    assert abs(lateral) < 0.01
    assert trace.twist[-1][0] == pytest.approx(0.2, rel=0.005)


def test_spin_in_place_tracks_yaw_rate(rig: Rig) -> None:
    trace = rig.run(3.0, (0.0, 1.5))
    t = np.array(trace.t_s)
    yaw = trace.yaw_unwrapped()
    steady = t >= 0.5
    rate = np.polyfit(t[steady], yaw[steady], 1)[0]
    assert rate == pytest.approx(1.5, rel=0.02)
    # Spinning about the axle midpoint: the reference point barely moves.
    assert float(np.max(np.linalg.norm(trace.xy(), axis=1))) < 0.005


def test_arc_has_commanded_radius(rig: Rig) -> None:
    trace = rig.run(6.0, (0.15, 0.5))
    t = np.array(trace.t_s)
    radius = fit_circle_radius_m(trace.xy()[t >= 0.5])
    assert radius == pytest.approx(0.3, rel=0.03)


def test_speed_limit_caps_forward_speed(rig: Rig) -> None:
    trace = rig.run(2.0, (1.0, 0.0))
    assert rig.firmware.sent_command() == Twist(u_mps=0.22, omega_radps=0.0)
    v_steady = np.mean([v for v, _ in trace.twist[-30:]])
    assert v_steady == pytest.approx(0.22, rel=0.02)


def test_clipping_preserves_the_commanded_curvature(rig: Rig) -> None:
    # 1 m/s at 2 rad/s: u is cut to 0.22, then the outer wheel to 6.67 rad/s; curvature stays 2.
    trace = rig.run(3.0, (1.0, 2.0))
    sent = rig.firmware.sent_command()
    assert sent.omega_radps / sent.u_mps == pytest.approx(2.0, rel=1e-9)
    t = np.array(trace.t_s)
    v = np.array([v for v, _ in trace.twist])
    w = np.array([w for _, w in trace.twist])
    steady = t >= 0.5
    assert float(np.mean(w[steady] / v[steady])) == pytest.approx(2.0, rel=0.02)
    assert float(np.mean(v[steady])) == pytest.approx(sent.u_mps, rel=0.02)
    assert sent.u_mps < 0.22
    assert max(abs(x) for x in rig.robot.wheel_rates()) == pytest.approx(6.67, rel=0.02)


def test_command_timeout_stops_the_robot(rig: Rig) -> None:
    rig.firmware.command(0.2, 0.0, rig.world.time_s)
    moving = rig.run(0.45, None)
    assert moving.twist[-1][0] == pytest.approx(0.2, rel=0.02)
    assert not rig.firmware.timed_out
    rig.run(0.55, None)  # command is now 1.0 s old
    assert rig.firmware.timed_out
    assert rig.firmware.timeout_count == 1
    assert rig.firmware.sent_command() == Twist(u_mps=0.0, omega_radps=0.0)
    assert rig.robot.wheel_targets() == (0.0, 0.0)
    still = rig.run(1.0, None)
    travel = float(np.linalg.norm(still.xy()[-1] - still.xy()[0]))
    assert travel < 1e-3
    assert max(abs(v) for v, _ in still.twist) < 0.01
    assert rig.firmware.timeout_count == 1  # counted once, not once per cycle


def test_encoder_odometry_matches_truth_on_a_two_metre_arc(world: World) -> None:
    rig = Rig(world, ticks_per_rev=TB3_TICKS_PER_REV)
    x0, y0, th0 = rig.robot.truth()
    rig.firmware.reset_odometry(x_m=x0, y_m=y0, theta_rad=th0)
    rig.firmware.update_odometry(*rig.robot.wheel_angles(), world.time_s)
    trace = rig.run(10.0, (0.2, 0.2))  # radius 1 m, 2 m of arc
    x1, y1, th1 = trace.pose[-1]
    ox, oy, oth = trace.odom[-1]
    travelled = rig.firmware.odometry.distance_m
    assert travelled == pytest.approx(2.0, rel=0.01)
    assert math.hypot(ox - x1, oy - y1) < 0.01 * travelled
    # If the wheels slipped while spinning up (both pushing equally), the arc would start straight
    # and odometry would keep a ~0.006 rad heading error; the motor ramp prevents that.
    assert abs(math.remainder(oth - th1, 2.0 * math.pi)) < 0.002
    # One 60 Hz cycle is ~65 ticks per wheel, so a single reading of omega is only good to ~10 %;
    # over the last second the tick errors average out.
    v_odom, w_odom = np.mean(trace.odom_twist[-60:], axis=0)
    assert v_odom == pytest.approx(0.2, rel=0.01)
    assert w_odom == pytest.approx(0.2, rel=0.02)


def test_robot_stays_upright_and_level(rig: Rig) -> None:
    traces = [
        rig.run(1.0, (0.22, 0.0)),
        rig.run(1.0, (0.0, 2.84)),
        rig.run(1.0, (-0.22, 0.0)),
        rig.run(1.0, (0.22, 0.0)),
        rig.run(1.0, None),  # hard stop when the command times out
    ]
    tilt = max(max(tr.tilt_rad) for tr in traces)
    heights = [h for tr in traces for h in tr.height_m]
    assert tilt < 0.05
    assert max(heights) - min(heights) < 1e-3
    assert np.mean(heights) == pytest.approx(0.033, abs=1e-3)


# -- world stepping --------------------------------------------------------------------------


class Probe:
    """A free-falling ball that records what it sees in apply() and read().

    In free fall the vertical speed drops by exactly g * dt per physics step, so the speed seen
    in read() minus the speed seen in the preceding apply() counts the steps in between.
    """

    kind = "probe"

    def __init__(self, robot_id: str, client: int, log: list[tuple[str, str, float]]) -> None:
        self.robot_id = robot_id
        self._client = client
        self._log = log
        shape = p.createCollisionShape(p.GEOM_SPHERE, radius=0.01, physicsClientId=client)
        self.body_id = p.createMultiBody(
            baseMass=0.1,
            baseCollisionShapeIndex=shape,
            basePosition=(5.0, 5.0 + len(log), 100.0),
            physicsClientId=client,
        )
        p.changeDynamics(self.body_id, -1, linearDamping=0.0, physicsClientId=client)
        self.applies = 0
        self.reads = 0

    def _vz(self) -> float:
        return float(p.getBaseVelocity(self.body_id, physicsClientId=self._client)[0][2])

    def apply(self, dt_s: float) -> None:
        self.applies += 1
        self._log.append(("apply", self.robot_id, self._vz()))

    def read(self) -> None:
        self.reads += 1
        self._log.append(("read", self.robot_id, self._vz()))

    def truth(self) -> tuple[float, float, float]:
        return (5.0, 5.0, 0.0)


def test_each_physics_step_is_apply_all_step_once_read_all(world: World) -> None:
    log: list[tuple[str, str, float]] = []
    probes = [Probe("a", world.client_id, log), Probe("b", world.client_id, log)]
    for probe in probes:
        world.add(probe)
    t0 = world.time_s
    world.step(10)
    assert world.time_s == pytest.approx(t0 + 10 * DT_S, abs=1e-12)
    assert [(pr.applies, pr.reads) for pr in probes] == [(10, 10), (10, 10)]
    phases = [(kind, rid) for kind, rid, _ in log]
    assert phases == [("apply", "a"), ("apply", "b"), ("read", "a"), ("read", "b")] * 10
    vz = {rid: [v for _, r, v in log if r == rid] for rid in ("a", "b")}
    for series in vz.values():
        steps = np.diff(series)  # alternating apply -> read, read -> next apply
        assert np.allclose(steps[0::2], -9.81 * DT_S, atol=1e-9)  # exactly one stepSimulation
        assert np.allclose(steps[1::2], 0.0, atol=1e-12)  # nothing between read and next apply


def test_two_turtlebots_share_sim_time_and_move_alike(world: World) -> None:
    robots = [
        TurtleBot3("r0", world.client_id, 0.0, 0.0, 0.0),
        TurtleBot3("r1", world.client_id, 0.0, 1.0, 0.0),
    ]
    for robot in robots:
        world.add(robot)
    assert list(world.robots) == ["r0", "r1"]
    with World(dt_s=DT_S) as solo_world:
        solo = TurtleBot3("solo", solo_world.client_id, 0.0, 0.0, 0.0)
        solo_world.add(solo)
        for robot in [*robots, solo]:
            robot.set_wheel_targets(6.0, 6.0)
        world.step(240)
        solo_world.step(240)
        assert world.time_s == pytest.approx(1.0, abs=1e-12)
        x_solo = solo.truth()[0]
    (xa, ya, _), (xb, yb, _) = (r.truth() for r in robots)
    # Stepping once per robot would move each of them twice as far as the robot alone.
    assert x_solo == pytest.approx(0.198, rel=0.05)
    assert xa == pytest.approx(x_solo, abs=1e-4)
    assert xb == pytest.approx(x_solo, abs=1e-4)
    assert yb - ya == pytest.approx(1.0, abs=1e-4)


def test_worlds_in_one_process_are_independent() -> None:
    with World() as w1, World() as w2:
        assert w1.client_id != w2.client_id
        r1 = TurtleBot3("r0", w1.client_id, 0.0, 0.0, 0.0)
        r2 = TurtleBot3("r0", w2.client_id, 0.0, 0.0, 0.0)
        w1.add(r1)
        w2.add(r2)
        r1.set_wheel_targets(6.0, 6.0)
        w1.step(120)
        w2.step(12)
        assert (w1.time_s, w2.time_s) == pytest.approx((0.5, 0.05))
        assert r1.truth()[0] > 0.08
        assert abs(r2.truth()[0]) < 1e-3


def test_world_rejects_duplicate_ids_and_use_after_close() -> None:
    world = World()
    world.add(TurtleBot3("r0", world.client_id))
    with pytest.raises(ValueError, match="'r0' is already in the world"):
        world.add(TurtleBot3("r0", world.client_id, 1.0, 0.0, 0.0))
    with pytest.raises(WorldError):
        world.step(-1)
    world.close()
    world.close()  # idempotent
    assert world.closed
    with pytest.raises(WorldError, match="closed"):
        world.step()


def test_turtlebot_saturates_wheel_targets_and_rejects_nan(world: World) -> None:
    robot = TurtleBot3("r0", world.client_id)
    robot.set_wheel_targets(100.0, -100.0)
    assert robot.wheel_targets() == (6.67, -6.67)
    with pytest.raises(TurtleBot3Error):
        robot.set_wheel_targets(math.nan, 0.0)
    with pytest.raises(TurtleBot3Error, match="wheel_radius_m"):
        TurtleBot3Spec(wheel_radius_m=-0.033)
    assert TurtleBot3Spec().total_mass_kg == pytest.approx(1.0)


# -- firmware (pure numbers) -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("request_twist", "expected"),
    [
        ((0.1, 0.5), (0.1, 0.5)),  # inside every limit: unchanged
        ((1.0, 0.0), (0.22, 0.0)),  # u limit
        ((-1.0, 0.0), (-0.22, 0.0)),
        ((0.0, 10.0), (0.0, 6.67 * 0.033 / 0.08)),  # 2.84 rad/s, then wheels cap at 2.751
        # Outer wheel would turn (0.1 + 0.16) / 0.033 = 7.88 rad/s: both scaled to reach 6.67.
        ((0.1, 2.0), (0.1 * 6.67 * 0.033 / 0.26, 2.0 * 6.67 * 0.033 / 0.26)),
    ],
)
def test_firmware_clipping_is_ratio_preserving(
    request_twist: tuple[float, float], expected: tuple[float, float]
) -> None:
    fw = DiffDriveFirmware()
    sent = fw.command(*request_twist, 0.0)
    assert (sent.u_mps, sent.omega_radps) == pytest.approx(expected, rel=1e-3)
    left, right = fw.wheel_targets(0.0)
    assert max(abs(left), abs(right)) <= 6.67 + 1e-9
    assert (right - left) * 0.033 / 0.160 == pytest.approx(sent.omega_radps, rel=1e-9, abs=1e-12)
    assert (right + left) * 0.033 / 2.0 == pytest.approx(sent.u_mps, rel=1e-9, abs=1e-12)
    if request_twist[0] != 0.0:
        ratio_in = request_twist[1] / request_twist[0]
        assert sent.omega_radps / sent.u_mps == pytest.approx(ratio_in, rel=1e-12)


def test_firmware_timeout_is_strictly_after_the_timeout() -> None:
    fw = DiffDriveFirmware(cmd_timeout_s=0.5)
    assert fw.wheel_targets(0.0) == (0.0, 0.0)  # no command yet
    assert not fw.timed_out
    fw.command(0.1, 0.0, 10.0)
    assert fw.wheel_targets(10.5) == pytest.approx((0.1 / 0.033, 0.1 / 0.033))
    assert fw.wheel_targets(10.51) == (0.0, 0.0)
    assert fw.wheel_targets(11.0) == (0.0, 0.0)
    assert (fw.timed_out, fw.timeout_count) == (True, 1)
    fw.command(0.1, 0.0, 11.0)
    assert not fw.timed_out
    assert fw.sent_command() == Twist(u_mps=0.1, omega_radps=0.0)
    fw.wheel_targets(12.0)
    assert fw.timeout_count == 2
    with pytest.raises(FirmwareError):
        fw.command(math.inf, 0.0, 12.0)
    with pytest.raises(FirmwareError, match="cmd_timeout_s"):
        DiffDriveFirmware(cmd_timeout_s=0.0)


def test_firmware_odometry_integrates_a_circle() -> None:
    fw = DiffDriveFirmware()
    r, track = 0.033, 0.160
    u, omega = 0.2, 0.5  # radius 0.4 m
    wl, wr = (u - omega * track / 2) / r, (u + omega * track / 2) / r
    n = 600
    dt = 2 * math.pi / omega / n  # exactly one turn in n readings
    state = fw.update_odometry(0.0, 0.0, 0.0)
    assert (state.x_m, state.y_m, state.v_mps) == (0.0, 0.0, 0.0)
    half = round(n / 2)
    for k in range(1, n + 1):
        state = fw.update_odometry(wl * k * dt, wr * k * dt, k * dt)
        if k == half:
            # Half a turn: on the far side of the circle, heading reversed.
            assert (state.x_m, state.y_m) == pytest.approx((0.0, 0.8), abs=2e-3)
    assert state.v_mps == pytest.approx(u, rel=1e-9)
    assert state.omega_radps == pytest.approx(omega, rel=1e-9)
    assert state.distance_m == pytest.approx(u * n * dt, rel=1e-9)
    closure = math.hypot(state.x_m, state.y_m)
    assert closure < 1e-3  # midpoint-heading error is O(d_theta^2) per step
    assert abs(math.remainder(state.theta_rad - omega * n * dt, 2 * math.pi)) < 1e-9


def test_firmware_encoder_quantisation_bounds_the_error() -> None:
    tick = 2 * math.pi / 4096
    fw = DiffDriveFirmware(ticks_per_rev=4096)
    fw.update_odometry(0.0, 0.0, 0.0)
    state = fw.update_odometry(0.7 * tick, 0.7 * tick, 0.01)  # below one tick: nothing seen
    assert (state.x_m, state.v_mps) == (0.0, 0.0)
    state = fw.update_odometry(100.3 * tick, 100.3 * tick, 0.02)
    assert state.x_m == pytest.approx(100 * tick * 0.033, rel=1e-12)


def test_a_firmware_reading_is_the_odometry_message_its_base_publishes() -> None:
    fw = DiffDriveFirmware()
    fw.reset_odometry(x_m=1.0, y_m=-2.0, theta_rad=0.5)
    fw.update_odometry(0.0, 0.0, 0.0)
    state = fw.update_odometry(1.0, 1.2, 0.1)
    msg = checked(state.message("tb3_0", seq=4, stamp_ns=100_000_000, epoch=9))
    assert msg == Odometry(
        seq=4,
        stamp_ns=100_000_000,
        robot_id="tb3_0",
        epoch=9,
        x_m=state.x_m,
        y_m=state.y_m,
        theta_rad=state.theta_rad,
        v_mps=state.v_mps,
        omega_radps=state.omega_radps,
    )
    assert Odometry.decode(msg.encode()) == msg


def test_the_plant_steps_every_base_and_publishes_each_ones_odometry() -> None:
    """Two TurtleBot3s at 50 Hz over 200 Hz physics: r0 is commanded 0.2 m/s for 2 s with a
    0.5 s stall in the middle, r1 never; odometry per base and tick; the dead-man reported once."""
    scenario = parse(
        {
            "fleet": {"spacing_m": 1.0, "speed_mps": 0.18},
            "robots": [{"id": "r0"}, {"id": "r1"}],
            "mocap": {"rate_hz": 50.0},
            "run": {"physics_hz": 200.0},
        }
    )
    dt_ns = 20_000_000
    plant = Plant(scenario, dt_ns=dt_ns, settle_s=0.2, gui=False, epoch=7)
    try:
        assert plant.robot_ids == ("r0", "r1")
        spawn = spawn_poses(scenario)
        for rid, pose in plant.truths().items():
            assert pose == pytest.approx(spawn[rid], abs=2e-3)
            assert plant.truth(rid) == pose
        odometry: list[Odometry] = []
        timed_out: dict[int, list[str]] = {}
        x_r0: list[float] = []
        for k in range(150):
            if k == 50:
                plant.stall("r0", until_s=1.5)
            x_r0.append(plant.truth("r0").x_m)
            odometry += [checked(o) for o in plant.odometry(k)]
            commands = {"r0": (0.2, 0.0)} if k < 100 else {}
            if out := plant.advance(k, commands):
                timed_out[k] = out
        assert not plant.new_falls()  # wheeled bases never fall
        end = plant.truths()
    finally:
        plant.close()
    for rid in ("r0", "r1"):
        mine = [o for o in odometry if o.robot_id == rid]
        assert [(o.seq, o.stamp_ns, o.epoch) for o in mine] == [
            (k, k * dt_ns, 7) for k in range(150)
        ]
        assert (mine[0].x_m, mine[0].y_m) == pytest.approx(spawn[rid][:2], abs=2e-3)
    # 1 s at 0.2 m/s less the wheels' spin-up; the stall holds the wheels (they coast to a stop
    # in a few mm); then 0.5 s more and, after the last command (tick 99), the firmware keeps it
    # for its 0.5 s dead-man.
    assert x_r0[50] - x_r0[0] == pytest.approx(0.194, abs=0.006)
    assert 0.0 <= x_r0[75] - x_r0[50] < 0.01
    assert end["r0"].x_m - x_r0[0] == pytest.approx(0.4, abs=0.01)
    assert timed_out == {125: ["r0"]}
    assert math.hypot(end["r1"].x_m - spawn["r1"].x_m, end["r1"].y_m - spawn["r1"].y_m) < 2e-3
    r0 = [o for o in odometry if o.robot_id == "r0"]
    assert r0[-1].x_m - r0[0].x_m == pytest.approx(end["r0"].x_m - x_r0[0], abs=0.01)
