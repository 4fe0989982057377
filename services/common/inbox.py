"""Receiving on the loop's own thread: every subscriber of a process feeds one FIFO of raw samples.

A Zenoh callback runs on Zenoh's receiving thread and must take the GIL; the old hand-off (decode
there, then a ``threading.Condition`` to wake the loop) paid the GIL twice and Python-level lock
juggling per message (≈ 100 µs of CPU per message here, see ``conga bench``). Here the callback
only appends ``(deliver, sample)`` to a C ``queue.SimpleQueue``; the loop blocks in ``get`` (which
releases the GIL), then decodes and handles the sample itself. One queue for all subscribers keeps
the link's order across keys (a frame's odometry before the frame) and lets the loop wait with a
timeout, which zenoh's own channel handlers cannot.

The queue is bounded by ``max_queued``: samples beyond it are dropped and counted (a flood cannot
exhaust memory); :meth:`wake` lets rarely used callbacks (liveliness, queries) or other threads
interrupt a wait.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

import zenoh

Deliver = Callable[[Any], None]
_WAKE: Any = object()


class Inbox:
    """One FIFO of ``(deliver, item)`` pairs filled by zenoh callbacks, run by :meth:`pump`."""

    def __init__(self, max_queued: int = 4096) -> None:
        self._q: queue.SimpleQueue[tuple[Deliver, Any]] = queue.SimpleQueue()
        self._max = max_queued
        self._lock = threading.Lock()
        self.dropped = 0

    def callback(self, deliver: Deliver) -> zenoh.handlers.Callback[Any]:
        """A zenoh handler (run on zenoh's thread, in link order) queueing items for ``deliver``."""
        q, limit = self._q, self._max

        def on_item(item: Any) -> None:
            if q.qsize() < limit:
                q.put((deliver, item))
            else:
                with self._lock:
                    self.dropped += 1

        return zenoh.handlers.Callback(on_item, indirect=False)

    def subscribe(
        self, session: zenoh.Session, key: str, deliver: Deliver, **kwargs: Any
    ) -> zenoh.Subscriber[Any]:
        """``session.declare_subscriber(key)`` whose samples go to ``deliver`` on the loop."""
        return session.declare_subscriber(key, self.callback(deliver), **kwargs)

    def put(self, deliver: Deliver, item: Any) -> None:
        """Queue an item from any thread (bounded like the callbacks)."""
        if self._q.qsize() < self._max:
            self._q.put((deliver, item))
        else:
            with self._lock:
                self.dropped += 1

    def wake(self) -> None:
        """End a :meth:`pump` wait without an item."""
        self._q.put((_skip, _WAKE))

    def pump(self, timeout_s: float, *, limit: int = 1024) -> int:
        """Wait up to ``timeout_s`` for the first item, then run every queued item (at most
        ``limit``) in order on this thread; the number run (wake-ups not counted)."""
        try:
            first = self._q.get(timeout=timeout_s) if timeout_s > 0.0 else self._q.get_nowait()
        except queue.Empty:
            return 0
        return self._run(first) + self.drain(limit - 1)

    def drain(self, limit: int = 1024) -> int:
        """Run what is queued now, without waiting (at most ``limit`` items)."""
        done = 0
        get = self._q.get_nowait
        for _ in range(max(0, limit)):
            try:
                item = get()
            except queue.Empty:
                break
            done += self._run(item)
        return done

    def pending(self) -> int:
        return self._q.qsize()

    @staticmethod
    def _run(entry: tuple[Deliver, Any]) -> int:
        deliver, item = entry
        if item is _WAKE:
            return 0
        deliver(item)
        return 1


def _skip(_: Any) -> None:
    return None
