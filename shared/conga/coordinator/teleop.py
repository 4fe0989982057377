"""The coordinator's teleop intake: operator commands queued until their frame, replays dropped.

A command is applied at the first frame stamped at or after its ``stamp_ns``, in arrival order
(scripted commands come early, stamped with their due time; keyboard ones carry the latest clock
the operator saw, so they apply at the next frame). Per source (one teleop process; a restarted
one is a new source) the ``seq`` must rise, by at most :data:`MAX_SEQ_AHEAD` (a forged huge seq
cannot block a source's later commands), and a new source must count from below
:data:`MAX_SEQ_START`. A command stamped more than :data:`MAX_LEAD_NS` ahead of the fleet's clock is
dropped (it would sit in the queue, armed, for days). An emergency stop is always taken, whatever
its seq or stamp, and applies at once if it is stamped far ahead: stopping is the safe side.
"""

from __future__ import annotations

import math
from collections import deque

from conga.freshness import OrderConfig, SourceOrders, Verdict
from conga.messages import TeleopCommand, TeleopKind

MAX_SEQ_AHEAD = 100
MAX_SEQ_START = 10_000
MAX_LEAD_NS = 10_000_000_000
MAX_QUEUED = 1024

OLD = "old_teleop"
AHEAD = "teleop_ahead"
FULL = "teleop_queue_full"


class TeleopIntake:
    """Queued operator commands of every source, in arrival order."""

    def __init__(self) -> None:
        self._queue: deque[TeleopCommand] = deque()
        self._orders = SourceOrders(
            OrderConfig(
                max_ahead=MAX_SEQ_AHEAD,
                max_ahead_ns=2
                ** 62,  # stamps are due times, not a clock: only MAX_LEAD_NS bounds them
                ahead_ns_per_s=0.0,
                # A teleop process is a new source every time it starts: a source's stream is
                # never replaced, however long it was silent (a forgery under its id after a
                # pause must not take it over).
                silence_s=math.inf,
                resync=1,
                start_max=MAX_SEQ_START,
            )
        )

    @property
    def pending(self) -> int:
        return len(self._queue)

    def offer(self, cmd: TeleopCommand, *, now_ns: int, now_s: float) -> str | None:
        """Queue ``cmd``; None, or why it was dropped (``now_ns``: the fleet clock, ``now_s``:
        the caller's wall clock)."""
        if cmd.kind is TeleopKind.ESTOP:
            if cmd.stamp_ns > now_ns + MAX_LEAD_NS:
                cmd = TeleopCommand(
                    seq=cmd.seq, stamp_ns=now_ns, kind=cmd.kind, value=0.0, source=cmd.source
                )
            self._queue.append(cmd)
            self._orders.offer(cmd.source, cmd.seq, 0, now_s)
            return None
        if cmd.stamp_ns > now_ns + MAX_LEAD_NS:
            return AHEAD
        verdict = self._orders.offer(cmd.source, cmd.seq, 0, now_s)
        if verdict is not Verdict.ACCEPT:
            return OLD if verdict is Verdict.OLD else AHEAD
        if len(self._queue) >= MAX_QUEUED:
            return FULL
        self._queue.append(cmd)
        return None

    def due(self, now_ns: int) -> list[TeleopCommand]:
        """Every queued command due at ``now_ns``, in arrival order; later ones stay queued."""
        if not any(cmd.stamp_ns <= now_ns for cmd in self._queue):
            return []
        due = [cmd for cmd in self._queue if cmd.stamp_ns <= now_ns]
        self._queue = deque(cmd for cmd in self._queue if cmd.stamp_ns > now_ns)
        return due
