"""Input-log records: what a core was offered, in order, so a run can be fed through it again.

A service appends one record per call it makes into its core (the coordinator's
:class:`~conga.coordinator.CoordinatorCore`, an agent's :class:`~conga.agent.AgentCore`), with
the arguments exactly as given (the cores take their times as arguments, so the record holds
every input), and what the call returned where a replay is compared with it (the agent's
command, the coordinator's References). Feeding the same records to a core built with the same
settings gives the same results bit for bit; feeding them to one with other settings answers
"what would it have done" open-loop (:mod:`services.replay.open_loop`).

A log is a sequence of frames, each a 4-byte little-endian length and a msgpack array (a
msgspec tagged struct: the tag first); the first record is a :class:`Header`. Pure: bytes in,
records out (the file I/O is :mod:`services.common.input_log`). :func:`split` reads the
complete records of a buffer and says how many bytes of it were a torn tail (a crash mid-write
leaves a readable prefix).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from typing import Any, Literal

import msgspec

from conga.messages import BodyPose, Frame, Odometry, References, RobotRef, TeleopCommand

FORMAT_VERSION: Literal[1] = 1
MAX_RECORD_BYTES = 4 << 20
"""No record is longer (a Frame and its References are a few kB): a longer length is garbage."""
_LEN = struct.Struct("<I")

Role = Literal["coordinator", "agent"]


class InputLogError(ValueError):
    """Bytes that are not an input log of this version."""


class _Record(msgspec.Struct, frozen=True, array_like=True, forbid_unknown_fields=True):
    pass


class Header(_Record, frozen=True, tag="header"):
    """Who wrote the log, under which clock, with which settings (informative: a replay builds
    its cores from the run's scenario, and the agent's from ``settings``)."""

    version: int
    role: Role
    process: str
    clock: str
    robot_id: str = ""
    settings: dict[str, Any] = {}


# --- the agent core's calls ------------------------------------------------------------------


class AgentOdometry(_Record, frozen=True, tag="odom"):
    """``AgentCore.on_odometry(stamp_ns, (x, y, theta), epoch=epoch)``."""

    stamp_ns: int
    x_m: float
    y_m: float
    theta_rad: float
    epoch: int


class AgentTeleop(_Record, frozen=True, tag="teleop"):
    """``AgentCore.teleop(cmd)``."""

    cmd: TeleopCommand


class AgentFrame(_Record, frozen=True, tag="frame"):
    """``AgentCore.on_frame(...)`` with its arguments, the command and status it returned, and
    what the service finally sent (the driver's clipping, the realtime watchdog's override)."""

    stamp_ns: int
    measured: BodyPose | None
    reference: RobotRef | None
    reference_stamp_ns: int | None
    reference_frame: tuple[str, int, int] | None
    """The (source, epoch, frame) of the References ``reference`` came from."""
    coordinator_alive: bool
    u_mps: float
    omega_radps: float
    status: str
    sent_u_mps: float
    sent_omega_radps: float


# --- the coordinator core's calls ----------------------------------------------------------------


class CoreStart(_Record, frozen=True, tag="core"):
    """The coordinator's core was made: ``scenario`` (its line, at start-up), ``measured`` (a
    site's line from the robots' first measured ``poses``, replacing the placeholder; the agents'
    ``alive`` tokens then and the queued teleop are offered to it at ``now_s``), ``restored``
    (taken over from the agents' state: not replayable from the log)."""

    how: Literal["scenario", "measured", "restored"]
    epoch: int
    now_s: float = 0.0
    poses: dict[str, tuple[float, float, float]] = {}
    alive: dict[str, bool] = {}


class CoordinatorOdometry(_Record, frozen=True, tag="c_odom"):
    """``CoordinatorCore.on_odometry(odom)``."""

    odom: Odometry


class CoordinatorTeleop(_Record, frozen=True, tag="c_teleop"):
    """``CoordinatorCore.on_teleop(cmd, now_s=now_s)``."""

    now_s: float
    cmd: TeleopCommand


class CoordinatorAlive(_Record, frozen=True, tag="alive"):
    """``CoordinatorCore.on_alive(robot_id, alive)``."""

    robot_id: str
    alive: bool


class CoordinatorFrame(_Record, frozen=True, tag="c_frame"):
    """``CoordinatorCore.on_frame(frame)`` and the References it returned."""

    frame: Frame
    references: References


Record = (
    Header
    | AgentOdometry
    | AgentTeleop
    | AgentFrame
    | CoreStart
    | CoordinatorOdometry
    | CoordinatorTeleop
    | CoordinatorAlive
    | CoordinatorFrame
)

_ENCODER = msgspec.msgpack.Encoder()
_DECODER: msgspec.msgpack.Decoder[Record] = msgspec.msgpack.Decoder(Record)


def encode(records: Iterable[Record]) -> bytes:
    """The framed bytes of ``records`` (appendable to a log)."""
    out = bytearray()
    for record in records:
        payload = _ENCODER.encode(record)
        if len(payload) > MAX_RECORD_BYTES:
            raise InputLogError(f"a {type(record).__name__} record of {len(payload)} bytes")
        out += _LEN.pack(len(payload))
        out += payload
    return bytes(out)


def decode(payload: bytes | memoryview) -> Record:
    """One record's msgpack bytes (without the length prefix)."""
    try:
        return _DECODER.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise InputLogError(f"not an input-log record: {exc}") from None


def split(data: bytes) -> tuple[list[Record], int]:
    """The complete records of ``data`` and the length of its torn tail (0: none).

    A record cut short by the end of ``data`` is the tail of a log whose writer died; a
    complete record that does not decode is an error (InputLogError, naming its offset).
    """
    records: list[Record] = []
    view, at, end = memoryview(data), 0, len(data)
    while end - at >= _LEN.size:
        (n,) = _LEN.unpack_from(view, at)
        if n > MAX_RECORD_BYTES:
            raise InputLogError(f"record at byte {at}: length {n} > {MAX_RECORD_BYTES}")
        if end - at - _LEN.size < n:
            break
        try:
            records.append(decode(view[at + _LEN.size : at + _LEN.size + n]))
        except InputLogError as exc:
            raise InputLogError(f"record at byte {at}: {exc}") from None
        at += _LEN.size + n
    return records, end - at


def header_of(records: Sequence[Record]) -> Header:
    """The log's header (its first record), checked for this format's version."""
    first = records[0] if records else None
    if not isinstance(first, Header):
        raise InputLogError("the log does not start with a header record")
    if first.version != FORMAT_VERSION:
        raise InputLogError(
            f"input log format {first.version}; this version reads {FORMAT_VERSION}"
        )
    return first
