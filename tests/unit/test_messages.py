"""Wire schemas (msgspec): round trips, the wire layout, and decode rejecting garbage and
implausible values with a DecodeError that names the field; nothing but DecodeError escapes."""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from typing import Any

import msgpack
import msgspec
import msgspec.inspect as mi
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conga import messages as m
from conga.coordinator.outbox import PathOut
from conga.keys import ID_PATTERN
from conga.kinds import MAX_SPEED_MPS, MAX_TURN_RATE_RADPS
from conga.path import Path
from conga.scenario import initial_path, parse

FAST = settings(deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow])
MAX_INT = 2**63 - 1
PI = math.pi

# --- strategies of valid messages -------------------------------------------------------------


def floats(lo: float, hi: float, **kw: Any) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_nan=False, allow_infinity=False, **kw)


ids = st.from_regex(ID_PATTERN, fullmatch=True)
optional_ids = st.just("") | ids
counts = st.integers(0, MAX_INT)
positions = floats(-m.MAX_POSITION_M, m.MAX_POSITION_M)
angles = floats(-PI, PI)
speeds = floats(-MAX_SPEED_MPS, MAX_SPEED_MPS)
forward_speeds = floats(0.0, MAX_SPEED_MPS)
turn_rates = floats(-MAX_TURN_RATE_RADPS, MAX_TURN_RATE_RADPS)
arcs = floats(-m.MAX_ARC_M, m.MAX_ARC_M)
curvatures = floats(-m.MAX_CURVATURE_PER_M, m.MAX_CURVATURE_PER_M)
ages = floats(0.0, m.MAX_AGE_MS)
signed_ms = floats(-m.MAX_AGE_MS, m.MAX_AGE_MS)
xy = st.tuples(positions, positions)
common: dict[str, Any] = {"seq": counts, "stamp_ns": counts}

body_poses = st.builds(m.BodyPose, ids, positions, positions, angles, st.booleans())


def unique_by_id(items: st.SearchStrategy[Any]) -> st.SearchStrategy[tuple[Any, ...]]:
    return st.lists(items, max_size=5, unique_by=lambda x: x.robot_id).map(tuple)


@st.composite
def frames(draw: st.DrawFn) -> m.Frame:
    stamp = draw(counts)
    return m.Frame(
        seq=draw(counts),
        stamp_ns=stamp,
        source=draw(ids),
        epoch=draw(counts),
        frame=draw(counts),
        sent_ns=stamp + draw(st.integers(0, MAX_INT - stamp)),
        wall_ns=draw(counts),
        bodies=draw(unique_by_id(body_poses)),
    )


robot_refs = st.builds(
    m.RobotRef,
    ids,
    st.integers(0, m.MAX_ROBOTS - 1),
    st.sampled_from(m.Role),
    arcs,
    positions,
    positions,
    angles,
    speeds,
    turn_rates,
    curvatures,
    body_poses,
)


@st.composite
def teleop_commands(draw: st.DrawFn) -> m.TeleopCommand:
    kind = draw(st.sampled_from(m.TeleopKind))
    value = {
        m.TeleopKind.TURN: floats(-PI, PI, exclude_min=True, exclude_max=True),
        m.TeleopKind.SPEED: forward_speeds,
    }.get(kind, st.just(0.0))
    return m.TeleopCommand(
        seq=draw(counts), stamp_ns=draw(counts), kind=kind, value=draw(value), source=draw(ids)
    )


segments = st.builds(
    m.Segment,
    kind=ids,
    k=st.integers(1, 5),
    periodic=st.booleans(),
    knots=st.lists(arcs, max_size=6).map(tuple),
    coeffs=st.lists(xy, max_size=6).map(tuple),
    u_lo=arcs,
    u_hi=arcs,
    s0_m=arcs,
    length_m=floats(0.0, m.MAX_ARC_M),
)


@st.composite
def path_messages(draw: st.DrawFn) -> m.PathMessage:
    s0, s1 = sorted([draw(arcs), draw(arcs)])
    return m.PathMessage(
        seq=draw(counts),
        stamp_ns=draw(counts),
        epoch=draw(counts),
        path_id=draw(counts),
        s_start_m=s0,
        s_end_m=s1,
        segments=tuple(draw(st.lists(segments, max_size=3))),
        samples_xy=tuple(draw(st.lists(xy, max_size=12))),
    )


@st.composite
def rosters(draw: st.DrawFn) -> m.Roster:
    order = tuple(draw(st.lists(ids, unique=True, max_size=6)))
    states = draw(st.dictionaries(ids, st.sampled_from(m.RobotState), max_size=4))
    states |= {rid: draw(st.sampled_from(m.RobotState)) for rid in order}
    return m.Roster(
        seq=draw(counts),
        stamp_ns=draw(counts),
        epoch=draw(counts),
        order=order,
        leader=order[0] if order else "",
        states=states,
        spacing_m=draw(floats(0.0, 100.0, exclude_min=True)),
        speed_mps=draw(forward_speeds),
    )


STRATEGIES: dict[type[m.Message], st.SearchStrategy[Any]] = {
    m.Frame: frames(),
    m.References: st.builds(
        m.References,
        epoch=counts,
        frame_source=ids,
        frame_epoch=counts,
        frame=counts,
        frame_sent_ns=counts,
        frame_wall_ns=counts,
        path_id=counts,
        v_cmd_mps=forward_speeds,
        v_line_mps=forward_speeds,
        estop=st.booleans(),
        refs=unique_by_id(robot_refs),
        **common,
    ),
    m.VelocityCommand: st.builds(
        m.VelocityCommand,
        robot_id=ids,
        epoch=counts,
        frame_source=optional_ids,
        frame_epoch=counts,
        frame=counts,
        u_mps=speeds,
        omega_radps=turn_rates,
        frame_wall_ns=counts,
        status=st.sampled_from(m.Status),
        **common,
    ),
    m.Odometry: st.builds(
        m.Odometry,
        robot_id=ids,
        epoch=counts,
        x_m=positions,
        y_m=positions,
        theta_rad=angles,
        v_mps=speeds,
        omega_radps=turn_rates,
        **common,
    ),
    m.TeleopCommand: teleop_commands(),
    m.PathMessage: path_messages(),
    m.Roster: rosters(),
    m.AgentStatus: st.builds(
        m.AgentStatus,
        robot_id=ids,
        epoch=counts,
        kind=ids,
        driver=ids,
        status=st.sampled_from(m.Status),
        last_s_m=arcs,
        pose_age_ms=ages,
        reference_age_ms=ages,
        watchdog_stops=counts,
        **common,
    ),
    m.CoordinatorStatus: st.builds(
        m.CoordinatorStatus,
        epoch=counts,
        frame_source=optional_ids,
        frame_epoch=counts,
        frame=counts,
        origin_ns=counts,
        frames=counts,
        late_frames=counts,
        compute_p50_ms=ages,
        compute_p99_ms=ages,
        clock_lag_ms=signed_ms,
        order=st.lists(ids, max_size=5).map(tuple),
        v_cmd_mps=forward_speeds,
        v_line_mps=forward_speeds,
        estop=st.booleans(),
        stopped=st.booleans(),
        **common,
    ),
    m.FaultEvent: st.builds(
        m.FaultEvent, kind=ids, robot_id=optional_ids, detail=st.text(max_size=40), **common
    ),
}
any_message = st.one_of(*STRATEGIES.values())

# --- one fixed valid example per type, for the per-field tests -----------------------------------

BODY = m.BodyPose("r0", 1.0, -2.0, 0.5, True)
REF = m.RobotRef("r1", 1, m.Role.FOLLOWER, 4.0, 1.0, 2.0, 0.3, 0.2, 0.1, 0.5, BODY)
SEGMENT = m.Segment(
    kind="line",
    k=1,
    periodic=False,
    knots=(0.0, 0.0, 5.0, 5.0),
    coeffs=((0.0, 0.0), (5.0, 0.0)),
    u_lo=0.0,
    u_hi=5.0,
    s0_m=0.0,
    length_m=5.0,
)
EXAMPLES: dict[type[m.Message], m.Message] = {
    m.Frame: m.Frame(
        seq=1,
        stamp_ns=2,
        source="mocap_sim",
        epoch=3,
        frame=4,
        sent_ns=5,
        wall_ns=6,
        bodies=(BODY, m.BodyPose("r1", 0.0, 0.0, 0.0, False)),
    ),
    m.References: m.References(
        seq=1,
        stamp_ns=2,
        epoch=3,
        frame_source="mocap_sim",
        frame_epoch=4,
        frame=5,
        frame_sent_ns=6,
        frame_wall_ns=7,
        path_id=8,
        v_cmd_mps=0.18,
        v_line_mps=0.15,
        estop=False,
        refs=(REF,),
    ),
    m.VelocityCommand: m.VelocityCommand(
        seq=1,
        stamp_ns=2,
        robot_id="r1",
        epoch=3,
        frame_source="mocap_sim",
        frame_epoch=4,
        frame=5,
        u_mps=0.2,
        omega_radps=-0.1,
        frame_wall_ns=6,
        status=m.Status.TRACKING,
    ),
    m.Odometry: m.Odometry(
        seq=1,
        stamp_ns=2,
        robot_id="r0",
        epoch=3,
        x_m=1.0,
        y_m=2.0,
        theta_rad=0.1,
        v_mps=0.2,
        omega_radps=-0.3,
    ),
    m.TeleopCommand: m.TeleopCommand(
        seq=1, stamp_ns=2, kind=m.TeleopKind.TURN, value=0.3, source="keyboard-1a2b"
    ),
    m.PathMessage: m.PathMessage(
        seq=1,
        stamp_ns=2,
        epoch=3,
        path_id=4,
        s_start_m=0.0,
        s_end_m=5.0,
        segments=(SEGMENT,),
        samples_xy=((0.0, 0.0), (5.0, 0.0)),
    ),
    m.Roster: m.Roster(
        seq=1,
        stamp_ns=2,
        epoch=3,
        order=("r0", "r1"),
        leader="r0",
        states={"r0": m.RobotState.LEADER, "r1": m.RobotState.FOLLOWER, "r2": m.RobotState.LOST},
        spacing_m=0.6,
        speed_mps=0.18,
    ),
    m.AgentStatus: m.AgentStatus(
        seq=1,
        stamp_ns=2,
        robot_id="r0",
        epoch=3,
        kind="turtlebot3",
        driver="sim",
        status=m.Status.STALE_POSE,
        last_s_m=1.5,
        pose_age_ms=120.0,
        reference_age_ms=0.0,
        watchdog_stops=2,
    ),
    m.CoordinatorStatus: m.CoordinatorStatus(
        seq=1,
        stamp_ns=2,
        epoch=3,
        frame_source="mocap_sim",
        frame_epoch=4,
        frame=5,
        origin_ns=1,
        frames=6,
        late_frames=0,
        compute_p50_ms=0.4,
        compute_p99_ms=1.2,
        clock_lag_ms=-3.0,
        order=("r0", "r1"),
        v_cmd_mps=0.18,
        v_line_mps=0.18,
        estop=False,
        stopped=False,
    ),
    m.FaultEvent: m.FaultEvent(seq=1, stamp_ns=2, kind="drop_pose", robot_id="", detail="x"),
}

# The wire contract: type tag and field names of every message (changing these needs a new version).
HEADER = {"t", "v", "seq", "stamp_ns"}
WIRE: dict[str, tuple[type[m.Message], set[str]]] = {
    "frame": (m.Frame, {"source", "epoch", "frame", "sent_ns", "wall_ns", "bodies"}),
    "references": (
        m.References,
        {"epoch", "frame_source", "frame_epoch", "frame", "frame_sent_ns", "frame_wall_ns"}
        | {"path_id", "v_cmd_mps", "v_line_mps", "estop", "refs"},
    ),
    "velocity_command": (
        m.VelocityCommand,
        {"robot_id", "epoch", "frame_source", "frame_epoch", "frame", "u_mps", "omega_radps"}
        | {"frame_wall_ns", "status"},
    ),
    "odometry": (
        m.Odometry,
        {"robot_id", "epoch", "x_m", "y_m", "theta_rad", "v_mps", "omega_radps"},
    ),
    "teleop_command": (m.TeleopCommand, {"kind", "value", "source"}),
    "path": (
        m.PathMessage,
        {"epoch", "path_id", "s_start_m", "s_end_m", "segments", "samples_xy"},
    ),
    "roster": (m.Roster, {"epoch", "order", "leader", "states", "spacing_m", "speed_mps"}),
    "agent_status": (
        m.AgentStatus,
        {"robot_id", "epoch", "kind", "driver", "status", "last_s_m", "pose_age_ms"}
        | {"reference_age_ms", "watchdog_stops"},
    ),
    "coordinator_status": (
        m.CoordinatorStatus,
        {"epoch", "frame_source", "frame_epoch", "frame", "origin_ns", "frames", "late_frames"}
        | {"compute_p50_ms", "compute_p99_ms", "clock_lag_ms", "order", "v_cmd_mps"}
        | {"v_line_mps", "estop", "stopped"},
    ),
    "fault_event": (m.FaultEvent, {"kind", "robot_id", "detail"}),
}
# Array-like structs travel as arrays, in this order (their index is the error path).
ARRAYS: dict[type[msgspec.Struct], tuple[str, ...]] = {
    m.BodyPose: ("robot_id", "x_m", "y_m", "theta_rad", "valid"),
    m.RobotRef: (
        "robot_id",
        "index",
        "role",
        "s_m",
        "x_m",
        "y_m",
        "theta_rad",
        "u_mps",
        "omega_radps",
        "kappa_per_m",
        "measured",
    ),
}


def raw(msg: m.Message) -> dict[str, Any]:
    out: dict[str, Any] = msgpack.unpackb(msg.encode())
    return out


def pack(obj: object) -> bytes:
    out: bytes = msgpack.packb(obj, use_bin_type=True)
    return out


def replaced(msg: m.Message, **change: Any) -> Any:
    return msgspec.structs.replace(msg, **change)


def field_names(cls: type[msgspec.Struct]) -> tuple[str, ...]:
    return tuple(f.name for f in msgspec.structs.fields(cls))


def assert_valid(msg: m.Message) -> None:
    """What decoded is a message a receiver may use: in bounds, re-encodes to itself."""
    assert m.checked(msg) == msg
    assert type(msg).decode(msg.encode()) == msg
    assert m.decode_any(msg.encode()) == msg
    for value in _leaves(msgspec.to_builtins(msg)):
        if isinstance(value, float):
            assert math.isfinite(value)


def _leaves(obj: object) -> Iterator[object]:
    if isinstance(obj, dict):
        for v in obj.values():
            yield from _leaves(v)
    elif isinstance(obj, list | tuple):
        for v in obj:
            yield from _leaves(v)
    else:
        yield obj


def decode_or_reject(data: bytes) -> m.Message | None:
    """Decode with every entry point: only DecodeError may escape; what decodes must be valid."""
    try:
        msg = m.decode_any(data)
    except m.DecodeError:
        for cls in m.MESSAGE_TYPES.values():
            with pytest.raises(m.DecodeError):
                cls.decode(data)
        return None
    assert_valid(msg)
    assert type(msg).decode(data) == msg
    for cls in m.MESSAGE_TYPES.values():
        if cls is not type(msg):
            with pytest.raises(m.DecodeError, match=r"\$\.t"):
                cls.decode(data)
    return msg


def rejects(cls: type[m.Message], doc: object, where: str) -> None:
    """``doc`` is rejected by ``cls.decode`` and ``decode_any``, both naming ``where``."""
    data = pack(doc)
    for decode in (cls.decode, m.decode_any):
        with pytest.raises(m.DecodeError) as info:
            decode(data)
        assert where in str(info.value), f"{where!r} not named in: {info.value}"


# --- round trips and layout ------------------------------------------------------------------


def test_every_type_is_registered_covered_and_matches_the_wire_contract() -> None:
    assert set(STRATEGIES) == set(EXAMPLES) == set(m.MESSAGE_TYPES.values())
    assert {tag: cls for tag, (cls, _) in WIRE.items()} == m.MESSAGE_TYPES
    assert m.SCHEMA_VERSION == 2
    for tag, (cls, names) in WIRE.items():
        assert tag == cls.TAG
        assert set(field_names(cls)) == names | {"v", "seq", "stamp_ns"}
        body = raw(EXAMPLES[cls])
        assert set(body) == names | HEADER
        assert (body["t"], body["v"]) == (tag, 2)
    for cls, order in ARRAYS.items():
        assert field_names(cls) == order
    assert raw(EXAMPLES[m.Frame])["bodies"][0] == ["r0", 1.0, -2.0, 0.5, True]


@pytest.mark.parametrize("cls", list(EXAMPLES), ids=lambda c: c.__name__)
def test_each_example_round_trips(cls: type[m.Message]) -> None:
    msg = EXAMPLES[cls]
    data = msg.encode()
    assert cls.decode(data) == msg and type(cls.decode(data)) is cls
    assert m.decode_any(data) == msg and type(m.decode_any(data)) is cls
    assert m.checked(msg) == msg


@FAST
@given(msg=any_message)
def test_round_trip(msg: m.Message) -> None:
    data = msg.encode()
    back = type(msg).decode(data)
    assert back == msg and type(back) is type(msg)
    assert m.decode_any(data) == msg
    assert back.encode() == data  # deterministic encoding
    for name in field_names(type(msg)):
        assert type(getattr(back, name)) is type(getattr(msg, name)), name
    assert_valid(back)


def test_decoded_values_are_plain_immutable_values() -> None:
    body = raw(EXAMPLES[m.Odometry]) | {"x_m": 3, "y_m": -2}  # ints on the wire become floats
    odom = m.Odometry.decode(pack(body))
    assert (odom.x_m, odom.y_m) == (3.0, -2.0)
    assert type(odom.x_m) is float and type(odom.y_m) is float
    single = msgpack.packb(raw(EXAMPLES[m.Odometry]), use_single_float=True)
    assert m.Odometry.decode(single).theta_rad == pytest.approx(0.1)
    with pytest.raises(AttributeError):
        odom.x_m = 2.0  # type: ignore[misc]
    roster = m.Roster.decode(EXAMPLES[m.Roster].encode())
    assert roster.order == ("r0", "r1") and type(roster.order) is tuple
    assert roster.states["r0"] is m.RobotState.LEADER and roster.states["r0"] == "leader"
    assert m.AgentStatus.decode(EXAMPLES[m.AgentStatus].encode()).status is m.Status.STALE_POSE
    refs = m.References.decode(EXAMPLES[m.References].encode())
    assert refs.refs[0].role is m.Role.FOLLOWER and refs.refs[0].measured == BODY
    path = m.PathMessage.decode(EXAMPLES[m.PathMessage].encode())
    assert path.samples_xy == ((0.0, 0.0), (5.0, 0.0)) and path.segments[0] == SEGMENT
    assert path.segments[0].to_dict()["coeffs"] == ((0.0, 0.0), (5.0, 0.0))


def test_lookups_by_robot() -> None:
    frame = EXAMPLES[m.Frame]
    assert isinstance(frame, m.Frame)
    assert frame.body("r0") == BODY
    assert frame.body("r1") == m.BodyPose("r1", 0.0, 0.0, 0.0, False)
    assert frame.body("r9") is None
    refs = EXAMPLES[m.References]
    assert isinstance(refs, m.References)
    assert refs.of("r1") == REF and refs.of("r0") is None


def test_a_real_path_message_rebuilds_the_path() -> None:
    scenario = parse(
        {
            "fleet": {"spacing_m": 1.0, "speed_mps": 0.18},
            "robots": [{"id": "a"}, {"id": "b"}],
            "path": {"start": [1.0, 2.0], "waypoints": [[4.0, 3.0], [7.0, 1.0]]},
        }
    )
    path, _ = initial_path(scenario)
    msg = PathOut(0.05).message(path, seq=1, epoch=2, path_id=3, now_ns=4)
    back = m.PathMessage.decode(msg.encode())
    assert back == msg
    rebuilt = Path.from_dicts([seg.to_dict() for seg in back.segments])
    s = np.linspace(path.s_start_m, path.s_end_m, 200)
    np.testing.assert_allclose(rebuilt.position(s), path.position(s), atol=1e-12)
    assert (back.s_start_m, back.s_end_m) == (path.s_start_m, path.s_end_m)
    assert len(back.samples_xy) > 10


def _ids(n: int) -> tuple[str, ...]:
    return tuple(f"r{i}" for i in range(n))


def test_limits_at_the_edge_are_accepted() -> None:
    edge = m.BodyPose("A-z_9" * 6 + "ab", m.MAX_POSITION_M, -m.MAX_POSITION_M, PI, True)
    frame = replaced(
        EXAMPLES[m.Frame],
        seq=MAX_INT,
        stamp_ns=MAX_INT,
        sent_ns=MAX_INT,
        frame=MAX_INT,
        bodies=(edge, *(m.BodyPose(r, 0.0, 0.0, -PI, False) for r in _ids(m.MAX_ROBOTS - 1))),
    )
    assert m.Frame.decode(frame.encode()) == frame
    cmd = replaced(
        EXAMPLES[m.VelocityCommand],
        u_mps=-MAX_SPEED_MPS,
        omega_radps=MAX_TURN_RATE_RADPS,
        frame_source="",
    )
    assert m.VelocityCommand.decode(cmd.encode()) == cmd
    many = _ids(m.MAX_ROBOTS)
    roster = replaced(
        EXAMPLES[m.Roster],
        order=many,
        leader="r0",
        states=dict.fromkeys(many, m.RobotState.JOINING),
        spacing_m=100.0,
        speed_mps=MAX_SPEED_MPS,
    )
    assert m.Roster.decode(roster.encode()) == roster
    longest = replaced(EXAMPLES[m.FaultEvent], detail="é" * m.MAX_TEXT_CHARS)
    assert m.FaultEvent.decode(longest.encode()) == longest
    big = replaced(
        EXAMPLES[m.PathMessage],
        s_start_m=-m.MAX_ARC_M,
        s_end_m=m.MAX_ARC_M,
        segments=(replaced(SEGMENT, knots=(1.5,), coeffs=((2.5, -3.5),)),) * m.MAX_SEGMENTS,
        samples_xy=((m.MAX_POSITION_M, -m.MAX_POSITION_M),) * m.MAX_SAMPLES,
    )
    data = big.encode()
    assert m.MAX_MESSAGE_BYTES // 2 < len(data) <= m.MAX_MESSAGE_BYTES
    assert m.PathMessage.decode(data) == big


VALID = [
    (m.TeleopCommand, {"kind": "turn", "value": -3.14}),
    (m.TeleopCommand, {"kind": "turn", "value": 0}),
    (m.TeleopCommand, {"kind": "speed", "value": 0}),
    (m.TeleopCommand, {"kind": "speed", "value": MAX_SPEED_MPS}),
    (m.TeleopCommand, {"kind": "release", "value": 0.0}),
    (m.TeleopCommand, {"kind": "estop", "value": -0.0}),
    (m.Roster, {"order": [], "leader": "", "states": {}}),
    (m.Roster, {"order": ["r1"], "leader": "r1"}),
    (m.FaultEvent, {"robot_id": "r3", "detail": "dropped 5 poses: ok?"}),
    (m.PathMessage, {"s_start_m": 5.0, "segments": [], "samples_xy": []}),
    (m.Frame, {"bodies": [], "sent_ns": 2}),
    (m.CoordinatorStatus, {"clock_lag_ms": -m.MAX_AGE_MS, "frame_source": ""}),
    (m.AgentStatus, {"pose_age_ms": m.MAX_AGE_MS, "last_s_m": -m.MAX_ARC_M}),
]


@pytest.mark.parametrize(("cls", "change"), VALID)
def test_edge_values_are_accepted(cls: type[m.Message], change: dict[str, Any]) -> None:
    msg = cls.decode(pack(raw(EXAMPLES[cls]) | change))
    assert_valid(msg)
    for name, value in change.items():
        assert getattr(msg, name) == (tuple(value) if isinstance(value, list) else value)


# --- plausibility: every bound names the field ------------------------------------------------

# (type, path of the field in the example's wire form, bad value, how the error names the field)
OUT_OF_BOUNDS = [
    # positions beyond the site limit (1e4 m)
    (m.Frame, ("bodies", 0, 1), 10_000.001, "$.bodies[0][1]"),
    (m.Frame, ("bodies", 1, 2), -10_001.0, "$.bodies[1][2]"),
    (m.References, ("refs", 0, 4), 2e4, "$.refs[0][4]"),
    (m.References, ("refs", 0, 10, 1), -1e5, "$.refs[0][10][1]"),
    (m.Odometry, ("y_m",), 1e300, "$.y_m"),
    (m.PathMessage, ("samples_xy", 1, 0), 10_000.5, "$.samples_xy[1][0]"),
    (m.PathMessage, ("segments", 0, "coeffs", 0, 1), -2e4, "$.segments[0].coeffs[0][1]"),
    # headings beyond ±pi
    (m.Frame, ("bodies", 0, 3), 3.1416, "$.bodies[0][3]"),
    (m.Frame, ("bodies", 0, 3), -3.1416, "$.bodies[0][3]"),
    (m.References, ("refs", 0, 6), 2 * PI, "$.refs[0][6]"),
    (m.References, ("refs", 0, 10, 3), -4.0, "$.refs[0][10][3]"),
    (m.Odometry, ("theta_rad",), math.nextafter(PI, 4.0), "$.theta_rad"),
    # speeds beyond MAX_SPEED_MPS (the forged 1e300 m/s command among them)
    (m.VelocityCommand, ("u_mps",), 1e300, "$.u_mps"),
    (m.VelocityCommand, ("u_mps",), -MAX_SPEED_MPS - 0.01, "$.u_mps"),
    (m.References, ("refs", 0, 7), MAX_SPEED_MPS + 0.01, "$.refs[0][7]"),
    (m.References, ("v_cmd_mps",), MAX_SPEED_MPS + 0.01, "$.v_cmd_mps"),
    (m.References, ("v_line_mps",), -0.01, "$.v_line_mps"),
    (m.Odometry, ("v_mps",), -6.0, "$.v_mps"),
    (m.Roster, ("speed_mps",), MAX_SPEED_MPS + 0.01, "$.speed_mps"),
    (m.CoordinatorStatus, ("v_cmd_mps",), -1.0, "$.v_cmd_mps"),
    (m.TeleopCommand, ("value",), MAX_SPEED_MPS + 0.01, "$.value"),
    # turn rates beyond MAX_TURN_RATE_RADPS
    (m.VelocityCommand, ("omega_radps",), MAX_TURN_RATE_RADPS + 0.01, "$.omega_radps"),
    (m.References, ("refs", 0, 8), -MAX_TURN_RATE_RADPS - 0.01, "$.refs[0][8]"),
    (m.Odometry, ("omega_radps",), 100.0, "$.omega_radps"),
    # other physical bounds
    (m.References, ("refs", 0, 9), m.MAX_CURVATURE_PER_M * 1.01, "$.refs[0][9]"),
    (m.References, ("refs", 0, 3), m.MAX_ARC_M * 1.01, "$.refs[0][3]"),
    (m.References, ("refs", 0, 1), m.MAX_ROBOTS, "$.refs[0][1]"),
    (m.Roster, ("spacing_m",), 0.0, "$.spacing_m"),
    (m.Roster, ("spacing_m",), 100.01, "$.spacing_m"),
    (m.AgentStatus, ("pose_age_ms",), -1e-9, "$.pose_age_ms"),
    (m.CoordinatorStatus, ("clock_lag_ms",), -m.MAX_AGE_MS * 2, "$.clock_lag_ms"),
    (m.PathMessage, ("segments", 0, "k"), 6, "$.segments[0].k"),
    (m.PathMessage, ("segments", 0, "length_m"), -1.0, "$.segments[0].length_m"),
    # negative counters and counters >= 2^63
    (m.Frame, ("frame",), -1, "$.frame"),
    (m.Frame, ("frame",), 2**63, "$.frame"),
    (m.Frame, ("seq",), 2**64 - 1, "$.seq"),
    (m.Frame, ("stamp_ns",), -(2**63), "$.stamp_ns"),
    (m.References, ("epoch",), -1, "$.epoch"),
    (m.Odometry, ("epoch",), 2**63, "$.epoch"),
    (m.AgentStatus, ("watchdog_stops",), -1, "$.watchdog_stops"),
    (m.CoordinatorStatus, ("frames",), 2**63, "$.frames"),
    (m.TeleopCommand, ("seq",), -5, "$.seq"),
]


def _set(doc: Any, path: tuple[str | int, ...], value: object) -> Any:
    """A copy of the wire document ``doc`` with the item at ``path`` replaced."""
    if not path:
        return value
    head, rest = path[0], path[1:]
    if isinstance(doc, dict):
        return doc | {head: _set(doc[head], rest, value)}
    out = list(doc)
    out[head] = _set(doc[head], rest, value)  # type: ignore[index]
    return out


def _where(path: tuple[str | int, ...]) -> str:
    return "$" + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path)


@pytest.mark.parametrize(("cls", "path", "bad", "where"), OUT_OF_BOUNDS)
def test_out_of_bounds_values_are_rejected_naming_the_field(
    cls: type[m.Message], path: tuple[str | int, ...], bad: object, where: str
) -> None:
    assert _where(path) == where
    rejects(cls, _set(raw(EXAMPLES[cls]), path, bad), where)


def _bad_for(t: mi.Type) -> list[object]:
    """Values a field of type ``t`` must refuse: just beyond each bound, NaN/inf, wrong kinds."""
    wrong: list[object] = [None, b"x", {"r0": None}, msgpack.ExtType(1, b"")]
    if isinstance(t, mi.IntType):
        lo = t.ge if t.ge is not None else t.gt + 1  # type: ignore[operator]
        hi = t.le if t.le is not None else t.lt - 1  # type: ignore[operator]
        return [*wrong, lo - 1, min(hi + 1, 2**64 - 1), True, 1.5, "1", [1]]
    if isinstance(t, mi.FloatType):
        out: list[object] = [*wrong, math.nan, math.inf, -math.inf, True, "1.0", [1.0]]
        out.append(t.gt if t.gt is not None else math.nextafter(t.ge, -math.inf))  # type: ignore[arg-type]
        out.append(math.nextafter(t.le, math.inf))  # type: ignore[arg-type]
        return out
    if isinstance(t, mi.StrType):
        out = [*wrong, 1, 1.0, True, ["r0"], "x" * 2000]
        if t.pattern is not None:
            out += [
                s for s in ("", "a" * 33, "a b", "r/0", "r*", "é") if not re.search(t.pattern, s)
            ]
        return out
    if isinstance(t, mi.BoolType):
        return [*wrong, 1, 0, "true", 1.0]
    if isinstance(t, mi.EnumType):
        first = next(iter(t.cls)).value
        return [*wrong, "bogus", first.upper(), 1, True]
    if isinstance(t, mi.LiteralType):
        return [*wrong, 1, 3, "2", 2.0, True, -1]
    if isinstance(t, mi.VarTupleType | mi.TupleType | mi.DictType):
        return [*wrong[:2], "xy", 1, True]
    raise AssertionError(f"no bad values for {t}")


def _fields(t: mi.Type, doc: Any, path: tuple[str | int, ...]) -> Iterator[tuple[Any, mi.Type]]:
    """Every (path, type) below a wire document of type ``t`` (list items: every present one)."""
    if isinstance(t, mi.StructType):
        for i, f in enumerate(t.fields):
            key: str | int = i if t.array_like else f.name
            if not t.array_like and f.name not in doc:
                continue
            yield from _fields(f.type, doc[key], (*path, key))
        return
    yield path, t
    if isinstance(t, mi.VarTupleType):
        for i, item in enumerate(doc):
            yield from _fields(t.item_type, item, (*path, i))
    elif isinstance(t, mi.TupleType):
        for i, (item_t, item) in enumerate(zip(t.item_types, doc, strict=True)):
            yield from _fields(item_t, item, (*path, i))


@pytest.mark.parametrize("cls", list(EXAMPLES), ids=lambda c: c.__name__)
def test_every_field_rejects_wrong_kinds_nan_inf_and_values_past_its_bounds(
    cls: type[m.Message],
) -> None:
    body = raw(EXAMPLES[cls])
    checked = 0
    for path, t in _fields(mi.type_info(cls), body, ()):
        if isinstance(t, mi.DictType):
            continue  # Roster.states: its own test (msgspec names keys differently)
        for bad in _bad_for(t):
            rejects(cls, _set(body, path, bad), _where(path))
            checked += 1
    assert checked >= 8 * len(field_names(cls))


def test_roster_states_are_checked_key_and_value() -> None:
    body = raw(EXAMPLES[m.Roster])
    rejects(m.Roster, body | {"states": body["states"] | {"bad id": "lost"}}, "$.states")
    rejects(m.Roster, body | {"states": body["states"] | {"r2": "dead"}}, "$.states[...]")
    rejects(m.Roster, body | {"states": body["states"] | {"r2": None}}, "$.states[...]")
    rejects(m.Roster, body | {"states": [["r0", "leader"]]}, "$.states")


@pytest.mark.parametrize("bad", ["", "r" * 33, "a/b", "r*", "**", "a b", "r?", "é", "r.0", "r$"])
def test_bad_ids_are_rejected_everywhere_an_id_goes(bad: str) -> None:
    cases: list[tuple[type[m.Message], tuple[str | int, ...]]] = [
        (m.Frame, ("source",)),
        (m.Frame, ("bodies", 0, 0)),
        (m.References, ("frame_source",)),
        (m.References, ("refs", 0, 0)),
        (m.References, ("refs", 0, 10, 0)),
        (m.VelocityCommand, ("robot_id",)),
        (m.Odometry, ("robot_id",)),
        (m.TeleopCommand, ("source",)),
        (m.PathMessage, ("segments", 0, "kind")),
        (m.Roster, ("order", 1)),
        (m.AgentStatus, ("robot_id",)),
        (m.AgentStatus, ("kind",)),
        (m.AgentStatus, ("driver",)),
        (m.CoordinatorStatus, ("order", 0)),
        (m.FaultEvent, ("kind",)),
    ]
    optional = [
        (m.VelocityCommand, ("frame_source",)),
        (m.CoordinatorStatus, ("frame_source",)),
        (m.FaultEvent, ("robot_id",)),
        (m.Roster, ("leader",)),
    ]
    for cls, path in cases + (optional if bad else []):
        rejects(cls, _set(raw(EXAMPLES[cls]), path, bad), _where(path))


def test_an_id_with_a_trailing_newline_is_rejected() -> None:
    for cls, path in [(m.Odometry, ("robot_id",)), (m.Frame, ("bodies", 0, 0))]:
        rejects(cls, _set(raw(EXAMPLES[cls]), path, "r0\n"), _where(path))


# --- the header, missing and unknown fields ------------------------------------------------------


@pytest.mark.parametrize("cls", list(EXAMPLES), ids=lambda c: c.__name__)
def test_missing_unknown_and_header_fields(cls: type[m.Message]) -> None:
    body = raw(EXAMPLES[cls])
    for name in sorted(set(body) - {"t", "v"}):
        partial = {k: v for k, v in body.items() if k != name}
        rejects(cls, partial, f"missing required field `{name}`")
    rejects(cls, body | {"extra": 1}, "unknown field `extra`")
    rejects(cls, body | {"": 0}, "unknown field ``")
    for version in [0, 1, 3, -1, True, 2.0, "2", None, [2]]:
        rejects(cls, body | {"v": version}, "$.v")
    for tag in ["nope", "", cls.TAG.upper(), 1, None, True, [cls.TAG]]:
        rejects(cls, body | {"t": tag}, "$.t")
    for other in m.MESSAGE_TYPES.values():
        if other is not cls:
            with pytest.raises(m.DecodeError, match=re.escape(f"Invalid value '{cls.TAG}'")):
                other.decode(EXAMPLES[cls].encode())
            with pytest.raises(m.DecodeError, match=r"required field|unknown field|at `\$\."):
                m.decode_any(pack(body | {"t": other.TAG}))


def test_a_message_without_a_schema_version_is_rejected() -> None:
    body = {k: v for k, v in raw(EXAMPLES[m.Odometry]).items() if k != "v"}
    rejects(m.Odometry, body, "`v`")


def test_a_message_without_a_type_tag_is_rejected_by_its_own_type() -> None:
    body = {k: v for k, v in raw(EXAMPLES[m.Odometry]).items() if k != "t"}
    rejects(m.Odometry, body, "missing required field `t`")


def test_nested_structs_reject_missing_and_extra_items() -> None:
    body = raw(EXAMPLES[m.Frame])
    short = ["r0", 1.0, 2.0, 0.5]
    rejects(m.Frame, _set(body, ("bodies", 0), short), "$.bodies[0]")
    rejects(m.Frame, _set(body, ("bodies", 0), [*short, True, 0]), "$.bodies[0]")
    rejects(
        m.Frame,
        _set(body, ("bodies", 0), dict(zip(ARRAYS[m.BodyPose], [*short, True], strict=True))),
        "$.bodies[0]",
    )
    refs = raw(EXAMPLES[m.References])
    rejects(m.References, _set(refs, ("refs", 0), refs["refs"][0][:-1]), "$.refs[0]")
    path = raw(EXAMPLES[m.PathMessage])
    segment = path["segments"][0]
    rejects(m.PathMessage, _set(path, ("segments", 0), segment | {"zz": 1}), "$.segments[0]")
    partial = {k: v for k, v in segment.items() if k != "knots"}
    rejects(m.PathMessage, _set(path, ("segments", 0), partial), "`knots` - at `$.segments[0]`")
    rejects(m.PathMessage, _set(path, ("samples_xy", 0), [1.0]), "$.samples_xy[0]")
    rejects(m.PathMessage, _set(path, ("samples_xy", 0), [1.0, 2.0, 3.0]), "$.samples_xy[0]")


# --- semantic rules (checked on decode and on construction) --------------------------------------

SEMANTIC = [
    (
        m.Frame,
        {"bodies": [["r0", 0.0, 0.0, 0.0, True], ["r0", 1.0, 0.0, 0.0, False]]},
        "Frame.bodies: duplicate",
    ),
    (m.Frame, {"sent_ns": 1}, "Frame.sent_ns"),
    (
        m.References,
        {"refs": [raw(EXAMPLES[m.References])["refs"][0]] * 2},
        "References.refs: duplicate",
    ),
    (m.Roster, {"order": ["r0", "r0"]}, "Roster.order: duplicate"),
    (m.Roster, {"leader": "r1"}, "Roster.leader"),
    (m.Roster, {"leader": ""}, "Roster.leader"),
    (m.Roster, {"order": [], "leader": "r0"}, "Roster.leader"),
    (m.Roster, {"order": ["r1", "r0"]}, "Roster.leader"),
    (m.Roster, {"states": {"r0": "leader"}}, "Roster.states"),
    (m.TeleopCommand, {"kind": "speed", "value": -0.1}, "TeleopCommand.value"),
    (m.TeleopCommand, {"kind": "turn", "value": PI}, "TeleopCommand.value"),
    (m.TeleopCommand, {"kind": "turn", "value": -PI}, "TeleopCommand.value"),
    (m.TeleopCommand, {"kind": "turn", "value": 4.0}, "TeleopCommand.value"),
    (m.TeleopCommand, {"kind": "stop", "value": 1.0}, "TeleopCommand.value"),
    (m.TeleopCommand, {"kind": "resume", "value": 0.1}, "TeleopCommand.value"),
    (m.TeleopCommand, {"kind": "estop", "value": -1.0}, "TeleopCommand.value"),
    (m.TeleopCommand, {"kind": "release", "value": 1e-9}, "TeleopCommand.value"),
    (m.PathMessage, {"s_end_m": -1.0}, "PathMessage.s_end_m"),
]


@pytest.mark.parametrize(("cls", "change", "where"), SEMANTIC)
def test_semantic_rules_name_the_field(
    cls: type[m.Message], change: dict[str, Any], where: str
) -> None:
    rejects(cls, raw(EXAMPLES[cls]) | change, where)


def test_duplicates_and_the_leader_rule_hold_on_construction_too() -> None:
    with pytest.raises(ValueError, match=r"Frame\.bodies: duplicate robot ids"):
        replaced(EXAMPLES[m.Frame], bodies=(BODY, BODY))
    with pytest.raises(ValueError, match=r"References\.refs: duplicate robot ids"):
        replaced(EXAMPLES[m.References], refs=(REF, REF))
    with pytest.raises(ValueError, match=r"Roster\.order: duplicate robot ids"):
        replaced(EXAMPLES[m.Roster], order=("r0", "r0"))
    with pytest.raises(ValueError, match=r"Roster.leader: must be 'r0' \(order\[0\]\)"):
        replaced(EXAMPLES[m.Roster], leader="r1")
    with pytest.raises(ValueError, match=r"Roster\.states: no state for robots in the order"):
        replaced(EXAMPLES[m.Roster], order=("r0", "r1", "r3"))
    with pytest.raises(ValueError, match="turn must be within"):
        m.TeleopCommand(seq=0, stamp_ns=0, kind=m.TeleopKind.TURN, value=3.2, source="k")


def test_checked_validates_a_constructed_message() -> None:
    # Construction does not check bounds (senders are this project's code); checked() does.
    wild = replaced(EXAMPLES[m.VelocityCommand], u_mps=1e300)
    assert wild.u_mps == 1e300
    with pytest.raises(ValueError, match=r"\$\.u_mps") as info:
        m.checked(wild)
    assert not isinstance(info.value, m.DecodeError)
    lost = replaced(EXAMPLES[m.Frame], bodies=(m.BodyPose("r0", 0.0, 0.0, 7.0, True),))
    with pytest.raises(ValueError, match=r"\$\.bodies\[0\]\[3\]"):
        m.checked(lost)
    with pytest.raises(ValueError, match=r"\$\.robot_id"):
        m.checked(replaced(EXAMPLES[m.Odometry], robot_id="a b"))
    with pytest.raises(ValueError, match=r"\$\.seq"):
        m.checked(replaced(EXAMPLES[m.Odometry], seq=-1))
    listed = replaced(EXAMPLES[m.Roster], order=["r0", "r1"])
    back = m.checked(listed)
    assert back.order == ("r0", "r1") and type(back.order) is tuple
    for msg in EXAMPLES.values():
        assert m.checked(msg) == msg


# --- sizes and list lengths ---------------------------------------------------------------------


def test_oversized_payloads_are_rejected_before_decoding() -> None:
    good = EXAMPLES[m.Odometry].encode()
    assert m.Odometry.decode(good, max_bytes=len(good)) == EXAMPLES[m.Odometry]
    assert m.decode_any(good, max_bytes=len(good)) == EXAMPLES[m.Odometry]
    for decode in (m.Odometry.decode, m.decode_any):
        with pytest.raises(m.DecodeError, match=f"{len(good)} bytes exceeds the {len(good) - 1}-"):
            decode(good, max_bytes=len(good) - 1)
    # garbage of the limit's size is refused for its size, not parsed
    junk = b"\xc1" * (m.MAX_MESSAGE_BYTES + 1)
    for decode in (m.Frame.decode, m.decode_any):
        with pytest.raises(m.DecodeError, match=f"exceeds the {m.MAX_MESSAGE_BYTES}-byte limit"):
            decode(junk)


def test_encode_refuses_what_receivers_would_reject() -> None:
    huge = replaced(
        EXAMPLES[m.PathMessage],
        segments=(replaced(SEGMENT, knots=(0.5,) * m.MAX_SAMPLES),) * 12,
    )
    with pytest.raises(ValueError, match="MAX_MESSAGE_BYTES"):
        huge.encode()


def test_too_long_lists_and_texts_are_rejected() -> None:
    frame = raw(EXAMPLES[m.Frame])
    bodies = [[r, 0.0, 0.0, 0.0, True] for r in _ids(m.MAX_ROBOTS + 1)]
    rejects(m.Frame, frame | {"bodies": bodies}, "$.bodies")
    refs = raw(EXAMPLES[m.References])
    many_refs = [[r, *refs["refs"][0][1:]] for r in _ids(m.MAX_ROBOTS + 1)]
    rejects(m.References, refs | {"refs": many_refs}, "$.refs")
    roster = raw(EXAMPLES[m.Roster])
    too_many = list(_ids(m.MAX_ROBOTS + 1))
    states = dict.fromkeys(too_many, "lost")
    rejects(m.Roster, roster | {"order": too_many, "states": states}, "$.order")
    rejects(m.Roster, roster | {"states": states}, "$.states")
    status = raw(EXAMPLES[m.CoordinatorStatus])
    rejects(m.CoordinatorStatus, status | {"order": too_many}, "$.order")
    path = raw(EXAMPLES[m.PathMessage])
    rejects(
        m.PathMessage, path | {"samples_xy": [[0.0, 0.0]] * (m.MAX_SAMPLES + 1)}, "$.samples_xy"
    )
    rejects(
        m.PathMessage,
        path | {"segments": [path["segments"][0]] * (m.MAX_SEGMENTS + 1)},
        "$.segments",
    )
    long_knots = _set(path, ("segments", 0, "knots"), [0.0] * (m.MAX_SAMPLES + 1))
    rejects(m.PathMessage, long_knots, "$.segments[0].knots")
    fault = raw(EXAMPLES[m.FaultEvent])
    rejects(m.FaultEvent, fault | {"detail": "x" * (m.MAX_TEXT_CHARS + 1)}, "$.detail")
    rejects(m.FaultEvent, fault | {"detail": "é" * (m.MAX_TEXT_CHARS + 1)}, "$.detail")


def test_huge_container_headers_are_rejected() -> None:
    headers = [
        b"\xdd\xff\xff\xff\xff",  # array32 claiming 2**32 - 1 items
        b"\xdf\xff\xff\xff\xff",  # map32
        b"\xdb\xff\xff\xff\xff",  # str32
        b"\xc6\xff\xff\xff\xff",  # bin32
        b"\xc9\xff\xff\xff\xff\x01",  # ext32
    ]
    for data in headers:
        for decode in (m.Frame.decode, m.decode_any):
            with pytest.raises(m.DecodeError, match=r"truncated|Expected `object`"):
                decode(data)
    body = raw(EXAMPLES[m.Frame])
    data = pack(body)[:-1]
    claim = pack(body | {"bodies": []})[:-1] + b"\xdd\xff\xff\xff\xff"
    for bad in (data, claim):
        with pytest.raises(m.DecodeError):
            m.decode_any(bad)


# --- decode rejects, and nothing but DecodeError escapes --------------------------------------


def test_not_bytes_or_not_a_map() -> None:
    good = EXAMPLES[m.Odometry].encode()
    assert m.decode_any(bytearray(good)) == EXAMPLES[m.Odometry]
    assert m.decode_any(memoryview(good)) == EXAMPLES[m.Odometry]
    assert m.Odometry.decode(bytearray(good)) == EXAMPLES[m.Odometry]
    for wrong in [good.decode("latin-1"), None, list(good), 5]:
        for decode in (m.decode_any, m.Odometry.decode):
            with pytest.raises(m.DecodeError, match="expected bytes"):
                decode(wrong)  # type: ignore[arg-type]
    for doc in [[1, 2], 1, "frame", None, 1.5, True]:
        for decode in (m.decode_any, m.Frame.decode):
            with pytest.raises(m.DecodeError, match="Expected `object`"):
                decode(pack(doc))
    for data in [b"", b"\xc1", b"\x81\xc1", good + b"\xc0", good[:-1]]:
        for decode in (m.decode_any, m.Odometry.decode):
            with pytest.raises(m.DecodeError, match=r"truncated|malformed|got `unknown`"):
                decode(data)
    bad_utf8 = pack(raw(EXAMPLES[m.FaultEvent])).replace(b"\xa1x", b"\xa1\xff")
    with pytest.raises(m.DecodeError, match="UTF-8"):
        m.decode_any(bad_utf8)


def test_decode_any_dispatches_on_the_type_tag() -> None:
    for cls, msg in EXAMPLES.items():
        back = m.decode_any(msg.encode())
        assert type(back) is cls and back == msg
    body = raw(EXAMPLES[m.Odometry])
    with pytest.raises(m.DecodeError, match="missing required field `t`"):
        m.decode_any(pack({k: v for k, v in body.items() if k != "t"}))
    rejects(m.Odometry, body | {"t": "pose"}, "$.t")  # a type of schema 1: gone
    rejects(m.Odometry, body | {"t": "tick"}, "$.t")
    # the tag may come anywhere in the map
    moved = {k: v for k, v in body.items() if k != "t"} | {"t": "odometry"}
    assert list(moved)[-1] == "t"
    assert m.decode_any(pack(moved)) == EXAMPLES[m.Odometry]


@pytest.mark.parametrize("cls", list(EXAMPLES), ids=lambda c: c.__name__)
def test_deep_nesting_is_rejected_by_each_type(cls: type[m.Message]) -> None:
    for depth in (3, 200, 100_000):
        deep_map = b"\x81\xa1a" * depth + b"\xc0"
        deep_list = b"\x81\xa1a" + b"\x91" * depth + b"\xc0"
        for data in (deep_map, deep_list):
            with pytest.raises(m.DecodeError):
                cls.decode(data)
        for name in field_names(cls):
            nested = b"\x82\xa1t" + pack(cls.TAG) + pack(name) + b"\x91" * depth + b"\xc0"
            with pytest.raises(m.DecodeError):
                cls.decode(nested)


def test_deep_nesting_before_the_tag_is_a_decode_error_for_decode_any() -> None:
    for data in (b"\x81\xa1a" * 100_000 + b"\xc0", b"\x81\xa1a" + b"\x91" * 100_000 + b"\xc0"):
        with pytest.raises(m.DecodeError):
            m.decode_any(data)


@FAST
@given(data=st.binary(max_size=400))
def test_random_bytes(data: bytes) -> None:
    decode_or_reject(data)


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=12)
    | st.binary(max_size=4)
    | st.sampled_from(["leader", "tracking", "turn", "r0", "", "frame", "odometry", 2]),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
    ),
    max_leaves=24,
)


@FAST
@given(doc=msgpack_values)
def test_random_documents(doc: object) -> None:
    decode_or_reject(pack(doc))


@FAST
@given(msg=any_message, data=st.data())
def test_one_field_replaced_by_anything(msg: m.Message, data: st.DataObject) -> None:
    body = raw(msg)
    paths = [p for p, _ in _fields(mi.type_info(type(msg)), body, ()) if p]
    path = data.draw(st.sampled_from(paths + [("t",), ("v",)]))
    decode_or_reject(pack(_set(body, path, data.draw(msgpack_values))))


@FAST
@given(
    msg=any_message,
    extra=st.dictionaries(st.text(max_size=4) | st.binary(max_size=1), msgpack_values),
)
def test_extra_keys_of_any_kind(msg: m.Message, extra: dict[Any, Any]) -> None:
    body = raw(msg)
    if decode_or_reject(pack(body | extra)) is not None:
        assert set(extra) <= set(body)  # accepted only when nothing new was added


@FAST
@given(msg=any_message, data=st.data())
def test_corrupted_bytes(msg: m.Message, data: st.DataObject) -> None:
    encoded = bytearray(msg.encode())
    for _ in range(data.draw(st.integers(1, 4))):
        encoded[data.draw(st.integers(0, len(encoded) - 1))] = data.draw(st.integers(0, 255))
    decode_or_reject(bytes(encoded))


@settings(deadline=None, max_examples=25)
@given(msg=any_message)
def test_every_truncation_is_rejected(msg: m.Message) -> None:
    data = msg.encode()
    for n in range(len(data)):
        for decode in (m.decode_any, type(msg).decode):
            with pytest.raises(m.DecodeError):
                decode(data[:n])
    with pytest.raises(m.DecodeError, match="trailing"):
        m.decode_any(data + b"\xc0")


def test_fuzz_helpers_are_not_vacuous() -> None:
    # decode_or_reject accepts a valid message and its checks fail on a wrong one
    assert decode_or_reject(EXAMPLES[m.Frame].encode()) == EXAMPLES[m.Frame]
    assert decode_or_reject(b"\xc1") is None
    with pytest.raises(pytest.fail.Exception):
        rejects(m.Odometry, raw(EXAMPLES[m.Odometry]), "$.x_m")
    with pytest.raises(AssertionError):
        rejects(m.Odometry, raw(EXAMPLES[m.Odometry]) | {"x_m": 1e5}, "$.y_m")
    paths = [p for p, _ in _fields(mi.type_info(m.References), raw(EXAMPLES[m.References]), ())]
    assert ("refs", 0, 10, 3) in paths and ("refs", 0, 2) in paths
    assert list(_leaves({"a": [1, (2.0, {"b": "c"})]})) == [1, 2.0, "c"]
