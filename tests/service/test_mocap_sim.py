"""mocap_sim's loop in-process over two real Zenoh sessions on loopback, with a fake agent.

Covers: frame 0 waits for liveliness; what goes on the bus per tick (each base's odometry, then
the frames due; truth only in the recording); the lockstep hold, timeout and dead-agent rules
(commands name the frame they answer; per agent epoch they are ordered by seq: replays and far
jumps are dropped, a restarted agent is followed again); physics (0.2 m/s for 2 s moves ~0.4 m);
garbage, absurd and unknown-robot commands; the noise, dropouts and latency of the published
frames (bit-for-bit the seeded model); realtime pacing; the laikago start-up error (a physics
rate its controller cannot run at); fault events.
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

from conga import entities, keys
from conga.messages import (
    DecodeError,
    FaultEvent,
    Frame,
    Message,
    Odometry,
    Status,
    VelocityCommand,
    decode_any,
)
from conga.scenario import load
from services.common.receive import SMALL_MESSAGE_BYTES
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session
from services.mocap_sim import app
from services.mocap_sim.config import MocapSimConfig
from services.mocap_sim.fault_events import FaultEventError, MocapFault, parse
from services.mocap_sim.loop import MocapSimLoop
from services.simulation.frames import SOURCE
from services.simulation.noise import robot_rng
from services.simulation.robots import RobotKindError
from services.telemetry import RecordingData, Telemetry, read_recording

FLEET = "mocaptest"
RID = "r0"
RATE_HZ = 50.0
DT_NS = 20_000_000
WALL_LIMIT_S = 20.0  # generous bound on any wait; a test never asserts a wall-clock duration
AGENT_EPOCH = 11

Answer = Callable[[int], tuple[float, float] | None]
M = TypeVar("M", bound=Message)


def write_scenario(
    tmp_path: Path,
    *,
    duration_s: float,
    mocap: str = "",
    clock: str = "lockstep",
    kind: str = "",
    robots: tuple[str, ...] = (RID,),
) -> Path:
    kind_line = f'\nkind = "{kind}"' if kind else ""
    robot_tables = "".join(f'[[robots]]\nid = "{rid}"{kind_line}\n' for rid in robots)
    text = f"""
name = "mocap_one"
[fleet]
spacing_m = 1.0
speed_mps = 0.18
{robot_tables}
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
    """The test's session: records every fleet message in arrival order and answers frames.

    ``answer(j)`` gives the (u, omega) to send for frame j, or None to stay silent. Answers go out
    from a worker thread (zenoh callbacks must not block), like a real agent's loop; each names
    its frame (source, epoch, number) and counts ``seq`` within the agent's ``epoch``.
    """

    def __init__(self, session: zenoh.Session, answer: Answer) -> None:
        self.session = session
        self.answer = answer
        self.epoch = AGENT_EPOCH
        self.sent: dict[int, bytes] = {}  # frame -> the first command sent for it
        self.log: list[Received] = []
        self._lock = threading.Lock()
        self._seq = 0
        self._frames: dict[int, Frame] = {}
        self._queue: queue.Queue[int | None] = queue.Queue()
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
            if isinstance(msg, Frame):
                self._frames[msg.frame] = msg
        if isinstance(msg, Frame):
            self._queue.put(msg.frame)

    def _run(self) -> None:
        while (j := self._queue.get()) is not None:
            twist = self.answer(j)
            if twist is not None:
                self.send(j, *twist)

    def command(
        self, j: int, u_mps: float, omega_radps: float = 0.0, *, sample: bool = True
    ) -> VelocityCommand:
        """The next command of this agent, answering frame ``j`` (``sample``: it names the
        frame's wall time, so it is a latency sample)."""
        with self._lock:
            frame = self._frames[j]
            seq = self._seq
            self._seq += 1
        return VelocityCommand(
            seq=seq,
            stamp_ns=frame.stamp_ns,
            robot_id=RID,
            epoch=self.epoch,
            frame_source=frame.source,
            frame_epoch=frame.epoch,
            frame=frame.frame,
            u_mps=u_mps,
            omega_radps=omega_radps,
            frame_wall_ns=frame.wall_ns if sample else 0,
            status=Status.TRACKING,
        )

    def send(self, j: int, u_mps: float, omega_radps: float = 0.0, *, sample: bool = True) -> None:
        payload = self.command(j, u_mps, omega_radps, sample=sample).encode()
        with self._lock:
            self.sent.setdefault(j, payload)
        self._pub.put(payload)

    def restart(self, epoch: int) -> None:
        """A new agent process on the same robot: a new epoch, seq from 0."""
        with self._lock:
            self.epoch, self._seq = epoch, 0

    def replay(self, j: int) -> None:
        """The bytes of the command that answered frame ``j``, again."""
        self._pub.put(self.sent[j])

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

    def frames(self) -> list[int]:
        return [m.frame for m in self.of(Frame, keys.frames(FLEET))]

    def close(self) -> None:
        self._queue.put(None)
        self._worker.join(timeout=5.0)
        for token in self._tokens.values():
            token.undeclare()
        self._sub.undeclare()
        self._pub.undeclare()


@contextmanager
def rig(
    scenario_path: Path, answer: Answer, rrd: Path | None = None, **config: Any
) -> Iterator[tuple[MocapSimLoop, FakeAgent]]:
    """A started loop on one session and a fake agent on another, torn down in finally (the
    recording, if any, is complete once the block has left)."""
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
    """Run the loop until it ends, then until the agent holds every frame and every odometry."""
    deadline = time.monotonic() + WALL_LIMIT_S
    while loop.step(0.05):
        assert time.monotonic() < deadline, f"gave up at tick {loop.tick}"
    stats = loop.stats()
    wait_for(lambda: len(agent.frames()) >= stats.frames)
    wait_for(lambda: len(agent.of(Odometry, keys.odom(FLEET, RID))) >= stats.ticks)


def wait_for(done: Callable[[], bool]) -> None:
    deadline = time.monotonic() + WALL_LIMIT_S
    while not done():
        assert time.monotonic() < deadline
        time.sleep(0.01)


def always(u_mps: float) -> Answer:
    return lambda _j: (u_mps, 0.0)


def truth_x(recording: RecordingData, robot_id: str = RID) -> dict[int, float]:
    """Ground truth x by tick, from mocap_sim's recording (truth is never on the bus)."""
    t_ns, x = recording.series(entities.robot_series(robot_id, "truth", "x"))
    return {t // DT_NS: v for t, v in zip(t_ns.tolist(), x.tolist(), strict=True)}


def truth_poses(recording: RecordingData, robot_id: str = RID) -> dict[int, tuple[float, ...]]:
    series = [
        recording.series(entities.robot_series(robot_id, "truth", name))
        for name in ("x", "y", "theta")
    ]
    t_ns = series[0][0]
    assert all(np.array_equal(t_ns, s[0]) for s in series)
    return {
        int(t) // DT_NS: tuple(float(s[1][i]) for s in series) for i, t in enumerate(t_ns.tolist())
    }


def published_at(log: list[Received]) -> dict[int, tuple[int, Frame]]:
    """frame number -> (the tick whose odometry came just before it, the frame).

    Per tick the bases' odometry goes out first, then the frames due at that tick."""
    out: dict[int, tuple[int, Frame]] = {}
    tick: int | None = None
    for r in log:
        if isinstance(r.msg, Odometry) and r.key == keys.odom(FLEET, RID):
            tick = r.msg.stamp_ns // DT_NS
        elif isinstance(r.msg, Frame):
            assert tick is not None, "a frame before the first odometry"
            assert r.msg.frame not in out, "published twice"
            assert r.msg.sent_ns == tick * DT_NS
            out[r.msg.frame] = (tick, r.msg)
    return out


# --- (a) start-up, and what goes on the bus -------------------------------------------------------


def test_frame0_waits_for_the_coordinator_and_every_agent(tmp_path: Path) -> None:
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
        wait_for(lambda: agent.frames() == [0])
        run_to_end(loop, agent)
        assert agent.frames() == list(range(10))  # 0.2 s at 50 Hz; t = 0.2 s is never published
        stats = loop.stats()
        assert (stats.ticks, stats.frames, stats.lost_commands) == (10, 10, 0)
        log = agent.messages()
    # Per tick: the base's odometry, then the frame; nothing else (truth stays in the recording).
    assert [r.key for r in log] == [keys.odom(FLEET, RID), keys.frames(FLEET)] * 10
    odometry = [r.msg for r in log if isinstance(r.msg, Odometry)]
    assert [(o.seq, o.stamp_ns, o.robot_id) for o in odometry] == [
        (k, k * DT_NS, RID) for k in range(10)
    ]
    frames = [r.msg for r in log if isinstance(r.msg, Frame)]
    assert len({(f.source, f.epoch) for f in frames}) == 1 and frames[0].source == SOURCE
    assert frames[0].epoch == loop.epoch == odometry[0].epoch
    for k, f in enumerate(frames):
        assert (f.seq, f.frame, f.stamp_ns, f.sent_ns) == (k, k, k * DT_NS, k * DT_NS)
        assert [(b.robot_id, b.valid) for b in f.bodies] == [(RID, True)]


def test_startup_timeout_starts_without_the_missing(tmp_path: Path) -> None:
    with rig(write_scenario(tmp_path, duration_s=0.1), always(0.0), startup_timeout_s=0.3) as (
        loop,
        agent,
    ):
        step_until(loop, lambda: loop.tick is not None)
        run_to_end(loop, agent)  # nobody is live, so nobody is waited for
        assert agent.frames() == list(range(5))
        assert loop.stats().lost_commands == 0


# --- (b) lockstep ----------------------------------------------------------------------------------


def test_lockstep_holds_a_frame_until_the_agent_answers_it(tmp_path: Path) -> None:
    hold = 3
    with rig(
        write_scenario(tmp_path, duration_s=0.2),
        lambda j: None if j == hold else (0.1, 0.0),
        lockstep_timeout_s=60.0,
    ) as (loop, agent):
        agent.alive()
        step_until(loop, lambda: loop.tick == hold)
        for _ in range(5):
            assert loop.step(0.05)
        assert loop.tick == hold
        wait_for(lambda: hold - 1 in agent.sent)
        agent.replay(hold - 1)  # a replay of frame 2's answer does not release this one
        agent.send(hold - 1, 0.1, sample=False)  # nor a new command that answers frame 2
        for _ in range(3):
            assert loop.step(0.05)
        assert loop.tick == hold
        assert agent.frames()[-1] == hold
        agent.send(hold, 0.1)
        step_until(loop, lambda: loop.tick == hold + 1)
        run_to_end(loop, agent)
        stats = loop.stats()
        assert (stats.ticks, stats.lost_commands, stats.deadline_misses) == (10, 0, 0)
        assert stats.latency_samples == 10  # neither the replay nor the unsampled one
        assert stats.replayed_commands == 1


def test_lockstep_timeout_counts_a_lost_command_and_moves_on(tmp_path: Path) -> None:
    rrd = tmp_path / "mocap_sim.rrd"
    with rig(
        write_scenario(tmp_path, duration_s=0.3),
        lambda j: None if j in (2, 5) else (0.1, 0.0),
        rrd=rrd,
        lockstep_timeout_s=0.3,
    ) as (loop, agent):
        agent.alive()
        run_to_end(loop, agent)
        stats = loop.stats()
        assert agent.frames() == list(range(15))
        assert (stats.ticks, stats.lost_commands, stats.deadline_misses) == (15, 2, 2)
        assert (stats.late_commands, stats.latency_samples) == (0, 13)
    recording = read_recording(rrd)
    for entity in (entities.LOST_COMMANDS, entities.DEADLINE_MISSES):
        t_ns, values = recording.series(entity)
        assert t_ns.tolist() == [15 * DT_NS] and values.tolist() == [2.0]
    t_ns, latency_ms = recording.series(entities.LATENCY)
    assert len(latency_ms) == 13 and np.all(latency_ms >= 0.0)
    assert sorted(set(t_ns.tolist())) == [k * DT_NS for k in range(15) if k not in (2, 5)]
    events = [text for _, entity, text in recording.text_events() if entity == "events/clock"]
    assert "lost command r0 frame 2" in events and "lost command r0 frame 5" in events
    assert sorted(truth_x(recording)) == list(range(15))


def test_an_agent_that_dies_is_not_waited_for(tmp_path: Path) -> None:
    rrd = tmp_path / "mocap_sim.rrd"
    with rig(
        write_scenario(tmp_path, duration_s=1.0),
        lambda j: None if j >= 4 else (0.2, 0.0),
        rrd=rrd,
        lockstep_timeout_s=60.0,
    ) as (loop, agent):
        agent.alive()
        step_until(loop, lambda: loop.tick == 4)
        agent.undeclare("agent")
        run_to_end(loop, agent)
        assert loop.stats().lost_commands == 0
    # The firmware's 0.5 s dead-man stopped the robot after its last command (tick 3).
    x = truth_x(read_recording(rrd))
    assert sorted(x) == list(range(50))
    speeds = np.diff([x[k] for k in range(50)]) / (DT_NS * 1e-9)
    assert speeds[10] > 0.15
    assert np.all(np.abs(speeds[-5:]) < 0.01)


def test_a_restarted_agent_is_followed_once_its_old_stream_falls_silent(tmp_path: Path) -> None:
    """Commands are ordered per agent epoch by seq: the new process's seq 0 is not mistaken for a
    replay, nor taken while the old stream is alive; two in a row after 0.3 s of silence are."""
    restart_at = 5
    agents: list[FakeAgent] = []

    def answer(j: int) -> tuple[float, float]:
        if j == restart_at:  # on the agent's own thread, before it answers frame 5
            agents[0].restart(AGENT_EPOCH + 1)
        return (0.1, 0.0)

    with rig(
        write_scenario(tmp_path, duration_s=0.4),
        answer,
        lockstep_timeout_s=0.5,  # > MESSAGES.silence_s: the lost answer's wait is the silence
    ) as (loop, agent):
        agents.append(agent)
        agent.alive()
        run_to_end(loop, agent)
        stats = loop.stats()
        problems = dict(loop._problems.counts)
        seqs = {j: VelocityCommand.decode(b).seq for j, b in agent.sent.items()}
    assert agent.frames() == list(range(20))
    assert seqs[restart_at - 1] == restart_at - 1 and seqs[restart_at] == 0
    # The new epoch's first command (frame 5's answer) is held back: that answer is lost.
    assert problems.get("command_other_epoch") == 1
    assert (stats.lost_commands, stats.replayed_commands, stats.latency_samples) == (1, 0, 19)


# --- (c) physics -----------------------------------------------------------------------------------


def test_commanding_0p2_mps_for_2_s_moves_the_robot_0p4_m(tmp_path: Path) -> None:
    moving_ticks = 100  # 2 s at 50 Hz
    rrd = tmp_path / "mocap_sim.rrd"
    with rig(
        write_scenario(tmp_path, duration_s=2.5),
        lambda j: (0.2 if j < moving_ticks else 0.0, 0.0),
        rrd=rrd,
    ) as (loop, agent):
        agent.alive()
        run_to_end(loop, agent)
        odom = {m.stamp_ns // DT_NS: m for m in agent.of(Odometry, keys.odom(FLEET, RID))}
        assert loop.stats().lost_commands == 0
    truth = truth_poses(read_recording(rrd))
    assert sorted(truth) == list(range(125)) and sorted(odom) == list(range(125))
    start, at_2s, end = truth[0], truth[moving_ticks], truth[124]
    assert start == pytest.approx((0.0, 0.0, 0.0), abs=2e-3)
    # 0.4 m less ~6 mm spent spinning the wheels up at 100 rad/s^2.
    assert at_2s[0] - start[0] == pytest.approx(0.394, abs=0.006)
    assert end[0] - start[0] == pytest.approx(0.4, abs=0.01)
    assert abs(end[1] - start[1]) < 5e-3 and abs(end[2]) < 0.02
    o_end = odom[124]
    assert (o_end.x_m, o_end.y_m) == pytest.approx((end[0], end[1]), abs=0.01)
    assert odom[50].v_mps == pytest.approx(0.2, abs=0.01)


# --- (d) garbage -----------------------------------------------------------------------------------


def stranger_command(**changes: Any) -> VelocityCommand:
    fields: dict[str, Any] = {
        "seq": 0,
        "stamp_ns": 0,
        "robot_id": "r9",
        "epoch": 1,
        "frame_source": SOURCE,
        "frame_epoch": 1,
        "frame": 2,
        "u_mps": 0.1,
        "omega_radps": 0.0,
        "frame_wall_ns": 0,
        "status": Status.TRACKING,
    }
    fields.update(changes)
    return VelocityCommand(**fields)


def test_garbage_and_unknown_robots_on_the_command_key_are_dropped_and_counted(
    tmp_path: Path,
) -> None:
    with rig(write_scenario(tmp_path, duration_s=0.3), always(0.1)) as (loop, agent):
        agent.alive()
        step_until(loop, lambda: loop.tick == 2)
        put = agent.session.put
        put(keys.command(FLEET, RID), b"\xc1 not msgpack")
        frame = agent.of(Frame, keys.frames(FLEET))[0]
        put(keys.command(FLEET, RID), frame.encode())  # another message type
        stranger = stranger_command()
        put(keys.command(FLEET, "r9"), stranger.encode())  # a robot not in the scenario
        put(keys.command(FLEET, RID), stranger.encode())  # r9's command on r0's key
        # Finite but absurd, not finite, and oversized: none of it reaches a base.
        for bad in (stranger_command(robot_id=RID, u_mps=1e300),
                    stranger_command(robot_id=RID, omega_radps=math.nan)):  # fmt: skip
            put(keys.command(FLEET, RID), bad.encode())
        put(keys.command(FLEET, RID), b"\x00" * (SMALL_MESSAGE_BYTES + 1))
        wait_for(lambda: loop.drain_inputs() or loop.stats().garbage_messages == 6)
        run_to_end(loop, agent)
        stats = loop.stats()
        assert (stats.garbage_messages, stats.unknown_robot_messages) == (6, 1)
        assert (stats.ticks, stats.lost_commands) == (15, 0)


def test_a_command_seq_far_ahead_is_dropped_not_adopted(tmp_path: Path) -> None:
    """One forged command of r0's epoch with seq 10^12 must not make every real one "old"."""
    with rig(write_scenario(tmp_path, duration_s=0.3), always(0.1)) as (loop, agent):
        agent.alive()
        step_until(loop, lambda: 2 in agent.sent)
        forged = stranger_command(robot_id=RID, epoch=AGENT_EPOCH, seq=10**12, stamp_ns=2 * DT_NS)
        agent.session.put(keys.command(FLEET, RID), forged.encode())
        run_to_end(loop, agent)
        stats = loop.stats()
        problems = dict(loop._problems.counts)
    assert problems.get("command_ahead") == 1
    assert (stats.ticks, stats.lost_commands, stats.latency_samples) == (15, 0, 15)


# --- (e) noise and latency -------------------------------------------------------------------------


def test_frames_carry_the_seeded_noise_dropouts_and_latency(tmp_path: Path) -> None:
    seed, std_m, std_rad, dropout = 12, 0.01, 0.02, 0.1
    latency_ticks = 3  # 60 ms at 50 Hz
    mocap = (
        f"noise_std_m = {std_m}\nnoise_std_rad = {std_rad}\nlatency_ms = 60.0\n"
        f"dropout_prob = {dropout}\nseed = {seed}"
    )
    n_ticks = 200
    rrd = tmp_path / "mocap_sim.rrd"
    with rig(write_scenario(tmp_path, duration_s=4.0, mocap=mocap), always(0.0), rrd=rrd) as (
        loop,
        agent,
    ):
        agent.alive()
        run_to_end(loop, agent)
        log = agent.messages()
        assert loop.stats().ticks == n_ticks
    assert len(agent.of(Odometry, keys.odom(FLEET, RID))) == n_ticks
    truth = truth_poses(read_recording(rrd))
    assert sorted(truth) == list(range(n_ticks))
    sent = published_at(log)
    measured = {j: f.body(RID) for j, (_, f) in sent.items()}
    valid = {j: b for j, b in measured.items() if b is not None and b.valid}
    # The seeded stream: per frame 3 normals then 4 uniforms (the first is the dropout draw).
    rng = robot_rng(seed, RID)
    kept = []
    for k in range(n_ticks - latency_ticks):
        z, u = rng.standard_normal(3), rng.random(4)
        if u[0] >= dropout:
            kept.append(k)
            m, t = valid[k], truth[k]
            assert m.x_m - t[0] == pytest.approx(std_m * z[0], abs=1e-12)
            assert m.y_m - t[1] == pytest.approx(std_m * z[1], abs=1e-12)
            assert m.theta_rad - t[2] == pytest.approx(std_rad * z[2], abs=1e-12)
            assert sent[k][1].stamp_ns == k * DT_NS
    assert sorted(valid) == kept
    assert kept[0] == 0, "pick a seed that keeps frame 0: it checks the primed first frame"
    assert 0.8 * (n_ticks - 3) < len(kept) < 0.98 * (n_ticks - 3)
    # Frame 0 goes out at once (the robots stood still before tick 0); frame j at j + 3.
    assert all(sent[k][0] == (k if k == 0 else k + latency_ticks) for k in kept)
    errors = np.array([(valid[k].x_m - truth[k][0]) for k in kept])
    assert np.std(errors) == pytest.approx(std_m, rel=0.25)
    assert abs(np.mean(errors)) < 4 * std_m / math.sqrt(len(kept))


def test_a_robot_lost_in_a_frame_is_in_it_marked_invalid(tmp_path: Path) -> None:
    """Two robots; r1 (no agent) drops out for 0.1 s from tick 10: its body stays in frames
    10..14, valid False; r0's is measured as usual, and r0's agent still answers every frame."""
    other = "r1"
    with rig(
        write_scenario(tmp_path, duration_s=0.5, robots=(RID, other)),
        always(0.0),
        startup_timeout_s=0.3,  # r1's agent never comes
    ) as (loop, agent):
        agent.alive()
        step_until(loop, lambda: loop.tick == 9)
        loop.inject_dropout(other, 0.3)  # frames measured at ticks 10..14
        run_to_end(loop, agent)
        stats = loop.stats()
        frames = agent.of(Frame, keys.frames(FLEET))
        odometry = [r.key for r in agent.messages() if isinstance(r.msg, Odometry)]
    assert odometry == [keys.odom(FLEET, RID), keys.odom(FLEET, other)] * 25
    assert [f.frame for f in frames] == list(range(25))
    assert (stats.ticks, stats.frames) == (25, 25)
    assert (stats.lost_commands, stats.latency_samples) == (0, 25)
    for f in frames:
        assert [b.robot_id for b in f.bodies] == [RID, other]
        assert f.bodies[0].valid
    assert [f.frame for f in frames if not f.bodies[1].valid] == list(range(10, 15))
    lost = [f.bodies[1] for f in frames if not f.bodies[1].valid]
    assert all((b.x_m, b.y_m, b.theta_rad) == (0.0, 0.0, 0.0) for b in lost)


def test_a_frame_in_which_every_body_is_lost_is_still_published(tmp_path: Path) -> None:
    """A real localisation system keeps sending frames while it has lost a body, and mocap_sim's
    frames do the same for one robot among several; with one robot (or all of them lost at once)
    the frame must still go out, its bodies marked invalid, and lockstep must still wait for it."""
    with rig(write_scenario(tmp_path, duration_s=0.5), always(0.1)) as (loop, agent):
        agent.alive()
        step_until(loop, lambda: loop.tick == 5)
        loop.inject_dropout(RID, 0.3)  # frames measured at ticks 6..14
        run_to_end(loop, agent)
        stats = loop.stats()
        frames = agent.of(Frame, keys.frames(FLEET))
    assert [f.frame for f in frames] == list(range(25))
    assert [f.frame for f in frames if not f.bodies[0].valid] == list(range(6, 15))
    assert (stats.frames, stats.lost_commands, stats.latency_samples) == (25, 0, 25)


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
    # The runner takes stop signals on a thread of its own while it runs; run in-process, it
    # leaves this thread's signal mask as it found it and its waiter gone.
    assert not {signal.SIGTERM, signal.SIGINT} & signal.pthread_sigmask(signal.SIG_BLOCK, [])
    assert "stop-signals" not in {t.name for t in threading.enumerate()}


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
            loop.drain_inputs()
        time.sleep(0.3)  # let the probes in flight land
        loop.drain_inputs()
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
        wait_for(
            lambda: (
                loop.drain_inputs()
                or (loop.stats().fault_events == probes + 7 and loop.stats().bad_faults == 1)
            )
        )
        agent.alive()
        step_until(loop, lambda: loop.tick == 20)
        put(key, dropout)  # a replay, after the window: nothing happens
        wait_for(lambda: loop.drain_inputs() or loop.stats().fault_events == probes + 8)
        run_to_end(loop, agent)
        stats = loop.stats()
        log = agent.messages()
        publisher.undeclare()
    assert (stats.faults_applied, stats.bad_faults, stats.fault_events) == (2, 6, probes + 8)
    sent = published_at(log)
    measured = {j for j, (_, f) in sent.items() if (b := f.body(RID)) is not None and b.valid}
    assert sorted(measured) == [k for k in range(50) if not 10 <= k < 15]
    late = {k: sent[k][0] - k for k in measured}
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
    assert all(late[k] == 0 for k in measured if not 25 <= k < 32)
