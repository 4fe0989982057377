"""mocap_sim's loop in-process over two real Zenoh sessions on loopback, with a fake agent.

Covers: tick 0 waits for liveliness; the lockstep hold, timeout and dead-agent rules; physics
(0.2 m/s for 2 s moves ~0.4 m); garbage and unknown-robot commands; the noise and latency of the
published poses (bit-for-bit the seeded model); realtime pacing; the laikago start-up error (a
physics rate its controller cannot run at).
"""

from __future__ import annotations

import math
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest
import zenoh

from conga import keys
from conga.messages import (
    DecodeError,
    FaultEvent,
    Message,
    Odometry,
    Pose,
    Status,
    Tick,
    VelocityCommand,
    decode_any,
)
from conga.scenario import load
from conga.telemetry import Telemetry, read_recording
from services.common.bus import BusConfig, endpoint, free_ports, open_session
from services.mocap_sim import app
from services.mocap_sim.config import MocapSimConfig
from services.mocap_sim.fault_events import FaultEventError, MocapFault, parse
from services.mocap_sim.loop import LATENCY_ENTITY, MocapSimLoop
from services.simulation.noise import robot_rng
from services.simulation.robots import RobotKindError

FLEET = "mocaptest"
RID = "r0"
RATE_HZ = 50.0
DT_NS = 20_000_000
WALL_LIMIT_S = 20.0  # generous bound on any wait; a test never asserts a wall-clock duration

Answer = Callable[[int], tuple[float, float] | None]
M = TypeVar("M", bound=Message)


def write_scenario(
    tmp_path: Path, *, duration_s: float, mocap: str = "", clock: str = "lockstep", kind: str = ""
) -> Path:
    robot = f'id = "{RID}"' + (f'\nkind = "{kind}"' if kind else "")
    text = f"""
name = "mocap_one"
[fleet]
spacing_m = 1.0
speed_mps = 0.18
[[robots]]
{robot}
[mocap]
rate_hz = {RATE_HZ}
{mocap}
[run]
duration_s = {duration_s}
clock = "{clock}"
physics_hz = 200.0
"""
    path = tmp_path / "scenario.toml"
    path.write_text(text, encoding="utf-8")
    return path


@dataclass
class Received:
    key: str
    msg: Message


class FakeAgent:
    """The test's session: records every fleet message in arrival order and answers ticks.

    ``answer(k)`` gives the (u, omega) to send for tick k, or None to stay silent. Answers go out
    from a worker thread (zenoh callbacks must not block), like a real agent's loop.
    """

    def __init__(self, session: zenoh.Session, answer: Answer) -> None:
        self.session = session
        self.answer = answer
        self.log: list[Received] = []
        self._lock = threading.Lock()
        self._ticks: queue.Queue[int | None] = queue.Queue()
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._pub = session.declare_publisher(keys.command(FLEET, RID))
        self._sub = session.declare_subscriber(keys.everything(FLEET), self._on_sample)
        self._worker = threading.Thread(target=self._run, daemon=True)
        self._worker.start()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key == keys.command(FLEET, RID):
            return
        try:
            msg = decode_any(sample.payload.to_bytes())
        except DecodeError:
            return  # the test's own garbage
        with self._lock:
            self.log.append(Received(key, msg))
        if isinstance(msg, Tick):
            self._ticks.put(msg.tick)

    def _run(self) -> None:
        while (k := self._ticks.get()) is not None:
            twist = self.answer(k)
            if twist is not None:
                self.send(k, *twist)

    def send(self, k: int, u_mps: float, omega_radps: float = 0.0) -> None:
        cmd = VelocityCommand(
            seq=k,
            stamp_ns=k * DT_NS,
            robot_id=RID,
            tick=k,
            u_mps=u_mps,
            omega_radps=omega_radps,
            pose_sent_wall_ns=time.time_ns(),
            status=Status.TRACKING,
        )
        self._pub.put(cmd.encode())

    def declare(self, name: str, key: str) -> None:
        self._tokens[name] = self.session.liveliness().declare_token(key)

    def undeclare(self, name: str) -> None:
        self._tokens.pop(name).undeclare()

    def alive(self) -> None:
        self.declare("agent", keys.agent_alive(FLEET, RID))
        self.declare("coordinator", keys.coordinator_alive(FLEET))

    def messages(self) -> list[Received]:
        with self._lock:
            return list(self.log)

    def of(self, kind: type[M], key: str) -> list[M]:
        return [r.msg for r in self.messages() if isinstance(r.msg, kind) and r.key == key]

    def ticks(self) -> list[int]:
        return [m.tick for m in self.of(Tick, keys.tick(FLEET))]

    def close(self) -> None:
        self._ticks.put(None)
        self._worker.join(timeout=5.0)
        for token in self._tokens.values():
            token.undeclare()
        self._sub.undeclare()
        self._pub.undeclare()


@contextmanager
def rig(
    scenario_path: Path, answer: Answer, rrd: Path | None = None, **config: Any
) -> Iterator[tuple[MocapSimLoop, FakeAgent]]:
    """A started loop on one session and a fake agent on another, torn down in finally."""
    sim_port, agent_port = free_ports(2)
    sim_session = open_session(BusConfig(listen=(endpoint(sim_port),)))
    agent_session: zenoh.Session | None = None
    agent: FakeAgent | None = None
    loop: MocapSimLoop | None = None
    telemetry = Telemetry(run_id="mocap-test", process="mocap_sim", rrd_path=rrd)
    try:
        agent_session = open_session(
            BusConfig(listen=(endpoint(agent_port),), connect=(endpoint(sim_port),))
        )
        agent = FakeAgent(agent_session, answer)
        loop = MocapSimLoop(
            scenario=load(scenario_path),
            session=sim_session,
            telemetry=telemetry,
            fleet=FLEET,
            config=MocapSimConfig(**config),
        )
        loop.start()
        yield loop, agent
    finally:
        if loop is not None:
            loop.close()
        if agent is not None:
            agent.close()
        telemetry.close()
        if agent_session is not None:
            agent_session.close()
        sim_session.close()


def step_until(loop: MocapSimLoop, done: Callable[[], bool]) -> None:
    deadline = time.monotonic() + WALL_LIMIT_S
    while not done():
        assert time.monotonic() < deadline, f"gave up at tick {loop.tick}"
        loop.step(0.05)


def run_to_end(loop: MocapSimLoop, agent: FakeAgent) -> None:
    """Run the loop until it ends, then until the agent holds every tick (so every message)."""
    deadline = time.monotonic() + WALL_LIMIT_S
    while loop.step(0.05):
        assert time.monotonic() < deadline, f"gave up at tick {loop.tick}"
    wait_for(lambda: len(agent.ticks()) >= loop.stats().ticks)


def wait_for(done: Callable[[], bool]) -> None:
    deadline = time.monotonic() + WALL_LIMIT_S
    while not done():
        assert time.monotonic() < deadline
        time.sleep(0.01)


def always(u_mps: float) -> Answer:
    return lambda _k: (u_mps, 0.0)


# --- (a) start-up ----------------------------------------------------------------------------------


def test_tick0_waits_for_the_coordinator_and_every_agent(tmp_path: Path) -> None:
    with rig(write_scenario(tmp_path, duration_s=0.2), always(0.0)) as (loop, agent):
        for _ in range(4):
            assert loop.step(0.05)
        assert loop.tick is None
        agent.declare("agent", keys.agent_alive(FLEET, RID))
        for _ in range(6):
            assert loop.step(0.05)
        assert loop.tick is None, "must also wait for the coordinator"
        agent.declare("coordinator", keys.coordinator_alive(FLEET))
        step_until(loop, lambda: loop.tick is not None)
        assert loop.tick == 0
        wait_for(lambda: agent.ticks() == [0])
        run_to_end(loop, agent)
        assert agent.ticks() == list(range(10))  # 0.2 s at 50 Hz; t = 0.2 s is never published
        assert loop.stats().lost_commands == 0


def test_startup_timeout_starts_without_the_missing(tmp_path: Path) -> None:
    with rig(write_scenario(tmp_path, duration_s=0.1), always(0.0), startup_timeout_s=0.3) as (
        loop,
        agent,
    ):
        step_until(loop, lambda: loop.tick is not None)
        run_to_end(loop, agent)  # nobody is live, so nobody is waited for
        assert agent.ticks() == list(range(5))
        assert loop.stats().lost_commands == 0


# --- (b) lockstep ----------------------------------------------------------------------------------


def test_lockstep_holds_tick_until_the_agent_answers_it(tmp_path: Path) -> None:
    hold = 3
    with rig(
        write_scenario(tmp_path, duration_s=0.2),
        lambda k: None if k == hold else (0.1, 0.0),
        lockstep_timeout_s=60.0,
    ) as (loop, agent):
        agent.alive()
        step_until(loop, lambda: loop.tick == hold)
        for _ in range(5):
            assert loop.step(0.05)
        assert loop.tick == hold
        agent.send(hold - 1, 0.1)  # a replay of tick 2's answer does not release this one
        for _ in range(3):
            assert loop.step(0.05)
        assert loop.tick == hold
        assert agent.ticks()[-1] == hold
        agent.send(hold, 0.1)
        step_until(loop, lambda: loop.tick == hold + 1)
        run_to_end(loop, agent)
        stats = loop.stats()
        assert (stats.ticks, stats.lost_commands, stats.deadline_misses) == (10, 0, 0)
        assert stats.latency_samples == 10  # the replay is not a sample either
        assert stats.replayed_commands == 1


def test_lockstep_timeout_counts_a_lost_command_and_moves_on(tmp_path: Path) -> None:
    rrd = tmp_path / "mocap_sim.rrd"
    with rig(
        write_scenario(tmp_path, duration_s=0.3),
        lambda k: None if k in (2, 5) else (0.1, 0.0),
        rrd=rrd,
        lockstep_timeout_s=0.3,
    ) as (loop, agent):
        agent.alive()
        run_to_end(loop, agent)
        stats = loop.stats()
        assert agent.ticks() == list(range(15))
        assert (stats.ticks, stats.lost_commands, stats.deadline_misses) == (15, 2, 2)
        assert (stats.late_commands, stats.latency_samples) == (0, 13)
    recording = read_recording(rrd)
    for entity in ("meta/lost_commands", "meta/deadline_misses"):
        t_ns, values = recording.series(entity)
        assert t_ns.tolist() == [15 * DT_NS] and values.tolist() == [2.0]
    t_ns, latency_ms = recording.series(LATENCY_ENTITY)
    assert len(latency_ms) == 13 and np.all(latency_ms >= 0.0)
    assert sorted(set(t_ns.tolist())) == [k * DT_NS for k in range(15) if k not in (2, 5)]
    events = [text for _, entity, text in recording.text_events() if entity == "events/clock"]
    assert "lost command r0 tick 2" in events and "lost command r0 tick 5" in events
    assert len(recording.series("robots/r0/truth/x")[1]) == 15


def test_an_agent_that_dies_is_not_waited_for(tmp_path: Path) -> None:
    with rig(
        write_scenario(tmp_path, duration_s=1.0),
        lambda k: None if k >= 4 else (0.2, 0.0),
        lockstep_timeout_s=60.0,
    ) as (loop, agent):
        agent.alive()
        step_until(loop, lambda: loop.tick == 4)
        agent.undeclare("agent")
        run_to_end(loop, agent)
        assert loop.stats().lost_commands == 0
        # The firmware's 0.5 s dead-man stopped the robot after its last command (tick 3).
        truth = agent.of(Pose, keys.truth(FLEET, RID))
        speeds = np.diff([m.x_m for m in truth]) / (DT_NS * 1e-9)
        assert speeds[10] > 0.15
        assert np.all(np.abs(speeds[-5:]) < 0.01)


# --- (c) physics -----------------------------------------------------------------------------------


def test_commanding_0p2_mps_for_2_s_moves_the_robot_0p4_m(tmp_path: Path) -> None:
    moving_ticks = 100  # 2 s at 50 Hz
    with rig(
        write_scenario(tmp_path, duration_s=2.5),
        lambda k: (0.2 if k < moving_ticks else 0.0, 0.0),
    ) as (loop, agent):
        agent.alive()
        run_to_end(loop, agent)
        truth = {m.tick: m for m in agent.of(Pose, keys.truth(FLEET, RID))}
        odom = {m.tick: m for m in agent.of(Odometry, keys.odom(FLEET, RID))}
        assert sorted(truth) == list(range(125)) and sorted(odom) == list(range(125))
        start, at_2s, end = truth[0], truth[moving_ticks], truth[124]
        assert (start.x_m, start.y_m, start.theta_rad) == pytest.approx((0.0, 0.0, 0.0), abs=2e-3)
        # 0.4 m less ~6 mm spent spinning the wheels up at 100 rad/s^2.
        assert at_2s.x_m - start.x_m == pytest.approx(0.394, abs=0.006)
        assert end.x_m - start.x_m == pytest.approx(0.4, abs=0.01)
        assert abs(end.y_m - start.y_m) < 5e-3 and abs(end.theta_rad) < 0.02
        o_end = odom[124]
        assert (o_end.x_m, o_end.y_m) == pytest.approx((end.x_m, end.y_m), abs=0.01)
        assert odom[50].v_mps == pytest.approx(0.2, abs=0.01)
        assert loop.stats().lost_commands == 0


# --- (d) garbage -----------------------------------------------------------------------------------


def test_garbage_and_unknown_robots_on_the_command_key_are_dropped_and_counted(
    tmp_path: Path,
) -> None:
    with rig(write_scenario(tmp_path, duration_s=0.3), always(0.1)) as (loop, agent):
        agent.alive()
        step_until(loop, lambda: loop.tick == 2)
        put = agent.session.put
        put(keys.command(FLEET, RID), b"\xc1 not msgpack")
        put(keys.command(FLEET, RID), Tick(seq=0, stamp_ns=0, tick=0, dt_ns=DT_NS).encode())
        stranger = VelocityCommand(
            seq=0,
            stamp_ns=0,
            robot_id="r9",
            tick=2,
            u_mps=0.1,
            omega_radps=0.0,
            pose_sent_wall_ns=0,
            status=Status.TRACKING,
        )
        put(keys.command(FLEET, "r9"), stranger.encode())  # a robot not in the scenario
        put(keys.command(FLEET, RID), stranger.encode())  # r9's command on r0's key
        wait_for(lambda: loop.stats().garbage_messages == 3)
        run_to_end(loop, agent)
        stats = loop.stats()
        assert (stats.garbage_messages, stats.unknown_robot_messages) == (3, 1)
        assert (stats.ticks, stats.lost_commands) == (15, 0)


# --- (e) noise and latency -------------------------------------------------------------------------


def test_poses_carry_the_seeded_noise_dropouts_and_latency(tmp_path: Path) -> None:
    seed, std_m, std_rad, dropout = 12, 0.01, 0.02, 0.1
    latency_ticks = 3  # 60 ms at 50 Hz
    mocap = (
        f"noise_std_m = {std_m}\nnoise_std_rad = {std_rad}\nlatency_ms = 60.0\n"
        f"dropout_prob = {dropout}\nseed = {seed}"
    )
    n_ticks = 200
    with rig(write_scenario(tmp_path, duration_s=4.0, mocap=mocap), always(0.0)) as (loop, agent):
        agent.alive()
        run_to_end(loop, agent)
        log = agent.messages()
    assert len([r for r in log if isinstance(r.msg, Tick)]) == n_ticks
    truth = {r.msg.tick: r.msg for r in log if isinstance(r.msg, Pose) and "truth" in r.key}
    published_at: dict[int, int] = {}
    measured: dict[int, Pose] = {}
    pending: list[Pose] = []
    for r in log:  # a pose published at tick k arrives before Tick(k), after Tick(k - 1)
        if isinstance(r.msg, Pose) and r.key == keys.pose(FLEET, RID):
            pending.append(r.msg)
        elif isinstance(r.msg, Tick):
            for pose in pending:
                assert pose.tick not in measured, "published twice"
                published_at[pose.tick], measured[pose.tick] = r.msg.tick, pose
            pending = []
    # The seeded stream: per frame 3 normals then 4 uniforms (the first is the dropout draw).
    rng = robot_rng(seed, RID)
    kept = []
    for k in range(n_ticks - latency_ticks):
        z, u = rng.standard_normal(3), rng.random(4)
        if u[0] >= dropout:
            kept.append(k)
            m, t = measured[k], truth[k]
            assert isinstance(t, Pose)
            assert m.x_m - t.x_m == pytest.approx(std_m * z[0], abs=1e-12)
            assert m.y_m - t.y_m == pytest.approx(std_m * z[1], abs=1e-12)
            assert m.theta_rad - t.theta_rad == pytest.approx(std_rad * z[2], abs=1e-12)
            assert m.stamp_ns == k * DT_NS
    assert sorted(measured) == kept
    assert kept[0] == 0, "pick a seed that keeps frame 0: it checks the primed first frame"
    assert 0.8 * (n_ticks - 3) < len(kept) < 0.98 * (n_ticks - 3)
    # Frame 0 goes out at once (the robots stood still before tick 0); frame j at j + 3.
    assert all(published_at[k] == (k if k == 0 else k + latency_ticks) for k in kept)
    errors = np.array([(measured[k].x_m - truth[k].x_m) for k in kept])
    assert np.std(errors) == pytest.approx(std_m, rel=0.25)
    assert abs(np.mean(errors)) < 4 * std_m / math.sqrt(len(kept))


# --- realtime and start-up errors ------------------------------------------------------------------


def test_realtime_paces_ticks_at_wall_rate(tmp_path: Path) -> None:
    with rig(write_scenario(tmp_path, duration_s=0.5, clock="realtime"), always(0.1)) as (
        loop,
        agent,
    ):
        agent.alive()
        step_until(loop, lambda: loop.tick == 0)
        started = time.monotonic()
        run_to_end(loop, agent)
        elapsed = time.monotonic() - started
        stats = loop.stats()
        assert stats.ticks == 25
        # A lower bound only: pacing sleeps until each deadline, so 24 periods at least.
        assert elapsed >= 24 * DT_NS * 1e-9 - 1e-3
        # a miss is any command not in by its deadline: late ones are among them
        assert stats.deadline_misses == stats.lost_commands <= stats.ticks
        assert stats.late_commands <= stats.lost_commands


def test_a_laikago_at_a_physics_rate_it_cannot_walk_at_fails_fast(tmp_path: Path) -> None:
    # write_scenario runs physics at 200 Hz; the laikago's 100 Hz MPC needs >= 400 Hz.
    scenario = load(write_scenario(tmp_path, duration_s=1.0, kind="laikago"))
    telemetry = Telemetry(run_id="x", process="mocap_sim", rrd_path=None)
    try:
        with pytest.raises(RobotKindError, match=r"robot 'r0' is a laikago: .*physics_hz >= 400"):
            MocapSimLoop(
                scenario=scenario,
                session=None,  # type: ignore[arg-type]  # never reached
                telemetry=telemetry,
            )
    finally:
        telemetry.close()
    (port,) = free_ports(1)
    argv = [str(tmp_path / "scenario.toml"), "--no-rrd", "--run-dir", str(tmp_path / "run")]
    argv += ["--listen", endpoint(port), "--fleet", FLEET]
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert app.main(argv) == 1  # the runner reports the error and exits non-zero
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)


def test_parser_has_the_mocap_options() -> None:
    ns = app.build_parser().parse_args(["s.toml"])
    assert (ns.gui, ns.lockstep_timeout_s, ns.startup_timeout_s) == (False, 2.0, 30.0)
    ns = app.build_parser().parse_args(["s.toml", "--gui", "--lockstep-timeout-s", "0.5"])
    assert MocapSimConfig.from_namespace(ns) == MocapSimConfig(gui=True, lockstep_timeout_s=0.5)


# --- (f) faults from the injector ------------------------------------------------------------------


def fault(kind: str, robot: str, detail: str, stamp_ns: int, seq: int = 0) -> bytes:
    return FaultEvent(seq=seq, stamp_ns=stamp_ns, kind=kind, robot_id=robot, detail=detail).encode()


@pytest.mark.parametrize(
    ("kind", "robot", "detail", "expected"),
    [
        ("mocap_dropout", RID, '{"for_s": 0.5}', MocapFault(kind="mocap_dropout", robot_id=RID,
         start_ns=DT_NS, for_s=0.5)),
        ("mocap_delay", "", '{"ms": 80, "for_s": 2}', MocapFault(kind="mocap_delay", robot_id="",
         start_ns=DT_NS, for_s=2.0, delay_ms=80.0)),
        ("kill_agent", RID, "", None),
        ("mocap_dropout", "r9", '{"for_s": 0.5}', "not simulated"),
        ("mocap_dropout", "", '{"for_s": 0.5}', "not simulated"),
        ("mocap_dropout", RID, "{", "not JSON"),
        ("mocap_dropout", RID, "[1]", "JSON object"),
        ("mocap_dropout", RID, '{"for_s": NaN}', "must be in"),
        ("mocap_dropout", RID, '{"for_s": 0}', "must be > 0"),
        ("mocap_dropout", RID, '{"for_s": true}', "expected a number"),
        ("mocap_delay", RID, '{"ms": -5, "for_s": 1}', "must be in"),
        ("mocap_delay", RID, '{"for_s": 1}', "expected a number"),
    ],
)  # fmt: skip
def test_fault_events_are_checked(kind: str, robot: str, detail: str, expected: object) -> None:
    event = FaultEvent(seq=0, stamp_ns=DT_NS, kind=kind, robot_id=robot, detail=detail)
    if isinstance(expected, str):
        with pytest.raises(FaultEventError, match=expected):
            parse(event, {RID})
    else:
        assert parse(event, {RID}) == expected


def test_fault_events_apply_at_their_stamp_and_bad_ones_are_counted(tmp_path: Path) -> None:
    """A 0.1 s dropout at tick 10 and +60 ms of latency at tick 25 (50 Hz: 3 ticks), sent before
    the run; then garbage, bad details, a stranger, and a replay after its window closed."""
    with rig(write_scenario(tmp_path, duration_s=1.0), always(0.0)) as (loop, agent):
        key = keys.faults(FLEET)
        publisher = agent.session.declare_publisher(key)
        # Our own everything-subscriber matches at once, so probe until the loop hears us.
        probe = fault("kill_agent", RID, "", 0, seq=99)  # a kind mocap_sim only counts
        deadline = time.monotonic() + WALL_LIMIT_S
        while loop.stats().fault_events == 0:
            assert time.monotonic() < deadline
            publisher.put(probe)
            time.sleep(0.05)
        time.sleep(0.3)  # let the probes in flight land
        probes = loop.stats().fault_events

        def put(_key: str, payload: bytes) -> None:
            publisher.put(payload)

        dropout = fault("mocap_dropout", RID, '{"for_s": 0.1}', 10 * DT_NS)
        put(key, dropout)
        put(key, fault("mocap_delay", "", '{"ms": 60, "for_s": 0.1}', 25 * DT_NS, seq=1))
        put(key, fault("kill_agent", RID, "", 5 * DT_NS, seq=2))  # the launcher's, not ours
        put(key, fault("mocap_dropout", "r9", '{"for_s": 0.1}', 3 * DT_NS, seq=3))
        put(key, fault("mocap_dropout", RID, "{", 3 * DT_NS, seq=4))
        put(key, fault("mocap_delay", "", '{"ms": NaN, "for_s": 1}', 3 * DT_NS, seq=5))
        put(key, fault("mocap_dropout", RID, '{"for_s": -1}', 3 * DT_NS, seq=6))
        put(key, b"\xc1 garbage")
        wait_for(lambda: loop.stats().fault_events == probes + 7 and loop.stats().bad_faults == 1)
        agent.alive()
        step_until(loop, lambda: loop.tick == 20)
        put(key, dropout)  # a replay, after the window: nothing happens
        wait_for(lambda: loop.stats().fault_events == probes + 8)
        run_to_end(loop, agent)
        stats = loop.stats()
        log = agent.messages()
        publisher.undeclare()
    assert (stats.faults_applied, stats.bad_faults, stats.fault_events) == (2, 6, probes + 8)
    published_at: dict[int, int] = {}
    pending: list[int] = []
    for r in log:
        if isinstance(r.msg, Pose) and r.key == keys.pose(FLEET, RID):
            pending.append(r.msg.tick)
        elif isinstance(r.msg, Tick):
            published_at.update(dict.fromkeys(pending, r.msg.tick))
            pending = []
    assert sorted(published_at) == [k for k in range(50) if not 10 <= k < 15]
    late = {k: published_at[k] - k for k in published_at}
    assert {k: late[k] for k in range(25, 33)} == {
        25: 3,
        26: 3,
        27: 3,
        28: 3,
        29: 3,
        30: 2,
        31: 1,
        32: 0,  # in order: 30 waits for 29
    }
    assert all(late[k] == 0 for k in published_at if not 25 <= k < 32)
