"""Every thread's stack in the log when a service's loop stops coming round.

A loop that blocks (a call that never returns, a lock, the GIL held by native code) cannot log
why: its own watchdog runs on it. ``faulthandler``'s watchdog is a C thread that needs no GIL;
armed with a deadline it writes every Python thread's stack to the log's descriptor when the
deadline passes. The loop re-arms it as it comes round, at most every half deadline (an arming
joins the last watchdog thread and starts a new one: 46 us of CPU, 77 us of the loop's time,
measured), so a loop that has not come round for ``after_s`` (at least half of it) leaves one dump
headed ``Timeout (0:00:0N)!`` and goes on as it would have. A realtime agent stopped for 17 s
this way once and left no trace of where (README, Performance); this is for the next time.

A stop signal takes the same watchdog over (one deadline at a time): :meth:`stopping` arms the
longer stop deadline and ends the re-arming, so a process that hangs on its way out is dumped as
before.
"""

from __future__ import annotations

import faulthandler
import threading
import time

STALL_DUMP_S = 2.0
"""A loop that has not come round for this long (at least half of it) has every thread's stack
dumped (a loop step waits at most 50 ms; a full collection of the imports took 55 ms; an agent's
first step, starved while a whole fleet started on 2 cores, 0.7 s)."""


class StallDump:
    """Re-arms ``faulthandler.dump_traceback_later`` from the loop; one deadline at a time."""

    def __init__(self, after_s: float = STALL_DUMP_S) -> None:
        if after_s <= 0.0:
            raise ValueError(f"stall dump deadline must be positive, got {after_s}")
        self.after_s = after_s
        self._lock = threading.Lock()
        self._armed_s: float | None = None
        self._stopping = False

    def tick(self) -> None:
        """The loop came round: push the deadline out (a cheap no-op most of the time)."""
        now = time.monotonic()
        if self._armed_s is not None and now - self._armed_s < self.after_s / 2.0:
            return
        with self._lock:
            if self._stopping:
                return
            faulthandler.dump_traceback_later(self.after_s, exit=False)
            self._armed_s = now

    def stopping(self, seconds: float) -> None:
        """A stop signal (any thread): dump if the process is still alive ``seconds`` from now."""
        with self._lock:
            self._stopping = True
            faulthandler.dump_traceback_later(seconds, exit=False)

    def close(self) -> None:
        """The loop ended without a stop signal: no dump pending (a stop's deadline stays)."""
        with self._lock:
            if not self._stopping:
                faulthandler.cancel_dump_traceback_later()
            self._armed_s = None
