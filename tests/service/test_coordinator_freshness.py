"""Coordinator freshness: forged, replayed and implausible inputs do no lasting damage, and a
restarted frame source is followed again (issue 10, "Freshness that survives restarts and
forgeries").

The coordinator loop runs on a fake session (it records what the loop declares and puts) and a
fake wall clock; inputs are handed to the loop's callbacks as zenoh would, and ``step`` runs the
loop thread's work. Robots stand on their last reference in every frame (perfect tracking).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import replace
from typing import Any

import msgspec
import numpy as np
import pytest
import zenoh

from conga import keys
from conga.agent_state import AgentSnapshot
from conga.coordinator import CoordinatorCore, FrameOutput
from conga.coordinator.restore import Resume, from_snapshots
from conga.coordinator.teleop import MAX_LEAD_NS, MAX_SEQ_AHEAD
from conga.messages import (
    AgentStatus,
    BodyPose,
    Frame,
    Odometry,
    PathMessage,
    References,
    RobotState,
    Roster,
    Status,
    TeleopCommand,
    TeleopKind,
)
from conga.scenario import Scenario, parse
from services.coordinator.loop import CoordinatorLoop
from services.telemetry import Telemetry

IDS = ("tb0", "tb1", "tb2", "tb3")
FLEET = "freshtest"
SOURCE = "optitrack"
DT_NS = 8_333_333  # 120 Hz
DT_S = DT_NS * 1e-9
V_MPS = 0.18
BIG = 2**62


def scenario(**site: object) -> Scenario:
    data: dict[str, Any] = {
        "fleet": {"spacing_m": 1.0, "speed_mps": V_MPS},
        "robots": [{"id": rid} for rid in IDS],
        "path": {"goal_m": 2.0, "bend_m": 1.0},
    }
    if site:
        data["site"] = site
    return parse(data, name="freshness")


# --- a fake bus and a fake wall clock ------------------------------------------------------------


class FakeClock:
    """The loop's wall clock; moves only when the test says so."""

    def __init__(self) -> None:
        self.now_s = 100.0

    def __call__(self) -> float:
        return self.now_s


class _Payload:
    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class FakeSample:
    def __init__(
        self, key: str, payload: bytes = b"", kind: zenoh.SampleKind = zenoh.SampleKind.PUT
    ) -> None:
        self.key_expr = key
        self.payload = _Payload(payload)
        self.kind = kind


class _Declared:
    def undeclare(self) -> None:
        pass


class _Publisher(_Declared):
    def __init__(self, session: FakeSession, key: str) -> None:
        self._session, self._key = session, key

    def put(self, payload: bytes) -> None:
        self._session.puts.append((self._key, bytes(payload)))


class _Liveliness:
    def __init__(self, session: FakeSession) -> None:
        self._session = session

    def declare_subscriber(self, key: str, handler: Callable[..., None], **_: Any) -> _Declared:
        self._session.subscribers[f"alive:{key}"] = handler
        return _Declared()

    def declare_token(self, key: str) -> _Declared:
        self._session.tokens.append(key)
        return _Declared()


class FakeSession:
    """What the coordinator loop declares and puts; ``deliver`` plays a sample to a subscriber."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []
        self.subscribers: dict[str, Callable[[Any], None]] = {}
        self.tokens: list[str] = []

    def liveliness(self) -> _Liveliness:
        return _Liveliness(self)

    def declare_publisher(self, key: str, **_: Any) -> _Publisher:
        return _Publisher(self, key)

    def declare_subscriber(self, key: str, handler: Any, **_: Any) -> _Declared:
        # in_link_order wraps the callback in a zenoh handler object: unwrap it
        self.subscribers[key] = getattr(handler, "callback", handler)
        return _Declared()

    def deliver(self, key: str, payload: bytes, *, subscriber: str | None = None) -> None:
        self.subscribers[subscriber or key](FakeSample(key, payload))


# --- the rig -------------------------------------------------------------------------------------


class Rig:
    """A CoordinatorLoop on the fake session and clock; frames of robots on their references."""

    def __init__(
        self,
        core: CoordinatorCore,
        snapshots: Mapping[str, AgentSnapshot] | None = None,
    ) -> None:
        self.clock = FakeClock()
        self.session = FakeSession()
        self.loop = CoordinatorLoop(
            core=core,
            session=self.session,  # type: ignore[arg-type]
            telemetry=Telemetry(run_id="fresh", process="coordinator", rrd_path=None),
            fleet=FLEET,
            query=lambda *_: dict(snapshots or {}),
            wall_clock_s=self.clock,
        )
        self.loop.start()
        self._read = 0
        for rid in IDS:
            self.loop.core.on_alive(rid, True)

    @property
    def core(self) -> CoordinatorCore:
        return self.loop.core

    def frame(
        self,
        number: int,
        *,
        stamp_ns: int | None = None,
        epoch: int = 1,
        bodies: Iterable[BodyPose] | None = None,
    ) -> Frame:
        stamp = number * DT_NS if stamp_ns is None else stamp_ns
        return Frame(
            seq=number,
            stamp_ns=stamp,
            source=SOURCE,
            epoch=epoch,
            frame=number,
            sent_ns=stamp,
            wall_ns=0,
            bodies=tuple(on_references(self.core) if bodies is None else bodies),
        )

    def offer(self, frame: Frame, *, wait_s: float = DT_S) -> list[References]:
        """Hand a frame to the loop (as its zenoh callback would), run the loop, let ``wait_s``
        of wall time pass; the References it published for it."""
        self.loop._on_frame(frame)
        self.loop.step(0.0)
        self.clock.now_s += wait_s
        return self.new_references()

    def teleop(self, cmd: TeleopCommand) -> None:
        self.loop._on_teleop(cmd)
        self.loop.step(0.0)

    def new_references(self) -> list[References]:
        puts = self.session.puts[self._read :]
        self._read = len(self.session.puts)
        return [References.decode(p) for k, p in puts if k == keys.references(FLEET)]

    def close(self) -> None:
        self.loop.close()


def on_references(core: CoordinatorCore) -> list[BodyPose]:
    """Every robot of the line stands on its last reference."""
    s_ref = core.s_reference_m
    p = core.path.evaluate(list(s_ref.values()))
    return [
        BodyPose(rid, float(p.x_m[i]), float(p.y_m[i]), float(p.theta_rad[i]), True)
        for i, rid in enumerate(s_ref)
    ]


def moved(bodies: Iterable[BodyPose], dx_m: float) -> list[BodyPose]:
    return [msgspec.structs.replace(b, x_m=b.x_m + dx_m) for b in bodies]


# --- frames: forged numbers and stamps -----------------------------------------------------------


def test_forged_frames_far_ahead_do_not_stop_the_coordinator_following_the_real_ones() -> None:
    rig = Rig(CoordinatorCore.from_scenario(scenario()))
    answered: list[int] = []
    real = list(range(240))
    forged = 0
    for k in real:
        sent = rig.frame(k)
        for refs in rig.offer(sent):
            answered.append(refs.frame)
            assert all(r.measured == sent.body(r.robot_id) for r in refs.refs)
        elsewhere = moved(on_references(rig.core), 3.0)  # every robot 3 m off: a lie
        forgeries = []
        if k in (30, 60):
            forgeries = [
                rig.frame(k + 10**7, bodies=elsewhere),  # a frame number 10^7 ahead
                rig.frame(BIG, bodies=elsewhere),  # frame 2^62
                rig.frame(k + 1, stamp_ns=BIG, bodies=elsewhere),  # the next one, stamped 2^62
            ]
        elif 90 <= k < 95:  # five consecutive frames 10^7 ahead: no stream while the real lives
            forgeries = [rig.frame(k + 10**7, bodies=elsewhere)]
        for lie in forgeries:
            assert rig.offer(lie, wait_s=0.0) == []  # dropped: no references for it
            forged += 1
    # every real frame got exactly its References, in order, none for a forgery
    assert answered == real
    assert rig.loop.problem_counts()["frame_ahead"] == forged == 11
    assert rig.loop.frames_processed == len(real)
    # the forgeries moved nothing: every robot is measured where it really is, on its reference
    for rid, s_m in rig.core.s_reference_m.items():
        assert abs(rig.core.s_measured_m[rid] - s_m) < 0.01
    assert rig.core.order == IDS and set(rig.core.states.values()) == {
        RobotState.LEADER,
        RobotState.FOLLOWER,
    }
    assert rig.core.s_reference_m["tb0"] == pytest.approx(4.0 + V_MPS * 239 * DT_S, abs=1e-5)
    rig.close()


def test_replayed_and_garbage_frames_are_dropped_and_counted() -> None:
    rig = Rig(CoordinatorCore.from_scenario(scenario()))
    frames = [rig.frame(k) for k in range(5)]
    for f in frames:
        assert [r.frame for r in rig.offer(f)] == [f.frame]
    for replay in (frames[4], frames[2]):  # the same frame again, an older one
        assert rig.offer(replay) == []
    # bytes on the frames key: decoded by the loop's own callback
    rig.session.deliver(keys.frames(FLEET), b"\x93not a frame")
    rig.session.deliver(keys.frames(FLEET), rig.frame(5).encode())
    rig.loop.step(0.0)
    assert [r.frame for r in rig.new_references()] == [5]
    counts = rig.loop.problem_counts()
    assert counts["frame_old"] == 2 and counts["decode"] == 1
    rig.close()


@pytest.mark.parametrize(
    "stamps",
    [
        "continue",  # a motion-capture system: its frame counter starts again, its clock runs on
        "restart",  # mocap_sim restarted: frame numbers and stamps both start from 0
    ],
)
def test_a_frame_source_restarted_from_frame_0_is_followed_again_within_1_s(stamps: str) -> None:
    rig = Rig(CoordinatorCore.from_scenario(scenario()))
    run_s = 3.0
    old = round(run_s / DT_S)
    for k in range(old):
        assert len(rig.offer(rig.frame(k))) == 1
    last_old = rig.frame(old - 1)
    rig.clock.now_s += 0.05  # the source restarts: a new epoch, counting from frame 0
    restart_s = rig.clock.now_s
    base_ns = old * DT_NS + 50_000_000 if stamps == "continue" else 0
    new_refs: list[References] = []
    followed_s = None
    misread: list[int] = []
    for j in range(round(2.0 / DT_S)):
        # the robots are measured 5 cm ahead of their references (the straight runs along x)
        expected = {rid: s_m + 0.05 for rid, s_m in rig.core.s_reference_m.items()}
        bodies = moved(on_references(rig.core), 0.05)
        sent_s = rig.clock.now_s
        got = rig.offer(rig.frame(j, epoch=2, stamp_ns=base_ns + j * DT_NS, bodies=bodies))
        if not got:
            continue
        if followed_s is None:
            followed_s = sent_s - restart_s
        new_refs += got
        measured = rig.core.s_measured_m
        if any(abs(measured[rid] - s_m) > 1e-6 for rid, s_m in expected.items()):
            misread.append(j)
    # 0.3 s of silence of the old run, then 3 frames of the new one: measured 0.25 s
    assert followed_s is not None and followed_s <= 1.0
    # from then on every frame of the restarted source is answered, in order, and named
    numbers = [r.frame for r in new_refs]
    assert numbers == list(range(numbers[0], numbers[0] + len(numbers)))
    assert all((r.frame_source, r.frame_epoch) == (SOURCE, 2) for r in new_refs)
    # ... and computed from its measurements: the line is measured where the new frames say
    assert misread == [] and "old_pose" not in rig.core.dropped
    # a late frame of the old run is not taken any more
    assert rig.offer(msgspec.structs.replace(last_old, frame=old)) == []
    assert rig.loop.problem_counts()["frame_other_epoch"] >= 1
    rig.close()


# --- bodies outside the site -----------------------------------------------------------------------


def test_a_body_outside_the_site_is_not_a_measurement() -> None:
    sc = scenario(bounds_m=[-10.0, -10.0, 10.0, 10.0])
    core, clean = CoordinatorCore.from_scenario(sc), CoordinatorCore.from_scenario(sc)
    assert core.cfg.bounds_m == (-10.0, -10.0, 10.0, 10.0)
    for k in range(120):
        bodies = on_references(core)
        away = bodies[:2] + [msgspec.structs.replace(bodies[2], x_m=50.0)] + bodies[3:]
        out = core.on_frame(frame_of(k, away if k % 10 == 5 else bodies))
        ref = clean.on_frame(frame_of(k, bodies))
        # a body 50 m off (well within the wire's 10 km) is dropped: the line as if unseen
        assert [r.s_m for r in out.references.refs] == pytest.approx(
            [r.s_m for r in ref.references.refs], abs=1e-9
        )
    assert core.dropped == {"out_of_bounds": 12}
    # outside the site for good: it is not seen, so after pose_timeout_s it is lost
    outs: list[FrameOutput] = []
    for k in range(120, 120 + round(1.5 / DT_S)):
        *line, tb3 = on_references(core)
        outs.append(core.on_frame(frame_of(k, [*line, msgspec.structs.replace(tb3, y_m=-20.0)])))
    lost = [o.references.frame for o in outs if "tb3" not in o.s_measured_m]
    assert lost and (lost[0] - 119) * DT_S == pytest.approx(core.cfg.pose_timeout_s, abs=2 * DT_S)
    assert core.states["tb3"] is RobotState.LOST


def frame_of(k: int, bodies: Iterable[BodyPose], *, epoch: int = 1) -> Frame:
    return Frame(
        seq=k,
        stamp_ns=k * DT_NS,
        source=SOURCE,
        epoch=epoch,
        frame=k,
        sent_ns=k * DT_NS,
        wall_ns=0,
        bodies=tuple(bodies),
    )


# --- teleop: forged seq, far-future stamps, estop ---------------------------------------------------


def command(
    kind: TeleopKind, seq: int, *, stamp_ns: int, value: float = 0.0, source: str = "script-1"
) -> TeleopCommand:
    return TeleopCommand(seq=seq, stamp_ns=stamp_ns, kind=kind, value=value, source=source)


def run_frames(rig: Rig, frames: range) -> list[References]:
    out = []
    for k in frames:
        out += rig.offer(rig.frame(k))
    return out


@pytest.mark.parametrize(
    "quiet_s",
    [
        0.1,  # the forgery comes while the source is busy
        1.0,  # ... or between two script steps (they are seconds apart)
    ],
)
def test_a_forged_teleop_seq_2_62_does_not_block_the_real_source(quiet_s: float) -> None:
    rig = Rig(CoordinatorCore.from_scenario(scenario()))
    run_frames(rig, range(12))
    now_ns = rig.core.now_ns
    rig.teleop(command(TeleopKind.SPEED, 1, stamp_ns=now_ns, value=0.1))
    run_frames(rig, range(12, 24))
    assert rig.core.v_cmd_mps == 0.1
    rig.clock.now_s += quiet_s
    now_ns = rig.core.now_ns
    rig.teleop(command(TeleopKind.STOP, BIG, stamp_ns=now_ns))  # forged on the real source
    rig.teleop(command(TeleopKind.STOP, BIG, stamp_ns=now_ns, source="intruder"))  # a new one
    run_frames(rig, range(24, 36))
    assert rig.core.v_cmd_mps == 0.1 and not rig.core.stopped  # neither was taken
    assert rig.loop.problem_counts().get("teleop_ahead") == 2
    # the real source's next command is taken
    rig.clock.now_s += 1.0
    rig.teleop(command(TeleopKind.SPEED, 2, stamp_ns=rig.core.now_ns, value=0.15))
    run_frames(rig, range(36, 48))
    assert rig.core.v_cmd_mps == 0.15
    assert "old_teleop" not in rig.loop.problem_counts()
    rig.close()


def test_a_source_may_skip_up_to_max_seq_ahead_numbers() -> None:
    core = CoordinatorCore.from_scenario(scenario())

    def speed(seq: int, source: str = "script-1") -> str | None:
        cmd = command(TeleopKind.SPEED, seq, stamp_ns=0, value=0.1, source=source)
        return core.on_teleop(cmd)

    assert speed(1) is None
    assert speed(1 + MAX_SEQ_AHEAD) is None  # the bound itself
    last = 1 + MAX_SEQ_AHEAD
    assert speed(last + MAX_SEQ_AHEAD + 1) == "teleop_ahead"  # one beyond it
    assert speed(last + 1) is None  # ... and the source goes on
    assert speed(BIG, source="new") == "teleop_ahead"  # a source's first seq counts from low
    assert core.dropped == {"teleop_ahead": 2} and core.pending_teleop == 3


def test_a_command_stamped_far_in_the_future_is_dropped_but_an_estop_is_always_taken() -> None:
    rig = Rig(CoordinatorCore.from_scenario(scenario()))
    run_frames(rig, range(12))
    now_ns = rig.core.now_ns
    # a stop due 1000 s from now would sit armed in the queue; 10 s ahead (the bound) is taken
    rig.teleop(command(TeleopKind.STOP, 1, stamp_ns=now_ns + 1000 * 10**9))
    rig.teleop(command(TeleopKind.SPEED, 2, stamp_ns=now_ns + MAX_LEAD_NS, value=0.1))
    assert rig.core.pending_teleop == 1
    assert rig.loop.problem_counts()["teleop_ahead"] == 1
    # an estop with an absurd seq and a stamp 2^62 from an unknown source: taken, at once
    rig.teleop(command(TeleopKind.ESTOP, BIG, stamp_ns=BIG, source="panic"))
    refs = run_frames(rig, range(12, 13))
    assert rig.core.estopped and refs[0].estop
    assert all(r.u_mps == 0.0 for r in refs[0].refs)
    assert rig.loop.problem_counts()["teleop_ahead"] == 1
    rig.close()


# --- restore cross-checks --------------------------------------------------------------------------


def running_fleet(seconds: float = 3.0) -> tuple[CoordinatorCore, list[FrameOutput]]:
    """Coordinator A (epoch 1) after ``seconds`` of a perfectly tracking line (and a turn)."""
    a = CoordinatorCore.from_scenario(scenario(), epoch=1)
    for rid in IDS:
        a.on_alive(rid, True)
    turn = command(TeleopKind.TURN, 1, stamp_ns=10**9, value=0.3, source="t")
    assert a.on_teleop(turn) is None
    outs = [a.on_frame(frame_of(k, on_references(a))) for k in range(round(seconds / DT_S))]
    return a, outs


def held(outs: list[FrameOutput]) -> tuple[References, PathMessage, Roster]:
    path = roster = None
    for o in outs:
        path, roster = o.path or path, o.roster or roster
    assert path is not None and roster is not None
    return outs[-1].references, path, roster


def snapshots(
    outs: list[FrameOutput],
    *,
    roster: Roster | None = None,
    references: Mapping[str, References] | None = None,
) -> dict[str, AgentSnapshot]:
    """Every agent's answer: the last References, path and roster (``roster`` / ``references``:
    what a forgery made some of them hold instead)."""
    refs, path, good_roster = held(outs)
    out = {}
    for rid in IDS:
        mine = (references or {}).get(rid, refs)
        own = mine.of(rid)
        assert own is not None
        status = AgentStatus(
            seq=1,
            stamp_ns=mine.stamp_ns,
            robot_id=rid,
            epoch=1,
            kind="turtlebot3",
            driver="sim",
            status=Status.STALE_REFERENCE,
            last_s_m=own.s_m,
            pose_age_ms=0.0,
            reference_age_ms=0.0,
            watchdog_stops=0,
        )
        out[rid] = AgentSnapshot(
            robot_id=rid,
            status=status,
            references=mine,
            path=path,
            roster=roster or good_roster,
        )
    return out


def with_ref(refs: References, rid: str, **change: Any) -> References:
    """The References with one robot's reference changed (a forgery that reached its agent)."""
    return msgspec.structs.replace(
        refs,
        refs=tuple(
            msgspec.structs.replace(r, **change) if r.robot_id == rid else r for r in refs.refs
        ),
    )


def take_over(a: CoordinatorCore, outs: list[FrameOutput], resume: Resume) -> FrameOutput:
    """Core B resumes; its first frame sees the robots where A's last references put them."""
    b = CoordinatorCore.resumed(a.cfg, resume, epoch=2)
    for rid in IDS:
        b.on_alive(rid, True)
    last = outs[-1].references
    return b.on_frame(frame_of(last.frame + 1, standing(a, last)))


def standing(a: CoordinatorCore, last: References) -> list[BodyPose]:
    """The robots on A's last references (they drove there during A's last frame)."""
    p = a.path.evaluate([r.s_m for r in last.refs])
    return [
        BodyPose(r.robot_id, float(p.x_m[i]), float(p.y_m[i]), float(p.theta_rad[i]), True)
        for i, r in enumerate(last.refs)
    ]


def assert_resumed(
    a: CoordinatorCore, outs: list[FrameOutput], first: FrameOutput, *, fresh: Iterable[str] = ()
) -> None:
    """B went on from A's state: the path, the line, and every stored reference without a jump
    (``fresh``: robots that started from where they are measured)."""
    bound = (V_MPS + a.cfg.propagation.spacing_rate_mps) * DT_S
    last = {r.robot_id: r for r in outs[-1].references.refs}
    assert first.references.path_id == a.path_id
    assert [r.robot_id for r in first.references.refs] == list(IDS)
    for ref in first.references.refs:
        if ref.robot_id in fresh:
            continue
        assert abs(ref.s_m - last[ref.robot_id].s_m) <= bound


@pytest.mark.parametrize(
    ("forge", "rejected"),
    [
        (
            lambda r: msgspec.structs.replace(r, spacing_m=0.5),
            "roster spacing 0.5 m (scenario 1.0)",
        ),
        (
            lambda r: msgspec.structs.replace(
                r,
                order=("tb0", "zz", *r.order[1:]),
                states={**r.states, "zz": RobotState.FOLLOWER},
            ),
            "roster names robots not in the scenario: ['zz']",
        ),
    ],
    ids=["wrong_spacing", "stranger"],
)
def test_restore_rejects_a_forged_roster_and_resumes_the_rest(
    forge: Callable[[Roster], Roster], rejected: str
) -> None:
    a, outs = running_fleet()
    forged = forge(held(outs)[2])
    resume = from_snapshots(snapshots(outs, roster=forged), a.cfg)
    assert resume is not None
    assert resume.rejected == (rejected,)
    # the line from the references instead; the path, speed and every reference resumed
    assert resume.order == IDS and resume.path_id == a.path_id
    assert set(resume.references) == set(IDS)
    # Without a roster that passed: the scenario's speed (a stored reference speed may be that of
    # a line slowed for a gap, which would keep it slow for good).
    assert resume.speed_mps is None
    first = take_over(a, outs, resume)
    assert first.v_cmd_mps == pytest.approx(V_MPS, abs=1e-9)
    assert_resumed(a, outs, first)
    assert first.roster is not None and first.roster.spacing_m == 1.0
    assert first.roster.order == IDS


def test_restore_rejects_a_speed_above_the_line_limit() -> None:
    a, outs = running_fleet()
    forged = msgspec.structs.replace(held(outs)[2], speed_mps=0.5)  # TurtleBot3s: 0.22 m/s
    resume = from_snapshots(snapshots(outs, roster=forged), a.cfg)
    assert resume is not None
    assert resume.rejected == ("speed 0.500 m/s above the line's limit 0.220",)
    assert resume.speed_mps is None and resume.order == IDS and len(resume.references) == 4
    b_first = take_over(a, outs, resume)
    assert b_first.v_cmd_mps == V_MPS  # the scenario's speed, not the forged one
    assert_resumed(a, outs, b_first)


def test_restore_rejects_a_reference_speed_above_the_robot_limit() -> None:
    a, outs = running_fleet()
    refs = held(outs)[0]
    forged = with_ref(refs, "tb2", u_mps=1.0)  # a TurtleBot3: 0.22 m/s (1.5x for noise)
    resume = from_snapshots(snapshots(outs, references={"tb2": forged}), a.cfg)
    assert resume is not None
    assert resume.rejected == ("tb2: reference speed 1.000 m/s",)
    assert resume.order == IDS and set(resume.references) == {"tb0", "tb1", "tb3"}
    first = take_over(a, outs, resume)
    assert_resumed(a, outs, first, fresh=("tb2",))
    tb2 = first.references.of("tb2")
    assert tb2 is not None and tb2.u_mps < 0.22  # it starts from where it is, from rest
    assert abs(tb2.s_m - first.s_measured_m["tb2"]) < 0.01


def test_restore_drops_a_stored_reference_far_from_its_robot_at_the_first_frame() -> None:
    a, outs = running_fleet()
    refs = held(outs)[0]
    real = refs.of("tb1")
    assert real is not None
    forged = with_ref(refs, "tb1", x_m=real.x_m + 3.0, y_m=real.y_m - 2.0, s_m=real.s_m + 3.0)
    snaps = snapshots(outs, references={"tb1": forged})
    # through the loop: the restart asks the agents, takes the fleet over, and drops the far one
    rig = Rig(CoordinatorCore.from_scenario(scenario(), epoch=2), snapshots=snaps)
    assert rig.loop.restored and rig.core.path_id == a.path_id and rig.core.order == IDS
    last = outs[-1].references
    bodies = standing(a, last)
    (first,) = rig.offer(rig.frame(last.frame + 1, stamp_ns=last.stamp_ns + DT_NS, bodies=bodies))
    assert rig.loop.problem_counts()["restore_far"] == 1
    # tb1 starts from where it is (no jump towards the stored point), the others go on
    tb1 = first.of("tb1")
    assert tb1 is not None
    assert math.hypot(tb1.x_m - bodies[1].x_m, tb1.y_m - bodies[1].y_m) < 0.01
    assert math.hypot(tb1.x_m - forged.refs[1].x_m, tb1.y_m - forged.refs[1].y_m) > 3.0
    bound = (V_MPS + a.cfg.propagation.spacing_rate_mps) * DT_S
    for rid in ("tb0", "tb2", "tb3"):
        now, then = first.of(rid), last.of(rid)
        assert now is not None and then is not None and abs(now.s_m - then.s_m) <= bound
    assert (first.epoch, first.path_id) == (2, a.path_id)
    rig.close()


def test_restore_takes_the_coordinator_most_agents_followed() -> None:
    a, outs = running_fleet()
    refs, path, roster = held(outs)
    # one agent followed a stranger's coordinator (epoch 99) that sent its own path and roster
    stranger = msgspec.structs.replace(refs, epoch=99)
    snaps = snapshots(outs, references={"tb3": stranger})
    snaps["tb3"] = replace(
        snaps["tb3"],
        path=msgspec.structs.replace(path, epoch=99, path_id=path.path_id + 50),
        roster=msgspec.structs.replace(roster, epoch=99, order=("tb3",), leader="tb3"),
    )
    resume = from_snapshots(snaps, a.cfg)
    assert resume is not None
    assert resume.path_id == a.path_id and resume.order == IDS  # epoch 1's, by majority
    assert set(resume.references) == {"tb0", "tb1", "tb2"}  # tb3's came from the stranger
    first = take_over(a, outs, resume)
    assert_resumed(a, outs, first, fresh=("tb3",))
    tb3 = first.references.of("tb3")
    assert tb3 is not None and abs(tb3.s_m - first.s_measured_m["tb3"]) < 0.01


# --- the loop's other inputs --------------------------------------------------------------------


def test_liveliness_and_odometry_through_the_loop_callbacks() -> None:
    data: dict[str, Any] = {
        "fleet": {"spacing_m": 1.0, "speed_mps": V_MPS},
        "robots": [{"id": rid} for rid in IDS],
        "mocap": {"profile": "uwb"},  # the coordinator filters with odometry: it subscribes
    }
    rig = Rig(CoordinatorCore.from_scenario(parse(data, name="uwb")))
    assert keys.all_odom(FLEET) in rig.session.subscribers
    odom = Odometry(
        seq=0, stamp_ns=0, robot_id="tb1", epoch=1, x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=0.0,
        omega_radps=0.0,
    )  # fmt: skip
    rig.session.deliver(keys.odom(FLEET, "tb0"), odom.encode(), subscriber=keys.all_odom(FLEET))
    rig.session.deliver(keys.odom(FLEET, "tb1"), odom.encode(), subscriber=keys.all_odom(FLEET))
    alive = f"alive:{keys.all_alive(FLEET)}"
    rig.loop._on_alive(FakeSample(keys.agent_alive(FLEET, "zz"), kind=zenoh.SampleKind.PUT))
    rig.loop._on_alive(FakeSample(keys.agent_alive(FLEET, "tb3"), kind=zenoh.SampleKind.DELETE))
    assert alive in rig.session.subscribers
    (refs,) = rig.offer(rig.frame(0))
    assert rig.core.order == ("tb0", "tb1", "tb2") and rig.core.states["tb3"] is RobotState.LOST
    counts = rig.loop.problem_counts()
    assert counts["key_mismatch"] == 1 and counts["alive"] == 1 and counts["unknown_robot"] == 1
    assert [r.robot_id for r in refs.refs] == ["tb0", "tb1", "tb2"]
    assert np.isfinite([r.s_m for r in refs.refs]).all()
    rig.close()
