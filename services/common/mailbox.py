"""Hand-off from Zenoh's threads to a service's loop: latest-value slots and FIFOs, and a
rate-limited, counting problem log."""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


class RateLimitedLog:
    """Log a given kind of problem at most once per ``period_s``; count every occurrence."""

    def __init__(self, logger: logging.Logger, period_s: float = 5.0) -> None:
        self._log = logger
        self._period_s = period_s
        self._last: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, kind: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1
            last = self._last.get(kind)
            if last is not None and now - last < self._period_s:
                return
            self._last[kind] = now
            count = self.counts[kind]
        self._log.warning(msg + " (%d so far)", *args, count)


@dataclass
class Mailbox:
    """Latest-value slots (state) and FIFO queues (commands) filled by callbacks, read by the loop."""

    fifo_depth: int = 256
    _cond: threading.Condition = field(default_factory=threading.Condition)
    _latest: dict[str, Any] = field(default_factory=dict)
    _fifos: dict[str, deque[Any]] = field(default_factory=dict)
    _version: int = 0

    def put_latest(self, slot: str, value: Any) -> None:
        with self._cond:
            self._latest[slot] = value
            self._version += 1
            self._cond.notify_all()

    def push(self, queue: str, value: Any) -> None:
        with self._cond:
            q = self._fifos.setdefault(queue, deque(maxlen=self.fifo_depth))
            q.append(value)
            self._version += 1
            self._cond.notify_all()

    def latest(self, slot: str) -> Any:
        with self._cond:
            return self._latest.get(slot)

    def snapshot(self, prefix: str = "") -> dict[str, Any]:
        with self._cond:
            return {k: v for k, v in self._latest.items() if k.startswith(prefix)}

    def drain(self, queue: str) -> list[Any]:
        with self._cond:
            q = self._fifos.get(queue)
            if not q:
                return []
            items = list(q)
            q.clear()
            return items

    def wait(self, since_version: int, timeout_s: float) -> int:
        """Block until something new arrived after ``since_version`` (or timeout); new version."""
        with self._cond:
            if self._version == since_version:
                self._cond.wait(timeout_s)
            return self._version

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(predicate, timeout_s)

    def notify(self) -> None:
        with self._cond:
            self._version += 1
            self._cond.notify_all()
