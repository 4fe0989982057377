"""Agents over real Zenoh sessions on loopback, under faults.

* estop: every agent commands zero within one tick of the operator's estop, latched until release;
* coordinator killed: zero from the next tick, ticks answered without waiting (lockstep goes on),
  the state queryable answers the last reference / path / roster, fresh references resume;
* replays on the bus (old ticks, references, odometry) are not used;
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

import pytest
import zenoh

from conga import keys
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
    VelocityCommand,
)
from conga.scenario import load
from conga.telemetry import Telemetry
from services.common.bus import BusConfig, RateLimitedLog, endpoint, free_ports, open_session
from services.mocap_sim.config import MocapSimConfig
from services.mocap_sim.loop import MocapSimLoop
from services.simulation.robots import spawn_poses
from services.robot_agent.agent import AgentService
from services.robot_agent.config import AgentConfig, from_scenario
from services.robot_agent.drivers import DriverSettings, SimDriver
from services.robot_agent.state import query_agents

SCENARIO = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "tb3_conga.toml"
DT_NS = round(1e9 / 120)
WALL_LIMIT_S = 60.0  # generous bound on any wait; no test asserts a wall-clock duration
ROBOTS = ("tb0", "tb1")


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


def pose(rid: str, k: int, x: float) -> Pose:
    return Pose(
        seq=k, stamp_ns=k * DT_NS, robot_id=rid, x_m=x, y_m=0.0, theta_rad=0.0, tick=k,
        sent_wall_ns=1,
    )  # fmt: skip


def ref(rid: str, k: int, x: float, u: float = 0.1) -> Reference:
    return Reference(
        seq=k, stamp_ns=k * DT_NS, robot_id=rid, tick=k, s_m=x, x_m=x, y_m=0.0, theta_rad=0.0,
        u_mps=u, omega_radps=0.0, kappa_per_m=0.0, index=ROBOTS.index(rid), role=Role.FOLLOWER,
        pose_sent_wall_ns=2,
    )  # fmt: skip


def odom(rid: str, k: int, x: float) -> Odometry:
    return Odometry(
        seq=k, stamp_ns=k * DT_NS, robot_id=rid, x_m=x, y_m=0.0, theta_rad=0.0, v_mps=0.0,
        omega_radps=0.0, tick=k,
    )  # fmt: skip


class Rig:
    """Agents tb0, tb1 on their own sessions; the test's session plays mocap and coordinator."""

    def __init__(self, stack: ExitStack, tmp_path: Path, **cfg: object) -> None:
        port = free_ports(1)[0]
        self.port = port
        self.fleet = f"t{port}"
        self.bus = stack.enter_context(open_session(BusConfig(listen=(endpoint(port),))))
        self.commands: dict[str, list[VelocityCommand]] = {r: [] for r in ROBOTS}
        self.alive: list[str] = []
        self._lock = threading.Lock()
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
            config: AgentConfig = replace(from_scenario(scenario, SCENARIO, rid), **cfg)  # type: ignore[arg-type]
            telemetry = Telemetry(run_id="t", process=f"robot_agent_{rid}", rrd_path=None)
            stack.callback(telemetry.close)
            problems = RateLimitedLog(logging.getLogger("test"))
            settings = DriverSettings(fleet=self.fleet, robot_id=rid, limits=config.limits)
            agent = AgentService(
                config, fleet=self.fleet, session=session, telemetry=telemetry,
                driver=SimDriver(session, settings, problems), problems=problems,
                wall_clock_s=lambda: 0.0,  # a reference is waited for until it comes
            )  # fmt: skip
            agent.start()
            stack.callback(agent.close)
            self.agents[rid] = agent
        self.token: zenoh.LivelinessToken | None = None
        self.coordinator_up()
        self.pump_until(lambda: set(self.alive) == set(ROBOTS))
        self.pump_until(lambda: all(a.coordinator_alive for a in self.agents.values()))
        stack.callback(self.coordinator_down)

    def _on_command(self, sample: zenoh.Sample) -> None:
        cmd = VelocityCommand.decode(sample.payload.to_bytes())
        with self._lock:
            self.commands[cmd.robot_id].append(cmd)

    def coordinator_up(self) -> None:
        self.token = self.bus.liveliness().declare_token(keys.coordinator_alive(self.fleet))

    def coordinator_down(self) -> None:
        if self.token is not None:
            self.token.undeclare()
            self.token = None

    def pump_until(self, done: Callable[[], bool]) -> None:
        def step() -> None:
            for agent in self.agents.values():
                agent.step(0.002)

        wait_for(done, step)

    def answer(self, rid: str, k: int) -> VelocityCommand:
        self.pump_until(lambda: any(c.tick == k for c in self.commands[rid]))
        with self._lock:
            return next(c for c in self.commands[rid] if c.tick == k)

    def tick(self, k: int, *, references: bool = True) -> dict[str, VelocityCommand]:
        """Publish tick k (poses on their references, odometry, references) and collect answers."""
        x = 0.1 * k * DT_NS * 1e-9
        put, f = self.bus.put, self.fleet
        for rid in ROBOTS:
            put(keys.pose(f, rid), pose(rid, k, x).encode())
            put(keys.odom(f, rid), odom(rid, k, x).encode())
        put(keys.tick(f), Tick(seq=k, stamp_ns=k * DT_NS, tick=k, dt_ns=DT_NS).encode())
        if references:
            for rid in ROBOTS:
                put(keys.reference(f, rid), ref(rid, k, x).encode())
        return {rid: self.answer(rid, k) for rid in ROBOTS}


@contextmanager
def rig(tmp_path: Path, **cfg: object) -> Iterator[Rig]:
    with ExitStack() as stack:
        yield Rig(stack, tmp_path, **cfg)


def test_estop_halts_every_robot_within_one_tick_and_latches(tmp_path: Path) -> None:
    with rig(tmp_path) as r:
        for k in range(10):
            assert all(c.status is Status.TRACKING for c in r.tick(k).values())
        # the operator's keyboard saw tick 9; the estop goes out after the agents answered it
        estop = TeleopCommand(seq=0, stamp_ns=9 * DT_NS, kind=TeleopKind.ESTOP, value=0.0,
                              source="keyboard")  # fmt: skip
        r.bus.put(keys.teleop(r.fleet), estop.encode())
        zero_at: dict[str, int] = {}
        for k in range(10, 60):
            for rid, cmd in r.tick(k).items():
                if cmd.status is Status.ESTOP:
                    assert (cmd.u_mps, cmd.omega_radps) == (0.0, 0.0)
                    zero_at.setdefault(rid, k)
                else:
                    assert rid not in zero_at, f"{rid} moved again at tick {k} while latched"
            if k == 30:  # a replay of the estop and a stale release change nothing
                r.bus.put(keys.teleop(r.fleet), estop.encode())
                release = replace(estop, seq=1, stamp_ns=5 * DT_NS, kind=TeleopKind.RELEASE)
                r.bus.put(keys.teleop(r.fleet), release.encode())
        assert {rid: k - 9 for rid, k in zero_at.items()} == {"tb0": 1, "tb1": 1}  # ticks
        release = replace(estop, seq=2, stamp_ns=59 * DT_NS, kind=TeleopKind.RELEASE)
        r.bus.put(keys.teleop(r.fleet), release.encode())
        cmds = r.tick(60)
        assert all(c.status is Status.TRACKING and c.u_mps > 0.05 for c in cmds.values())
        for agent in r.agents.values():
            assert agent.problems.counts.get("old_release", 0) == 1
            assert agent.problems.counts.get("teleop_replay", 0) == 1


def test_a_killed_coordinator_stops_every_robot_at_the_next_tick_and_a_new_one_resumes(
    tmp_path: Path,
) -> None:
    """The agents never wait for a reference here (their wall clock stands still), so if they
    waited on a dead coordinator this test would time out."""
    with rig(tmp_path) as r:
        f = r.fleet
        path = PathMessage(
            seq=1, stamp_ns=5 * DT_NS, path_id=4, s_start_m=0.0, s_end_m=9.0,
            segments=[{"kind": "line", "s0_m": 0.0}], samples_xy=[[0.0, 0.0], [9.0, 0.0]],
        )  # fmt: skip
        roster = Roster(
            seq=1, stamp_ns=5 * DT_NS, order=list(ROBOTS), leader="tb0",
            states={"tb0": RobotState.LEADER, "tb1": RobotState.FOLLOWER}, spacing_m=1.0,
            speed_mps=0.18,
        )  # fmt: skip
        r.bus.put(keys.path(f), path.encode())
        r.bus.put(keys.roster(f), roster.encode())
        for k in range(20):
            cmds = r.tick(k)
        assert all(c.status is Status.TRACKING for c in cmds.values())
        r.coordinator_down()  # killed after publishing tick 19's references
        r.pump_until(lambda: all(a.coordinator_alive is False for a in r.agents.values()))
        for k in range(20, 40):
            for cmd in r.tick(k, references=False).values():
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
            assert snap.reference is not None and snap.reference.tick == 19
            assert snap.reference.robot_id == rid and snap.status.robot_id == rid
            assert snap.status.status is Status.STALE_REFERENCE
            assert snap.status.last_s_m == snap.reference.s_m
            assert snap.path == path and snap.roster == roster

        r.coordinator_up()  # a new coordinator: fresh references, tracking again at once
        r.pump_until(lambda: all(a.coordinator_alive for a in r.agents.values()))
        cmds = r.tick(40)
        assert all(c.status is Status.TRACKING for c in cmds.values())
        assert all(c.u_mps == pytest.approx(0.1, abs=1e-6) for c in cmds.values())  # no jump


def test_replays_on_the_bus_are_not_used(tmp_path: Path) -> None:
    with rig(tmp_path) as r:
        f = r.fleet
        for k in range(30):
            r.tick(k)
        # Right behind tick 30, on the same link: replays of tick 12, its references and poses,
        # and odometry from long ago. None of it may steal tick 30 or move anyone.
        x = 0.1 * 30 * DT_NS * 1e-9
        for rid in ROBOTS:
            r.bus.put(keys.pose(f, rid), pose(rid, 30, x).encode())
            r.bus.put(keys.odom(f, rid), odom(rid, 30, x).encode())
        r.bus.put(keys.tick(f), Tick(seq=30, stamp_ns=30 * DT_NS, tick=30, dt_ns=DT_NS).encode())
        r.bus.put(keys.tick(f), Tick(seq=12, stamp_ns=12 * DT_NS, tick=12, dt_ns=DT_NS).encode())
        for rid in ROBOTS:
            r.bus.put(keys.reference(f, rid), ref(rid, 30, x).encode())
            r.bus.put(keys.reference(f, rid), ref(rid, 12, 0.0).encode())
            r.bus.put(keys.pose(f, rid), pose(rid, 12, 0.0).encode())
            r.bus.put(keys.odom(f, rid), odom(rid, 12, 0.0).encode())
        answers = {rid: r.answer(rid, 30) for rid in ROBOTS}
        for k in range(31, 40):
            answers = r.tick(k)
        for rid, agent in r.agents.items():
            assert answers[rid].status is Status.TRACKING
            assert answers[rid].u_mps == pytest.approx(0.1, abs=1e-6)  # on its reference
            assert not any(c.tick == 12 for c in r.commands[rid][12 + 1 :])
            counts = agent.problems.counts
            assert counts.get("old_tick", 0) >= 3 and counts.get("old_odometry", 0) == 1, counts
            est = agent.core.estimate
            assert est is not None and est.x_m == pytest.approx(0.1 * 39 * DT_NS * 1e-9, abs=1e-9)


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
    """Straight-line references along each robot's start heading, one set per Tick.

    ``s0`` per robot: where each reference starts (0 = the spawn pose); the speed ramps up from 0.
    """

    def __init__(self, session: zenoh.Session, fleet: str, spawn: dict, s0: dict) -> None:
        self.fleet, self.spawn, self.s = fleet, spawn, dict(s0)
        self.session = session
        self.u = 0.0
        self.last_tick: int | None = None
        self.pubs = {r: session.declare_publisher(keys.reference(fleet, r)) for r in spawn}
        self.sub = session.declare_subscriber(keys.tick(fleet), self._on_tick)
        # mocap_sim's first tick waits for this token, so the references must already reach
        # every agent: else tick 0's are dropped, unrouted, and the agents wait this test's
        # 20 s reference_wait_s for them, as long as mocap_sim's lockstep timeout (a lost command).
        wait_for(lambda: all(p.matching_status.matching for p in self.pubs.values()))
        self.token = session.liveliness().declare_token(keys.coordinator_alive(fleet))

    def _on_tick(self, sample: zenoh.Sample) -> None:  # test code: publishing here is fine
        tick = Tick.decode(sample.payload.to_bytes())
        if self.last_tick is not None:
            dt = (tick.tick - self.last_tick) * tick.dt_ns * 1e-9
            self.u = min(SPEED, self.u + ACCEL * dt)
            self.s = {r: s + self.u * dt for r, s in self.s.items()}
        self.last_tick = tick.tick
        for i, (rid, (x0, y0, th)) in enumerate(self.spawn.items()):
            s = self.s[rid]
            msg = Reference(
                seq=tick.tick, stamp_ns=tick.stamp_ns, robot_id=rid, tick=tick.tick, s_m=s,
                x_m=x0 + s * math.cos(th), y_m=y0 + s * math.sin(th), theta_rad=th, u_mps=self.u,
                omega_radps=0.0, kappa_per_m=0.0, index=i,
                role=Role.LEADER if i == 0 else Role.FOLLOWER, pose_sent_wall_ns=0,
            )  # fmt: skip
            self.pubs[rid].put(msg.encode())


def test_with_the_simulator_robots_stop_within_0p3_s_of_a_coordinator_loss(tmp_path: Path) -> None:
    scenario_path = tmp_path / "s.toml"
    scenario_path.write_text(SIM_SCENARIO)
    scenario = load(scenario_path)
    spawn = spawn_poses(scenario)
    hub_port = free_ports(1)[0]
    hub = endpoint(hub_port)
    truth: dict[int, dict[str, tuple[float, float]]] = {}
    lock = threading.Lock()

    def on_truth(sample: zenoh.Sample) -> None:
        p = Pose.decode(sample.payload.to_bytes())
        with lock:
            truth.setdefault(p.tick, {})[p.robot_id] = (p.x_m, p.y_m)

    stop = threading.Event()
    with ExitStack() as stack:
        sim_session = stack.enter_context(open_session(BusConfig(listen=(hub,))))
        observer = stack.enter_context(peer(hub_port))
        stack.callback(observer.declare_subscriber(keys.all_truth("default"), on_truth).undeclare)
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
                               limits=cfg.limits), problems)  # fmt: skip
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
        zero = dict.fromkeys(ROBOTS, 0.0)
        FakeCoordinator(coordinator_session, "default", spawn, zero)

        def run_sim_until(t_s: float) -> None:
            wait_for(lambda: sim.tick is not None and sim.tick * sim.dt_ns >= t_s * 1e9,
                     lambda: sim.step(0.05))  # fmt: skip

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
            last = snapshots[rid].reference
            assert last is not None
            s0[rid] = last.s_m
        FakeCoordinator(restarted, "default", spawn, s0)
        run_sim_until(7.0)
        stats = sim.stats()

    assert stats.lost_commands == 0  # nobody waited for the dead coordinator
    speeds = {}
    ticks = sorted(truth)
    for k0, k1 in itertools.pairwise(ticks):
        if k1 == k0 + 1 and len(truth[k0]) == len(truth[k1]) == 2:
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
