"""Every wire schema of Robot Conga: typed msgspec structs encoded as msgpack maps.

An encoded message is the map ``{"t": <TAG>, "v": SCHEMA_VERSION, <field>: <value>, ...}``. Every
message carries ``seq`` (per-publisher counter) and ``stamp_ns``: nanoseconds of the clock the
message's data was measured on. That clock is the localisation's: simulation time under mocap_sim,
the localisation host's UNIX time on a real site; services never compare it with their own wall
clock (they use ``wall_ns`` fields, or arrival times, for that).

Validation happens on decode, from the annotations: types, ids, enum values, list lengths, and
physical plausibility (every number finite and within bounds: positions within
:data:`MAX_POSITION_M`, headings within ±π, speeds within a few times the fastest robot kind's
limit). ``decode`` of any bytes returns a valid message or raises :class:`DecodeError` naming the
field. Constructing a message in Python does not validate (senders are this project's code);
:func:`checked` does, for tests and for values that came from elsewhere.

Order and freshness: each stream has a source (a ``source`` id, or the publisher's robot or
role), an ``epoch`` (a number the publisher picks anew every time it starts, so a restarted source
is told apart from a replay) and a counter (``frame``, ``seq``); :mod:`conga.freshness` keeps them.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Annotated, Any, ClassVar, Literal, Self, TypeVar

import msgspec

from conga.keys import ID_PATTERN
from conga.kinds import MAX_SPEED_MPS, MAX_TURN_RATE_RADPS

SCHEMA_VERSION: Literal[2] = 2
MAX_MESSAGE_BYTES = 1 << 20
MAX_TEXT_CHARS = 1024
"""Longest free text (a fault event's detail)."""
MAX_ROBOTS = 256
MAX_SEGMENTS = 4096
MAX_SAMPLES = 20_000
"""Longest list anywhere in a message (display samples, spline knots)."""
MAX_POSITION_M = 10_000.0
"""No site is larger: a position beyond this is not a measurement."""
MAX_ARC_M = 1.0e7
MAX_CURVATURE_PER_M = 1000.0
MAX_AGE_MS = 1.0e12
MAX_INT = 2**63 - 1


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


Id = Annotated[str, msgspec.Meta(pattern=rf"\A{ID_PATTERN}\Z")]
OptionalId = Annotated[str, msgspec.Meta(pattern=r"\A[A-Za-z0-9_-]{0,32}\Z")]
Text = Annotated[str, msgspec.Meta(max_length=MAX_TEXT_CHARS)]
Count = Annotated[int, msgspec.Meta(ge=0, le=MAX_INT)]
Position = Annotated[float, msgspec.Meta(ge=-MAX_POSITION_M, le=MAX_POSITION_M)]
Angle = Annotated[float, msgspec.Meta(ge=-math.pi, le=math.pi)]
Speed = Annotated[float, msgspec.Meta(ge=-MAX_SPEED_MPS, le=MAX_SPEED_MPS)]
ForwardSpeed = Annotated[float, msgspec.Meta(ge=0.0, le=MAX_SPEED_MPS)]
TurnRate = Annotated[float, msgspec.Meta(ge=-MAX_TURN_RATE_RADPS, le=MAX_TURN_RATE_RADPS)]
ArcLength = Annotated[float, msgspec.Meta(ge=-MAX_ARC_M, le=MAX_ARC_M)]
Curvature = Annotated[float, msgspec.Meta(ge=-MAX_CURVATURE_PER_M, le=MAX_CURVATURE_PER_M)]
Spacing = Annotated[float, msgspec.Meta(gt=0.0, le=100.0)]
AgeMs = Annotated[float, msgspec.Meta(ge=0.0, le=MAX_AGE_MS)]
SignedMs = Annotated[float, msgspec.Meta(ge=-MAX_AGE_MS, le=MAX_AGE_MS)]
Real = Annotated[float, msgspec.Meta(ge=-MAX_ARC_M, le=MAX_ARC_M)]


class Message(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True, tag_field="t"):
    """Base of every message: the schema version, ``seq`` and ``stamp_ns``; encode and decode."""

    TAG: ClassVar[str] = ""
    v: Literal[2] = SCHEMA_VERSION
    seq: Count
    stamp_ns: Count

    def encode(self) -> bytes:
        data = _ENCODER.encode(self)
        if len(data) > MAX_MESSAGE_BYTES:
            raise ValueError(
                f"{type(self).__name__} encodes to {len(data)} bytes > MAX_MESSAGE_BYTES "
                f"({MAX_MESSAGE_BYTES}); receivers would reject it"
            )
        return data

    @classmethod
    def decode(
        cls, data: bytes | bytearray | memoryview, *, max_bytes: int = MAX_MESSAGE_BYTES
    ) -> Self:
        """Decode bytes that must hold a ``cls`` message; raise DecodeError otherwise."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise DecodeError(f"expected bytes, got {type(data).__name__}")
        if len(data) > max_bytes:
            raise DecodeError(f"message of {len(data)} bytes exceeds the {max_bytes}-byte limit")
        try:  # the header first (``v`` and ``t`` are required), then the tagged union
            _HEADER.decode(data)
            msg = _ANY.decode(data)
        except (msgspec.DecodeError, ValueError, TypeError, RecursionError) as exc:
            raise DecodeError(f"{cls.__name__}: {exc}") from None
        if not isinstance(msg, cls):
            raise DecodeError(
                f"{cls.__name__}: Invalid value {msg.TAG!r} - at `$.t` (a {type(msg).__name__}, "
                f"expected {cls.TAG!r})"
            )
        return msg


_ENCODER = msgspec.msgpack.Encoder()


class _Header(msgspec.Struct):
    """What every message must carry (a message without ``v`` is of no known schema)."""

    v: Literal[2]
    t: str


_HEADER = msgspec.msgpack.Decoder(_Header)


def _unique(ids: tuple[str, ...], what: str) -> None:
    if len(set(ids)) != len(ids):
        raise ValueError(f"{what}: duplicate robot ids in {list(ids)}")


class BodyPose(msgspec.Struct, frozen=True, array_like=True, forbid_unknown_fields=True):
    """One tracked robot in a frame; ``valid`` False: the system lost it in this frame (its
    coordinates are then meaningless, conventionally 0)."""

    robot_id: Id
    x_m: Position
    y_m: Position
    theta_rad: Angle
    valid: bool


class Frame(Message, frozen=True, tag="frame"):
    """One localisation frame: every tracked robot, measured at ``stamp_ns`` (the clock).

    ``source`` names the localisation system (``mocap_sim``, ``optitrack``...), ``epoch`` its
    current run (a restart picks a new one), ``frame`` the system's frame number. ``sent_ns`` is
    when the frame was published, on the same clock as ``stamp_ns`` (the difference is the
    localisation latency); ``wall_ns`` is the publishing host's wall clock (latency figures only).
    """

    source: Id
    epoch: Count
    frame: Count
    sent_ns: Count
    wall_ns: Count
    bodies: Annotated[tuple[BodyPose, ...], msgspec.Meta(max_length=MAX_ROBOTS)]

    def __post_init__(self) -> None:
        _unique(tuple(b.robot_id for b in self.bodies), "Frame.bodies")
        if self.sent_ns < self.stamp_ns:
            raise ValueError(f"Frame.sent_ns {self.sent_ns} is before stamp_ns {self.stamp_ns}")

    def body(self, robot_id: str) -> BodyPose | None:
        for b in self.bodies:
            if b.robot_id == robot_id:
                return b
        return None


class RobotRef(msgspec.Struct, frozen=True, array_like=True, forbid_unknown_fields=True):
    """One robot's reference state (a virtual unicycle on the path) and the pose it came from."""

    robot_id: Id
    index: Annotated[int, msgspec.Meta(ge=0, lt=MAX_ROBOTS)]
    role: Role
    s_m: ArcLength
    x_m: Position
    y_m: Position
    theta_rad: Angle
    u_mps: Speed
    omega_radps: TurnRate
    kappa_per_m: Curvature
    measured: BodyPose
    """The robot's pose in the frame these references were computed from (as measured)."""


class References(Message, frozen=True, tag="references"):
    """Coordinator -> agents, one per frame: the whole line's references and its state.

    ``stamp_ns`` is the frame's stamp; ``frame_source`` / ``frame_epoch`` / ``frame`` name the frame;
    ``frame_sent_ns`` and ``frame_wall_ns`` are copied from it. ``epoch`` is the coordinator's.
    """

    epoch: Count
    frame_source: Id
    frame_epoch: Count
    frame: Count
    frame_sent_ns: Count
    frame_wall_ns: Count
    path_id: Count
    v_cmd_mps: ForwardSpeed
    v_line_mps: ForwardSpeed
    estop: bool
    refs: Annotated[tuple[RobotRef, ...], msgspec.Meta(max_length=MAX_ROBOTS)]

    def __post_init__(self) -> None:
        _unique(tuple(r.robot_id for r in self.refs), "References.refs")

    def of(self, robot_id: str) -> RobotRef | None:
        for r in self.refs:
            if r.robot_id == robot_id:
                return r
        return None


class VelocityCommand(Message, frozen=True, tag="velocity_command"):
    """Agent -> simulated base: the body twist computed from frame ``frame`` (``stamp_ns`` is that
    frame's stamp). ``frame_wall_ns`` 0: carries no latency sample (a watchdog or exit stop)."""

    robot_id: Id
    epoch: Count
    frame_source: OptionalId
    frame_epoch: Count
    frame: Count
    u_mps: Speed
    omega_radps: TurnRate
    frame_wall_ns: Count
    status: Status


class Odometry(Message, frozen=True, tag="odometry"):
    """A base's integrated odometry pose (its own odom frame) and measured body twist, measured at
    ``stamp_ns`` (the localisation's clock in simulation; the robot's clock on a real one)."""

    robot_id: Id
    epoch: Count
    x_m: Position
    y_m: Position
    theta_rad: Angle
    v_mps: Speed
    omega_radps: TurnRate


class TeleopCommand(Message, frozen=True, tag="teleop_command"):
    """Operator command; ``value`` is radians (+left, within ±π) for turn, m/s >= 0 for speed, else
    0.0. ``source`` is one teleop process (a new id every start: its epoch)."""

    kind: TeleopKind
    value: Annotated[float, msgspec.Meta(ge=-MAX_SPEED_MPS, le=MAX_SPEED_MPS)]
    source: Id

    def __post_init__(self) -> None:
        if self.kind is TeleopKind.SPEED and self.value < 0.0:
            raise ValueError(f"TeleopCommand.value: speed must be >= 0, got {self.value!r}")
        if self.kind is TeleopKind.TURN and not -math.pi < self.value < math.pi:
            raise ValueError(f"TeleopCommand.value: turn must be within ±π, got {self.value!r}")
        if self.kind not in (TeleopKind.SPEED, TeleopKind.TURN) and self.value != 0.0:
            raise ValueError(
                f"TeleopCommand.value: must be 0.0 for {self.kind}, got {self.value!r}"
            )


class Segment(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One path segment (a B-spline piece), as :meth:`conga.path.Segment.to_dict` describes it."""

    kind: Id
    k: Annotated[int, msgspec.Meta(ge=1, le=5)]
    periodic: bool
    knots: Annotated[tuple[ArcLength, ...], msgspec.Meta(max_length=MAX_SAMPLES)]
    coeffs: Annotated[tuple[tuple[Position, Position], ...], msgspec.Meta(max_length=MAX_SAMPLES)]
    u_lo: ArcLength
    u_hi: ArcLength
    s0_m: ArcLength
    length_m: Annotated[float, msgspec.Meta(ge=0.0, le=MAX_ARC_M)]

    def to_dict(self) -> dict[str, Any]:
        return msgspec.structs.asdict(self)


class PathMessage(Message, frozen=True, tag="path"):
    """The shared path: its segments (to rebuild it exactly) and a display polyline."""

    epoch: Count
    path_id: Count
    s_start_m: ArcLength
    s_end_m: ArcLength
    segments: Annotated[tuple[Segment, ...], msgspec.Meta(max_length=MAX_SEGMENTS)]
    samples_xy: Annotated[
        tuple[tuple[Position, Position], ...], msgspec.Meta(max_length=MAX_SAMPLES)
    ]

    def __post_init__(self) -> None:
        if self.s_end_m < self.s_start_m:
            raise ValueError(
                f"PathMessage.s_end_m: {self.s_end_m!r} < s_start_m {self.s_start_m!r}"
            )


class Roster(Message, frozen=True, tag="roster"):
    """Line order (live robots, leader first) and the state of every known robot."""

    epoch: Count
    order: Annotated[tuple[Id, ...], msgspec.Meta(max_length=MAX_ROBOTS)]
    leader: OptionalId
    states: Annotated[dict[Id, RobotState], msgspec.Meta(max_length=MAX_ROBOTS)]
    spacing_m: Spacing
    speed_mps: ForwardSpeed
    """The operator's commanded V_cmd (what a restarted coordinator resumes at; the leader's
    reference may be slower while the line waits for a gap to close)."""

    def __post_init__(self) -> None:
        _unique(self.order, "Roster.order")
        expected = self.order[0] if self.order else ""
        if self.leader != expected:
            raise ValueError(f"Roster.leader: must be {expected!r} (order[0]), got {self.leader!r}")
        missing = [rid for rid in self.order if rid not in self.states]
        if missing:
            raise ValueError(f"Roster.states: no state for robots in the order: {missing}")


class AgentStatus(Message, frozen=True, tag="agent_status"):
    """Agent heartbeat and state (a few Hz), used to rebuild the roster and for operators."""

    robot_id: Id
    epoch: Count
    kind: Id
    driver: Id
    status: Status
    last_s_m: ArcLength
    pose_age_ms: AgeMs
    reference_age_ms: AgeMs
    watchdog_stops: Count
    """How many times the wall-clock watchdog has stopped the robot (inputs went stale)."""


class CoordinatorStatus(Message, frozen=True, tag="coordinator_status"):
    """The coordinator's state for operators and tools (~10 Hz of frame time): the clock, the
    line, and how well the coordinator keeps up with the frames.

    ``stamp_ns`` is the newest frame's stamp (the fleet's clock) and ``origin_ns`` the first
    one's; ``clock_lag_ms`` is how far the frame clock has fallen behind the coordinator's wall
    clock since the first frame (grows when the fleet runs slower than real time).
    """

    epoch: Count
    frame_source: OptionalId
    frame_epoch: Count
    frame: Count
    origin_ns: Count
    frames: Count
    late_frames: Count
    """Frames whose references went out later than one frame period after the frame arrived."""
    compute_p50_ms: AgeMs
    compute_p99_ms: AgeMs
    clock_lag_ms: SignedMs
    order: Annotated[tuple[Id, ...], msgspec.Meta(max_length=MAX_ROBOTS)]
    v_cmd_mps: ForwardSpeed
    v_line_mps: ForwardSpeed
    estop: bool
    stopped: bool


class FaultEvent(Message, frozen=True, tag="fault_event"):
    """An injected fault, for the recording; ``robot_id`` is "" when no robot is involved."""

    kind: Id
    robot_id: OptionalId
    detail: Text


MESSAGE_TYPES: dict[str, type[Message]] = {
    str(cls.__struct_config__.tag): cls
    for cls in (
        Frame,
        References,
        VelocityCommand,
        Odometry,
        TeleopCommand,
        PathMessage,
        Roster,
        AgentStatus,
        CoordinatorStatus,
        FaultEvent,
    )
}
for _tag, _cls in MESSAGE_TYPES.items():
    _cls.TAG = _tag
_ANY = msgspec.msgpack.Decoder(
    Frame
    | References
    | VelocityCommand
    | Odometry
    | TeleopCommand
    | PathMessage
    | Roster
    | AgentStatus
    | CoordinatorStatus
    | FaultEvent
)


def decode_any(data: bytes, *, max_bytes: int = MAX_MESSAGE_BYTES) -> Message:
    """Decode a message of any registered type, dispatching on its type tag."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise DecodeError(f"expected bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise DecodeError(f"message of {len(data)} bytes exceeds the {max_bytes}-byte limit")
    try:
        _HEADER.decode(data)
        msg: Message = _ANY.decode(data)
    except (msgspec.DecodeError, ValueError, TypeError, RecursionError) as exc:
        raise DecodeError(str(exc)) from None
    return msg


M = TypeVar("M", bound=Message)


def checked(msg: M) -> M:
    """``msg`` validated as a receiver would (ValueError naming the field if it is not valid)."""
    try:
        return type(msg).decode(msg.encode())
    except DecodeError as exc:
        raise ValueError(str(exc)) from None
