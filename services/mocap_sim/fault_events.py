"""Mocap faults on the wire: the launcher's ``FaultEvent`` messages, checked and put in time order.

The fault injector publishes ``FaultEvent`` on ``keys.faults(fleet)``; mocap_sim acts on three kinds:

* ``mocap_dropout``: ``robot_id`` is a robot of the scenario, ``detail`` is JSON
  ``{"for_s": 2.0}``: no frame of that robot measured in [stamp, stamp + for_s) is published;
* ``mocap_delay``: ``robot_id`` is "" or a robot of the scenario (the delay is the whole mocap
  system's), ``detail`` is ``{"ms": 80, "for_s": 2.0}``: frames measured in that window come
  ``ms`` later;
* ``stall``: ``robot_id`` is a robot of the scenario, ``detail`` is ``{"for_s": 3.0}``: its wheels
  are held still for that long (a blocked robot; the benchmarks' disturbance).

``stamp_ns`` is simulation time: an event takes effect at the first tick stamped at or after it;
one that arrives after its window closed (a replay, or far too late) is dropped. Other kinds
(``kill_agent``, ...) are the launcher's own business and only go into the recording.
"""

from __future__ import annotations

import bisect
import json
import math
from collections.abc import Collection
from dataclasses import dataclass

from conga.messages import FaultEvent

NS_PER_S = 1_000_000_000
DROPOUT = "mocap_dropout"
DELAY = "mocap_delay"
STALL = "stall"
KINDS = (DROPOUT, DELAY, STALL)
MAX_FOR_S = 3600.0
MAX_DELAY_MS = 10_000.0
MAX_PENDING = 1024


class FaultEventError(ValueError):
    """A mocap FaultEvent that cannot be applied (unknown robot, bad detail)."""


@dataclass(frozen=True, kw_only=True)
class MocapFault:
    """A checked mocap fault: what, for whom, and its window in simulation time."""

    kind: str
    robot_id: str
    start_ns: int
    for_s: float
    delay_ms: float = 0.0

    @property
    def until_s(self) -> float:
        """The end of the window (exclusive), in whole nanoseconds so tick edges are exact."""
        return (self.start_ns + round(self.for_s * NS_PER_S)) / NS_PER_S


def _number(detail: dict[str, object], name: str, low: float, high: float) -> float:
    value = detail.get(name)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FaultEventError(f"detail.{name}: expected a number, got {value!r}")
    if not (math.isfinite(value) and low <= value <= high):
        raise FaultEventError(f"detail.{name}: must be in [{low}, {high}], got {value!r}")
    return float(value)


def parse(event: FaultEvent, robot_ids: Collection[str]) -> MocapFault | None:
    """The mocap fault ``event`` asks for; None if it is not a mocap kind; FaultEventError if bad."""
    if event.kind not in KINDS:
        return None
    if event.robot_id not in robot_ids and not (event.kind == DELAY and event.robot_id == ""):
        raise FaultEventError(
            f"{event.kind}: robot {event.robot_id!r} is not simulated; known: "
            f"{', '.join(sorted(robot_ids))}"
        )
    try:
        detail = json.loads(event.detail)
    except json.JSONDecodeError as exc:
        raise FaultEventError(f"{event.kind}: detail is not JSON: {exc}") from None
    if not isinstance(detail, dict):
        raise FaultEventError(f"{event.kind}: detail must be a JSON object, got {detail!r}")
    for_s = _number(detail, "for_s", 0.0, MAX_FOR_S)
    if for_s <= 0.0:
        raise FaultEventError(f"{event.kind}: detail.for_s must be > 0, got {for_s!r}")
    delay_ms = _number(detail, "ms", 0.0, MAX_DELAY_MS) if event.kind == DELAY else 0.0
    return MocapFault(
        kind=event.kind,
        robot_id=event.robot_id,
        start_ns=event.stamp_ns,
        for_s=for_s,
        delay_ms=delay_ms,
    )


class FaultSchedule:
    """Checked mocap faults waiting for their start, in stamp order (then arrival order)."""

    def __init__(self) -> None:
        self._pending: list[tuple[int, int, MocapFault]] = []
        self._arrivals = 0

    def __len__(self) -> int:
        return len(self._pending)

    def add(self, fault: MocapFault) -> bool:
        """Queue ``fault``; False if the queue is full (the latest-starting one is dropped)."""
        bisect.insort(self._pending, (fault.start_ns, self._arrivals, fault))
        self._arrivals += 1
        if len(self._pending) > MAX_PENDING:
            return self._pending.pop()[2] is not fault
        return True

    def due(self, stamp_ns: int) -> list[MocapFault]:
        """Every fault starting at or before ``stamp_ns``, oldest first (each handed out once)."""
        if not self._pending or self._pending[0][0] > stamp_ns:
            return []
        cut = bisect.bisect_right([p[0] for p in self._pending], stamp_ns)
        out = [p[2] for p in self._pending[:cut]]
        del self._pending[:cut]
        return out
