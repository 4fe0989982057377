"""Every wire schema of Robot Conga: frozen dataclasses encoded as msgpack maps.

An encoded message is the map ``{"v": SCHEMA_VERSION, "t": <TAG>, <field>: <value>, ...}``. Every
message carries ``seq`` (per-publisher counter) and ``stamp_ns`` (nanoseconds of the clock it was
measured on: simulation time in this project).

Validation is table-driven: each field's annotation is an ``Annotated`` alias whose metadata is
its checker, and ``__post_init__`` runs them all, so a message that exists is valid. A checker also
normalises: ints become floats in float fields, sequences become tuples, mappings become dict
copies, enum strings become :class:`~enum.StrEnum` members. Constructing an invalid message raises
ValueError naming the field; ``decode`` of any bytes returns a valid message or raises
:class:`DecodeError`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import numbers
import reprlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from enum import StrEnum
from typing import Annotated, Any, ClassVar, Self, get_type_hints

import msgpack

from conga.keys import ID_PATTERN, is_valid_id

SCHEMA_VERSION = 1
MAX_MESSAGE_BYTES = 1 << 20
MAX_TEXT_BYTES = 1024
"""Longest str anywhere in a message, in UTF-8 bytes."""
MAX_ROBOTS = 256
MAX_SEGMENTS = 4096
MAX_SEGMENT_KEYS = 64
MAX_SAMPLES = 20_000
"""Longest list anywhere in a message (samples_xy rows, segment value lists)."""
_COUNT_END = 2**63
_INT64_MIN = -(2**63)

# Unpacking limits match the constructor limits, so every valid message decodes.
_UNPACK_OPTIONS: dict[str, Any] = {
    "raw": False,
    "strict_map_key": True,
    "use_list": False,
    "max_str_len": MAX_TEXT_BYTES,
    "max_bin_len": 0,
    "max_ext_len": 0,
    "max_array_len": MAX_SAMPLES,
    "max_map_len": MAX_ROBOTS,
}
_UNPACK_ERRORS = (ValueError, TypeError, OverflowError, RecursionError, msgpack.UnpackException)


class DecodeError(ValueError):
    """Bytes that are not a valid message of the expected type."""


class Status(StrEnum):
    """What a robot agent is doing (VelocityCommand.status, AgentStatus.status)."""

    TRACKING = "tracking"
    STALE_POSE = "stale_pose"
    STALE_REFERENCE = "stale_reference"
    ESTOP = "estop"
    STOPPED = "stopped"


class Role(StrEnum):
    LEADER = "leader"
    FOLLOWER = "follower"
    HOLD = "hold"


class TeleopKind(StrEnum):
    TURN = "turn"
    SPEED = "speed"
    STOP = "stop"
    RESUME = "resume"
    ESTOP = "estop"
    RELEASE = "release"


class RobotState(StrEnum):
    LEADER = "leader"
    FOLLOWER = "follower"
    LOST = "lost"
    JOINING = "joining"
    HOLD = "hold"


Checker = Callable[[Any], Any]


def _show(value: object) -> str:
    return f"{type(value).__name__} {reprlib.repr(value)}"


def _count(value: object) -> int:
    if type(value) is int and 0 <= value < _COUNT_END:
        return value  # the common case, without the ABC checks (hot: every message field)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ValueError(f"expected an int, got {_show(value)}")
    if not 0 <= int(value) < _COUNT_END:
        raise ValueError(f"must be in [0, 2**63), got {int(value)}")
    return int(value)


def _positive_count(value: object) -> int:
    if (count := _count(value)) == 0:
        raise ValueError("must be > 0, got 0")
    return count


def _real(value: object) -> float:
    if type(value) is float and math.isfinite(value):
        return value  # the common case, without the ABC checks (hot: every message field)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"expected a float, got {_show(value)}")
    try:
        result = float(value)
    except OverflowError:
        result = math.inf
    if not math.isfinite(result):
        raise ValueError(f"must be finite, got {_show(value)}")
    return result


def _non_negative(value: object) -> float:
    if (result := _real(value)) < 0.0:
        raise ValueError(f"must be >= 0, got {result!r}")
    return result


def _positive(value: object) -> float:
    if (result := _real(value)) <= 0.0:
        raise ValueError(f"must be > 0, got {result!r}")
    return result


def _text(value: object) -> str:
    if not isinstance(value, str):
        raise ValueError(f"expected a str, got {_show(value)}")
    try:
        size = len(value.encode("utf-8"))
    except UnicodeEncodeError:
        raise ValueError(f"not encodable as UTF-8: {_show(value)}") from None
    if size > MAX_TEXT_BYTES:
        raise ValueError(f"longer than {MAX_TEXT_BYTES} UTF-8 bytes: {_show(value)}")
    return str(value)


_SEEN_IDS: set[str] = set()  # ids already matched (a fleet has a handful; bounded below)
_SEEN_IDS_MAX = 4096


def _id(value: object) -> str:
    if type(value) is str and value in _SEEN_IDS:
        return value
    if not is_valid_id(value):
        raise ValueError(f"expected an id matching {ID_PATTERN}, got {_show(value)}")
    if type(value) is str and len(_SEEN_IDS) < _SEEN_IDS_MAX:
        _SEEN_IDS.add(value)
    return str(value)


def _optional_id(value: object) -> str:
    return "" if isinstance(value, str) and value == "" else _id(value)


def _enum(kind: type[StrEnum]) -> Checker:
    def check(value: object) -> StrEnum:
        if isinstance(value, str) and value in kind._value2member_map_:
            return kind(value)
        raise ValueError(f"expected one of {[m.value for m in kind]}, got {_show(value)}")

    return check


def _items(value: object, limit: int) -> tuple[Any, ...]:
    """The items of a list-like value (list, tuple, numpy array...), at most ``limit`` of them."""
    if isinstance(value, str | bytes | bytearray | Mapping | set | frozenset) or not isinstance(
        value, Iterable
    ):
        raise ValueError(f"expected a list, got {_show(value)}")
    try:
        items = tuple(itertools.islice(value, limit + 1))
    except TypeError as exc:  # e.g. a 0-d numpy array
        raise ValueError(f"expected a list, got {_show(value)}") from exc
    if len(items) > limit:
        raise ValueError(f"more than {limit} items")
    return items


def _each(check: Checker, items: Iterable[Any]) -> tuple[Any, ...]:
    out = []
    for i, item in enumerate(items):
        try:
            out.append(check(item))
        except ValueError as exc:
            raise ValueError(f"[{i}]: {exc}") from None
    return tuple(out)


def _id_list(value: object) -> tuple[str, ...]:
    return _each(_id, _items(value, MAX_ROBOTS))


def _states(value: object) -> dict[str, RobotState]:
    if not isinstance(value, Mapping):
        raise ValueError(f"expected a map, got {_show(value)}")
    if len(value) > MAX_ROBOTS:
        raise ValueError(f"more than {MAX_ROBOTS} entries")
    check_state = _enum(RobotState)
    out = {}
    for key, state in value.items():
        try:
            out[_id(key)] = check_state(state)
        except ValueError as exc:
            raise ValueError(f"[{key!r}]: {exc}") from None
    return out


def _xy(value: object) -> tuple[float, float]:
    row = _each(_real, _items(value, 2))
    if len(row) != 2:
        raise ValueError(f"expected [x, y], got {len(row)} values")
    return row[0], row[1]


def _samples(value: object) -> tuple[tuple[float, float], ...]:
    fast = _plain_pairs(value)
    return fast if fast is not None else _each(_xy, _items(value, MAX_SAMPLES))


def _float_or_floats(value: object) -> float | tuple[float, ...]:
    if isinstance(value, numbers.Real):
        return _real(value)
    fast = _plain_floats(value)
    return fast if fast is not None else _each(_real, _items(value, MAX_SAMPLES))


# Fast paths for the long lists of a path (thousands of numbers, validated by every agent on every
# path message): plain lists of finite floats pass in one sweep; anything else (ints, numpy
# scalars, a bad value) takes the checked path, which names what is wrong.


def _plain_floats(value: object) -> tuple[float, ...] | None:
    if not isinstance(value, list | tuple) or len(value) > MAX_SAMPLES:
        return None
    items = tuple(value)
    # sum() propagates inf and nan (and may overflow: then the checked path decides)
    if all(type(v) is float for v in items) and math.isfinite(sum(items)):
        return items
    return None


def _plain_pairs(value: object) -> tuple[tuple[float, float], ...] | None:
    if not isinstance(value, list | tuple) or len(value) > MAX_SAMPLES:
        return None
    out: list[tuple[float, float]] = []
    for p in value:
        if not isinstance(p, list | tuple) or len(p) != 2:
            return None
        x, y = p
        if type(x) is not float or type(y) is not float:
            return None
        out.append((x, y))
    total = sum(x + y for x, y in out)
    return tuple(out) if math.isfinite(total) else None


def _segment_value(value: object) -> str | int | float | tuple[float | tuple[float, ...], ...]:
    """A str, an int64, a finite float, or a list of floats / of lists of floats."""
    if isinstance(value, str):
        return _text(value)
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        if not _INT64_MIN <= int(value) < _COUNT_END:
            raise ValueError(f"int out of int64 range: {int(value)}")
        return int(value)
    if isinstance(value, numbers.Real) and not isinstance(value, bool):
        return _real(value)
    return _each(_float_or_floats, _items(value, MAX_SAMPLES))


def _segment(value: object) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise ValueError(f"expected a map, got {_show(value)}")
    if len(value) > MAX_SEGMENT_KEYS:
        raise ValueError(f"more than {MAX_SEGMENT_KEYS} keys")
    out = {}
    for key, item in value.items():
        try:
            out[_text(key)] = _segment_value(item)
        except ValueError as exc:
            raise ValueError(f"[{key!r}]: {exc}") from None
    return out


def _segments(value: object) -> tuple[dict[str, Any], ...]:
    return _each(_segment, _items(value, MAX_SEGMENTS))


Id = Annotated[str, _id]
OptionalId = Annotated[str, _optional_id]
Text = Annotated[str, _text]
Count = Annotated[int, _count]
PositiveCount = Annotated[int, _positive_count]
Real = Annotated[float, _real]
NonNegative = Annotated[float, _non_negative]
Positive = Annotated[float, _positive]
SegmentValue = str | int | float | Sequence[float | Sequence[float]]


_SPECS: dict[type, tuple[tuple[str, Checker], ...]] = {}


def _spec(cls: type[Message]) -> tuple[tuple[str, Checker], ...]:
    """(field name, checker) for every field of ``cls``, from its ``Annotated`` hints."""
    if (cached := _SPECS.get(cls)) is not None:
        return cached
    hints = get_type_hints(cls, include_extras=True)
    spec = []
    for field in dataclasses.fields(cls):
        checkers = [m for m in getattr(hints[field.name], "__metadata__", ()) if callable(m)]
        if len(checkers) != 1:
            raise TypeError(f"{cls.__name__}.{field.name} needs exactly one checker")
        spec.append((field.name, checkers[0]))
    _SPECS[cls] = tuple(spec)
    return _SPECS[cls]


@dataclasses.dataclass(frozen=True, kw_only=True)
class Message:
    """Base of every message: the common fields, validation, encode and decode."""

    TAG: ClassVar[str] = ""
    seq: Count
    stamp_ns: Count

    def __post_init__(self) -> None:
        cls = type(self)
        if MESSAGE_TYPES.get(cls.TAG) is not cls:
            raise TypeError(f"{cls.__name__} is not a registered message type")
        for name, check in _spec(cls):
            try:
                value = check(getattr(self, name))
            except ValueError as exc:
                raise ValueError(f"{cls.__name__}.{name}: {exc}") from None
            object.__setattr__(self, name, value)
        self._check()

    def _check(self) -> None:
        """Cross-field rules; raise ValueError naming the field."""

    def encode(self) -> bytes:
        body: dict[str, Any] = {"v": SCHEMA_VERSION, "t": self.TAG}
        for name, _ in _spec(type(self)):
            body[name] = getattr(self, name)
        data: bytes = msgpack.packb(body, use_bin_type=True)
        if len(data) > MAX_MESSAGE_BYTES:
            raise ValueError(
                f"{type(self).__name__} encodes to {len(data)} bytes > MAX_MESSAGE_BYTES "
                f"({MAX_MESSAGE_BYTES}); receivers would reject it"
            )
        return data

    @classmethod
    def decode(cls, data: bytes, *, max_bytes: int = MAX_MESSAGE_BYTES) -> Self:
        """Decode bytes that must hold a ``cls`` message; raise DecodeError otherwise."""
        obj = _unpack(data, max_bytes)
        tag = obj.get("t")
        if cls.TAG and tag != cls.TAG:
            raise DecodeError(f"expected type tag {cls.TAG!r}, got {_show(tag)}")
        target = MESSAGE_TYPES[tag] if isinstance(tag, str) and tag in MESSAGE_TYPES else None
        if target is None:
            raise DecodeError(f"unknown type tag {_show(tag)}")
        names = {name for name, _ in _spec(target)}
        given = obj.keys() - {"v", "t"}
        if missing := names - given:
            raise DecodeError(f"{target.__name__}: missing fields {sorted(missing)}")
        if unknown := given - names:
            raise DecodeError(f"{target.__name__}: unknown fields {sorted(unknown, key=repr)}")
        try:
            message = target(**{name: obj[name] for name in names})
        except ValueError as exc:
            raise DecodeError(str(exc)) from exc
        assert isinstance(message, cls)  # target is cls, or any registered type for Message
        return message


def _unpack(data: object, max_bytes: int) -> dict[str, Any]:
    if not isinstance(data, bytes | bytearray):
        raise DecodeError(f"expected bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise DecodeError(f"message of {len(data)} bytes exceeds the {max_bytes}-byte limit")
    try:
        obj = msgpack.unpackb(data, **_UNPACK_OPTIONS)
    except _UNPACK_ERRORS as exc:
        raise DecodeError(f"not a valid msgpack document: {exc}") from exc
    if not isinstance(obj, dict):
        raise DecodeError(f"top level must be a map, got {type(obj).__name__}")
    version = obj.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise DecodeError(f"schema version must be {SCHEMA_VERSION}, got {_show(version)}")
    return obj


def decode_any(data: bytes, *, max_bytes: int = MAX_MESSAGE_BYTES) -> Message:
    """Decode a message of any registered type, dispatching on its type tag."""
    return Message.decode(data, max_bytes=max_bytes)


@dataclasses.dataclass(frozen=True, kw_only=True)
class Pose(Message):
    """Mocap / UWB measurement of one robot (also simulated ground truth, on its own key)."""

    TAG: ClassVar[str] = "pose"
    robot_id: Id
    x_m: Real
    y_m: Real
    theta_rad: Real
    tick: Count
    sent_wall_ns: Count


@dataclasses.dataclass(frozen=True, kw_only=True)
class Odometry(Message):
    """Integrated wheel-odometry pose (odom frame) and measured body twist."""

    TAG: ClassVar[str] = "odometry"
    robot_id: Id
    x_m: Real
    y_m: Real
    theta_rad: Real
    v_mps: Real
    omega_radps: Real
    tick: Count


@dataclasses.dataclass(frozen=True, kw_only=True)
class Reference(Message):
    """Coordinator -> agent: one robot's reference state, computed from the pose at ``tick``."""

    TAG: ClassVar[str] = "reference"
    robot_id: Id
    tick: Count
    s_m: Real
    x_m: Real
    y_m: Real
    theta_rad: Real
    u_mps: Real
    omega_radps: Real
    kappa_per_m: Real
    index: Count
    role: Annotated[Role, _enum(Role)]
    pose_sent_wall_ns: Count


@dataclasses.dataclass(frozen=True, kw_only=True)
class VelocityCommand(Message):
    """Agent -> actuator: body twist computed from the pose at ``tick``."""

    TAG: ClassVar[str] = "velocity_command"
    robot_id: Id
    tick: Count
    u_mps: Real
    omega_radps: Real
    pose_sent_wall_ns: Count
    status: Annotated[Status, _enum(Status)]


@dataclasses.dataclass(frozen=True, kw_only=True)
class TeleopCommand(Message):
    """Operator command; ``value`` is radians (+left) for turn, m/s >= 0 for speed, else 0.0."""

    TAG: ClassVar[str] = "teleop_command"
    kind: Annotated[TeleopKind, _enum(TeleopKind)]
    value: Real
    source: Id

    def _check(self) -> None:
        if self.kind is TeleopKind.SPEED and self.value < 0.0:
            raise ValueError(f"TeleopCommand.value: speed must be >= 0, got {self.value!r}")
        if self.kind not in (TeleopKind.SPEED, TeleopKind.TURN) and self.value != 0.0:
            raise ValueError(
                f"TeleopCommand.value: must be 0.0 for {self.kind}, got {self.value!r}"
            )


@dataclasses.dataclass(frozen=True, kw_only=True)
class PathMessage(Message):
    """The shared path: serialised segments (to rebuild it) and a display polyline."""

    TAG: ClassVar[str] = "path"
    path_id: Count
    s_start_m: Real
    s_end_m: Real
    segments: Annotated[Sequence[dict[str, SegmentValue]], _segments]
    samples_xy: Annotated[Sequence[Sequence[float]], _samples]

    def _check(self) -> None:
        if self.s_end_m < self.s_start_m:
            raise ValueError(
                f"PathMessage.s_end_m: {self.s_end_m!r} < s_start_m {self.s_start_m!r}"
            )


@dataclasses.dataclass(frozen=True, kw_only=True)
class Roster(Message):
    """Line order (live robots, leader first) and the state of every known robot."""

    TAG: ClassVar[str] = "roster"
    order: Annotated[Sequence[str], _id_list]
    leader: OptionalId
    states: Annotated[Mapping[str, RobotState], _states]
    spacing_m: Positive
    speed_mps: NonNegative
    """The operator's commanded V_cmd (what a restarted coordinator resumes at; the leader's
    reference may be slower while the line waits for a gap to close)."""

    def _check(self) -> None:
        if len(set(self.order)) != len(self.order):
            raise ValueError(f"Roster.order: duplicate robot ids in {list(self.order)}")
        expected = self.order[0] if self.order else ""
        if self.leader != expected:
            raise ValueError(f"Roster.leader: must be {expected!r} (order[0]), got {self.leader!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Tick(Message):
    """Lockstep clock: tick ``tick`` starts; ticks are ``dt_ns`` apart."""

    TAG: ClassVar[str] = "tick"
    tick: Count
    dt_ns: PositiveCount


@dataclasses.dataclass(frozen=True, kw_only=True)
class AgentStatus(Message):
    """Agent heartbeat and state (~10 Hz), used to rebuild the roster."""

    TAG: ClassVar[str] = "agent_status"
    robot_id: Id
    kind: Id
    status: Annotated[Status, _enum(Status)]
    last_s_m: Real
    pose_age_ms: NonNegative
    reference_age_ms: NonNegative


@dataclasses.dataclass(frozen=True, kw_only=True)
class FaultEvent(Message):
    """An injected fault, for the recording; ``robot_id`` is "" when no robot is involved."""

    TAG: ClassVar[str] = "fault_event"
    kind: Id
    robot_id: OptionalId
    detail: Text


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.TAG: cls
    for cls in (
        Pose,
        Odometry,
        Reference,
        VelocityCommand,
        TeleopCommand,
        PathMessage,
        Roster,
        Tick,
        AgentStatus,
        FaultEvent,
    )
}
