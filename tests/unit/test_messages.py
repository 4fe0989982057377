"""Wire schemas: round trips, wire layout, and decode rejecting garbage with DecodeError only."""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conga import messages as m
from conga.keys import ID_PATTERN

FAST = settings(deadline=None, max_examples=60, suppress_health_check=[HealthCheck.too_slow])

# --- strategies of valid messages -------------------------------------------------------------

ids = st.from_regex(ID_PATTERN, fullmatch=True)
counts = st.integers(0, 2**63 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False)
reals = finite | st.integers(-(10**9), 10**9)  # ints are accepted in float fields
non_negative = st.floats(min_value=0.0, allow_infinity=False) | st.integers(0, 10**9)
text = st.text(max_size=40)
common: dict[str, Any] = {"seq": counts, "stamp_ns": counts}
segment_values = (
    text
    | st.integers(-(2**63), 2**63 - 1)
    | finite
    | st.lists(reals, max_size=5)
    | st.lists(st.lists(reals, max_size=3), max_size=4)
)
segments = st.lists(st.dictionaries(st.text(max_size=8), segment_values, max_size=6), max_size=4)
samples = st.lists(st.tuples(reals, reals), max_size=12)


@st.composite
def teleop_commands(draw: st.DrawFn) -> m.TeleopCommand:
    kind = draw(st.sampled_from(m.TeleopKind))
    value = {
        m.TeleopKind.TURN: reals,
        m.TeleopKind.SPEED: non_negative,
    }.get(kind, st.just(0.0))
    return m.TeleopCommand(
        seq=draw(counts), stamp_ns=draw(counts), kind=kind, value=draw(value), source=draw(ids)
    )


@st.composite
def path_messages(draw: st.DrawFn) -> m.PathMessage:
    s0, s1 = sorted([draw(finite), draw(finite)])
    return m.PathMessage(
        seq=draw(counts),
        stamp_ns=draw(counts),
        path_id=draw(counts),
        s_start_m=s0,
        s_end_m=s1,
        segments=draw(segments),
        samples_xy=draw(samples),
    )


@st.composite
def rosters(draw: st.DrawFn) -> m.Roster:
    order = draw(st.lists(ids, unique=True, max_size=6))
    return m.Roster(
        seq=draw(counts),
        stamp_ns=draw(counts),
        order=order,
        leader=order[0] if order else "",
        states=draw(st.dictionaries(ids, st.sampled_from(m.RobotState), max_size=6)),
        spacing_m=draw(st.floats(min_value=1e-6, max_value=1e6)),
        speed_mps=draw(st.floats(min_value=0.0, max_value=1e3)),
    )


STRATEGIES: dict[type[m.Message], st.SearchStrategy[Any]] = {
    m.Pose: st.builds(
        m.Pose,
        robot_id=ids,
        x_m=reals,
        y_m=reals,
        theta_rad=reals,
        tick=counts,
        sent_wall_ns=counts,
        **common,
    ),
    m.Odometry: st.builds(
        m.Odometry,
        robot_id=ids,
        x_m=reals,
        y_m=reals,
        theta_rad=reals,
        v_mps=reals,
        omega_radps=reals,
        tick=counts,
        **common,
    ),
    m.Reference: st.builds(
        m.Reference,
        robot_id=ids,
        tick=counts,
        s_m=reals,
        x_m=reals,
        y_m=reals,
        theta_rad=reals,
        u_mps=reals,
        omega_radps=reals,
        kappa_per_m=reals,
        index=counts,
        role=st.sampled_from(m.Role) | st.sampled_from([r.value for r in m.Role]),
        pose_sent_wall_ns=counts,
        **common,
    ),
    m.VelocityCommand: st.builds(
        m.VelocityCommand,
        robot_id=ids,
        tick=counts,
        u_mps=reals,
        omega_radps=reals,
        pose_sent_wall_ns=counts,
        status=st.sampled_from(m.Status),
        **common,
    ),
    m.TeleopCommand: teleop_commands(),
    m.PathMessage: path_messages(),
    m.Roster: rosters(),
    m.Tick: st.builds(m.Tick, tick=counts, dt_ns=st.integers(1, 2**63 - 1), **common),
    m.AgentStatus: st.builds(
        m.AgentStatus,
        robot_id=ids,
        kind=ids,
        status=st.sampled_from(m.Status),
        last_s_m=reals,
        pose_age_ms=non_negative,
        reference_age_ms=non_negative,
        **common,
    ),
    m.FaultEvent: st.builds(
        m.FaultEvent, kind=ids, robot_id=st.just("") | ids, detail=text, **common
    ),
}
any_message = st.one_of(*STRATEGIES.values())

# One fixed valid example per type, for the exhaustive per-field tests.
EXAMPLES: dict[type[m.Message], m.Message] = {
    m.Pose: m.Pose(
        seq=1, stamp_ns=2, robot_id="r0", x_m=1.0, y_m=-2.0, theta_rad=0.5, tick=7, sent_wall_ns=9
    ),
    m.Odometry: m.Odometry(
        seq=1,
        stamp_ns=2,
        robot_id="r0",
        x_m=1.0,
        y_m=2.0,
        theta_rad=0.1,
        v_mps=0.2,
        omega_radps=-0.3,
        tick=3,
    ),
    m.Reference: m.Reference(
        seq=1,
        stamp_ns=2,
        robot_id="r1",
        tick=3,
        s_m=4.0,
        x_m=1.0,
        y_m=2.0,
        theta_rad=0.3,
        u_mps=0.2,
        omega_radps=0.1,
        kappa_per_m=0.5,
        index=1,
        role=m.Role.FOLLOWER,
        pose_sent_wall_ns=11,
    ),
    m.VelocityCommand: m.VelocityCommand(
        seq=1,
        stamp_ns=2,
        robot_id="r1",
        tick=3,
        u_mps=0.2,
        omega_radps=0.1,
        pose_sent_wall_ns=11,
        status=m.Status.TRACKING,
    ),
    m.TeleopCommand: m.TeleopCommand(seq=1, stamp_ns=2, kind="turn", value=0.3, source="keyboard"),
    m.PathMessage: m.PathMessage(
        seq=1,
        stamp_ns=2,
        path_id=3,
        s_start_m=0.0,
        s_end_m=5.0,
        segments=[
            {"kind": "line", "k": 1, "knots": [0.0, 0.0, 1.0, 1.0], "coeffs": [[0, 0], [5, 0]]}
        ],
        samples_xy=[[0.0, 0.0], [5.0, 0.0]],
    ),
    m.Roster: m.Roster(
        seq=1,
        stamp_ns=2,
        order=["r0", "r1"],
        leader="r0",
        states={"r0": "leader", "r1": "follower", "r2": "lost"},
        spacing_m=0.6,
        speed_mps=0.18,
    ),
    m.Tick: m.Tick(seq=1, stamp_ns=2, tick=3, dt_ns=20_000_000),
    m.AgentStatus: m.AgentStatus(
        seq=1,
        stamp_ns=2,
        robot_id="r0",
        kind="turtlebot3",
        status="stale_pose",
        last_s_m=1.5,
        pose_age_ms=120.0,
        reference_age_ms=0.0,
    ),
    m.FaultEvent: m.FaultEvent(seq=1, stamp_ns=2, kind="drop_pose", robot_id="", detail=""),
}

# The wire contract: type tag and field names of every message (changing these needs a new version).
WIRE: dict[str, tuple[type[m.Message], set[str]]] = {
    "pose": (m.Pose, {"robot_id", "x_m", "y_m", "theta_rad", "tick", "sent_wall_ns"}),
    "odometry": (
        m.Odometry,
        {"robot_id", "x_m", "y_m", "theta_rad", "v_mps", "omega_radps", "tick"},
    ),
    "reference": (
        m.Reference,
        {"robot_id", "tick", "s_m", "x_m", "y_m", "theta_rad", "u_mps", "omega_radps"}
        | {"kappa_per_m", "index", "role", "pose_sent_wall_ns"},
    ),
    "velocity_command": (
        m.VelocityCommand,
        {"robot_id", "tick", "u_mps", "omega_radps", "pose_sent_wall_ns", "status"},
    ),
    "teleop_command": (m.TeleopCommand, {"kind", "value", "source"}),
    "path": (m.PathMessage, {"path_id", "s_start_m", "s_end_m", "segments", "samples_xy"}),
    "roster": (m.Roster, {"order", "leader", "states", "spacing_m", "speed_mps"}),
    "tick": (m.Tick, {"tick", "dt_ns"}),
    "agent_status": (
        m.AgentStatus,
        {"robot_id", "kind", "status", "last_s_m", "pose_age_ms", "reference_age_ms"},
    ),
    "fault_event": (m.FaultEvent, {"kind", "robot_id", "detail"}),
}


def raw(msg: m.Message) -> dict[str, Any]:
    out: dict[str, Any] = msgpack.unpackb(msg.encode())
    return out


def pack(obj: object) -> bytes:
    out: bytes = msgpack.packb(obj, use_bin_type=True)
    return out


def decode_or_reject(data: bytes) -> m.Message | None:
    """Decode with every entry point: only DecodeError may escape; what decodes must be valid."""
    try:
        msg = m.decode_any(data)
    except m.DecodeError:
        for cls in m.MESSAGE_TYPES.values():
            with pytest.raises(m.DecodeError):
                cls.decode(data)
        return None
    assert type(msg).decode(data) == msg
    assert m.decode_any(msg.encode()) == msg
    for cls in m.MESSAGE_TYPES.values():
        if cls is not type(msg):
            with pytest.raises(m.DecodeError):
                cls.decode(data)
    return msg


# --- round trips and layout ------------------------------------------------------------------


def test_every_type_is_registered_covered_and_matches_the_wire_contract() -> None:
    assert set(STRATEGIES) == set(EXAMPLES) == set(m.MESSAGE_TYPES.values())
    assert {tag: cls for tag, (cls, _) in WIRE.items()} == m.MESSAGE_TYPES
    for tag, (cls, names) in WIRE.items():
        assert tag == cls.TAG
        assert {f.name for f in dataclasses.fields(cls)} == names | {"seq", "stamp_ns"}
        assert set(raw(EXAMPLES[cls])) == names | {"seq", "stamp_ns", "v", "t"}
        assert raw(EXAMPLES[cls])["v"] == m.SCHEMA_VERSION == 1
        assert raw(EXAMPLES[cls])["t"] == tag


@FAST
@given(msg=any_message)
def test_round_trip(msg: m.Message) -> None:
    data = msg.encode()
    back = type(msg).decode(data)
    assert back == msg and type(back) is type(msg)
    assert m.decode_any(data) == msg
    assert back.encode() == data  # deterministic encoding
    for field in dataclasses.fields(msg):
        value = getattr(back, field.name)
        assert type(value) is type(getattr(msg, field.name))
        if isinstance(value, float):
            assert math.isfinite(value)


def test_normalisation_to_plain_immutable_values() -> None:
    pose = m.Pose(
        seq=np.int64(1),
        stamp_ns=2,
        robot_id="r0",
        x_m=1,
        y_m=np.float32(0.5),
        theta_rad=np.int64(-3),
        tick=0,
        sent_wall_ns=0,
    )
    assert (pose.x_m, pose.y_m, pose.theta_rad, pose.seq) == (1.0, 0.5, -3.0, 1)
    assert [type(v) for v in (pose.x_m, pose.y_m, pose.theta_rad, pose.seq)] == [
        float,
        float,
        float,
        int,
    ]
    with pytest.raises(dataclasses.FrozenInstanceError):
        pose.x_m = 2.0  # type: ignore[misc]

    order, states = ["r0", "r1"], {"r0": "leader", "r1": "follower"}
    roster = m.Roster(
        seq=0, stamp_ns=0, order=order, leader="r0", states=states, spacing_m=1, speed_mps=0
    )
    order.append("r2")
    states["r1"] = "lost"
    assert roster.order == ("r0", "r1")
    assert roster.states == {"r0": m.RobotState.LEADER, "r1": m.RobotState.FOLLOWER}
    assert roster.states["r0"] is m.RobotState.LEADER and roster.states["r0"] == "leader"
    assert roster.spacing_m == 1.0 and type(roster.spacing_m) is float

    xy = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.5]])
    path = dataclasses.replace(EXAMPLES[m.PathMessage], samples_xy=xy)
    assert path.samples_xy == ((0.0, 1.0), (2.0, 3.0), (4.0, 5.5))
    assert all(type(v) is float for row in path.samples_xy for v in row)
    assert path.segments[0]["coeffs"] == ((0.0, 0.0), (5.0, 0.0))
    assert path.segments[0]["k"] == 1 and type(path.segments[0]["k"]) is int

    status = m.AgentStatus.decode(EXAMPLES[m.AgentStatus].encode()).status
    assert status is m.Status.STALE_POSE


def test_ints_on_the_wire_become_floats_and_the_base_class_dispatches() -> None:
    body = raw(EXAMPLES[m.Pose]) | {"x_m": 3, "y_m": -(2**63)}
    pose = m.Pose.decode(pack(body))
    assert (pose.x_m, pose.y_m) == (3.0, -(2.0**63)) and type(pose.x_m) is float
    assert m.Message.decode(pack(body)) == pose
    single = msgpack.packb(body, use_single_float=True)
    assert m.Pose.decode(single).theta_rad == pytest.approx(0.5)
    with pytest.raises(TypeError, match="not a registered message type"):
        m.Message(seq=0, stamp_ns=0)


def test_limits_at_the_edge_still_round_trip() -> None:
    big = m.PathMessage(
        seq=2**63 - 1,
        stamp_ns=2**63 - 1,
        path_id=0,
        s_start_m=-1e300,
        s_end_m=1e300,
        segments=[{"i": i, "c": [[1.5, 2.5]] * 2} for i in range(m.MAX_SEGMENTS)],
        samples_xy=np.zeros((m.MAX_SAMPLES, 2)),
    )
    data = big.encode()
    assert m.MAX_MESSAGE_BYTES // 2 < len(data) <= m.MAX_MESSAGE_BYTES
    assert m.PathMessage.decode(data) == big
    ids_ = [f"r{i}" for i in range(m.MAX_ROBOTS)]
    roster = m.Roster(
        seq=0,
        stamp_ns=0,
        order=ids_,
        leader="r0",
        states=dict.fromkeys(ids_, "joining"),
        spacing_m=1,
        speed_mps=1e300,
    )
    assert m.Roster.decode(roster.encode()) == roster
    longest = m.FaultEvent(seq=0, stamp_ns=0, kind="k", robot_id="", detail="é" * 512)
    assert m.FaultEvent.decode(longest.encode()) == longest


# --- decode rejects, and nothing but DecodeError escapes --------------------------------------


@FAST
@given(data=st.binary(max_size=300))
def test_random_bytes(data: bytes) -> None:
    decode_or_reject(data)


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=12)
    | st.binary(max_size=4)
    | st.sampled_from(["leader", "tracking", "turn", "r0", ""]),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4)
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
    name = data.draw(st.sampled_from(sorted(body)))
    body[name] = data.draw(msgpack_values)
    decode_or_reject(pack(body))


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
        with pytest.raises(m.DecodeError):
            m.decode_any(data[:n])
        with pytest.raises(m.DecodeError):
            type(msg).decode(data[:n])
    with pytest.raises(m.DecodeError, match="msgpack"):
        m.decode_any(data + b"\xc0")


EXT = msgpack.ExtType(1, b"")  # a zero-length ext passes the unpacker limits


def _bad_values(value: object) -> list[object]:
    """Values of the wrong kind for a field currently holding ``value`` (NaN/inf for floats)."""
    anything_wrong: list[object] = [None, True, False, b"x", {"r0": None}, [None], EXT]
    if isinstance(value, bool):
        raise AssertionError("no bool fields")
    if isinstance(value, int):
        return [*anything_wrong, 1.0, 1.5, "1", -1, 2**63, -(2**63)]
    if isinstance(value, float):
        return [*anything_wrong, math.nan, math.inf, -math.inf, "1.0", [1.0]]
    if isinstance(value, str):
        return [*anything_wrong, 1, 1.0, ["r0"], "x" * 2000, "bad id!" if value else "%"]
    return [*anything_wrong, 1, 1.5, "r0"]


def expect_rejected(build: Any, match: str, label: str) -> None:
    try:
        build()
    except ValueError as exc:  # DecodeError is a ValueError too
        assert re.search(match, str(exc)), f"{label}: wrong error {exc}"
    else:
        pytest.fail(f"{label}: accepted")


@pytest.mark.parametrize("cls", list(EXAMPLES), ids=lambda c: c.__name__)
def test_wrong_typed_and_non_finite_fields(cls: type[m.Message]) -> None:
    example = EXAMPLES[cls]
    checked = 0
    for field in dataclasses.fields(cls):
        for bad in _bad_values(getattr(example, field.name)):
            if field.name == "detail" and isinstance(bad, str) and len(bad) < 2000:
                continue  # any short str is a valid detail
            label = f"{cls.__name__}.{field.name} = {bad!r:.40}"
            data = pack(raw(example) | {field.name: bad})
            with pytest.raises(m.DecodeError):
                cls.decode(data)
            with pytest.raises(m.DecodeError):
                m.decode_any(data)
            change = {field.name: bad}
            expect_rejected(
                lambda change=change: dataclasses.replace(example, **change),
                re.escape(f"{cls.__name__}.{field.name}: "),
                label,
            )
            checked += 1
    assert checked >= 10 * len(dataclasses.fields(cls))


@pytest.mark.parametrize("cls", list(EXAMPLES), ids=lambda c: c.__name__)
def test_missing_unknown_and_header_fields(cls: type[m.Message]) -> None:
    body = raw(EXAMPLES[cls])
    for name in body:
        partial = {k: v for k, v in body.items() if k != name}
        with pytest.raises(m.DecodeError, match=r"missing|version|type tag"):
            cls.decode(pack(partial))
    with pytest.raises(m.DecodeError, match=r"unknown fields \['extra'\]"):
        cls.decode(pack(body | {"extra": 1}))
    with pytest.raises(m.DecodeError, match="unknown fields"):
        m.decode_any(pack(body | {"": 0}))
    with pytest.raises(m.DecodeError, match="unknown fields"):
        m.decode_any(pack(body | {b"": 0, "zz": 1}))  # str and bytes keys do not sort together
    for version in [0, 2, -1, True, 1.0, "1", None, [1]]:
        with pytest.raises(m.DecodeError, match="schema version"):
            m.decode_any(pack(body | {"v": version}))
    for tag in ["nope", "", 1, None, True, [cls.TAG], cls.TAG.upper()]:
        with pytest.raises(m.DecodeError, match="type tag"):
            m.decode_any(pack(body | {"t": tag}))
    for other in m.MESSAGE_TYPES.values():
        if other is not cls:
            with pytest.raises(m.DecodeError, match=f"expected type tag '{other.TAG}'"):
                other.decode(EXAMPLES[cls].encode())
            with pytest.raises(m.DecodeError, match=r"missing|unknown"):
                m.decode_any(pack(body | {"t": other.TAG}))


def test_bool_is_not_an_int() -> None:
    for cls, name in [(m.Tick, "seq"), (m.Tick, "stamp_ns"), (m.Tick, "tick"), (m.Tick, "dt_ns")]:
        with pytest.raises(m.DecodeError, match=rf"{cls.__name__}\.{name}: expected an int"):
            cls.decode(pack(raw(EXAMPLES[cls]) | {name: True}))
    with pytest.raises(m.DecodeError, match=r"Pose\.x_m: expected a float"):
        m.Pose.decode(pack(raw(EXAMPLES[m.Pose]) | {"x_m": False}))


def test_not_bytes_or_not_a_map() -> None:
    good = EXAMPLES[m.Tick].encode()
    assert m.decode_any(bytearray(good)) == EXAMPLES[m.Tick]
    for wrong in [good.decode("latin-1"), None, memoryview(good), list(good), 5]:
        with pytest.raises(m.DecodeError, match="expected bytes"):
            m.decode_any(wrong)  # type: ignore[arg-type]
    for doc in [[1, 2], 1, "pose", None, 1.5]:
        with pytest.raises(m.DecodeError, match="top level must be a map"):
            m.decode_any(pack(doc))
    for data in [b"", b"\xc1", b"\x81\x01\x02", b"\x81\xc3\x01", b"\x81\x90\x01", b"\x81\x80\x01"]:
        with pytest.raises(m.DecodeError, match="msgpack"):
            m.decode_any(data)


def test_oversized_payload_is_rejected_before_unpacking(monkeypatch: pytest.MonkeyPatch) -> None:
    body = raw(EXAMPLES[m.FaultEvent]) | {"detail": "x" * m.MAX_MESSAGE_BYTES}
    data = pack(body)

    def must_not_unpack(*args: object, **kwargs: object) -> object:
        raise AssertionError("unpacked an oversized message")

    good = EXAMPLES[m.Pose].encode()
    assert m.Pose.decode(good, max_bytes=len(good)) == EXAMPLES[m.Pose]
    monkeypatch.setattr(m.msgpack, "unpackb", must_not_unpack)
    with pytest.raises(m.DecodeError, match=f"exceeds the {m.MAX_MESSAGE_BYTES}-byte limit"):
        m.decode_any(data)
    with pytest.raises(m.DecodeError, match="exceeds"):
        m.Pose.decode(good, max_bytes=len(good) - 1)


def test_encode_refuses_what_receivers_would_reject() -> None:
    huge = dataclasses.replace(
        EXAMPLES[m.PathMessage], segments=[{"note": "x" * 1000}] * 1100, samples_xy=[]
    )
    with pytest.raises(ValueError, match="MAX_MESSAGE_BYTES"):
        huge.encode()


@pytest.mark.parametrize("depth", [3, 200, 100_000])
def test_deep_nesting(depth: int) -> None:
    for data in [b"\x91" * depth + b"\xc0", b"\x81\xa1a" * depth + b"\xc0"]:
        with pytest.raises(m.DecodeError):
            m.decode_any(data)
    nested: object = 1.0
    for _ in range(min(depth, 400)):
        nested = [nested]
    body = raw(EXAMPLES[m.PathMessage]) | {"segments": [{"c": nested}]}
    with pytest.raises(m.DecodeError, match=r"PathMessage\.segments"):
        m.PathMessage.decode(pack(body))
    deep_map: object = {}
    for _ in range(min(depth, 400)):
        deep_map = {"a": deep_map}
    with pytest.raises(m.DecodeError):
        m.decode_any(pack(raw(EXAMPLES[m.Roster]) | {"states": deep_map}))


def test_huge_lists_maps_and_strings() -> None:
    headers = [
        b"\xdd\xff\xff\xff\xff",  # array32 claiming 2**32 - 1 items
        b"\xdf\xff\xff\xff\xff",  # map32
        b"\xdb\xff\xff\xff\xff",  # str32
        b"\xc6\xff\xff\xff\xff",  # bin32
        b"\xc9\xff\xff\xff\xff\x01",  # ext32
    ]
    for data in headers:
        with pytest.raises(m.DecodeError, match="msgpack"):
            m.decode_any(data)
    example = raw(EXAMPLES[m.PathMessage])
    for field, value in [
        ("samples_xy", [[0.0, 0.0]] * (m.MAX_SAMPLES + 1)),
        ("segments", [{}] * (m.MAX_SEGMENTS + 1)),
    ]:
        with pytest.raises(m.DecodeError):
            m.PathMessage.decode(pack(example | {field: value}))
        with pytest.raises(ValueError, match=f"PathMessage.{field}: more than"):
            dataclasses.replace(EXAMPLES[m.PathMessage], **{field: value})
    too_many = [f"r{i}" for i in range(m.MAX_ROBOTS + 1)]
    with pytest.raises(ValueError, match=r"Roster\.order: more than"):
        dataclasses.replace(EXAMPLES[m.Roster], order=too_many, leader="r0")
    with pytest.raises(m.DecodeError):
        m.Roster.decode(pack(raw(EXAMPLES[m.Roster]) | {"order": too_many, "leader": "r0"}))


def test_unpacker_limits_stop_big_containers_before_they_are_built() -> None:
    path = raw(EXAMPLES[m.PathMessage])
    with pytest.raises(m.DecodeError, match="exceeds max_array_len"):
        m.decode_any(pack(path | {"samples_xy": [None] * (m.MAX_SAMPLES + 1)}))
    roster = raw(EXAMPLES[m.Roster])
    states = {f"r{i}": None for i in range(m.MAX_ROBOTS + 1)}
    with pytest.raises(m.DecodeError, match="exceeds max_map_len"):
        m.decode_any(pack(roster | {"states": states}))
    fault = raw(EXAMPLES[m.FaultEvent])
    with pytest.raises(m.DecodeError, match="exceeds max_str_len"):
        m.decode_any(pack(fault | {"detail": "x" * (m.MAX_TEXT_BYTES + 1)}))


# --- semantic rules: construction raises ValueError naming the field --------------------------

INVALID = [
    (m.Pose, {"robot_id": "a/b"}, "robot_id"),
    (m.Pose, {"robot_id": ""}, "robot_id"),
    (m.Pose, {"robot_id": "r" * 33}, "robot_id"),
    (m.Pose, {"tick": -1}, "tick"),
    (m.Pose, {"sent_wall_ns": 2**63}, "sent_wall_ns"),
    (m.Pose, {"x_m": 10**400}, "x_m"),
    (m.Reference, {"role": "boss"}, "role"),
    (m.Reference, {"role": "Leader"}, "role"),
    (m.Reference, {"index": -1}, "index"),
    (m.VelocityCommand, {"status": "running"}, "status"),
    (m.TeleopCommand, {"kind": "speed", "value": -0.1}, "value"),
    (m.TeleopCommand, {"kind": "stop", "value": 1.0}, "value"),
    (m.TeleopCommand, {"kind": "estop", "value": -1.0}, "value"),
    (m.TeleopCommand, {"kind": "jump"}, "kind"),
    (m.TeleopCommand, {"value": math.nan}, "value"),
    (m.TeleopCommand, {"source": ""}, "source"),
    (m.PathMessage, {"s_end_m": -1.0}, "s_end_m"),
    (m.PathMessage, {"samples_xy": [[1.0]]}, "samples_xy"),
    (m.PathMessage, {"samples_xy": [[1.0, 2.0, 3.0]]}, "samples_xy"),
    (m.PathMessage, {"samples_xy": [[1.0, math.inf]]}, "samples_xy"),
    (m.PathMessage, {"samples_xy": np.zeros((2, 3))}, "samples_xy"),
    (m.PathMessage, {"samples_xy": "xy"}, "samples_xy"),
    (m.PathMessage, {"segments": [[1.0]]}, "segments"),
    (m.PathMessage, {"segments": [{1: 1.0}]}, "segments"),
    (m.PathMessage, {"segments": [{"k": True}]}, "segments"),
    (m.PathMessage, {"segments": [{"k": None}]}, "segments"),
    (m.PathMessage, {"segments": [{"k": math.nan}]}, "segments"),
    (m.PathMessage, {"segments": [{"k": 2**63}]}, "segments"),
    (m.PathMessage, {"segments": [{"k": [1.0, "a"]}]}, "segments"),
    (m.PathMessage, {"segments": [{"k": [[1.0, math.inf]]}]}, "segments"),
    (m.PathMessage, {"segments": [{"k": [[[1.0]]]}]}, "segments"),
    (m.PathMessage, {"segments": [{"k": {"a": 1.0}}]}, "segments"),
    (m.PathMessage, {"segments": [{str(i): 0 for i in range(65)}]}, "segments"),
    (m.Roster, {"leader": "r1"}, "leader"),
    (m.Roster, {"leader": ""}, "leader"),
    (m.Roster, {"order": [], "leader": "r0"}, "leader"),
    (m.Roster, {"order": ["r0", "r0"]}, "order"),
    (m.Roster, {"order": ["r0", "bad id"]}, "order"),
    (m.Roster, {"states": {"r0": "dead"}}, "states"),
    (m.Roster, {"states": {"bad id": "lost"}}, "states"),
    (m.Roster, {"spacing_m": 0.0}, "spacing_m"),
    (m.Roster, {"spacing_m": -0.5}, "spacing_m"),
    (m.Tick, {"dt_ns": 0}, "dt_ns"),
    (m.AgentStatus, {"pose_age_ms": -1.0}, "pose_age_ms"),
    (m.AgentStatus, {"reference_age_ms": -1e-9}, "reference_age_ms"),
    (m.AgentStatus, {"kind": ""}, "kind"),
    (m.AgentStatus, {"status": "estopped"}, "status"),
    (m.FaultEvent, {"kind": ""}, "kind"),
    (m.FaultEvent, {"robot_id": "bad id"}, "robot_id"),
    (m.FaultEvent, {"detail": "x" * (m.MAX_TEXT_BYTES + 1)}, "detail"),
    (m.FaultEvent, {"detail": "é" * (m.MAX_TEXT_BYTES // 2 + 1)}, "detail"),
    (m.FaultEvent, {"detail": "\ud800"}, "detail"),
]


@pytest.mark.parametrize(("cls", "change", "field"), INVALID)
def test_invalid_messages_cannot_be_built_or_decoded(
    cls: type[m.Message], change: dict[str, Any], field: str
) -> None:
    with pytest.raises(ValueError, match=re.escape(f"{cls.__name__}.{field}:")):
        dataclasses.replace(EXAMPLES[cls], **change)
    try:
        data = pack(raw(EXAMPLES[cls]) | change)
    except (TypeError, ValueError, OverflowError):
        return  # not representable on the wire at all (numpy array, lone surrogate, 10**400)
    with pytest.raises(m.DecodeError):
        cls.decode(data)


VALID = [
    (m.TeleopCommand, {"kind": "turn", "value": -3.0}),
    (m.TeleopCommand, {"kind": "speed", "value": 0}),
    (m.TeleopCommand, {"kind": "release", "value": 0.0}),
    (m.Roster, {"order": [], "leader": "", "states": {}}),
    (m.Roster, {"order": ["r1"], "leader": "r1"}),
    (m.FaultEvent, {"robot_id": "r3", "detail": "dropped 5 poses: ok?"}),
    (m.PathMessage, {"s_start_m": 5.0, "segments": [], "samples_xy": []}),
    (m.PathMessage, {"segments": [{"": "", "mixed": [1.0, [2.0, 3]], "neg": -(2**63)}]}),
    (m.Tick, {"tick": 0, "dt_ns": 1}),
    (m.Pose, {"robot_id": "A-z_9" * 6 + "ab", "theta_rad": -1e300}),
]


@pytest.mark.parametrize(("cls", "change"), VALID)
def test_edge_values_are_accepted(cls: type[m.Message], change: dict[str, Any]) -> None:
    msg = dataclasses.replace(EXAMPLES[cls], **change)
    assert cls.decode(msg.encode()) == msg
    assert cls.decode(pack(raw(EXAMPLES[cls]) | change)) == msg


@pytest.mark.parametrize(
    ("samples", "message"),
    [
        ([[0.0, 1.0], [2.0, math.nan], [4.0, 5.0]], r"samples_xy: \[1\]: \[1\]: must be finite"),
        ([[0.0, 1.0], [math.inf, -math.inf]], r"samples_xy: \[1\]: \[0\]: must be finite"),
        ([[0.0, 1.0], [2.0]], r"samples_xy: \[1\]: expected \[x, y\]"),
        ([[0.0, 1.0]] * (m.MAX_SAMPLES + 1), "more than"),
    ],
)
def test_long_float_lists_are_checked_as_strictly_as_short_ones(
    samples: list[list[float]], message: str
) -> None:
    # plain lists of finite floats take a fast path (a path is thousands of numbers); anything
    # else falls back to the checked path, which names the bad item
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(EXAMPLES[m.PathMessage], samples_xy=samples)


def test_the_fast_path_takes_huge_finite_values_and_checks_segment_lists_too() -> None:
    huge = [[1e308, 1e308], [1e308, -1e308]]  # sums overflow; the values are finite
    assert dataclasses.replace(EXAMPLES[m.PathMessage], samples_xy=huge).samples_xy == (
        (1e308, 1e308),
        (1e308, -1e308),
    )
    seg = {"knots": [0.0, 1.0, math.nan]}
    with pytest.raises(ValueError, match=r"segments: \[0\]: \['knots'\]: \[2\]: must be finite"):
        dataclasses.replace(EXAMPLES[m.PathMessage], segments=[seg])
