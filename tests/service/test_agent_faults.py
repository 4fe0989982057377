"""Agents over real Zenoh sessions on loopback, under faults.

* estop: every agent commands zero within one frame of the operator's estop, latched until release;
* coordinator killed: zero from the next frame, frames answered without waiting (lockstep goes
  on), the state queryable answers the last references / path / roster, and a new coordinator
  (a new epoch) is followed once the old one fell silent;
* replays on the bus (old frames, references, odometry) are not used;
* with the real simulator (PyBullet, lockstep) the robots stand still within 0.3 s of simulation
  time after the coordinator dies, and drive on when a new one resumes from the agents' state.
"""

from __future__ import annotations

import itertools
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import replace
from pathlib import Path

import msgspec.structs as structs
import pytest
import zenoh

from conga import keys
from conga.geometry import Pose2D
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
    Segment,
    Status,
    TeleopCommand,
    TeleopKind,
    VelocityCommand,
)
from conga.scenario import load
from services.common.agent_query import query_agents
from services.common.mailbox import RateLimitedLog
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session
from services.mocap_sim.config import MocapSimConfig
from services.mocap_sim.loop import MocapSimLoop
from services.robot_agent.config import from_scenario
from services.robot_agent.drivers import DriverSettings
from services.robot_agent.drivers.sim import SimDriver
from services.robot_agent.service import AgentService
from services.simulation.robots import spawn_poses
from services.telemetry import Telemetry

SCENARIO = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "tb3_conga.toml"
DT_NS = round(1e9 / 120)
WALL_LIMIT_S = 60.0  # generous bound on any wait; no test asserts a wall-clock duration
ROBOTS = ("tb0", "tb1")
SOURCE = "mocap_sim"
FRAME_EPOCH = 4
BASE_EPOCH = 6


def wait_for(done: Callable[[], bool], step: Callable[[], object] | None = None) -> None:
    deadline = time.monotonic() + WALL_LIMIT_S
    while not done():
        assert time.monotonic() < deadline, "timed out"
        if step is None:
            time.sleep(0.005)
        else:
            step()


def peer(hub_port: int) -> zenoh.Session:
    """A session like a fleet process's: its own listening port, connected to the hub (so
    gossip links it directly to every other peer; the hub does not forward between peers)."""
    return open_session(
        BusConfig(listen=(endpoint(free_ports(1)[0]),), connect=(endpoint(hub_port),))
    )


def x_at(k: int) -> float:
    return 0.1 * k * DT_NS * 1e-9


def frame_msg(k: int, x: float) -> Frame:
    return Frame(
        seq=k, stamp_ns=k * DT_NS, source=SOURCE, epoch=FRAME_EPOCH, frame=k, sent_ns=k * DT_NS,
        wall_ns=10_000 + k, bodies=tuple(BodyPose(rid, x, 0.0, 0.0, True) for rid in ROBOTS),
    )  # fmt: skip


def robot_ref(
    rid: str, i: int, s: float, x: float, y: float, th: float, u: float, measured: BodyPose
) -> RobotRef:
    role = Role.LEADER if i == 0 else Role.FOLLOWER
    return RobotRef(rid, i, role, s, x, y, th, u, 0.0, 0.0, measured)


def refs_msg(k: int, x: float, *, seq: int, epoch: int, u: float = 0.1) -> References:
    refs = tuple(
        robot_ref(rid, i, x, x, 0.0, 0.0, u, BodyPose(rid, x, 0.0, 0.0, True))
        for i, rid in enumerate(ROBOTS)
    )
    return References(
        seq=seq, stamp_ns=k * DT_NS, epoch=epoch, frame_source=SOURCE, frame_epoch=FRAME_EPOCH,
        frame=k, frame_sent_ns=k * DT_NS, frame_wall_ns=10_000 + k, path_id=4, v_cmd_mps=u,
        v_line_mps=u, estop=False, refs=refs,
    )  # fmt: skip


def odom_msg(rid: str, k: int, x: float) -> Odometry:
    return Odometry(
        seq=k, stamp_ns=k * DT_NS, robot_id=rid, epoch=BASE_EPOCH, x_m=x, y_m=0.0, theta_rad=0.0,
        v_mps=0.0, omega_radps=0.0,
    )  # fmt: skip


class FakeWall:
    """The agents' wall clock: it stands still (a reference is waited for until it comes) and
    moves when a test says so (a silence the freshness rules and the watchdog see)."""

    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


class Rig:
    """Agents tb0, tb1 on their own sessions; the test's session plays mocap and coordinator."""

    def __init__(self, stack: ExitStack, tmp_path: Path, **cfg: object) -> None:
        port = free_ports(1)[0]
        self.port = port
        self.fleet = f"t{port}"
        self.wall = FakeWall()
        self.bus = stack.enter_context(open_session(BusConfig(listen=(endpoint(port),))))
        self.commands: dict[str, list[VelocityCommand]] = {r: [] for r in ROBOTS}
        self.alive: list[str] = []
        self._lock = threading.Lock()
        self.epoch = 1  # the coordinator's
        self._seq = 0
        for rid in ROBOTS:
            stack.callback(
                self.bus.declare_subscriber(
                    keys.command(self.fleet, rid), self._on_command
                ).undeclare
            )
        stack.callback(
            self.bus.liveliness()
            .declare_subscriber(
                keys.all_alive(self.fleet),
                lambda s: self.alive.append(keys.robot_from_key(str(s.key_expr))),
                history=True,
            )
            .undeclare
        )
        scenario = load(SCENARIO)
        self.agents: dict[str, AgentService] = {}
        for rid in ROBOTS:
            session = stack.enter_context(peer(port))
            config = replace(from_scenario(scenario, SCENARIO, rid), **cfg)  # type: ignore[arg-type]
            telemetry = Telemetry(run_id="t", process=f"robot_agent_{rid}", rrd_path=None)
            stack.callback(telemetry.close)
            problems = RateLimitedLog(logging.getLogger("test"))
            settings = DriverSettings(fleet=self.fleet, robot_id=rid, limits=config.agent.limits)
            agent = AgentService(
                config, fleet=self.fleet, session=session, telemetry=telemetry,
                driver=SimDriver(session, settings, problems), problems=problems,
                wall_clock_s=self.wall,
            )  # fmt: skip
            agent.start()
            stack.callback(agent.close)
            self.agents[rid] = agent
        self.token: zenoh.LivelinessToken | None = None
        self.coordinator_up()
        self.pump_until(lambda: set(self.alive) == set(ROBOTS))
        stack.callback(self.coordinator_down)

    def _on_command(self, sample: zenoh.Sample) -> None:
        cmd = VelocityCommand.decode(sample.payload.to_bytes())
        with self._lock:
            self.commands[cmd.robot_id].append(cmd)

    def answers(self, rid: str) -> list[VelocityCommand]:
        """The commands answering frames (stops carry no frame wall time)."""
        with self._lock:
            return [c for c in self.commands[rid] if c.frame_wall_ns != 0]

    def coordinator_up(self, epoch: int | None = None) -> None:
        if epoch is not None:
            self.epoch, self._seq = epoch, 0
        self.token = self.bus.liveliness().declare_token(keys.coordinator_alive(self.fleet))
        self.pump_until(lambda: all(a.coordinator_alive for a in self.agents.values()))

    def coordinator_down(self) -> None:
        if self.token is not None:
            self.token.undeclare()
            self.token = None
            self.pump_until(lambda: all(a.coordinator_alive is False for a in self.agents.values()))

    def pump_until(self, done: Callable[[], bool]) -> None:
        def step() -> None:
            for agent in self.agents.values():
                agent.step(0.002)

        wait_for(done, step)

    def answer(self, rid: str, k: int) -> VelocityCommand:
        self.pump_until(lambda: any(c.frame == k for c in self.answers(rid)))
        return next(c for c in self.answers(rid) if c.frame == k)

    def references(self, k: int, x: float) -> References:
        """The coordinator's references of frame k (its next seq)."""
        msg = refs_msg(k, x, seq=self._seq, epoch=self.epoch)
        self._seq += 1
        return msg

    def frame(self, k: int, *, references: bool = True) -> dict[str, VelocityCommand]:
        """Publish frame k (robots on their references), the odometry and the references of
        frame k, and collect the answers."""
        x = x_at(k)
        put, f = self.bus.put, self.fleet
        for rid in ROBOTS:
            put(keys.odom(f, rid), odom_msg(rid, k, x).encode())
        put(keys.frames(f), frame_msg(k, x).encode())
        if references:
            put(keys.references(f), self.references(k, x).encode())
        return {rid: self.answer(rid, k) for rid in ROBOTS}


@contextmanager
def rig(tmp_path: Path, **cfg: object) -> Iterator[Rig]:
    with ExitStack() as stack:
        yield Rig(stack, tmp_path, **cfg)


def test_estop_halts_every_robot_within_one_frame_and_latches(tmp_path: Path) -> None:
    with rig(tmp_path) as r:
        r.frame(0)  # (frame 0 has no earlier references to fall back on)
        for k in range(1, 10):
            assert all(c.status is Status.TRACKING for c in r.frame(k).values())
        # the operator's keyboard saw frame 9; the estop goes out after the agents answered it
        estop = TeleopCommand(seq=0, stamp_ns=9 * DT_NS, kind=TeleopKind.ESTOP, value=0.0,
                              source="keyboard")  # fmt: skip
        r.bus.put(keys.teleop(r.fleet), estop.encode())
        zero_at: dict[str, int] = {}
        for k in range(10, 60):
            for rid, cmd in r.frame(k).items():
                if cmd.status is Status.ESTOP:
                    assert (cmd.u_mps, cmd.omega_radps) == (0.0, 0.0)
                    zero_at.setdefault(rid, k)
                else:
                    assert rid not in zero_at, f"{rid} moved again at frame {k} while latched"
            if k == 30:  # a replay of the estop and a stale release change nothing
                r.bus.put(keys.teleop(r.fleet), estop.encode())
                release = structs.replace(estop, seq=1, stamp_ns=5 * DT_NS, kind=TeleopKind.RELEASE)
                r.bus.put(keys.teleop(r.fleet), release.encode())
        assert {rid: k - 9 for rid, k in zero_at.items()} == {"tb0": 1, "tb1": 1}  # frames
        release = structs.replace(estop, seq=2, stamp_ns=59 * DT_NS, kind=TeleopKind.RELEASE)
        r.bus.put(keys.teleop(r.fleet), release.encode())
        cmds = r.frame(60)
        assert all(c.status is Status.TRACKING and c.u_mps > 0.05 for c in cmds.values())
        for agent in r.agents.values():
            assert agent.problems.counts.get("old_release", 0) == 1
            assert agent.problems.counts.get("teleop_replay", 0) == 1


def path_and_roster(epoch: int) -> tuple[PathMessage, Roster]:
    line = Segment(
        kind="line", k=1, periodic=False, knots=(0.0, 0.0, 9.0, 9.0),
        coeffs=((0.0, 0.0), (9.0, 0.0)), u_lo=0.0, u_hi=9.0, s0_m=0.0, length_m=9.0,
    )  # fmt: skip
    path = PathMessage(
        seq=1, stamp_ns=5 * DT_NS, epoch=epoch, path_id=4, s_start_m=0.0, s_end_m=9.0,
        segments=(line,), samples_xy=((0.0, 0.0), (9.0, 0.0)),
    )  # fmt: skip
    roster = Roster(
        seq=1, stamp_ns=5 * DT_NS, epoch=epoch, order=ROBOTS, leader="tb0",
        states={"tb0": RobotState.LEADER, "tb1": RobotState.FOLLOWER}, spacing_m=1.0,
        speed_mps=0.18,
    )  # fmt: skip
    return path, roster


def test_a_killed_coordinator_stops_every_robot_at_the_next_frame_and_a_new_one_resumes(
    tmp_path: Path,
) -> None:
    """The agents never give up waiting for references here (their wall clock stands still), so
    if they waited on a dead coordinator this test would time out."""
    with rig(tmp_path) as r:
        f = r.fleet
        path, roster = path_and_roster(r.epoch)
        for k in range(20):
            cmds = r.frame(k)
            if k == 0:  # (the agents follow this coordinator now: its path and roster are kept)
                r.bus.put(keys.path(f), path.encode())
                r.bus.put(keys.roster(f), roster.encode())
        assert all(c.status is Status.TRACKING for c in cmds.values())
        r.coordinator_down()  # killed after publishing frame 19's references
        for k in range(20, 60):
            for cmd in r.frame(k, references=False).values():
                assert (cmd.u_mps, cmd.omega_radps, cmd.status) == (0, 0, Status.STALE_REFERENCE)

        with peer(r.port) as restarted:
            # the agents answer from their loops: keep them stepping while we ask
            done = threading.Event()
            pumping = threading.Thread(target=r.pump_until, args=(done.is_set,), daemon=True)
            pumping.start()
            snapshots = query_agents(restarted, f, timeout_s=10.0, robots=ROBOTS)
            done.set()
            pumping.join()
        assert set(snapshots) == set(ROBOTS)
        for rid, snap in snapshots.items():
            assert snap.references is not None and snap.references.frame == 19
            mine = snap.references.of(rid)
            assert mine is not None and snap.status.robot_id == rid
            assert snap.status.status is Status.STALE_REFERENCE
            assert snap.status.last_s_m == mine.s_m
            assert snap.path == path and snap.roster == roster

        # a new coordinator (a new epoch, seq from 0), once the old one has been silent a while:
        # its first references are a run of one, its second are followed
        r.wall.now_s += 1.0
        r.coordinator_up(epoch=2)
        statuses = [r.frame(k) for k in range(60, 63)]
        assert all(c.status is Status.STALE_REFERENCE for c in statuses[0].values())
        cmds = statuses[-1]
        assert all(c.status is Status.TRACKING for c in cmds.values())
        assert all(c.u_mps == pytest.approx(0.1, abs=1e-6) for c in cmds.values())  # no jump
        for agent in r.agents.values():
            assert agent.problems.counts.get("references_other_epoch", 0) == 1


def test_replays_on_the_bus_are_not_used(tmp_path: Path) -> None:
    with rig(tmp_path) as r:
        f = r.fleet
        for k in range(30):
            r.frame(k)
        # Right behind frame 30, on the same link: replays of frame 12, its references, and
        # odometry from long ago. None of it may steal frame 30 or move anyone.
        x = x_at(30)
        for rid in ROBOTS:
            r.bus.put(keys.odom(f, rid), odom_msg(rid, 30, x).encode())
        r.bus.put(keys.frames(f), frame_msg(30, x).encode())
        r.bus.put(keys.frames(f), frame_msg(12, 0.0).encode())
        r.bus.put(keys.references(f), r.references(30, x).encode())
        r.bus.put(keys.references(f), refs_msg(12, 0.0, seq=12, epoch=r.epoch).encode())
        for rid in ROBOTS:
            r.bus.put(keys.odom(f, rid), odom_msg(rid, 12, 0.0).encode())
        answers = {rid: r.answer(rid, 30) for rid in ROBOTS}
        for k in range(31, 40):
            answers = r.frame(k)
        for rid, agent in r.agents.items():
            assert answers[rid].status is Status.TRACKING
            assert answers[rid].u_mps == pytest.approx(0.1, abs=1e-6)  # on its reference
            assert [c.frame for c in r.answers(rid)] == list(range(40))  # each frame once
            counts = agent.problems.counts
            assert counts.get("frame_old", 0) >= 1, counts
            assert counts.get("references_old", 0) >= 1, counts
            assert counts.get("odometry_old", 0) == 1, counts
            est = agent.core.estimate
            assert est is not None and est.x_m == pytest.approx(x_at(39), abs=1e-9)


# --- the real simulator ------------------------------------------------------------------------

SIM_SCENARIO = """
name = "coordinator_loss"
[fleet]
spacing_m = 1.0
speed_mps = 0.15
[[robots]]
id = "tb0"
[[robots]]
id = "tb1"
[mocap]
profile = "optical"
seed = 2
[run]
duration_s = 60.0
clock = "lockstep"
physics_hz = 240.0
"""
SPEED = 0.15
ACCEL = 0.5  # the fake coordinator's reference speed ramps up at this rate


class FakeCoordinator:
    """Straight-line references along each robot's start heading, one References per Frame.

    ``s0`` per robot: where each reference starts (0 = the spawn pose); the speed ramps up from 0.
    """

    def __init__(
        self,
        session: zenoh.Session,
        fleet: str,
        spawn: dict[str, Pose2D],
        s0: dict[str, float],
        epoch: int,
    ) -> None:
        self.fleet, self.spawn, self.s = fleet, spawn, dict(s0)
        self.epoch = epoch
        self.u = 0.0
        self.seq = 0
        self.last_stamp_ns: int | None = None
        self.pub = session.declare_publisher(keys.references(fleet))
        self.sub = session.declare_subscriber(keys.frames(fleet), self._on_frame)
        wait_for(lambda: self.pub.matching_status.matching)
        # mocap_sim's first frame waits for this token
        self.token = session.liveliness().declare_token(keys.coordinator_alive(fleet))

    def _on_frame(self, sample: zenoh.Sample) -> None:  # test code: publishing here is fine
        frame = Frame.decode(sample.payload.to_bytes())
        if self.last_stamp_ns is not None:
            dt = (frame.stamp_ns - self.last_stamp_ns) * 1e-9
            self.u = min(SPEED, self.u + ACCEL * dt)
            self.s = {r: s + self.u * dt for r, s in self.s.items()}
        self.last_stamp_ns = frame.stamp_ns
        refs = []
        for i, (rid, (x0, y0, th)) in enumerate(self.spawn.items()):
            s = self.s[rid]
            measured = frame.body(rid) or BodyPose(rid, 0.0, 0.0, 0.0, False)
            x, y = x0 + s * math.cos(th), y0 + s * math.sin(th)
            refs.append(robot_ref(rid, i, s, x, y, th, self.u, measured))
        msg = References(
            seq=self.seq, stamp_ns=frame.stamp_ns, epoch=self.epoch, frame_source=frame.source,
            frame_epoch=frame.epoch, frame=frame.frame, frame_sent_ns=frame.sent_ns,
            frame_wall_ns=frame.wall_ns, path_id=0, v_cmd_mps=self.u, v_line_mps=self.u,
            estop=False, refs=tuple(refs),
        )  # fmt: skip
        self.seq += 1
        self.pub.put(msg.encode())


def test_with_the_simulator_robots_stop_within_0p3_s_of_a_coordinator_loss(tmp_path: Path) -> None:
    scenario_path = tmp_path / "s.toml"
    scenario_path.write_text(SIM_SCENARIO)
    scenario = load(scenario_path)
    spawn = spawn_poses(scenario)
    hub_port = free_ports(1)[0]
    hub = endpoint(hub_port)
    truth: dict[int, dict[str, tuple[float, float]]] = {}  # ground truth: never on the bus

    stop = threading.Event()
    with ExitStack() as stack:
        sim_session = stack.enter_context(open_session(BusConfig(listen=(hub,))))
        sim_tm = Telemetry(run_id="t", process="mocap_sim", rrd_path=None)
        stack.callback(sim_tm.close)
        sim = MocapSimLoop(
            scenario=scenario, session=sim_session, telemetry=sim_tm,
            config=MocapSimConfig(lockstep_timeout_s=20.0),
        )  # fmt: skip
        sim.start()
        stack.callback(sim.close)
        services: list[AgentService] = []
        for rid in ROBOTS:
            session = stack.enter_context(peer(hub_port))
            cfg = replace(from_scenario(scenario, scenario_path, rid), reference_wait_s=20.0)
            tm = Telemetry(run_id="t", process=f"robot_agent_{rid}", rrd_path=None)
            stack.callback(tm.close)
            problems = RateLimitedLog(logging.getLogger("test"))
            driver = SimDriver(session, DriverSettings(fleet="default", robot_id=rid,
                               limits=cfg.agent.limits), problems)  # fmt: skip
            agent = AgentService(cfg, fleet="default", session=session, telemetry=tm,
                                 driver=driver, problems=problems)  # fmt: skip
            agent.start()
            services.append(agent)

        def run(step: Callable[[float], bool]) -> None:
            while not stop.is_set() and step(0.02):
                pass

        threads = [threading.Thread(target=run, args=(s.step,), daemon=True) for s in services]
        for t in threads:
            t.start()

        def close_all() -> None:
            stop.set()
            for t in threads:
                t.join(10)
            for s in services:
                s.close()

        stack.callback(close_all)
        coordinator_session = peer(hub_port)
        FakeCoordinator(coordinator_session, "default", spawn, dict.fromkeys(ROBOTS, 0.0), 1)

        def sim_step() -> None:
            sim.step(0.05)
            k = sim.tick
            if k is not None and k not in truth:
                truth[k] = {rid: tuple(sim.truth(rid))[:2] for rid in ROBOTS}  # type: ignore[misc]

        def run_sim_until(t_s: float) -> None:
            wait_for(lambda: sim.tick is not None and sim.tick * sim.dt_ns >= t_s * 1e9, sim_step)

        run_sim_until(3.0)
        coordinator_session.close()  # killed: its links close, its token goes
        kill_tick = sim.tick
        assert kill_tick is not None
        run_sim_until(4.5)
        with peer(hub_port) as probe:
            snapshots = query_agents(probe, "default", timeout_s=10.0, robots=ROBOTS)
        restarted = peer(hub_port)
        stack.callback(restarted.close)
        s0 = {}
        for rid in ROBOTS:
            last = snapshots[rid].references
            mine = None if last is None else last.of(rid)
            assert mine is not None
            s0[rid] = mine.s_m
        FakeCoordinator(restarted, "default", spawn, s0, 2)  # a new epoch
        run_sim_until(7.0)
        stats = sim.stats()

    assert stats.lost_commands == 0  # nobody waited for the dead coordinator
    speeds = {}
    ticks = sorted(truth)
    for k0, k1 in itertools.pairwise(ticks):
        if k1 == k0 + 1:
            speeds[k1] = max(
                math.dist(truth[k0][r], truth[k1][r]) / (sim.dt_ns * 1e-9) for r in ROBOTS
            )
    moving_before = min(speeds[k] for k in range(kill_tick - 20, kill_tick))
    assert moving_before > 0.12  # at speed when the coordinator died
    still = [k for k in range(kill_tick, kill_tick + 180) if speeds[k] < 0.005]
    first_still = still[0]
    assert all(speeds[k] < 0.005 for k in range(first_still, kill_tick + 180))  # and stays
    stop_s = (first_still - kill_tick) * sim.dt_ns * 1e-9
    print(f"stopped {stop_s:.3f} s of sim time after the coordinator died")
    assert stop_s <= 0.3
    # resumed: moving at speed again by the end, with no jump in between
    assert min(speeds[k] for k in ticks[-60:] if k in speeds) > 0.12
    resumed = [speeds[k] for k in speeds if k > kill_tick + 180]
    assert max(resumed) < 0.2  # never faster than the references plus a small correction
