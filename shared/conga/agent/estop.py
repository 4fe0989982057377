"""The operator's emergency stop as one agent sees it: latched by "estop", lifted by "release".

Commands take effect at the first frame stamped at or after their ``stamp_ns`` (scripted ones
come early, keyboard ones carry the latest clock the operator saw, so they apply at the next frame
the agent computes: within one control period). Pending commands are kept in stamp order, so a command
stamped far in the future cannot hold up the ones behind it. Replays must not lift a stop:

* an exact repeat (source, seq, stamp, kind) of a recent command is dropped;
* a release stamped before the last applied estop is dropped (it is older than the stop);
* an estop is never dropped for its age: stopping is the safe side, so a late one applies at once.
"""

from __future__ import annotations

import bisect
import itertools
import logging
from collections import deque

from conga.messages import TeleopCommand, TeleopKind

log = logging.getLogger(__name__)

MAX_PENDING = 64
_REMEMBERED = 256
REPLAY = "teleop_replay"
OLD_RELEASE = "old_release"
FULL = "teleop_queue_full"

_Key = tuple[str, int, int, str]


class EstopLatch:
    """Estop / release commands of one agent, applied in stamp order."""

    def __init__(self, robot_id: str, logger: logging.Logger = log) -> None:
        self._robot_id = robot_id
        self._log = logger
        self._pending: list[tuple[int, int, TeleopCommand]] = []  # (stamp, arrival, command)
        self._arrivals = itertools.count()
        self._seen: deque[_Key] = deque(maxlen=_REMEMBERED)
        self._latched = False
        self._estop_stamp_ns: int | None = None

    @property
    def latched(self) -> bool:
        return self._latched

    @property
    def pending(self) -> int:
        return len(self._pending)

    def offer(self, cmd: TeleopCommand) -> str | None:
        """Queue an estop / release (other kinds are not the agent's: ignored); None or why not."""
        if cmd.kind not in (TeleopKind.ESTOP, TeleopKind.RELEASE):
            return None
        key = (cmd.source, cmd.seq, cmd.stamp_ns, str(cmd.kind))
        if key in self._seen:
            return REPLAY
        if self._too_old(cmd):
            return OLD_RELEASE
        self._seen.append(key)
        bisect.insort(self._pending, (cmd.stamp_ns, next(self._arrivals), cmd))
        if len(self._pending) > MAX_PENDING:
            dropped = self._pending.pop()  # the farthest in the future
            if dropped[2] is cmd:
                return FULL
        return None

    def update(self, stamp_ns: int) -> bool:
        """Apply every command due at ``stamp_ns``; whether the stop is latched now."""
        while self._pending and self._pending[0][0] <= stamp_ns:
            _, _, cmd = self._pending.pop(0)
            if self._too_old(cmd):
                continue
            if cmd.kind is TeleopKind.ESTOP:
                if not self._latched:
                    self._log.warning(
                        "%s: emergency stop (from %s): latched", self._robot_id, cmd.source
                    )
                self._latched = True
                self._estop_stamp_ns = max(cmd.stamp_ns, self._estop_stamp_ns or 0)
            else:
                if self._latched:
                    self._log.info(
                        "%s: emergency stop released (by %s)", self._robot_id, cmd.source
                    )
                self._latched = False
        return self._latched

    def _too_old(self, cmd: TeleopCommand) -> bool:
        return (
            cmd.kind is TeleopKind.RELEASE
            and self._estop_stamp_ns is not None
            and cmd.stamp_ns < self._estop_stamp_ns
        )
