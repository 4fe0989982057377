"""Zenoh plumbing shared by every service: loopback-only configs, sessions, and callback hand-off.

Zenoh callbacks run on zenoh's threads and must not block, so they only decode and drop the message
into a :class:`Mailbox`; the service's loop thread waits on the mailbox and does all the work
(including every zenoh ``put`` and every Rerun call).
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import zenoh

from conga import keys
from conga.messages import DecodeError, Message

log = logging.getLogger(__name__)

SMALL_MESSAGE_BYTES = 4096
"""Largest payload decoded of the small per-tick kinds (pose, odometry, reference, tick,
command, teleop, fault event: each ~200 bytes); anything bigger on those keys is dropped."""

DEPLOY_DIR = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
LOOPBACK = "127.0.0.1"
MODES = ("peer", "router", "client")

M = TypeVar("M", bound=Message)


class BusError(RuntimeError):
    """A bus configuration that would leave loopback, or a session that could not open."""


def endpoint(port: int, host: str = LOOPBACK) -> str:
    if not 0 < port < 65536:
        raise BusError(f"port must be in 1..65535, got {port}")
    return f"tcp/{host}:{port}"


def free_ports(n: int) -> list[int]:
    """``n`` distinct free TCP ports on 127.0.0.1 (held open together so they differ)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind((LOOPBACK, 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    """Where a process listens and what it connects to; explicit loopback endpoints only."""

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    allow_non_loopback: bool = False
    # Transport lease: how long the others keep this process "alive" after it stops answering (a
    # hung process; a killed one is seen at once when its sockets close). None: the config file's.
    lease_ms: int | None = None

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise BusError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")
        if self.lease_ms is not None and not 50 <= self.lease_ms <= 60_000:
            raise BusError(f"lease_ms must be in 50..60000, got {self.lease_ms}")
        if not self.allow_non_loopback:
            for ep in (*self.listen, *self.connect):
                if not ep.startswith(f"tcp/{LOOPBACK}:"):
                    raise BusError(
                        f"endpoint {ep!r} is not tcp/{LOOPBACK}:PORT; this deployment is "
                        "loopback-only (pass a config file for multi-host)"
                    )

    def to_zenoh(self) -> zenoh.Config:
        path = self.config_file or DEPLOY_DIR / f"{self.mode}.json5"
        try:
            config = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own ZError for unreadable / invalid files
            raise BusError(f"cannot load zenoh config {path}: {exc}") from exc
        config.insert_json5("mode", json.dumps(self.mode))
        config.insert_json5("scouting/multicast/enabled", "false")
        if self.listen or self.mode != "client":
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.lease_ms is not None:
            config.insert_json5("transport/link/tx/lease", str(self.lease_ms))
        return config

    @classmethod
    def from_args(
        cls, listen: Iterable[str], connect: Iterable[str], mode: str = "peer"
    ) -> BusConfig:
        return cls(mode=mode, listen=tuple(listen), connect=tuple(connect))


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a session (use it as a context manager so declared callbacks end with it)."""
    try:
        return zenoh.open(cfg.to_zenoh())
    except zenoh.ZError as exc:
        raise BusError(f"cannot open zenoh session ({cfg}): {exc}") from exc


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


def decoding_callback(
    msg_cls: type[M],
    deliver: Callable[[M], None],
    problems: RateLimitedLog,
    *,
    max_bytes: int | None = None,
    robot_key: bool = False,
) -> Callable[[zenoh.Sample], None]:
    """A zenoh callback that decodes ``msg_cls`` and hands it on; garbage is counted and dropped.

    ``robot_key``: the message's ``robot_id`` must be the robot of the per-robot key it came on
    (a pose for tb1 published on tb2's key is dropped and counted as ``key_mismatch``).
    """
    limit = {} if max_bytes is None else {"max_bytes": max_bytes}

    def callback(sample: zenoh.Sample) -> None:
        try:
            msg = msg_cls.decode(sample.payload.to_bytes(), **limit)
        except DecodeError as exc:
            problems.warning("decode", "dropped a bad message on %s: %s", sample.key_expr, exc)
            return
        if robot_key:
            key = str(sample.key_expr)
            try:
                robot = keys.robot_from_key(key)
            except ValueError:
                robot = None
            if robot is None or robot != getattr(msg, "robot_id", None):
                problems.warning(
                    "key_mismatch",
                    "dropped a message for robot %r on %s",
                    getattr(msg, "robot_id", None),
                    key,
                )
                return
        deliver(msg)

    return callback


def in_link_order(
    callback: Callable[[zenoh.Sample], None],
) -> zenoh.handlers.Callback[zenoh.Sample]:
    """A handler that runs ``callback`` on zenoh's receiving thread, in the order the link delivered.

    zenoh-python's default for a plain function is one Python thread per subscriber, so samples
    of *different* subscribers (a tick's poses on one, its ``Tick`` on another) reach the callbacks
    in any order. Declare every subscriber whose relative order matters with this handler; the
    callback must only decode and hand over (it runs on the network thread).
    """
    return zenoh.handlers.Callback(callback, indirect=False)


class TickOrder:
    """Which clock ticks to use: each one newer than the last used, so replays and duplicates drop.

    Thread-safe: the callbacks of several links (the simulator's, a stranger's) may call it at
    once. A forged tick far in the future must not silence the real clock for good, so ``resync``
    consecutive ticks (each one more than the one before) below the mark are taken as the clock
    (a restarted simulator looks the same); replays of scattered old ticks never line up like that.
    """

    def __init__(self, resync: int = 3) -> None:
        if resync < 2:
            raise ValueError(f"resync must be >= 2, got {resync}")
        self._resync = resync
        self._lock = threading.Lock()
        self._last: int | None = None
        self._run_last: int | None = None
        self._run = 0

    @property
    def last(self) -> int | None:
        """The last tick accepted (None before the first)."""
        with self._lock:
            return self._last

    def accept(self, tick: int) -> bool:
        """Whether to use ``tick`` (it becomes the last accepted one if so)."""
        with self._lock:
            if self._last is None or tick > self._last:
                self._last, self._run_last, self._run = tick, None, 0
                return True
            consecutive = self._run_last is not None and tick == self._run_last + 1
            self._run = self._run + 1 if consecutive else 1
            self._run_last = tick
            if self._run < self._resync:
                return False
            self._last, self._run_last, self._run = tick, None, 0
            return True
