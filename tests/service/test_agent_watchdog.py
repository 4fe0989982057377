"""The robot_agent service on a fake bus and a fake wall clock: when it computes, its wall-clock
watchdog, which inputs it follows, and lockstep determinism.

The session below stands in for zenoh (it hands each put to the agent's callbacks on the test's
thread; the agent handles them when it is stepped), the driver records every command it is sent with the fake wall time, and the loop is
stepped with ``step(0.0)``: nothing here waits on, or measures, the real clock.

* compute rule: frame k and references k give one command for frame k; references that come
  before their frame stand for it; a frame without references waits ``reference_wait_s`` and then
  uses the newest, and later frames do not wait until references come on time; a gone
  coordinator is not waited for;
* watchdog: frames (or references) stop -> zero through the driver within ``watchdog_s`` (0.25 s),
  repeated, counted once per episode, announced in AgentStatus; back -> tracking again;
* freshness: forged references and frames far ahead, a restarted coordinator or frame source,
  another coordinator's path and roster, a body outside the site;
* lockstep: the same inputs give bit-identical commands, whatever the wall-clock timing.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import msgspec.structs as structs
import numpy as np
import pytest
import zenoh

from conga import keys
from conga.agent_state import collect
from conga.control import Command, saturate
from conga.messages import (
    AgentStatus,
    BodyPose,
    Frame,
    Message,
    Odometry,
    PathMessage,
    References,
    RobotRef,
    RobotState,
    Role,
    Roster,
    Segment,
    Status,
)
from conga.scenario import load
from services.robot_agent.config import ServiceConfig, from_scenario
from services.robot_agent.drivers import NO_FRAME, CommandTag
from services.robot_agent.service import LATE_PERIODS, AgentService
from services.telemetry import Telemetry

SCENARIO = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "tb3_conga.toml"
FLEET = "t"
RID = "tb0"
DT_NS = round(1e9 / 120)
DT_S = DT_NS * 1e-9
SOURCE = "mocap_sim"
FRAME_EPOCH = 7
COORDINATOR = 9  # the coordinator's epoch
U = 0.1  # the reference speed (m/s)
WATCHDOG_BAR_S = 0.3  # the bar: zero within 0.3 s of the last input
LOOP_S = 0.005  # how often the fake loop wakes while the fake wall clock moves on
REFS_AFTER_S = 0.001  # a frame's references come this long after it (realtime pacing)


# --- a fake zenoh session and driver --------------------------------------------------------------


class FakePayload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class FakeSample:
    def __init__(self, key: str, data: bytes, kind: zenoh.SampleKind = zenoh.SampleKind.PUT):
        self.key_expr, self.payload, self.kind = key, FakePayload(data), kind


class FakeDeclared:
    def __init__(self, table: dict[str, list[Any]], key: str, item: Any) -> None:
        self._table, self._key, self._item = table, key, item
        table.setdefault(key, []).append(item)

    def undeclare(self) -> None:
        self._table[self._key].remove(self._item)


class FakePublisher:
    def __init__(self, published: list[tuple[str, bytes]], key: str) -> None:
        self._published, self._key = published, key

    def put(self, payload: bytes) -> None:
        self._published.append((self._key, bytes(payload)))

    def undeclare(self) -> None:
        pass


class FakeQuery:
    def __init__(self) -> None:
        self.replies: list[tuple[str, bytes]] = []
        self.dropped = False

    def reply(self, key: str, payload: bytes) -> None:
        self.replies.append((key, bytes(payload)))

    def drop(self) -> None:
        self.dropped = True


class FakeLiveliness:
    def __init__(self, session: FakeSession) -> None:
        self._s = session

    def declare_subscriber(
        self, key: str, handler: Callable[[FakeSample], None], history: bool = False
    ) -> FakeDeclared:
        return FakeDeclared(self._s.liveliness_subs, key, handler)

    def declare_token(self, key: str) -> FakeDeclared:
        return FakeDeclared(self._s.tokens, key, object())


class FakeSession:
    """What AgentService uses of a zenoh session; puts reach its callbacks synchronously."""

    def __init__(self) -> None:
        self.subs: dict[str, list[Callable[[FakeSample], None]]] = {}
        self.liveliness_subs: dict[str, list[Callable[[FakeSample], None]]] = {}
        self.queryables: dict[str, list[Callable[[FakeQuery], None]]] = {}
        self.tokens: dict[str, list[object]] = {}
        self.published: list[tuple[str, bytes]] = []

    def declare_subscriber(self, key: str, handler: Callable[[FakeSample], None]) -> FakeDeclared:
        return FakeDeclared(self.subs, key, handler)

    def declare_queryable(self, key: str, handler: Callable[[FakeQuery], None]) -> FakeDeclared:
        return FakeDeclared(self.queryables, key, handler)

    def declare_publisher(self, key: str, **_: object) -> FakePublisher:
        return FakePublisher(self.published, key)

    def liveliness(self) -> FakeLiveliness:
        return FakeLiveliness(self)

    def put(self, key: str, payload: bytes) -> None:
        for handler in list(self.subs.get(key, [])):
            handler(FakeSample(key, payload))

    def liveliness_change(self, key: str, alive: bool) -> None:
        kind = zenoh.SampleKind.PUT if alive else zenoh.SampleKind.DELETE
        for handler in list(self.liveliness_subs.get(key, [])):
            handler(FakeSample(key, b"", kind))

    def query(self, key: str) -> FakeQuery:
        q = FakeQuery()
        for handler in self.queryables.get(key, []):
            handler(q)
        return q


@dataclass(frozen=True)
class Sent:
    wall_s: float
    u_mps: float
    omega_radps: float
    status: Status
    tag: CommandTag
    thread: str = "MainThread"

    @property
    def zero(self) -> bool:
        return self.u_mps == 0.0 and self.omega_radps == 0.0

    @property
    def answer(self) -> bool:
        """An answer to a frame (stops, the watchdog's and close()'s, carry no frame wall time)."""
        return self.tag.frame_wall_ns != 0


class FakeDriver:
    name = "fake"

    def __init__(self, cfg: ServiceConfig, wall: FakeWall) -> None:
        self._limits, self._wall = cfg.agent.limits, wall
        self.sent: list[Sent] = []
        self.pending_odometry: list[Odometry] = []
        self.closed = False

    def send(self, cmd: Command, *, status: Status, tag: CommandTag) -> Command:
        out, _ = saturate(cmd, self._limits)
        thread = threading.current_thread().name
        self.sent.append(Sent(self._wall(), out.u_mps, out.omega_radps, status, tag, thread))
        return out

    def odometry(self) -> list[Odometry]:
        out, self.pending_odometry = self.pending_odometry, []
        return out

    def close(self) -> None:
        self.closed = True


class FakeWall:
    def __init__(self) -> None:
        self.now_s = 1000.0

    def __call__(self) -> float:
        return self.now_s


# --- messages --------------------------------------------------------------------------------------


def x_at(k: int) -> float:
    return U * k * DT_S


def body(x: float, *, y: float = 0.0, th: float = 0.0, valid: bool = True) -> BodyPose:
    return BodyPose(RID, x, y, th, valid)


def frame_msg(
    k: int,
    x: float | None = None,
    *,
    epoch: int = FRAME_EPOCH,
    stamp_ns: int | None = None,
    measured: BodyPose | None = None,
) -> Frame:
    """Frame k (stamped k * dt unless told), the robot at ``x`` (default: on its reference)."""
    stamp = k * DT_NS if stamp_ns is None else stamp_ns
    b = body(x_at(k) if x is None else x) if measured is None else measured
    return Frame(
        seq=k, stamp_ns=stamp, source=SOURCE, epoch=epoch, frame=k, sent_ns=stamp,
        wall_ns=10_000 + k, bodies=(b, BodyPose("tb1", 5.0, 5.0, 0.0, True)),
    )  # fmt: skip


def refs_msg(
    k: int,
    x: float | None = None,
    *,
    seq: int | None = None,
    epoch: int = COORDINATOR,
    frame_epoch: int = FRAME_EPOCH,
    stamp_ns: int | None = None,
    measured: BodyPose | None = None,
) -> References:
    """The references of frame k: the robot's reference at ``x`` (default x_at(k)), moving at U."""
    stamp = k * DT_NS if stamp_ns is None else stamp_ns
    xr = x_at(k) if x is None else x
    mine = RobotRef(RID, 0, Role.LEADER, xr, xr, 0.0, 0.0, U, 0.0, 0.0, measured or body(xr))
    other = RobotRef("tb1", 1, Role.FOLLOWER, 0.0, 5.0, 5.0, 0.0, U, 0.0, 0.0, body(5.0))
    return References(
        seq=k if seq is None else seq, stamp_ns=stamp, epoch=epoch, frame_source=SOURCE,
        frame_epoch=frame_epoch, frame=k, frame_sent_ns=stamp, frame_wall_ns=10_000 + k,
        path_id=0, v_cmd_mps=U, v_line_mps=U, estop=False, refs=(mine, other),
    )  # fmt: skip


def odom_msg(seq: int, stamp_ns: int, x: float, y: float = 0.0, th: float = 0.0) -> Odometry:
    return Odometry(
        seq=seq, stamp_ns=stamp_ns, robot_id=RID, epoch=3, x_m=x, y_m=y, theta_rad=th, v_mps=U,
        omega_radps=0.0,
    )  # fmt: skip


def path_msg(epoch: int, path_id: int, seq: int) -> PathMessage:
    line = Segment(
        kind="line", k=1, periodic=False, knots=(0.0, 0.0, 9.0, 9.0),
        coeffs=((0.0, 0.0), (9.0, 0.0)), u_lo=0.0, u_hi=9.0, s0_m=0.0, length_m=9.0,
    )  # fmt: skip
    return PathMessage(
        seq=seq, stamp_ns=0, epoch=epoch, path_id=path_id, s_start_m=0.0, s_end_m=9.0,
        segments=(line,), samples_xy=((0.0, 0.0), (9.0, 0.0)),
    )  # fmt: skip


def roster_msg(epoch: int, seq: int, order: tuple[str, ...] = (RID, "tb1")) -> Roster:
    states = {
        rid: RobotState.LEADER if i == 0 else RobotState.FOLLOWER for i, rid in enumerate(order)
    }
    return Roster(
        seq=seq, stamp_ns=0, epoch=epoch, order=order, leader=order[0], states=states,
        spacing_m=1.0, speed_mps=0.18,
    )  # fmt: skip


_KEYS: dict[type, Callable[[str], str]] = {
    Frame: keys.frames,
    References: keys.references,
    PathMessage: keys.path,
    Roster: keys.roster,
}


# --- the rig ---------------------------------------------------------------------------------------


def service_config(clock: str = "realtime", **changes: Any) -> ServiceConfig:
    cfg = from_scenario(load(SCENARIO), SCENARIO, RID, clock=clock)
    agent_changes = {k: changes.pop(k) for k in ("stale_s",) if k in changes}
    if agent_changes:
        cfg = replace(cfg, agent=replace(cfg.agent, **agent_changes))
    return replace(cfg, **changes)


class Rig:
    """One AgentService on the fake session, driver and wall clock (started, coordinator up)."""

    def __init__(
        self, cfg: ServiceConfig, *, coordinator: bool | None = True, guard: bool = False
    ) -> None:
        self.cfg = cfg
        self.wall = FakeWall()
        self.session = FakeSession()
        self.driver = FakeDriver(cfg, self.wall)
        self.telemetry = Telemetry(run_id="t", process=f"robot_agent_{RID}", rrd_path=None)
        session: Any = self.session  # what AgentService uses of a zenoh.Session
        self.service = AgentService(
            cfg, fleet=FLEET, session=session, telemetry=self.telemetry, driver=self.driver,
            wall_clock_s=self.wall, guard=guard,
        )  # fmt: skip
        self.service.start()
        if coordinator is not None:
            self.coordinator(coordinator)

    def close(self) -> None:
        self.service.close()
        self.telemetry.close()

    def coordinator(self, alive: bool) -> None:
        self.session.liveliness_change(keys.coordinator_alive(FLEET), alive)
        self.step()

    def put(self, msg: Message) -> None:
        self.session.put(_KEYS[type(msg)](FLEET), msg.encode())

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.service.step(0.0)

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` of wall time pass, the loop waking every LOOP_S."""
        end = self.wall.now_s + dt_s
        while self.wall.now_s < end - 1e-12:
            self.wall.now_s = min(end, self.wall.now_s + LOOP_S)
            self.step()

    def frame(
        self,
        k: int,
        *,
        refs: bool = True,
        measured: BodyPose | None = None,
        frame_epoch: int = FRAME_EPOCH,
        coordinator: int = COORDINATOR,
        seq: int | None = None,
    ) -> None:
        """Realtime pacing: frame k, its references 1 ms later (``seq`` of ``coordinator``'s
        stream, default k), then the rest of the frame period passes."""
        self.put(frame_msg(k, epoch=frame_epoch, measured=measured))
        self.step()
        self.wall.now_s += REFS_AFTER_S
        if refs:
            self.put(
                refs_msg(k, seq=seq, epoch=coordinator, frame_epoch=frame_epoch, measured=measured)
            )
            self.step()
        self.advance(DT_S - REFS_AFTER_S)

    def run(self, frames: range, **kw: Any) -> None:
        for k in frames:
            self.frame(k, **kw)

    @property
    def answers(self) -> list[Sent]:
        return [s for s in self.driver.sent if s.answer]

    def answered(self) -> Counter[int]:
        return Counter(s.tag.frame for s in self.answers)

    def statuses(self) -> list[AgentStatus]:
        key = keys.agent_status(FLEET, RID)
        return [AgentStatus.decode(p) for k, p in self.session.published if k == key]


@pytest.fixture
def rigs() -> Any:
    made: list[Rig] = []

    def make(cfg: ServiceConfig | None = None, **kw: Any) -> Rig:
        made.append(Rig(cfg or service_config(), **kw))
        return made[-1]

    yield make
    for rig in made:
        rig.close()


# --- the compute rule ------------------------------------------------------------------------------


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_frame_and_its_references_give_one_command_for_that_frame(rigs: Any, clock: str) -> None:
    """The robot drives at U along its reference; each frame's references come 1 ms after it.
    The command of frame k is the feed-forward of references k exactly (references k-1 would be
    U * dt behind the measured pose: a slower command)."""
    rig = rigs(service_config(clock))
    rig.run(range(121))
    assert rig.answered() == Counter(range(121))  # exactly one per frame
    # (frame 0 has no earlier references to fall back on: see the xfail on the first frame)
    for k, sent in enumerate(rig.answers[1:], start=1):
        tag = sent.tag
        assert (tag.frame_source, tag.frame_epoch, tag.frame) == (SOURCE, FRAME_EPOCH, k)
        assert (tag.stamp_ns, tag.frame_wall_ns) == (k * DT_NS, 10_000 + k)
        assert sent.status is Status.TRACKING
        assert (sent.u_mps, sent.omega_radps) == pytest.approx((U, 0.0), abs=1e-12)
    # nothing else went through the driver but start()'s zero
    assert [s.status for s in rig.driver.sent if not s.answer] == [Status.STOPPED]


def test_references_that_come_before_their_frame_stand_for_it(rigs: Any) -> None:
    """References k carry this robot's pose measured in frame k: the command goes out at once,
    from them, and frame k arriving afterwards is not answered again."""
    rig = rigs()
    rig.run(range(2))
    measured = body(x_at(2) - 0.01)  # 1 cm behind its reference: a faster command than U
    rig.put(refs_msg(2, measured=measured))
    rig.step()
    sent = rig.answers[-1]
    assert (sent.tag.frame, sent.tag.stamp_ns, sent.tag.frame_wall_ns) == (2, 2 * DT_NS, 10_002)
    assert sent.status is Status.TRACKING and sent.u_mps > U + 0.01
    rig.put(frame_msg(2, measured=measured))
    rig.step(5)
    rig.advance(0.1)
    assert rig.answered() == Counter({0: 1, 1: 1, 2: 1})


@pytest.mark.parametrize("clock", ["realtime", "lockstep"])
def test_a_missing_reference_is_waited_for_once(
    rigs: Any, clock: str, caplog: pytest.LogCaptureFixture
) -> None:
    """Coordinator alive but silent: frame 2 waits reference_wait_s, then is answered from the
    newest references (of frame 1); frame 3 is answered at once; references on time again
    (frame 4's, before it) make frame 5 wait again."""
    rig = rigs(service_config(clock))
    wait_s = rig.cfg.reference_wait_s
    assert wait_s == (0.5 if clock == "lockstep" else 0.5 / 120)
    rig.run(range(2))
    rig.put(frame_msg(2))
    rig.step(10)
    rig.wall.now_s += 0.999 * wait_s
    rig.step(10)
    assert 2 not in rig.answered()  # held back: the references of frame 2 may still come
    with caplog.at_level(logging.WARNING, logger="services.robot_agent.service"):
        rig.wall.now_s += 0.002 * wait_s
        rig.step()
    assert rig.answered()[2] == 1
    assert sum("no references for frame 2" in r.getMessage() for r in caplog.records) == 1
    late = rig.answers[-1]
    # frame 2 from the references of frame 1, driven on by one frame (the robot is where frame
    # 2's reference would have been): the law asks for u* again
    assert late.status is Status.TRACKING and late.u_mps == pytest.approx(U, abs=1e-3)
    rig.put(frame_msg(3))
    rig.step()
    assert rig.answered()[3] == 1  # no second wait (the clock did not move)
    rig.put(refs_msg(4))  # on time again...
    rig.put(frame_msg(4))
    rig.step()
    assert rig.answered()[4] == 1 and rig.answers[-1].u_mps == pytest.approx(U, abs=1e-12)
    rig.put(frame_msg(5))  # ...so the next missing one is waited for again
    rig.step(10)
    assert 5 not in rig.answered()
    assert [(s.tag.frame, s.status) for s in rig.answers[1:]] == [
        (k, Status.TRACKING) for k in (1, 2, 3, 4)
    ]


def test_after_one_late_frame_references_that_follow_their_frames_are_waited_for_again(
    rigs: Any,
) -> None:
    rig = rigs()
    rig.run(range(2))
    rig.put(frame_msg(2))  # its references are lost
    rig.step()
    rig.advance(2 * rig.cfg.reference_wait_s)
    assert rig.answered()[2] == 1
    rig.run(range(3, 30))  # the coordinator answers every frame again, 1 ms after it
    # each of these frames is answered from its own references: the feed-forward U exactly
    for sent in rig.answers[-10:]:
        assert sent.u_mps == pytest.approx(U, abs=1e-9), sent


def test_a_gone_coordinator_is_not_waited_for(rigs: Any) -> None:
    rig = rigs()
    rig.run(range(5))
    rig.coordinator(False)
    rig.put(frame_msg(5))
    rig.step()
    (sent,) = rig.answers[5:]  # at once, without moving the clock
    assert (sent.tag.frame, sent.status, sent.zero) == (5, Status.STALE_REFERENCE, True)


def test_stale_references_are_not_waited_for(rigs: Any) -> None:
    """The newest references are older than stale_s (frame time): no point waiting for them."""
    rig = rigs(service_config("lockstep"))
    rig.run(range(2))
    late = 1 + 25  # 25 frames: 0.208 s > stale_s
    rig.put(frame_msg(late))
    rig.step()
    assert rig.answered()[late] == 1
    assert rig.answers[-1].status is Status.STALE_REFERENCE and rig.answers[-1].zero


def test_lockstep_waits_for_the_odometry_up_to_the_frame(rigs: Any) -> None:
    """mocap_sim publishes the bases' odometry, then the frame: in lockstep the command of frame
    k is computed once the odometry up to frame k's publication is in (within the wait budget)."""
    rig = rigs(service_config("lockstep"))
    driver = rig.driver
    driver.pending_odometry.append(odom_msg(0, 0, x_at(0)))
    rig.frame(0)
    driver.pending_odometry.append(odom_msg(1, DT_NS, x_at(1)))
    rig.frame(1)
    assert rig.answered()[1] == 1
    rig.put(frame_msg(2))
    rig.put(refs_msg(2))
    rig.step(10)
    assert 2 not in rig.answered()  # the odometry of frame 2 is not in yet
    driver.pending_odometry.append(odom_msg(2, 2 * DT_NS, x_at(2)))
    rig.step()
    assert rig.answered()[2] == 1 and rig.answers[-1].status is Status.TRACKING
    # a base that stops reporting odometry is waited for at most the budget
    rig.put(frame_msg(3))
    rig.put(refs_msg(3))
    rig.step(10)
    assert 3 not in rig.answered()
    rig.wall.now_s += rig.cfg.reference_wait_s
    rig.step()
    assert rig.answered()[3] == 1


# --- the frames, on demand ---------------------------------------------------------------------

FRAMES_KEY = keys.frames(FLEET)


def frames_subscribed(rig: Rig) -> bool:
    return bool(rig.session.subs.get(FRAMES_KEY))


def test_references_on_time_stand_for_the_frames_which_are_then_not_received(rigs: Any) -> None:
    """Once the coordinator's references come on time, the frames are unsubscribed (after
    FRAMES_LINGER_S): one receive per frame less. Each References is still answered once."""
    rig = rigs()
    assert frames_subscribed(rig)  # no references yet: the frames are the clock
    rig.run(range(240))  # 2 s
    assert frames_subscribed(rig)  # lingers (FRAMES_LINGER_S)
    rig.run(range(240, 480))  # 2 s more
    assert not frames_subscribed(rig)
    assert rig.service.inputs.frame is None
    assert rig.answered() == Counter(range(480))
    assert rig.service.frames_subscriptions == 1
    assert {s.status for s in rig.answers[1:]} == {Status.TRACKING}
    assert all(s.u_mps == pytest.approx(U, abs=1e-12) for s in rig.answers[1:])


def test_in_lockstep_too_references_stand_for_the_frames_and_every_frame_is_answered(
    rigs: Any,
) -> None:
    """The simulator waits for an answer to every frame; the references of frame k carry the
    robot's pose in it, so the frames go once references come (a receive less per frame) and
    the answers are the same as while the frames were held."""
    rig = rigs(service_config("lockstep"))
    rig.run(range(240))  # 2 s: still lingering
    assert frames_subscribed(rig)
    with_frames = [(s.u_mps, s.omega_radps, s.status) for s in rig.answers[1:240]]
    rig.run(range(240, 480))
    assert not frames_subscribed(rig) and rig.service.inputs.frame is None
    assert rig.answered() == Counter(range(480))
    without = [(s.u_mps, s.omega_radps, s.status) for s in rig.answers[241:480]]
    assert set(with_frames) == set(without) == {(with_frames[0][0], 0.0, Status.TRACKING)}


def test_a_frame_behind_the_answered_references_is_not_waited_on(rigs: Any) -> None:
    """References come a frame ahead of the frames (a slow localisation link): each is answered
    at once, and the frame that follows is not a frame to wait for (the loop sleeps until its
    next deadline instead of spinning)."""
    rig = rigs()
    for k in range(1, 30):
        rig.put(refs_msg(k))
        rig.step()
        rig.put(frame_msg(k - 1))
        rig.step()
        assert rig.service._next_deadline_s() > rig.wall.now_s + 0.5 * rig.cfg.reference_wait_s
        rig.advance(DT_S)
    assert all(rig.answered()[k] == 1 for k in range(1, 30))


def test_late_references_after_the_frames_are_let_go_do_not_answer_an_older_frame(
    rigs: Any,
) -> None:
    """Seen in a suite run (a 60 Hz line across hosts): two frames came close together while
    their references were late, the newer one was answered from the frame, the frames' linger
    ended, and then the late references came. They must not answer their (older) frames again:
    the base drops a command for an older frame as old, and a second answer to the same frame
    is a second command for it. Frames are answered in order, once."""
    rig = rigs()
    k = 0
    while rig.service._frames_until_s - rig.wall.now_s > DT_S:  # the start-up linger runs out
        rig.frame(k)
        k += 1
    assert frames_subscribed(rig)
    rig.put(frame_msg(k))
    rig.step()
    rig.put(frame_msg(k + 1))  # a late tick: two frames at once, neither has references yet
    rig.step()
    rig.advance(rig.cfg.reference_wait_s + LOOP_S)
    assert (rig.answered()[k], rig.answered()[k + 1]) == (0, 1)  # the newest, from the frame
    assert not frames_subscribed(rig)  # the linger is over: references are the clock again
    rig.put(refs_msg(k))
    rig.step()
    rig.put(refs_msg(k + 1))
    rig.step()
    assert (rig.answered()[k], rig.answered()[k + 1]) == (0, 1)
    rig.advance(DT_S - REFS_AFTER_S)
    rig.frame(k + 2)  # not received (nobody listens); its references are the clock
    assert rig.answered()[k + 2] == 1
    frames = [s.tag.frame for s in rig.answers]
    assert frames == sorted(frames) and len(frames) == len(set(frames))


def test_late_references_bring_the_frames_back_and_frames_are_answered_again(rigs: Any) -> None:
    """References stop (coordinator alive, but late): within LATE_PERIODS frame periods the
    frames are subscribed again, and the next frames are answered from the newest references (the
    old fall-back); references on time again: answered from them."""
    rig = rigs()
    rig.run(range(480))
    assert not frames_subscribed(rig)
    last_refs_s = rig.wall.now_s - (DT_S - REFS_AFTER_S)
    rig.put(frame_msg(480))  # its references are late; the frame is not received: nobody listens
    while not frames_subscribed(rig):
        rig.advance(LOOP_S)
    assert rig.wall.now_s - last_refs_s <= LATE_PERIODS * DT_S + LOOP_S + 1e-9
    for k in range(481, 484):
        rig.frame(k, refs=False)
    assert [rig.answered()[k] for k in (480, 481, 482, 483)] == [0, 1, 1, 1]
    assert {s.status for s in rig.answers[-3:]} == {Status.TRACKING}  # a few frames old: not stale
    rig.run(range(484, 490))
    assert all(rig.answered()[k] == 1 for k in range(484, 490))
    assert rig.answers[-1].u_mps == pytest.approx(U, abs=1e-12)
    assert rig.service.frames_subscriptions == 2


def test_a_gone_coordinator_brings_the_frames_back(rigs: Any) -> None:
    rig = rigs()
    rig.run(range(480))
    assert not frames_subscribed(rig)
    rig.coordinator(False)
    assert frames_subscribed(rig)
    rig.frame(480, refs=False)
    (sent,) = [s for s in rig.answers if s.tag.frame == 480]  # at once: nobody to wait for
    assert (sent.status, sent.zero) == (Status.STALE_REFERENCE, True)


def test_without_frames_a_silent_line_is_a_stale_pose_once_frames_do_not_come_either(
    rigs: Any,
) -> None:
    """Everything stops (mocap_sim died) while the frames are not subscribed: the agent takes
    them back, none come, and the watchdog stops the robot within 0.25 s as a stale pose."""
    rig = rigs()
    rig.run(range(240))
    last_s = rig.wall.now_s - (DT_S - REFS_AFTER_S)
    rig.advance(0.5)
    first = stops_after(rig, last_s)[0]
    assert first.wall_s - last_s < WATCHDOG_BAR_S
    assert first.status is Status.STALE_POSE
    assert frames_subscribed(rig)


# --- the watchdog ----------------------------------------------------------------------------------


def test_nothing_before_the_first_input_but_the_zero_of_start(rigs: Any) -> None:
    rig = rigs(coordinator=None)
    rig.advance(3.0)
    rig.coordinator(True)
    rig.advance(3.0)
    (sent,) = rig.driver.sent
    assert (sent.zero, sent.status, sent.tag) == (True, Status.STOPPED, NO_FRAME)
    assert rig.service.watchdog_stops == 0 and rig.statuses() == []


def stops_after(rig: Rig, since_s: float) -> list[Sent]:
    """The zero commands not answering a frame (the watchdog's) sent after ``since_s``."""
    return [s for s in rig.driver.sent if s.wall_s > since_s and s.zero and not s.answer]


def test_frames_stop_the_watchdog_sends_zero_within_0p25_s_and_repeats_it(rigs: Any) -> None:
    rig = rigs()
    rig.run(range(61))
    assert rig.answers[-1].status is Status.TRACKING and not rig.answers[-1].zero
    last_frame_s = rig.wall.now_s - DT_S  # frame 60 came then, its references 1 ms later
    statuses_before = len(rig.statuses())
    rig.advance(1.0)  # mocap_sim died: no frames, no references
    stops = stops_after(rig, last_frame_s)
    first = stops[0]
    delay_s = first.wall_s - last_frame_s
    assert rig.cfg.watchdog_s < delay_s <= rig.cfg.watchdog_s + LOOP_S + 1e-9
    assert delay_s < WATCHDOG_BAR_S
    assert first.status is Status.STALE_POSE
    assert (first.tag.frame, first.tag.frame_wall_ns) == (60, 0)  # the last frame, no latency
    # repeated every watchdog_repeat_s while it holds (a lossy link may have eaten one)
    times = [s.wall_s for s in stops]
    gaps = np.diff(times)
    repeat_s = rig.cfg.watchdog_repeat_s
    assert np.all(gaps >= repeat_s - 1e-9) and np.all(gaps <= repeat_s + LOOP_S + 1e-9)
    assert rig.wall.now_s - times[-1] < repeat_s + LOOP_S
    assert all(s.status is Status.STALE_POSE for s in stops)
    assert rig.service.watchdog_stops == 1  # one episode
    # AgentStatus announced the stop once, at once
    new = rig.statuses()[statuses_before:]
    assert [(s.status, s.watchdog_stops) for s in new] == [(Status.STALE_POSE, 1)]
    # inputs back: tracking at the first frame
    rig.frame(61)
    back = rig.driver.sent[-1]
    assert (back.tag.frame, back.status) == (61, Status.TRACKING)
    assert back.u_mps == pytest.approx(U, abs=1e-12)
    assert rig.statuses()[-1].status is Status.TRACKING
    rig.run(range(62, 80))
    assert not stops_after(rig, back.wall_s)
    assert rig.service.watchdog_stops == 1
    # a second outage is a second episode
    rig.advance(0.5)
    assert rig.service.watchdog_stops == 2


@pytest.mark.parametrize("stale_s", [0.2, 1.0])
def test_references_stop_zero_within_0p3_s(rigs: Any, stale_s: float) -> None:
    """Frames go on (realtime pacing), the references stop. With the default stale_s the core
    zeroes at 0.2 s of frame time; with a lax one the wall-clock watchdog does, at 0.25 s. Either
    way the base's last command is zero within 0.3 s, and stays zero; references back: tracking."""
    rig = rigs(service_config(stale_s=stale_s))
    rig.run(range(61))
    last_refs_s = rig.wall.now_s - (DT_S - REFS_AFTER_S)
    base: list[tuple[float, Sent]] = []  # the base's command after each frame
    for k in range(61, 61 + 60):
        rig.frame(k, refs=False)
        base.append((rig.wall.now_s, rig.driver.sent[-1]))
    stopped_s = next(t for t, s in base if s.zero)
    assert stopped_s - last_refs_s < WATCHDOG_BAR_S
    assert all(s.zero and s.status is Status.STALE_REFERENCE for t, s in base if t >= stopped_s)
    assert rig.service.watchdog_stops == 1
    rig.run(range(121, 124))
    assert rig.driver.sent[-1].status is Status.TRACKING
    assert rig.driver.sent[-1].u_mps == pytest.approx(U, abs=3e-3)


def test_close_sends_zero_once(rigs: Any) -> None:
    rig = rigs()
    rig.run(range(11))
    rig.service.close()
    rig.service.close()
    stop = rig.driver.sent[-1]
    assert (stop.zero, stop.status, stop.tag.frame, stop.tag.frame_wall_ns) == (
        True, Status.STOPPED, 10, 0,
    )  # fmt: skip
    assert [s.status for s in rig.driver.sent].count(Status.STOPPED) == 2  # start() and close()
    assert rig.driver.closed
    assert not rig.session.tokens[keys.agent_alive(FLEET, RID)]  # the token is gone


# --- freshness -------------------------------------------------------------------------------------


def test_references_with_an_absurd_seq_or_stamp_do_not_block_the_real_ones(rigs: Any) -> None:
    rig = rigs()
    rig.run(range(31))
    rig.put(refs_msg(31, seq=2**62))
    rig.put(refs_msg(31, stamp_ns=31 * DT_NS + 10**12))  # the next seq, stamped 1000 s ahead
    rig.run(range(31, 91))
    assert rig.service.problems.counts["references_ahead"] == 2
    assert rig.answered() == Counter(range(91))
    assert {s.status for s in rig.answers[1:]} == {Status.TRACKING}
    assert all(s.u_mps == pytest.approx(U, abs=1e-12) for s in rig.answers[1:])


def test_a_forged_references_of_a_future_frame_does_not_block_the_real_ones(rigs: Any) -> None:
    rig = rigs()
    rig.run(range(31))
    # a copy of the newest references with the next seq, for a frame 10^7 ahead
    rig.put(structs.replace(refs_msg(30, seq=31), frame=30 + 10**7))
    rig.step()
    rig.run(range(31, 91))  # the references of frame 31 (seq 31) are dropped as a replay
    answered = rig.answered()
    assert all(answered[k] == 1 for k in range(32, 91)), answered
    assert {s.status for s in rig.answers if s.tag.frame in range(32, 91)} == {Status.TRACKING}


def test_a_forged_frame_far_ahead_does_not_block_the_real_frames(rigs: Any) -> None:
    rig = rigs()
    rig.run(range(31))
    rig.put(frame_msg(31 + 10**7, stamp_ns=31 * DT_NS))  # frame number 10^7 ahead
    rig.put(frame_msg(31 + 10**7, stamp_ns=31 * DT_NS + 10**12))  # and 1000 s ahead
    rig.put(frame_msg(31, stamp_ns=31 * DT_NS + 10**12))  # the next number, 1000 s ahead
    rig.run(range(31, 91))
    assert rig.service.problems.counts["frame_ahead"] == 3
    assert rig.answered() == Counter(range(91))
    assert {s.status for s in rig.answers[1:]} == {Status.TRACKING}
    assert rig.service.watchdog_stops == 0


def test_a_restarted_coordinator_is_followed_again_after_the_silence(rigs: Any) -> None:
    rig = rigs()
    rig.run(range(31))
    # a stranger's references while the coordinator is alive: not taken
    stranger = replace_refs_x(9.0)
    for k in range(31, 41):
        rig.put(stranger(k, seq=k - 31, epoch=COORDINATOR + 1))
        rig.frame(k)
    assert rig.service.problems.counts["references_other_epoch"] == 10
    assert all(s.u_mps == pytest.approx(U, abs=1e-12) for s in rig.answers[1:])
    # the coordinator dies (token gone): 0.33 s of frames without references
    rig.coordinator(False)
    rig.run(range(41, 81), refs=False)
    assert {s.status for s in rig.answers[41:]} == {Status.STALE_REFERENCE}
    # a new one (a new epoch, seq from 0) takes over: its first references are a run of one
    rig.coordinator(True)
    rig.run(range(81, 101), coordinator=COORDINATOR + 2, seq=None)
    status = [s.status for s in rig.answers[81:]]
    first_tracking = status.index(Status.TRACKING)
    assert first_tracking <= 2
    assert set(status[first_tracking:]) == {Status.TRACKING}
    assert rig.answers[-1].u_mps == pytest.approx(U, abs=1e-12)


def replace_refs_x(x: float) -> Callable[..., References]:
    def make(k: int, *, seq: int, epoch: int) -> References:
        return refs_msg(k, x, seq=seq, epoch=epoch)

    return make


def test_a_restarted_frame_source_is_followed_again_within_1_s(rigs: Any) -> None:
    rig = rigs()
    first = 1200  # the old source has run for 10 s
    for i, k in enumerate(range(first, first + 60)):
        rig.frame(k, seq=i)
    rig.advance(0.5)  # mocap_sim restarts: a new epoch, frames and stamps from 0
    assert rig.service.watchdog_stops == 1
    restarted_s = rig.wall.now_s
    for k in range(120):  # 1 s of the new source; the coordinator's seq goes on
        rig.frame(k, frame_epoch=FRAME_EPOCH + 1, seq=60 + k)
    tracking = [
        s
        for s in rig.answers
        if s.tag.frame_epoch == FRAME_EPOCH + 1 and s.status is Status.TRACKING
    ]
    assert tracking, rig.service.problems.counts
    assert tracking[0].wall_s - restarted_s < 1.0


def test_another_coordinators_path_and_roster_are_not_stored_nor_served(rigs: Any) -> None:
    rig = rigs(coordinator=None)
    stranger = COORDINATOR + 5
    # before any references: stored, until the references say whose they are
    rig.put(roster_msg(stranger, seq=0, order=("tb1", RID)))
    rig.put(path_msg(stranger, path_id=7, seq=0))
    rig.step()  # the loop handles what came
    assert rig.service.inputs.roster is not None and rig.service.inputs.path is not None
    rig.coordinator(True)
    rig.run(range(2))
    assert rig.service.inputs.roster is None and rig.service.inputs.path is None
    real_path, real_roster = path_msg(COORDINATOR, path_id=2, seq=0), roster_msg(COORDINATOR, 0)
    rig.put(real_path)
    rig.put(real_roster)
    rig.run(range(2, 5))
    # a well-formed forgery of another epoch, however new its numbers: not stored
    rig.put(roster_msg(stranger, seq=10**6, order=("tb1", RID)))
    rig.put(path_msg(stranger, path_id=10**6, seq=10**6))
    rig.step()
    assert rig.service.problems.counts["other_coordinator"] == 2
    query = rig.session.query(keys.agent_state(FLEET, RID))
    rig.step()
    assert query.dropped
    snapshot = collect(query.replies)[RID]
    assert snapshot.roster == real_roster and snapshot.path == real_path
    assert snapshot.references == refs_msg(4)
    assert snapshot.status.robot_id == RID and snapshot.status.status is Status.TRACKING
    assert snapshot.status.last_s_m == x_at(4)


def test_a_body_outside_the_site_bounds_is_not_used(rigs: Any, tmp_path: Path) -> None:
    scenario = tmp_path / "small.toml"
    text = SCENARIO.read_text()
    assert text.count("\n[run]\n") == 1
    scenario.write_text(
        text.replace("\n[run]\n", "\n[site]\nbounds_m = [-5.0, -5.0, 5.0, 5.0]\n\n[run]\n")
    )
    cfg = from_scenario(load(scenario), scenario, RID, clock="realtime")
    assert cfg.bounds_m == (-5.0, -5.0, 5.0, 5.0)
    rig = rigs(cfg)
    rig.run(range(11))
    est = rig.service.core.estimate
    assert est is not None and est.x_m == pytest.approx(x_at(10), abs=1e-12)
    outside = body(7.0)  # a glitch (or a forgery) 7 m away, within the wire's plausibility
    rig.frame(11, measured=outside)
    rig.put(refs_msg(12, measured=outside))  # also when the references stand for the frame
    rig.step()
    rig.put(frame_msg(12, measured=outside))
    rig.step()
    assert rig.service.problems.counts["out_of_bounds"] == 2
    est = rig.service.core.estimate
    assert est is not None and est.x_m == pytest.approx(x_at(10), abs=1e-12)  # not moved
    # frames 11 and 12: still tracking from the estimate (2 frames behind: a little faster)
    assert [s.tag.frame for s in rig.answers[-2:]] == [11, 12]
    assert all(s.u_mps == pytest.approx(U, abs=0.02) for s in rig.answers[-2:])


# --- lockstep determinism --------------------------------------------------------------------------

Answer = tuple[float, float, Status, int, int]


def lockstep_run(jitter_seed: int | None, *, first_frame_jitter: bool = False) -> list[Answer]:
    """Noisy frames, odometry and curving references; ``jitter_seed`` scrambles the wall timing
    and the arrival order (odometry early or late, references before or after their frame) of
    every frame but the first (``first_frame_jitter``: that one too)."""
    rig = Rig(service_config("lockstep"))
    try:
        noise = np.random.default_rng(5)
        order = None if jitter_seed is None else np.random.default_rng(jitter_seed)
        x = y = th = 0.0
        for k in range(240):
            x, y, th = x + 0.12 * DT_S * np.cos(th), y + 0.12 * DT_S * np.sin(th), th + 0.2 * DT_S
            meas = body(
                float(x + noise.normal(0, 1e-3)),
                y=float(y + noise.normal(0, 1e-3)),
                th=float(th + noise.normal(0, 2e-3)),
            )
            t = k * DT_S
            ref = RobotRef(RID, 0, Role.LEADER, U * t, U * t, 0.0, 0.0, U, 0.1, 1.0, meas)
            refs = structs.replace(refs_msg(k), refs=(ref,))
            odom = odom_msg(k, k * DT_NS, float(x), float(y), float(th))
            jitter = order is not None and (k > 0 or first_frame_jitter)
            early = not jitter or order.random() < 0.5  # type: ignore[union-attr]
            refs_first = jitter and order.random() < 0.3  # type: ignore[union-attr]
            if early:
                rig.driver.pending_odometry.append(odom)
            msgs = (refs, frame_msg(k, measured=meas))
            for msg in msgs if refs_first else msgs[::-1]:
                rig.put(msg)
                if jitter:
                    rig.wall.now_s += float(order.uniform(0.0, 0.2))  # type: ignore[union-attr]
                    rig.step()
            if not early:
                rig.driver.pending_odometry.append(odom)
            rig.step()
            rig.wall.now_s += 0.001
        return [
            (s.u_mps, s.omega_radps, s.status, s.tag.frame, s.tag.stamp_ns) for s in rig.answers
        ]
    finally:
        rig.close()


def test_lockstep_the_same_inputs_give_bit_identical_commands() -> None:
    reference = lockstep_run(None)
    assert [c[3] for c in reference] == list(range(240))
    assert {c[2] for c in reference[1:]} == {Status.TRACKING}
    assert len({c[:2] for c in reference}) > 200  # the commands really differ frame to frame
    for seed in (1, 2, 3):
        assert lockstep_run(seed) == reference  # ==: bit for bit


def test_lockstep_the_first_frame_does_not_depend_on_arrival_order() -> None:
    reference = lockstep_run(None)
    for seed in (1, 2, 3, 4):
        assert lockstep_run(seed, first_frame_jitter=True) == reference


def test_the_loop_sleeps_while_the_watchdog_holds(rigs: Any) -> None:
    """Inputs gone, the watchdog holding: the next wake-up is the zero's repeat (or the loop's
    longest wait), never now (the limits behind us would make the loop spin)."""
    rig = rigs()
    rig.run(range(61))
    rig.advance(1.0)
    assert rig.service.watchdog_stops == 1
    for _ in range(20):
        wait_s = rig.service._next_deadline_s() - rig.wall.now_s
        assert 0.0 < wait_s <= rig.cfg.watchdog_repeat_s + 1e-9
        rig.advance(0.01)


# --- the loop guard (a thread of its own) ---------------------------------------------------------


def test_a_stalled_loop_has_its_base_stopped_by_the_guard_thread_once(rigs: Any) -> None:
    """The loop stops coming round (this test stops stepping it): the guard's thread sends one
    zero (stale pose, no frame latency) within its limit of real time, not one per look; the
    loop's next round takes over and its commands are the frames' again. A stall while the
    loop's own watchdog holds the base at zero sends nothing more."""
    rig = rigs(service_config("realtime"), guard=True)
    guard = rig.service.guard
    assert guard is not None and guard.limit_s == rig.cfg.watchdog_s
    time.sleep(4 * guard.limit_s)  # no input yet: the base holds start()'s zero, nothing to guard
    assert guard.stops == 0
    rig.run(range(3))
    assert rig.answered() == Counter(range(3))
    before = len(rig.driver.sent)
    give_up = time.monotonic() + 30.0
    while guard.stops == 0 and time.monotonic() < give_up:
        time.sleep(0.01)
    time.sleep(4 * guard.limit_s)  # the thread looks 16 more times meanwhile
    assert guard.stops == 1
    from_guard = [s for s in rig.driver.sent[before:] if s.thread != "MainThread"]
    assert len(from_guard) == 1 and from_guard[0].thread == f"{RID}-guard"
    assert from_guard[0].zero and from_guard[0].status is Status.STALE_POSE
    assert not from_guard[0].answer and from_guard[0].tag.frame == 2
    rig.run(range(3, 5))  # the loop is back: the frames' commands, from the loop
    assert rig.answered() == Counter(range(5))
    assert rig.driver.sent[-1].thread == "MainThread" and not rig.driver.sent[-1].zero
    # The inputs stop: the loop's watchdog holds the base at zero; a stall then sends no more.
    rig.advance(2 * rig.cfg.watchdog_s)
    assert rig.driver.sent[-1].zero and rig.driver.sent[-1].thread == "MainThread"
    sent, stops = len(rig.driver.sent), guard.stops
    give_up = time.monotonic() + 30.0
    while guard.stops == stops and time.monotonic() < give_up:
        time.sleep(0.01)
    assert guard.stops == stops + 1 and len(rig.driver.sent) == sent


def test_no_guard_in_lockstep_where_a_slow_loop_is_the_machines_pace(rigs: Any) -> None:
    assert rigs(service_config("lockstep"), guard=True).service.guard is None
    assert rigs(service_config("realtime")).service.guard is None  # off unless asked for


def test_a_frame_delivered_after_the_frames_are_let_go_does_not_pin_the_agent(rigs: Any) -> None:
    """A frame already queued when the frames' linger ends is delivered after it: held, it stood
    for the newest frame while the references ran on more than _REFERENCES_AHEAD past it, and the
    agent answered nothing until frames came again (a ROS 2 site run: 7.25 s without a command,
    its inputs fresh, its watchdog silent, the robot declared stuck)."""
    rig = rigs(service_config("realtime"))
    frames_key = keys.frames(FLEET)
    queued = rig.session.subs[frames_key][0]  # the frames' subscriber, while it is declared
    k = 0
    while rig.service.frames_subscribed:
        rig.frame(k)
        k += 1
    assert rig.answered() == Counter(range(k))
    queued(FakeSample(frames_key, frame_msg(k).encode()))  # the next frame, out of the queue late
    rig.step()
    rig.run(range(k, k + 10))  # references only now: the frames are not subscribed
    assert rig.answered() == Counter(range(k + 10))
