"""A watchdog that does not depend on the loop it watches.

The agent's own watchdog (``AgentService._watch``) stops the base when its inputs stop coming; it
runs on the loop, so a loop that blocks (a call that never returns, a lock) cannot run it, and the
base keeps its last command until its firmware's own timeout, if it has one. :class:`LoopGuard` is
a thread of its own: when the loop has not come round for ``limit_s`` it calls ``stop_base``
once (a zero command through the driver; None from it: the base was at zero already) and logs it; when the loop comes round again it says so,
and the loop's next command takes over. Armed by the first input (before it the base holds the
zero the agent started with). Realtime only: in lockstep a slow loop is the machine's pace, not a
fault. Needs the GIL like any Python thread, so a loop stuck in native code that holds
it stops this thread too (the stall dump of :mod:`services.common.stall_dump` still shows where).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)


class LoopGuard:
    """Calls ``stop_base`` once per stall of the loop longer than ``limit_s`` (monotonic)."""

    def __init__(
        self,
        limit_s: float,
        stop_base: Callable[[float], bool | None],
        *,
        name: str,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if limit_s <= 0.0:
            raise ValueError(f"loop guard limit must be positive, got {limit_s}")
        self.limit_s = limit_s
        self._stop_base = stop_base
        self._name = name
        self._clock = clock
        self._seen_s: float | None = None  # the loop's last round (None: not started yet)
        self._stalled_from_s: float | None = None  # the last round before a stall acted on
        self._lock = threading.Lock()
        self.stops = 0
        """Stalls acted on."""
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """The thread: it looks four times per ``limit_s``."""
        self._thread = threading.Thread(target=self._run, name=f"{self._name}-guard", daemon=True)
        self._thread.start()

    def came_round(self) -> None:
        """The loop is here (its every round)."""
        now = self._clock()
        with self._lock:
            self._seen_s = now
            since, self._stalled_from_s = self._stalled_from_s, None
        if since is not None:
            log.warning(
                "%s: the loop came round again after %.0f ms: its commands take over",
                self._name, (now - since) * 1e3,
            )  # fmt: skip

    def check(self) -> bool:
        """Act on a stall now if there is one (the thread's every look); True if it acted."""
        now = self._clock()
        with self._lock:
            seen = self._seen_s
            if seen is None or self._stalled_from_s is not None or now - seen <= self.limit_s:
                return False
            self._stalled_from_s = seen
            self.stops += 1
        stalled_s = now - seen
        sent = self._stop_base(stalled_s)
        if sent is None:  # the loop's last command was a zero: the base is stopped already
            log.info(
                "%s: the loop has not come round for %.0f ms (its last command was a zero)",
                self._name, stalled_s * 1e3,
            )  # fmt: skip
            return True
        log.error(
            "%s: the loop has not come round for %.0f ms: %s",
            self._name, stalled_s * 1e3,
            "zero command sent from the guard thread" if sent
            else "could not send a zero command (the loop holds the driver)",
        )  # fmt: skip
        return True

    def _run(self) -> None:
        while not self._closing.wait(self.limit_s / 4.0):
            self.check()

    def close(self) -> None:
        self._closing.set()
        if self._thread is not None:
            self._thread.join(self.limit_s + 1.0)
            self._thread = None
