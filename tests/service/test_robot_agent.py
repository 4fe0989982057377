"""robot_agent: the pure AgentCore (law, stale inputs, estop, filter, frames) and one Zenoh round
trip of the AgentService."""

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

from conga import entities, keys
from conga.agent import AgentConfig, AgentCore
from conga.control import Command, LawOutput, RefState, paper_law
from conga.geometry import Pose2D, wrap
from conga.kinds import LAIKAGO, MIXED_GAINS, TURTLEBOT3
from conga.messages import (
    AgentStatus,
    BodyPose,
    Frame,
    Odometry,
    References,
    RobotRef,
    Role,
    Status,
    TeleopCommand,
    TeleopKind,
    VelocityCommand,
)
from conga.pose_filter import FilterConfig
from conga.scenario import load
from services.common.mailbox import RateLimitedLog
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session
from services.robot_agent.app import main
from services.robot_agent.config import LOCKSTEP_WAIT_S, from_scenario
from services.robot_agent.drivers import DriverSettings
from services.robot_agent.drivers.sim import SimDriver
from services.robot_agent.service import AgentService
from services.telemetry import Telemetry, read_recording

SCENARIO = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "tb3_conga.toml"
DT_NS = round(1e9 / 120)
RID = "tb0"
SOURCE = "mocap_sim"


def config(**changes: object) -> AgentConfig:
    cfg = AgentConfig(
        robot_id=RID,
        kind="turtlebot3",
        law="paper",
        gains=TURTLEBOT3.gains,
        limits=TURTLEBOT3.limits,
    )
    return replace(cfg, **changes)  # type: ignore[arg-type]


def body(x: float, y: float, th: float, *, valid: bool = True) -> BodyPose:
    return BodyPose(RID, x, y, th, valid)


def robot_ref(x: float, y: float, th: float, u: float = 0.15, w: float = 0.3) -> RobotRef:
    return RobotRef(
        RID, 0, Role.LEADER, 1.0, x, y, th, u, w, w / u if u else 0.0, body(x, y, th)
    )  # the pose measured in the reference's frame: on it


def teleop_msg(kind: TeleopKind, stamp_ns: int, seq: int = 0) -> TeleopCommand:
    return TeleopCommand(seq=seq, stamp_ns=stamp_ns, kind=kind, value=0.0, source="script")


def on_frame(
    core: AgentCore,
    k: int,
    measured: BodyPose | None,
    reference: RobotRef | None,
    *,
    reference_frame: int | None = None,
    dt_ns: int = DT_NS,
) -> tuple[Command, Status, LawOutput | None]:
    """Frame k (stamped k * dt); ``reference`` computed from frame ``reference_frame`` (default
    k)."""
    ref_k = k if reference_frame is None else reference_frame
    return core.on_frame(
        stamp_ns=k * dt_ns,
        measured=measured,
        reference=reference,
        reference_stamp_ns=None if reference is None else ref_k * dt_ns,
    )


# --- the law through the core --------------------------------------------------------------------


@pytest.mark.parametrize("law", ["paper", "frenet"])
@pytest.mark.parametrize("heading", [0.0, 0.7, math.pi / 2, 1.2, -2.5, math.pi])
def test_on_reference_the_command_is_the_feed_forward(law: str, heading: float) -> None:
    core = AgentCore(config(law=law))
    cmd, status, out = core.on_frame(
        stamp_ns=0,
        measured=body(1.0, 2.0, heading),
        reference=robot_ref(1.0, 2.0, heading, u=0.15, w=0.3),
        reference_stamp_ns=0,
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
        cmd, status, out = core.on_frame(
            stamp_ns=k * DT_NS,
            measured=body(x, y, float(th) + 0.05),
            reference=robot_ref(0.0, 0.0, float(th), u=0.15, w=0.0),
            reference_stamp_ns=k * DT_NS,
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
        TURTLEBOT3.gains,
        TURTLEBOT3.limits,
        frame_rad=0.0,
    )
    assert abs(at_90.requested.u_mps) > 0.9 and at_90.sent.u_mps < 0.0


# --- stale inputs and estop ----------------------------------------------------------------------


def run_frames(
    core: AgentCore,
    frames: range,
    measured_in: Callable[[int], bool],
    reference_of: Callable[[int], int],
) -> dict[int, Status]:
    """Robot at rest on a reference at the origin; ``measured_in(k)``: whether frame k has the
    robot (else its body is lost, valid=False); ``reference_of(k)``: the frame the newest
    references were computed from."""
    out = {}
    for k in frames:
        cmd, status, _ = on_frame(
            core,
            k,
            body(0.0, 0.0, 0.0, valid=measured_in(k)),
            robot_ref(0.0, 0.0, 0.0, u=0.1, w=0.0),
            reference_frame=reference_of(k),
        )
        if status is not Status.TRACKING:
            assert (cmd.u_mps, cmd.omega_radps) == (0.0, 0.0)
        else:  # an older reference is driven on to the measurement's instant: at least u*
            assert cmd.u_mps >= 0.1 - 1e-9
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
    """The input's last one is of frame 100, it comes back at frame 200 (120 Hz, stale after
    0.2 s of frame time)."""
    core = AgentCore(config())

    def lost(k: int) -> bool:
        return not 100 < k < 200

    def frozen(k: int) -> int:
        return 100 if 100 <= k < 200 else k

    feeds = (lost, lambda k: k) if what == "pose" else (lambda k: True, frozen)
    with caplog.at_level(logging.INFO, logger="conga.agent"):
        statuses = run_frames(core, range(260), *feeds)
    # 24 frames are 0.19999999 s: still fresh; the 25th is stale
    assert transitions(statuses) == [(0, Status.TRACKING), (125, status), (200, Status.TRACKING)]
    warned = [r for r in caplog.records if f"{what} stale" in r.getMessage()]
    recovered = [r for r in caplog.records if f"{what} fresh again" in r.getMessage()]
    assert len(warned) == 1 and warned[0].levelno == logging.WARNING
    assert len(recovered) == 1
    assert core.pose_age_s == pytest.approx(0.0) and core.reference_age_s == pytest.approx(0.0)


def test_no_input_yet_is_stale_pose_first() -> None:
    core = AgentCore(config())
    cmd, status, out = on_frame(core, 0, None, None)
    assert (cmd.u_mps, cmd.omega_radps, status, out) == (0.0, 0.0, Status.STALE_POSE, None)
    _, status, _ = on_frame(core, 1, body(0.0, 0.0, 0.0), None)
    assert status is Status.STALE_REFERENCE


def test_estop_latches_until_release(caplog: pytest.LogCaptureFixture) -> None:
    core = AgentCore(config())
    # scripted commands arrive early and apply at the first frame stamped at or after them
    core.teleop(teleop_msg(TeleopKind.ESTOP, stamp_ns=120 * DT_NS, seq=0))
    core.teleop(teleop_msg(TeleopKind.RESUME, stamp_ns=150 * DT_NS, seq=1))  # not a release
    core.teleop(teleop_msg(TeleopKind.ESTOP, stamp_ns=180 * DT_NS, seq=2))  # already latched
    core.teleop(teleop_msg(TeleopKind.RELEASE, stamp_ns=240 * DT_NS, seq=3))
    with caplog.at_level(logging.INFO, logger="conga.agent"):
        statuses = run_frames(core, range(300), lambda k: True, lambda k: k)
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
    """UWB-grade localisation (50 Hz, 0.1 m, 0.05 rad) + odometry with a 1 % scale error.

    The robot drives at ``speed_mps``; its reference at ``ref_speed_mps`` (default: the same).
    Odometry and frames come at the same instants here (their stamps align them).

    Returns the estimate's (x, y) errors and the raw fixes' distance errors per frame, the core.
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
        core.on_odometry(k * UWB_DT_NS, (odom_d, 0.0, 0.0))
        on_frame(
            core,
            k,
            body(float(mx), float(my), float(mth)),
            robot_ref(rx, ry, th, u=ref_u, w=0.0),
            dt_ns=UWB_DT_NS,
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
    stays put while the localisation's fixes scatter around the robot."""
    est_xy, _, _ = filter_run(0.0, ref_speed_mps=0.18)
    est = np.hypot(est_xy[:, 0], est_xy[:, 1])
    assert float(np.max(est[100:])) < 0.06
    assert float(np.mean(est[100:])) < 0.03
    # no drift: over the last 10 s the estimate is centred on the robot
    assert float(np.hypot(*np.mean(est_xy[-500:], axis=0))) < 0.015


def test_delayed_measurement_is_brought_forward_with_odometry() -> None:
    """Optical mocap (no blending) with 3 frames of latency: frame k - 3 (stamped when it was
    measured) arrives with the odometry of k; the estimate is where the robot is now."""
    core = AgentCore(config(filter=FilterConfig()))
    speed, lag = 0.18, 3
    errors = []
    for k in range(lag, 200):
        t, t_meas = k * DT_NS * 1e-9, (k - lag) * DT_NS * 1e-9
        core.on_odometry(k * DT_NS, (speed * t, 0.0, 0.0))
        on_frame(core, k - lag, body(speed * t_meas, 0.0, 0.0), robot_ref(speed * t_meas, 0.0, 0.0))
        est = core.estimate
        assert est is not None
        errors.append(abs(est.x_m - speed * t))
    assert max(errors[5:]) < 1e-9  # without the odometry shift it would lag by 4.5 mm


# --- configuration and start-up ----------------------------------------------------------------


def test_unknown_robot_fails_fast(caplog: pytest.LogCaptureFixture) -> None:
    assert main([str(SCENARIO), "--robot", "r9", "--no-rrd"]) == 2
    assert (
        "tb3_conga.toml: robot id 'r9' is not in scenario 'tb3_conga'; known: tb0, tb1, tb2, tb3"
        in caplog.text
    )


def test_a_laikago_gets_its_limits_and_the_mixed_gains_in_a_mixed_line(tmp_path: Path) -> None:
    scenario = tmp_path / "dogs.toml"
    robots = '[[robots]]\nid = "dog0"\nkind = "laikago"\n'
    scenario.write_text("[fleet]\nspacing_m = 1.0\nspeed_mps = 0.2\n" + robots)
    cfg = from_scenario(load(scenario), scenario, "dog0").agent
    assert (cfg.kind, cfg.limits, cfg.gains) == ("laikago", LAIKAGO.limits, LAIKAGO.gains)
    scenario.write_text(
        "[fleet]\nspacing_m = 1.0\nspeed_mps = 0.2\n" + robots + '[[robots]]\nid = "tb"\n'
    )
    cfg = from_scenario(load(scenario), scenario, "dog0").agent
    assert (cfg.limits, cfg.gains) == (LAIKAGO.limits, MIXED_GAINS)
    tb = from_scenario(load(scenario), scenario, "tb").agent
    assert (tb.kind, tb.limits, tb.gains) == ("turtlebot3", TURTLEBOT3.limits, MIXED_GAINS)


def test_config_from_scenario() -> None:
    cfg = from_scenario(load(SCENARIO), SCENARIO, "tb2", stale_s=0.3, law="frenet")
    a = cfg.agent
    assert (a.robot_id, a.kind, a.law, a.stale_ns) == ("tb2", "turtlebot3", "frenet", 3e8)
    assert a.gains == TURTLEBOT3.gains and a.limits == TURTLEBOT3.limits
    assert a.filter == FilterConfig()  # optical profile: trust each fix
    # the service's own: lockstep waits long for references, and its watchdog (wall time) waits
    # longer still; realtime: 0.25 s (the bar is 0.3 s)
    assert (cfg.robot_id, cfg.clock, cfg.driver) == ("tb2", "lockstep", "sim")
    assert (cfg.reference_wait_s, cfg.watchdog_s) == (0.5, 1.0)
    assert cfg.bounds_m == (-100.0, -100.0, 100.0, 100.0)  # the default site
    realtime = from_scenario(load(SCENARIO), SCENARIO, "tb2", clock="realtime")
    assert realtime.reference_wait_s == pytest.approx(0.5 / 120)  # half a frame period
    assert realtime.watchdog_s == 0.25


# --- over Zenoh ----------------------------------------------------------------------------------


def frame_msg(k: int, x: float, y: float, th: float) -> Frame:
    return Frame(
        seq=k, stamp_ns=k * DT_NS, source=SOURCE, epoch=1, frame=k, sent_ns=k * DT_NS,
        wall_ns=1_000 + k, bodies=(body(x, y, th), BodyPose("tb1", 9.0, 9.0, 0.0, True)),
    )  # fmt: skip


def refs_msg(k: int, *refs: RobotRef) -> References:
    return References(
        seq=k, stamp_ns=k * DT_NS, epoch=2, frame_source=SOURCE, frame_epoch=1, frame=k,
        frame_sent_ns=k * DT_NS, frame_wall_ns=1_000 + k, path_id=0, v_cmd_mps=0.15,
        v_line_mps=0.15, estop=False, refs=refs,
    )  # fmt: skip


def odom_msg(k: int, x: float, robot: str = RID) -> Odometry:
    return Odometry(
        seq=k, stamp_ns=k * DT_NS, robot_id=robot, epoch=3, x_m=x, y_m=0.0, theta_rad=0.0,
        v_mps=0.0, omega_radps=0.0,
    )  # fmt: skip


class Bus:
    """The test's own session: plays mocap_sim and the coordinator; collects the agent's output."""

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

    def answers(self) -> list[VelocityCommand]:
        """Commands answering a frame (start()'s, the watchdog's and close()'s stops carry no
        frame wall time)."""
        return [c for c in self.commands if c.frame_wall_ns != 0]


class FakeWall:
    """The agent's wall clock (reference wait, watchdog); moves only when a test says so."""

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
        settings = DriverSettings(fleet=fleet, robot_id=RID, limits=cfg.agent.limits)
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


def test_frame_and_references_in_command_out_and_close_stops(
    agent_on_bus: tuple[AgentService, Bus, Telemetry], tmp_path: Path
) -> None:
    service, bus, telemetry = agent_on_bus
    f = bus.fleet
    token = bus.session.liveliness().declare_token(keys.coordinator_alive(f))
    pump(service, lambda: service.coordinator_alive is True)
    bus.put(keys.frames(f), b"\x93garbage")
    other = RobotRef("tb1", 1, Role.FOLLOWER, 0.0, 9.0, 9.0, 0.0, 0.1, 0.0, 0.0, body(9.0, 9.0, 0))
    bus.put(keys.references(f), refs_msg(3, other).encode())  # no reference for tb0 in it
    bus.put(keys.odom(f, RID), odom_msg(3, 9.0, robot="tb1").encode())  # on tb0's key
    # frame 4: its references first (they carry the measured pose: they stand for the frame)
    on_it = robot_ref(1.0, 2.0, 0.4)
    bus.put(keys.odom(f, RID), odom_msg(4, 0.0).encode())
    bus.put(keys.references(f), refs_msg(4, on_it, other).encode())
    bus.put(keys.frames(f), frame_msg(4, 1.0, 2.0, 0.4).encode())
    pump(service, lambda: bool(bus.answers()))
    # frame 5: the usual order (odometry, the frame, then the references computed from it)
    k = 5
    frame = frame_msg(k, 1.0, 2.0, 0.4)
    bus.put(keys.odom(f, RID), odom_msg(k, 0.0).encode())
    bus.put(keys.frames(f), frame.encode())
    bus.put(keys.references(f), refs_msg(k, on_it, other).encode())
    pump(service, lambda: len(bus.answers()) == 2)
    for cmd, frame_k in zip(bus.answers(), (4, k), strict=True):
        assert (cmd.frame_source, cmd.frame_epoch, cmd.frame) == (SOURCE, 1, frame_k)
        assert (cmd.stamp_ns, cmd.frame_wall_ns) == (frame_k * DT_NS, 1_000 + frame_k)
        assert cmd.status is Status.TRACKING
        assert (cmd.u_mps, cmd.omega_radps) == pytest.approx((0.15, 0.3), abs=1e-12)
    counts = service.problems.counts
    assert counts.get("decode", 0) >= 1  # garbage dropped, counted
    assert counts.get("not_mine", 0) >= 1  # references without this robot's
    assert counts.get("key_mismatch", 0) >= 1  # another robot's odometry on this robot's key
    pump(service, lambda: bool(bus.statuses))
    assert bus.statuses[0].status is Status.TRACKING and bus.statuses[0].last_s_m == 1.0

    service.close()
    deadline = time.monotonic() + 10.0
    while not any(c.frame == k and c.frame_wall_ns == 0 for c in bus.commands) or (
        zenoh.SampleKind.DELETE not in bus.alive
    ):
        assert time.monotonic() < deadline, "no stop command / token still alive"
        time.sleep(0.02)
    stop = bus.commands[-1]
    assert (stop.u_mps, stop.omega_radps, stop.status, stop.frame) == (0.0, 0.0, Status.STOPPED, k)
    assert stop.frame_wall_ns == 0  # no latency sample in a stop
    token.undeclare()
    telemetry.close()
    rec = read_recording(tmp_path / "a.rrd")
    t_ns, u = rec.series(entities.robot_series(RID, "cmd", "u"))
    assert list(t_ns) == [4 * DT_NS, k * DT_NS, k * DT_NS]
    assert list(u) == pytest.approx([0.15, 0.15, 0.0])


def test_without_a_coordinator_the_agent_answers_the_frame_with_zero(
    agent_on_bus: tuple[AgentService, Bus, Telemetry],
) -> None:
    """No coordinator token: the agent does not wait for references (lockstep must go on)."""
    service, bus, _ = agent_on_bus
    f = bus.fleet
    token = bus.session.liveliness().declare_token(keys.coordinator_alive(f))
    pump(service, lambda: service.coordinator_alive is True)
    token.undeclare()
    pump(service, lambda: service.coordinator_alive is False)
    bus.put(keys.frames(f), frame_msg(3, 0.0, 0.0, 0.0).encode())
    pump(service, lambda: bool(bus.answers()))
    (cmd,) = bus.answers()
    assert (cmd.frame, cmd.u_mps, cmd.omega_radps) == (3, 0.0, 0.0)
    assert cmd.status is Status.STALE_REFERENCE


def test_a_missing_reference_is_waited_for_once(
    agent_on_bus: tuple[AgentService, Bus, Telemetry], wall: FakeWall
) -> None:
    """Coordinator alive but silent: wait reference_wait_s once, then answer each frame at once,
    until references come on time again (here: before their frame, which they stand for)."""
    service, bus, _ = agent_on_bus
    f = bus.fleet
    token = bus.session.liveliness().declare_token(keys.coordinator_alive(f))
    pump(service, lambda: service.coordinator_alive is True)
    on_it = robot_ref(0.0, 0.0, 0.0, u=0.1, w=0.0)

    def frame(k: int, references: str | None) -> None:
        if references == "before":
            bus.put(keys.references(f), refs_msg(k, on_it).encode())
        bus.put(keys.frames(f), frame_msg(k, 0.0, 0.0, 0.0).encode())
        if references == "after":
            bus.put(keys.references(f), refs_msg(k, on_it).encode())

    def commanded(k: int) -> Callable[[], bool]:
        return lambda: any(c.frame == k for c in bus.answers())

    def arrived(k: int) -> Callable[[], bool]:
        return lambda: service.inputs.frame is not None and service.inputs.frame.frame.frame == k

    frame(0, "before")
    pump(service, commanded(0))
    frame(1, "after")
    pump(service, commanded(1))
    frame(2, None)
    pump(service, arrived(2))
    for _ in range(10):
        service.step(0.01)
    assert not commanded(2)()  # held back: the references of frame 2 may still come
    wall.now_s += LOCKSTEP_WAIT_S
    pump(service, commanded(2))
    frame(3, None)
    pump(service, commanded(3))  # no second wait (the clock did not move)
    frame(4, "before")  # on time again...
    pump(service, commanded(4))
    frame(5, None)  # ...so the next missing one is waited for again
    pump(service, arrived(5))
    for _ in range(10):
        service.step(0.01)
    assert not commanded(5)()
    answers = bus.answers()
    assert [(c.frame, c.status) for c in answers] == [(k, Status.TRACKING) for k in range(5)]
    # on time: u*; frames 2 and 3 from frame 1's references, driven on to their instants: the
    # robot (at rest here) is behind them, so a little faster
    assert [c.u_mps == pytest.approx(0.1) for c in answers] == [True, True, False, False, True]
    assert all(0.1 < c.u_mps < 0.11 for c in answers[2:4])
    token.undeclare()
