"""robot_agent: the pure AgentCore (law, watchdogs, estop, filter, frames) and one Zenoh round trip."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import zenoh

from conga import keys
from conga.control import GAINS, LAIKAGO_LIMITS, TURTLEBOT3_LIMITS, Pose2D, RefState, paper_law
from conga.geometry import wrap
from conga.messages import (
    AgentStatus,
    Odometry,
    Pose,
    Reference,
    Role,
    Status,
    TeleopCommand,
    TeleopKind,
    Tick,
    VelocityCommand,
)
from conga.pose_filter import FilterConfig
from conga.scenario import load
from conga.telemetry import Telemetry, read_recording
from services.common.bus import BusConfig, RateLimitedLog, endpoint, free_ports, open_session
from services.robot_agent.agent import AgentCore, AgentService
from services.robot_agent.app import main
from services.robot_agent.config import AgentConfig, from_scenario
from services.robot_agent.drivers import DriverSettings, SimDriver

SCENARIO = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "tb3_conga.toml"
DT_NS = round(1e9 / 120)
RID = "tb0"


def config(**changes: object) -> AgentConfig:
    cfg = AgentConfig(
        robot_id=RID,
        kind="turtlebot3",
        law="paper",
        gains=GAINS["turtlebot3"],
        limits=TURTLEBOT3_LIMITS,
    )
    return replace(cfg, **changes)  # type: ignore[arg-type]


def pose_msg(tick: int, x: float, y: float, th: float, dt_ns: int = DT_NS) -> Pose:
    return Pose(
        seq=tick,
        stamp_ns=tick * dt_ns,
        robot_id=RID,
        x_m=x,
        y_m=y,
        theta_rad=th,
        tick=tick,
        sent_wall_ns=1_000 + tick,
    )


def ref_msg(
    tick: int, x: float, y: float, th: float, u: float = 0.15, w: float = 0.3, dt_ns: int = DT_NS
) -> Reference:
    return Reference(
        seq=tick,
        stamp_ns=tick * dt_ns,
        robot_id=RID,
        tick=tick,
        s_m=1.0,
        x_m=x,
        y_m=y,
        theta_rad=th,
        u_mps=u,
        omega_radps=w,
        kappa_per_m=w / u if u else 0.0,
        index=0,
        role=Role.LEADER,
        pose_sent_wall_ns=2_000 + tick,
    )


def odom_msg(tick: int, x: float, y: float, th: float, dt_ns: int = DT_NS) -> Odometry:
    return Odometry(
        seq=tick,
        stamp_ns=tick * dt_ns,
        robot_id=RID,
        x_m=x,
        y_m=y,
        theta_rad=th,
        v_mps=0.0,
        omega_radps=0.0,
        tick=tick,
    )


def teleop_msg(kind: TeleopKind, stamp_ns: int, seq: int = 0) -> TeleopCommand:
    return TeleopCommand(seq=seq, stamp_ns=stamp_ns, kind=kind, value=0.0, source="script")


# --- the law through the core --------------------------------------------------------------------


@pytest.mark.parametrize("law", ["paper", "frenet"])
@pytest.mark.parametrize("heading", [0.0, 0.7, math.pi / 2, 1.2, -2.5, math.pi])
def test_on_reference_the_command_is_the_feed_forward(law: str, heading: float) -> None:
    core = AgentCore(config(law=law))
    cmd, status, out = core.on_tick(
        stamp_ns=0,
        pose=pose_msg(0, 1.0, 2.0, heading),
        reference=ref_msg(0, 1.0, 2.0, heading, u=0.15, w=0.3),
        odometry=None,
    )
    assert status is Status.TRACKING
    assert out is not None and not out.saturated
    assert cmd.u_mps == pytest.approx(0.15, abs=1e-12)
    assert cmd.omega_radps == pytest.approx(0.3, abs=1e-12)
    assert (out.e1, out.e2, out.e3) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_frame_change_keeps_the_paper_law_regular_across_90_degrees() -> None:
    """Reference heading sweeps 0 -> +2 rad -> -2 rad with a small pose error; the frame follows."""
    core = AgentCore(config())
    headings = np.concatenate([np.linspace(0.0, 2.0, 200), np.linspace(2.0, -2.0, 400)])
    frames, requested = [], []
    for k, th in enumerate(headings):
        # 2 cm to the left of the reference, 0.05 rad of heading error
        x, y = 0.02 * -math.sin(th), 0.02 * math.cos(th)
        cmd, status, out = core.on_tick(
            stamp_ns=k * DT_NS,
            pose=pose_msg(k, x, y, th + 0.05),
            reference=ref_msg(k, 0.0, 0.0, float(th), u=0.15, w=0.0),
            odometry=None,
        )
        assert status is Status.TRACKING and out is not None
        assert abs(wrap(th - out.frame_rad)) <= math.pi / 3 + 1e-9
        assert cmd.u_mps > 0.02  # always driving forward along the path
        frames.append(out.frame_rad)
        requested.append(out.requested.u_mps)
    used = set(np.round(np.array(frames) / (math.pi / 4)).astype(int).tolist())
    assert used == {0, 1, 2, -1, -2}  # 0, +-45, +-90 deg frames were all used
    # |th* - frame| <= 60 deg bounds the division: (0.15 + 0.05) / cos(60 deg + e3) < 0.5
    assert max(abs(u) for u in requested) < 0.5
    # ...where the same errors in a fixed frame at 90 deg are singular: full speed backwards
    at_90 = paper_law(
        Pose2D(x_m=-0.02, y_m=0.0, theta_rad=math.pi / 2 + 0.05),
        RefState(x_m=0.0, y_m=0.0, theta_rad=math.pi / 2, u_mps=0.15, omega_radps=0.0),
        GAINS["turtlebot3"],
        TURTLEBOT3_LIMITS,
        frame_rad=0.0,
    )
    assert abs(at_90.requested.u_mps) > 0.9 and at_90.sent.u_mps < 0.0


# --- watchdogs and estop -------------------------------------------------------------------------


def run_ticks(
    core: AgentCore,
    ticks: range,
    pose_tick: Callable[[int], int],
    ref_tick: Callable[[int], int],
) -> dict[int, Status]:
    """Robot at rest on a reference at the origin; inputs come from the ticks the callables say."""
    out = {}
    for k in ticks:
        pt, rt = pose_tick(k), ref_tick(k)
        cmd, status, _ = core.on_tick(
            stamp_ns=k * DT_NS,
            pose=pose_msg(pt, 0.0, 0.0, 0.0),
            reference=ref_msg(rt, 0.0, 0.0, 0.0, u=0.1, w=0.0),
            odometry=None,
        )
        if status is not Status.TRACKING:
            assert (cmd.u_mps, cmd.omega_radps) == (0.0, 0.0)
        else:
            assert cmd.u_mps == pytest.approx(0.1)
        out[k] = status
    return out


def transitions(statuses: dict[int, Status]) -> list[tuple[int, Status]]:
    changes, last = [], None
    for k, status in statuses.items():
        if status is not last:
            changes.append((k, status))
            last = status
    return changes


@pytest.mark.parametrize(
    ("what", "status"), [("pose", Status.STALE_POSE), ("reference", Status.STALE_REFERENCE)]
)
def test_stale_input_commands_zero_logs_once_and_recovers(
    what: str, status: Status, caplog: pytest.LogCaptureFixture
) -> None:
    """The input stops at tick 100 and comes back at tick 200 (120 Hz, stale after 0.2 s)."""
    core = AgentCore(config())

    def frozen(k: int) -> int:
        return 100 if 100 <= k < 200 else k

    def live(k: int) -> int:
        return k

    feeds = (frozen, live) if what == "pose" else (live, frozen)
    with caplog.at_level(logging.INFO, logger="services.robot_agent.agent"):
        statuses = run_ticks(core, range(260), *feeds)
    # 24 ticks are 0.19999999 s: still fresh; the 25th is stale
    assert transitions(statuses) == [(0, Status.TRACKING), (125, status), (200, Status.TRACKING)]
    warned = [r for r in caplog.records if f"{what} stale" in r.getMessage()]
    recovered = [r for r in caplog.records if f"{what} fresh again" in r.getMessage()]
    assert len(warned) == 1 and warned[0].levelno == logging.WARNING
    assert len(recovered) == 1
    assert core.pose_age_s == pytest.approx(0.0) and core.reference_age_s == pytest.approx(0.0)


def test_no_input_yet_is_stale_pose_first() -> None:
    core = AgentCore(config())
    cmd, status, out = core.on_tick(stamp_ns=0, pose=None, reference=None, odometry=None)
    assert (cmd.u_mps, cmd.omega_radps, status, out) == (0.0, 0.0, Status.STALE_POSE, None)
    _, status, _ = core.on_tick(
        stamp_ns=DT_NS, pose=pose_msg(1, 0.0, 0.0, 0.0), reference=None, odometry=None
    )
    assert status is Status.STALE_REFERENCE


def test_estop_latches_until_release(caplog: pytest.LogCaptureFixture) -> None:
    core = AgentCore(config())
    # scripted commands arrive early and apply at the first tick stamped at or after them
    core.teleop(teleop_msg(TeleopKind.ESTOP, stamp_ns=120 * DT_NS, seq=0))
    core.teleop(teleop_msg(TeleopKind.RESUME, stamp_ns=150 * DT_NS, seq=1))  # not a release
    core.teleop(teleop_msg(TeleopKind.ESTOP, stamp_ns=180 * DT_NS, seq=2))  # already latched
    core.teleop(teleop_msg(TeleopKind.RELEASE, stamp_ns=240 * DT_NS, seq=3))
    with caplog.at_level(logging.INFO, logger="services.robot_agent.agent"):
        statuses = run_ticks(core, range(300), lambda k: k, lambda k: k)
    assert transitions(statuses) == [
        (0, Status.TRACKING),
        (120, Status.ESTOP),
        (240, Status.TRACKING),
    ]
    assert sum("emergency stop (from" in r.getMessage() for r in caplog.records) == 1
    assert sum("released" in r.getMessage() for r in caplog.records) == 1


# --- pose filter through the core ------------------------------------------------------------------

UWB_DT_NS = round(1e9 / 50)


def filter_run(
    speed_mps: float,
    *,
    ref_speed_mps: float | None = None,
    duration_s: float = 20.0,
    outlier_prob: float = 0.0,
    seed: int = 3,
) -> tuple[np.ndarray, np.ndarray, AgentCore]:
    """UWB-grade mocap (50 Hz, 0.1 m, 0.05 rad) + odometry with a 1 % scale error.

    The robot drives at ``speed_mps``; its reference at ``ref_speed_mps`` (default: the same).

    Returns the estimate's (x, y) errors and the raw fixes' distance errors per tick, and the core.
    """
    rng = np.random.default_rng(seed)
    core = AgentCore(config(filter=FilterConfig.for_noise(0.1)))
    x0, y0, th = 1.0, 2.0, 0.3
    est_err, raw_err = [], []
    for k in range(round(duration_s * 1e9 / UWB_DT_NS)):
        t = k * UWB_DT_NS * 1e-9
        tx, ty = x0 + speed_mps * t * math.cos(th), y0 + speed_mps * t * math.sin(th)
        mx, my = tx + rng.normal(0, 0.1), ty + rng.normal(0, 0.1)
        if rng.random() < outlier_prob:
            mx += 1.5
        mth = th + rng.normal(0, 0.05)
        # the odometry frame starts at the origin, rotated: increments are body-frame
        odom_d = 1.01 * speed_mps * t
        ref_u = speed_mps if ref_speed_mps is None else ref_speed_mps
        rx, ry = x0 + ref_u * t * math.cos(th), y0 + ref_u * t * math.sin(th)
        core.on_tick(
            stamp_ns=k * UWB_DT_NS,
            pose=pose_msg(k, mx, my, mth, dt_ns=UWB_DT_NS),
            reference=ref_msg(k, rx, ry, th, u=ref_u, w=0.0, dt_ns=UWB_DT_NS),
            odometry=odom_msg(k, odom_d, 0.0, 0.0, dt_ns=UWB_DT_NS),
        )
        est = core.estimate
        assert est is not None
        est_err.append((est.x_m - tx, est.y_m - ty))
        raw_err.append(math.hypot(mx - tx, my - ty))
    return np.array(est_err), np.array(raw_err), core


def test_filter_beats_uwb_noise_on_a_straight_drive() -> None:
    est_xy, raw, _ = filter_run(0.18)
    est = np.hypot(est_xy[:, 0], est_xy[:, 1])
    settled = slice(100, None)  # after 2 s
    rms_est = float(np.sqrt(np.mean(est[settled] ** 2)))
    rms_raw = float(np.sqrt(np.mean(raw[settled] ** 2)))
    assert rms_raw > 0.12  # sqrt(2) * 0.1 m: the raw fixes really are that noisy
    assert rms_est < 0.05
    assert rms_est < 0.3 * rms_raw


def test_filter_rejects_outliers() -> None:
    est_xy, _, core = filter_run(0.18, outlier_prob=0.02)
    est = np.hypot(est_xy[:, 0], est_xy[:, 1])
    assert core.rejected >= 10
    assert float(np.sqrt(np.mean(est[100:] ** 2))) < 0.05


def test_filter_does_not_drift_when_the_robot_is_stalled() -> None:
    """Wheels blocked: the reference runs on and the agent commands full speed, but odometry
    stays put while the mocap fixes scatter around the robot."""
    est_xy, _, _ = filter_run(0.0, ref_speed_mps=0.18)
    est = np.hypot(est_xy[:, 0], est_xy[:, 1])
    assert float(np.max(est[100:])) < 0.06
    assert float(np.mean(est[100:])) < 0.03
    # no drift: over the last 10 s the estimate is centred on the robot
    assert float(np.hypot(*np.mean(est_xy[-500:], axis=0))) < 0.015


def test_delayed_measurement_is_brought_forward_with_odometry() -> None:
    """Optical mocap (no blending) with 3 ticks of latency: the estimate is where the robot is now."""
    core = AgentCore(config(filter=FilterConfig()))
    speed, lag = 0.18, 3
    errors = []
    for k in range(lag, 200):
        t, t_meas = k * DT_NS * 1e-9, (k - lag) * DT_NS * 1e-9
        core.on_tick(
            stamp_ns=k * DT_NS,
            pose=pose_msg(k - lag, speed * t_meas, 0.0, 0.0),
            reference=ref_msg(k, speed * t, 0.0, 0.0),
            odometry=odom_msg(k, speed * t, 0.0, 0.0),
        )
        est = core.estimate
        assert est is not None
        errors.append(abs(est.x_m - speed * t))
    assert max(errors[5:]) < 1e-9  # without the odometry shift it would lag by 4.5 mm


# --- configuration and start-up ----------------------------------------------------------------


def test_unknown_robot_fails_fast(caplog: pytest.LogCaptureFixture) -> None:
    assert main([str(SCENARIO), "--robot", "r9", "--no-rrd"]) == 2
    assert "robot id 'r9' is not in tb3_conga.toml; known: tb0, tb1, tb2, tb3" in caplog.text


def test_a_laikago_gets_its_limits_and_the_mixed_gains_in_a_mixed_line(tmp_path: Path) -> None:
    scenario = tmp_path / "dogs.toml"
    robots = '[[robots]]\nid = "dog0"\nkind = "laikago"\n'
    scenario.write_text("[fleet]\nspacing_m = 1.0\nspeed_mps = 0.2\n" + robots)
    cfg = from_scenario(load(scenario), scenario, "dog0")
    assert (cfg.kind, cfg.limits, cfg.gains) == ("laikago", LAIKAGO_LIMITS, GAINS["laikago"])
    scenario.write_text(
        "[fleet]\nspacing_m = 1.0\nspeed_mps = 0.2\n" + robots + '[[robots]]\nid = "tb"\n'
    )
    cfg = from_scenario(load(scenario), scenario, "dog0")
    assert (cfg.limits, cfg.gains) == (LAIKAGO_LIMITS, GAINS["mixed"])


def test_config_from_scenario() -> None:
    cfg = from_scenario(load(SCENARIO), SCENARIO, "tb2", stale_s=0.3, law="frenet")
    assert (cfg.robot_id, cfg.kind, cfg.law, cfg.stale_ns) == ("tb2", "turtlebot3", "frenet", 3e8)
    assert cfg.gains == GAINS["turtlebot3"] and cfg.limits == TURTLEBOT3_LIMITS
    assert cfg.filter == FilterConfig()  # optical profile: trust each fix


# --- over Zenoh ----------------------------------------------------------------------------------


class Bus:
    """The test's own session: plays mocap_sim and the coordinator, collects what the agent sends."""

    def __init__(self, session: zenoh.Session, fleet: str) -> None:
        self.session, self.fleet = session, fleet
        self.commands: list[VelocityCommand] = []
        self.statuses: list[AgentStatus] = []
        self.alive: list[zenoh.SampleKind] = []
        self.subs = [
            session.declare_subscriber(
                keys.command(fleet, RID),
                lambda s: self.commands.append(VelocityCommand.decode(s.payload.to_bytes())),
            ),
            session.declare_subscriber(
                keys.agent_status(fleet, RID),
                lambda s: self.statuses.append(AgentStatus.decode(s.payload.to_bytes())),
            ),
            session.liveliness().declare_subscriber(
                keys.agent_alive(fleet, RID), lambda s: self.alive.append(s.kind), history=True
            ),
        ]

    def put(self, key: str, payload: bytes) -> None:
        self.session.put(key, payload)


class FakeWall:
    """The agent's wall clock for waiting on references; moves only when a test says so."""

    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


def pump(service: AgentService, until: Callable[[], bool], timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not until():
        assert time.monotonic() < deadline, "timed out"
        service.step(0.02)


@pytest.fixture
def wall() -> FakeWall:
    return FakeWall()


@pytest.fixture
def agent_on_bus(tmp_path: Path, wall: FakeWall) -> Iterator[tuple[AgentService, Bus, Telemetry]]:
    port = free_ports(1)[0]
    fleet = f"t{port}"
    with (
        open_session(BusConfig(listen=(endpoint(port),))) as bus_session,
        open_session(BusConfig(connect=(endpoint(port),))) as agent_session,
    ):
        bus = Bus(bus_session, fleet)
        cfg = from_scenario(load(SCENARIO), SCENARIO, RID)
        problems = RateLimitedLog(logging.getLogger("test"))
        settings = DriverSettings(fleet=fleet, robot_id=RID, limits=cfg.limits)
        telemetry = Telemetry(
            run_id="test", process=f"robot_agent_{RID}", rrd_path=tmp_path / "a.rrd"
        )
        service = AgentService(
            cfg,
            fleet=fleet,
            session=agent_session,
            telemetry=telemetry,
            driver=SimDriver(agent_session, settings, problems),
            problems=problems,
            wall_clock_s=wall,
        )
        service.start()
        try:
            # the token is declared last, so once it is seen the subscriptions are in place
            pump(service, lambda: zenoh.SampleKind.PUT in bus.alive)
            yield service, bus, telemetry
        finally:
            service.close()
            telemetry.close()
            for sub in bus.subs:
                sub.undeclare()


def test_tick_pose_reference_in_command_out_and_close_stops(
    agent_on_bus: tuple[AgentService, Bus, Telemetry], tmp_path: Path
) -> None:
    service, bus, telemetry = agent_on_bus
    f = bus.fleet
    token = bus.session.liveliness().declare_token(keys.coordinator_alive(f))
    bus.put(keys.pose(f, RID), b"\x93garbage")
    bus.put(keys.pose(f, RID), replace(pose_msg(5, 9.0, 9.0, 0.0), robot_id="tb1").encode())
    tick = 5
    ref = ref_msg(tick, 1.0, 2.0, 0.4, u=0.15, w=0.3)
    bus.put(keys.pose(f, RID), pose_msg(tick, 1.0, 2.0, 0.4).encode())
    bus.put(keys.odom(f, RID), odom_msg(tick, 0.0, 0.0, 0.0).encode())
    bus.put(keys.tick(f), Tick(seq=tick, stamp_ns=tick * DT_NS, tick=tick, dt_ns=DT_NS).encode())
    bus.put(keys.reference(f, RID), ref.encode())
    pump(service, lambda: bool(bus.commands))
    (cmd,) = bus.commands
    assert (cmd.tick, cmd.stamp_ns, cmd.pose_sent_wall_ns) == (5, 5 * DT_NS, ref.pose_sent_wall_ns)
    assert cmd.status is Status.TRACKING
    assert (cmd.u_mps, cmd.omega_radps) == pytest.approx((0.15, 0.3), abs=1e-12)
    assert service.problems.counts.get("decode", 0) >= 1  # garbage dropped, counted
    assert service.problems.counts.get("unknown_robot", 0) >= 1
    pump(service, lambda: bool(bus.statuses))
    assert bus.statuses[0].status is Status.TRACKING and bus.statuses[0].last_s_m == 1.0

    service.close()
    deadline = time.monotonic() + 10.0
    while len(bus.commands) < 2 or zenoh.SampleKind.DELETE not in bus.alive:
        assert time.monotonic() < deadline, "no stop command / token still alive"
        time.sleep(0.02)
    stop = bus.commands[-1]
    assert (stop.u_mps, stop.omega_radps, stop.status, stop.tick) == (0.0, 0.0, Status.STOPPED, 5)
    assert stop.pose_sent_wall_ns == 0  # no latency sample in a stop
    token.undeclare()
    telemetry.close()
    rec = read_recording(tmp_path / "a.rrd")
    t_ns, u = rec.series(f"robots/{RID}/cmd/u")
    assert list(t_ns) == [5 * DT_NS, 5 * DT_NS] and list(u) == pytest.approx([0.15, 0.0])


def test_without_a_coordinator_the_agent_answers_the_tick_with_zero(
    agent_on_bus: tuple[AgentService, Bus, Telemetry],
) -> None:
    """No coordinator token: the agent does not wait for a reference (lockstep must go on)."""
    service, bus, _ = agent_on_bus
    f = bus.fleet
    token = bus.session.liveliness().declare_token(keys.coordinator_alive(f))
    pump(service, lambda: service.coordinator_alive is True)
    token.undeclare()
    pump(service, lambda: service.coordinator_alive is False)
    bus.put(keys.pose(f, RID), pose_msg(3, 0.0, 0.0, 0.0).encode())
    bus.put(keys.tick(f), Tick(seq=3, stamp_ns=3 * DT_NS, tick=3, dt_ns=DT_NS).encode())
    pump(service, lambda: bool(bus.commands))
    (cmd,) = bus.commands
    assert (cmd.tick, cmd.u_mps, cmd.omega_radps) == (3, 0.0, 0.0)
    assert cmd.status is Status.STALE_REFERENCE


def test_a_missing_reference_is_waited_for_once(
    agent_on_bus: tuple[AgentService, Bus, Telemetry], wall: FakeWall
) -> None:
    """Coordinator alive but silent: wait reference_wait_s once, then answer each tick at once."""
    service, bus, _ = agent_on_bus
    f = bus.fleet
    token = bus.session.liveliness().declare_token(keys.coordinator_alive(f))
    pump(service, lambda: service.coordinator_alive is True)

    def tick(k: int, with_reference: bool) -> None:
        bus.put(keys.pose(f, RID), pose_msg(k, 0.0, 0.0, 0.0).encode())
        if with_reference:
            bus.put(keys.reference(f, RID), ref_msg(k, 0.0, 0.0, 0.0, u=0.1, w=0.0).encode())
        bus.put(keys.tick(f), Tick(seq=k, stamp_ns=k * DT_NS, tick=k, dt_ns=DT_NS).encode())

    def commanded(k: int) -> Callable[[], bool]:
        return lambda: any(c.tick == k for c in bus.commands)

    tick(1, with_reference=True)
    pump(service, commanded(1))
    tick(2, with_reference=False)
    pump(service, lambda: service.waiting_tick == 2)
    for _ in range(10):
        service.step(0.01)
    assert not commanded(2)()  # held back: the reference of tick 2 may still come
    wall.now_s += service.core.cfg.reference_wait_s
    pump(service, commanded(2))
    tick(3, with_reference=False)
    pump(service, commanded(3))  # no second wait (the clock did not move)
    tick(4, with_reference=True)  # on time again...
    pump(service, commanded(4))
    tick(5, with_reference=False)  # ...so the next missing one is waited for again
    pump(service, lambda: service.waiting_tick == 5)
    assert not commanded(5)()
    assert [(c.tick, c.status, c.u_mps) for c in bus.commands] == [
        (k, Status.TRACKING, pytest.approx(0.1)) for k in (1, 2, 3, 4)
    ]
    token.undeclare()
