"""Which messages of a stream to use: in order, not replayed, not absurdly far ahead, and a
restarted source followed again.

Every stream has a source, an *epoch* (a number the publisher picks anew each time it starts) and
a counter (a frame number, a ``seq``) with a stamp. :class:`StreamOrder` keeps one stream:

* within the epoch it follows, a message is used if its counter is above the last one used and
  not more than ``max_ahead`` above it (plus ``ahead_per_s`` for each second of wall time since),
  and its stamp is not before the last one nor more than ``max_ahead_ns`` after it (plus
  ``ahead_ns_per_s`` per second since): a forged frame number 10^7 ahead is dropped, never
  adopted;
* a message of another epoch (a restart, or a stranger) is not used while the followed stream is
  alive. Once that stream has been silent for ``silence_s`` (no message used), ``resync``
  consecutive messages of one epoch (counters rising within the bounds) become the stream: a
  restarted source is followed again within ``silence_s`` plus a few messages, and a stream that
  jumped (a long outage) is picked up again the same way;
* the first stream ever seen is followed from its first message if that counts from below
  ``start_max`` (None: any number may start one, as a motion-capture system's frame counter does);
  a first stream already further on (this receiver started late) is followed after a run of
  ``resync`` (at least 2) consistent messages.

Pure: the caller passes its wall clock (``now_s``) in; lockstep runs only depend on it when a
stream falls silent. :class:`SourceOrders` keeps one StreamOrder per source (teleop: one per
operator process) with a bound on how many it remembers.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Hashable
from dataclasses import dataclass
from enum import StrEnum

_MAX_RUNS = 8


class Verdict(StrEnum):
    """What :meth:`StreamOrder.offer` decided (anything but ACCEPT is a drop reason)."""

    ACCEPT = "accept"
    OLD = "old"
    """Not newer than the last message used (a replay or a duplicate)."""
    AHEAD = "ahead"
    """Counter or stamp implausibly far ahead of the stream."""
    OTHER_EPOCH = "other_epoch"
    """From another epoch (or source) than the stream followed, which is still alive."""
    START = "start"
    """A new stream whose first counter is not below ``start_max``."""


@dataclass(frozen=True, kw_only=True)
class OrderConfig:
    max_ahead: int
    """A counter this much above the last one used (at most) is plausible."""
    max_ahead_ns: int
    """A stamp this much after the last one used (at most) is plausible."""
    ahead_per_s: float = 0.0
    """Counter allowance per second of wall time since the last message used."""
    ahead_ns_per_s: float = 2.0e9
    """Stamp allowance per second of wall time since (2: a clock may run 2x real time)."""
    silence_s: float = 0.3
    resync: int = 3
    start_max: int | None = None

    def __post_init__(self) -> None:
        if self.max_ahead < 1 or self.max_ahead_ns < 0:
            raise ValueError(
                f"max_ahead must be >= 1 and max_ahead_ns >= 0, got {self.max_ahead}, "
                f"{self.max_ahead_ns}"
            )
        for name in ("ahead_per_s", "ahead_ns_per_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if not self.silence_s >= 0:  # inf: a stream is never replaced (its source id is its epoch)
            raise ValueError(f"silence_s must be >= 0, got {self.silence_s!r}")
        if self.resync < 1:
            raise ValueError(f"resync must be >= 1, got {self.resync}")
        if self.start_max is not None and self.start_max < 1:
            raise ValueError(f"start_max must be >= 1, got {self.start_max}")


@dataclass
class _Run:
    epoch: Hashable
    number: int
    stamp_ns: int
    count: int


class StreamOrder:
    """The order of one stream; see the module docstring."""

    def __init__(self, cfg: OrderConfig) -> None:
        self.cfg = cfg
        self.epoch: Hashable | None = None
        self.number: int | None = None
        self.stamp_ns: int | None = None
        self._used_s = -math.inf
        self._runs: OrderedDict[Hashable, _Run] = OrderedDict()
        self.adoptions = 0
        """How many times a stream was (re)adopted (the first one included)."""

    def silent(self, now_s: float) -> bool:
        """Whether the followed stream has been silent for ``silence_s`` (or there is none)."""
        return self.epoch is None or now_s - self._used_s >= self.cfg.silence_s

    def offer(self, epoch: Hashable, number: int, stamp_ns: int, now_s: float) -> Verdict:
        """Whether to use a message; if so it becomes the last one used."""
        cfg = self.cfg
        if self.adoptions == 0 and (cfg.start_max is None or number < cfg.start_max):
            return self._adopt(epoch, number, stamp_ns, now_s)  # the first stream, at once
        if self.epoch is not None and epoch == self.epoch:
            assert self.number is not None and self.stamp_ns is not None
            if number <= self.number or stamp_ns < self.stamp_ns:
                return Verdict.OLD  # a replay never takes the stream, not even after a silence
            if self._plausible(self.number, self.stamp_ns, number, stamp_ns, now_s - self._used_s):
                self._use(number, stamp_ns, now_s)
                return Verdict.ACCEPT
            verdict = Verdict.AHEAD
        else:
            verdict = Verdict.OTHER_EPOCH if self.epoch is not None else Verdict.START
        return self._candidate(epoch, number, stamp_ns, now_s, verdict)

    def _candidate(
        self, epoch: Hashable, number: int, stamp_ns: int, now_s: float, verdict: Verdict
    ) -> Verdict:
        """A message the stream does not take: does it continue a run that may replace it?

        One run is kept per epoch (a few), so strangers interleaved with a restarted source do
        not keep breaking its run; a run is adopted once ``resync`` long while the followed
        stream is silent. Old numbers of the followed epoch never start a run (replays of a
        recorded stream must not take over a stream whose source died), so a forgery that comes
        before a source's very first message, in its name, takes its place: only
        authentication (the router's access control, issue [4/4]) prevents that."""
        run = self._runs.get(epoch)
        continues = (
            run is not None
            and number > run.number
            and stamp_ns >= run.stamp_ns
            and self._plausible(run.number, run.stamp_ns, number, stamp_ns, 0.0)
        )
        if continues and run is not None:
            run.number, run.stamp_ns, run.count = number, stamp_ns, run.count + 1
        else:
            run = self._runs[epoch] = _Run(epoch=epoch, number=number, stamp_ns=stamp_ns, count=1)
        self._runs.move_to_end(epoch)
        while len(self._runs) > _MAX_RUNS:
            self._runs.popitem(last=False)
        need = max(self.cfg.resync, 2 if self.adoptions == 0 else 1)
        if run.count >= need and self.silent(now_s):
            return self._adopt(epoch, number, stamp_ns, now_s)
        return verdict

    def _plausible(
        self, last: int, last_ns: int, number: int, stamp_ns: int, elapsed_s: float
    ) -> bool:
        cfg = self.cfg
        elapsed = max(0.0, elapsed_s)
        if number - last > cfg.max_ahead + cfg.ahead_per_s * elapsed:
            return False
        return stamp_ns - last_ns <= cfg.max_ahead_ns + cfg.ahead_ns_per_s * elapsed

    def _adopt(self, epoch: Hashable, number: int, stamp_ns: int, now_s: float) -> Verdict:
        self.epoch = epoch
        self.adoptions += 1
        self._runs.clear()
        self._use(number, stamp_ns, now_s)
        return Verdict.ACCEPT

    def _use(self, number: int, stamp_ns: int, now_s: float) -> None:
        self.number, self.stamp_ns, self._used_s = number, stamp_ns, now_s


class SourceOrders:
    """One :class:`StreamOrder` per source id (e.g. teleop processes); the least recently used is
    forgotten beyond ``max_sources``, so a flood of invented sources cannot grow memory."""

    def __init__(self, cfg: OrderConfig, *, max_sources: int = 64) -> None:
        if max_sources < 1:
            raise ValueError(f"max_sources must be >= 1, got {max_sources}")
        self.cfg = cfg
        self._max = max_sources
        self._orders: OrderedDict[str, StreamOrder] = OrderedDict()

    def offer(self, source: str, number: int, stamp_ns: int, now_s: float) -> Verdict:
        order = self._orders.get(source)
        if order is None:
            order = self._orders[source] = StreamOrder(self.cfg)
            if len(self._orders) > self._max:
                self._orders.popitem(last=False)
        self._orders.move_to_end(source)
        return order.offer(source, number, stamp_ns, now_s)


FRAMES = OrderConfig(
    max_ahead=1000,
    max_ahead_ns=1_000_000_000,
    ahead_per_s=2000.0,
    ahead_ns_per_s=2.0e9,
    silence_s=0.3,
    resync=3,
)
"""Localisation frames: a motion-capture counter may start anywhere; a frame more than 1000
numbers or 1 s (plus what the time since allows) ahead is not believed; a silent source is
replaced by a consistent run of 3 frames (a restart, a new epoch) after 0.3 s."""
MESSAGES = OrderConfig(
    max_ahead=1000,
    max_ahead_ns=1_000_000_000,
    ahead_per_s=2000.0,
    ahead_ns_per_s=2.0e9,
    silence_s=0.3,
    resync=2,
    start_max=1000,
)
"""Per-frame streams of this project's own publishers (references, commands, odometry): their
``seq`` counts from 0 in every epoch."""
