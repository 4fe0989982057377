"""Run events, written by one process and read back by the report: one module encodes and decodes
them all.

An :class:`Event` is a category (the Rerun entity ``events/<category>``) and a text. Events the
report reads carry a JSON object (``teleop``, ``roster``, ``obstacle``, ``fall``); the others are
plain text for people (``path``, ``status``, ``clock``, ``fault``). Encoders build the event; the
``parse_*`` functions return None for text that is not such an event, so a log with stray lines
still reads.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

TELEOP = "teleop"
ROSTER = "roster"
OBSTACLE = "obstacle"
PATH = "path"
STATUS = "status"
CLOCK = "clock"
FAULT = "fault"
FALL = "fall"
CATEGORIES = (TELEOP, ROSTER, OBSTACLE, PATH, STATUS, CLOCK, FAULT, FALL)

STEERING_KINDS = ("turn", "speed", "stop", "resume", "estop", "release")


@dataclass(frozen=True, kw_only=True)
class Event:
    """A text event for telemetry (``events/<category>``)."""

    category: str
    text: str

    def __post_init__(self) -> None:
        if self.category not in CATEGORIES:
            raise ValueError(f"unknown event category {self.category!r}; known: {CATEGORIES}")


@dataclass(frozen=True, kw_only=True)
class TeleopApplied:
    """A steering command as the coordinator applied it (``rejected``: why it was not)."""

    kind: str
    value: float
    source: str
    rejected: str | None = None


@dataclass(frozen=True, kw_only=True)
class RosterChange:
    """The line after a membership change."""

    order: tuple[str, ...]
    leader: str
    states: Mapping[str, str]
    reason: str
    robot: str = ""


@dataclass(frozen=True, kw_only=True)
class Fall:
    robot_id: str
    t_s: float


def _json(obj: Mapping[str, Any]) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def _load(text: str) -> dict[str, Any] | None:
    try:
        obj = json.loads(text)
    except (json.JSONDecodeError, TypeError):
        return None
    return obj if isinstance(obj, dict) else None


def teleop(applied: TeleopApplied) -> Event:
    body: dict[str, Any] = {"kind": applied.kind, "value": applied.value, "source": applied.source}
    if applied.rejected is not None:
        body["rejected"] = applied.rejected
    return Event(category=TELEOP, text=_json(body))


def parse_teleop(text: str) -> TeleopApplied | None:
    obj = _load(text)
    if obj is None or obj.get("kind") not in STEERING_KINDS:
        return None
    value = obj.get("value", 0.0)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    rejected = obj.get("rejected")
    return TeleopApplied(
        kind=str(obj["kind"]),
        value=float(value),
        source=str(obj.get("source", "")),
        rejected=None if rejected is None else str(rejected),
    )


def roster(change: RosterChange) -> Event:
    return Event(
        category=ROSTER,
        text=_json(
            {
                "order": list(change.order),
                "leader": change.leader,
                "states": {rid: str(state) for rid, state in change.states.items()},
                "reason": change.reason,
                "robot": change.robot,
            }
        ),
    )


def parse_roster(text: str) -> RosterChange | None:
    obj = _load(text)
    if obj is None or not isinstance(obj.get("order"), list):
        return None
    states = obj.get("states", {})
    if not isinstance(states, dict):
        return None
    order = tuple(str(r) for r in obj["order"])
    return RosterChange(
        order=order,
        leader=str(obj.get("leader", order[0] if order else "")),
        states={str(k): str(v) for k, v in states.items()},
        reason=str(obj.get("reason", "")),
        robot=str(obj.get("robot", "")),
    )


def obstacle(robot_id: str, x_m: float, y_m: float, action: str) -> Event:
    return Event(
        category=OBSTACLE, text=_json({"robot": robot_id, "x_m": x_m, "y_m": y_m, "action": action})
    )


def fall(robot_id: str, t_s: float) -> Event:
    """A walking robot fell over (a failure of the run: the report marks it)."""
    return Event(category=FALL, text=_json({"robot": robot_id, "t_s": t_s}))


def parse_fall(text: str) -> Fall | None:
    obj = _load(text)
    if obj is None or not isinstance(obj.get("robot"), str):
        return None
    t_s = obj.get("t_s")
    if isinstance(t_s, bool) or not isinstance(t_s, int | float):
        return None
    return Fall(robot_id=obj["robot"], t_s=float(t_s))


def text(category: str, message: str) -> Event:
    """A plain-text event for people (path, status, clock, fault)."""
    return Event(category=category, text=message)


def steering(events: Sequence[tuple[float, str]]) -> list[tuple[float, TeleopApplied]]:
    """(t_s, command) of every applied (not rejected) teleop event in ``(t_s, text)`` pairs."""
    out = []
    for t, body in events:
        applied = parse_teleop(body)
        if applied is not None and applied.rejected is None:
            out.append((t, applied))
    return out
