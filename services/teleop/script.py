"""The scripted operator: the scenario's [teleop] script as timed TeleopCommands.

Each step is published ``LEAD_S`` of simulation time before it is due, stamped with its due time;
the coordinator applies it at the first tick stamped at or after that, so a lockstep run gets the
same command at the same tick every time, however late the bus delivers it (within the lead).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from conga.messages import TeleopKind
from conga.scenario import TeleopStep

LEAD_S = 0.5


@dataclass(frozen=True, kw_only=True)
class Planned:
    """One operator command: what, and the simulation time (ns) it takes effect."""

    kind: TeleopKind
    value: float
    stamp_ns: int


@dataclass(frozen=True, kw_only=True)
class Scheduled:
    command: Planned
    publish_ns: int


def schedule(steps: Sequence[TeleopStep], lead_s: float = LEAD_S) -> tuple[Scheduled, ...]:
    """Every step with its due stamp and publish time (never before 0), in due order."""
    lead_ns = round(lead_s * 1e9)
    out = []
    for step in sorted(steps, key=lambda st: st.t_s):  # stable: same-time steps keep their order
        due_ns = round(step.t_s * 1e9)
        command = Planned(kind=TeleopKind(step.kind), value=step.value, stamp_ns=due_ns)
        out.append(Scheduled(command=command, publish_ns=max(0, due_ns - lead_ns)))
    return tuple(out)


class ScriptPlayer:
    """Hands out the script's commands as simulation time reaches their publish times."""

    def __init__(self, steps: Sequence[TeleopStep], lead_s: float = LEAD_S) -> None:
        self._plan = schedule(steps, lead_s)
        self._next = 0

    @property
    def done(self) -> bool:
        return self._next == len(self._plan)

    @property
    def remaining(self) -> int:
        return len(self._plan) - self._next

    def due(self, now_ns: int) -> list[Planned]:
        """Commands to publish now that simulation time is ``now_ns`` (each exactly once)."""
        out = []
        while self._next < len(self._plan) and self._plan[self._next].publish_ns <= now_ns:
            out.append(self._plan[self._next].command)
            self._next += 1
        return out


class ScriptSource:
    """The script as a teleop source: commands come out as simulation time advances."""

    name = "script"
    waits_for_input = False  # the loop waits on the bus (ticks) instead
    finished = False  # runs until stopped, so late subscribers still find it

    def __init__(self, player: ScriptPlayer) -> None:
        self._player = player

    def start(self) -> None:
        """Nothing to open."""

    def poll(self, now_ns: int | None, timeout_s: float) -> list[Planned]:
        del timeout_s  # never blocks
        return [] if now_ns is None else self._player.due(now_ns)

    def close(self) -> None:
        """Nothing to close."""
