"""mocap_sim's command intake: which agents' commands to apply, and the deadline bookkeeping.

Each robot's commands form one stream per agent epoch (:data:`conga.freshness.MESSAGES`: a replay,
a duplicate or a seq far ahead is dropped and counted; a restarted agent is followed once the old
one fell silent). A command answers the frame it names. After each frame goes out, every agent
that was live then owes an answer to it:

* lockstep: the clock steps once every owed answer is in (or ``lockstep_timeout_s`` passed: each
  missing one is lost), and each robot is driven by its answer to that frame, the first one
  received (a later command for the same frame, e.g. a watchdog's, does not change a
  deterministic run);
* realtime: the newest command of each robot is applied at every tick; an answer that came after
  the next frame went out is late, and one that never came is lost. A deadline miss is every
  answer not in by the next frame.
Latency samples (frame published -> command received, wall clock) come from every command that
names its frame's publication time.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Collection
from dataclasses import dataclass

import numpy as np

from conga.freshness import MESSAGES, StreamOrder, Verdict
from conga.messages import Frame, VelocityCommand
from services.common.mailbox import RateLimitedLog

log = logging.getLogger(__name__)

_MAX_LATENCY_SAMPLES = 1_000_000
_KEEP_PUBLISHED = 64

FrameId = tuple[str, int, int]


@dataclass(frozen=True, kw_only=True)
class Arrived:
    command: VelocityCommand
    wall_ns: int


class CommandIntake:
    """Commands of every simulated robot's agent, checked, and who still owes the current frame."""

    def __init__(self, robot_ids: Collection[str], problems: RateLimitedLog) -> None:
        self._ids = frozenset(robot_ids)
        self._problems = problems
        self._orders = {rid: StreamOrder(MESSAGES) for rid in self._ids}
        self._newest: dict[str, VelocityCommand] = {}
        self._answer: dict[str, VelocityCommand] = {}  # to the awaited frame
        self._fresh: set[str] = set()
        self._awaited: FrameId | None = None
        self._owed: set[str] = set()
        self._published: deque[tuple[FrameId, int]] = deque(maxlen=_KEEP_PUBLISHED)  # wall ns
        self.latency_ms: list[float] = []
        self.lost = 0
        self.late = 0

    @property
    def owed(self) -> set[str]:
        return set(self._owed)

    def published(self, frame: Frame, live: Collection[str], wall_ns: int) -> None:
        """``frame`` went out; every live agent now owes it an answer."""
        fid = (frame.source, frame.epoch, frame.frame)
        self._published.append((fid, wall_ns))
        self._awaited = fid
        self._owed = set(live) & self._ids
        self._answer.clear()

    def forget(self, gone: Collection[str]) -> None:
        """Agents that died owe nothing."""
        self._owed -= set(gone)

    def offer(self, arrived: Arrived, now_s: float) -> None:
        cmd = arrived.command
        rid = cmd.robot_id
        if rid not in self._ids:
            self._problems.warning("unknown_robot", "dropped a command for unknown %r", rid)
            return
        verdict = self._orders[rid].offer(cmd.epoch, cmd.seq, cmd.stamp_ns, now_s)
        if verdict is not Verdict.ACCEPT:
            self._problems.warning(
                f"command_{verdict}", "dropped a command of %s (seq %d): %s", rid, cmd.seq, verdict
            )
            return
        fid = (cmd.frame_source, cmd.frame_epoch, cmd.frame)
        if 0 < cmd.frame_wall_ns <= arrived.wall_ns and len(self.latency_ms) < _MAX_LATENCY_SAMPLES:
            self.latency_ms.append((arrived.wall_ns - cmd.frame_wall_ns) / 1e6)
        if (
            fid != self._awaited
            and cmd.frame_wall_ns > 0
            and self._after_next(fid, arrived.wall_ns)
        ):
            self.late += 1
        if fid == self._awaited and rid not in self._answer:
            self._answer[rid] = cmd
            self._owed.discard(rid)
        self._newest[rid] = cmd
        self._fresh.add(rid)

    def all_answered(self) -> bool:
        return not self._owed

    def count_missing(self, lockstep: bool, frame: int) -> list[str]:
        """The owed answers that did not come (lost); call when the awaited frame's time is up."""
        missing = sorted(self._owed)
        self.lost += len(missing)
        for rid in missing:
            self._problems.warning("lost", "no command from %s for frame %d", rid, frame)
        self._owed.clear()
        return missing

    def to_apply(self, lockstep: bool) -> dict[str, tuple[float, float]]:
        """The command each robot gets at this tick (robots with nothing new: none)."""
        if lockstep:
            out = {rid: (c.u_mps, c.omega_radps) for rid, c in self._answer.items()}
        else:
            out = {
                rid: (self._newest[rid].u_mps, self._newest[rid].omega_radps) for rid in self._fresh
            }
        self._fresh.clear()
        self._answer.clear()
        return out

    def _after_next(self, fid: FrameId, wall_ns: int) -> bool:
        """Whether a command for ``fid`` arrived after the frame following it went out."""
        seen = False
        for published, sent_ns in self._published:
            if seen:
                return wall_ns > sent_ns
            seen = published == fid
        return not seen  # older than anything remembered

    def latency_percentiles(self) -> tuple[float, float]:
        lat = np.array(self.latency_ms) if self.latency_ms else np.array([np.nan])
        return float(np.percentile(lat, 50)), float(np.percentile(lat, 99))


def now_wall_ns() -> int:
    return time.time_ns()
