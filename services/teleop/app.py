"""conga-teleop: the operator. Scripted from the scenario (default) or from the keyboard.

Both modes publish the same TeleopCommand messages on ``keys.teleop`` (source "script-<8 hex>" or
"keyboard-<8 hex>", one per process: seq counts per source); the loop takes the fleet's clock (the
frames' stamps) from the coordinator's CoordinatorStatus, ten times a second: a script step is
published ahead of its due time and applied at its frame, so the status's pace is enough. The
script runs until SIGINT / SIGTERM
(so a late subscriber still finds it); the keyboard also ends on its quit key (exit 0: the launcher
then ends the run). close() publishes a "stop" so the fleet halts. A Zenoh publisher with no
matching subscriber drops what it is given, so commands are held, in order, until one matches.
Bad statuses (garbage, oversized, replayed or far-ahead ones) are dropped and counted.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import secrets
import sys
import time
from collections import deque
from collections.abc import Sequence
from typing import Any, Protocol

import zenoh

from conga import keys
from conga.freshness import MESSAGES, StreamOrder, Verdict
from conga.kinds import line_speed_limit_mps
from conga.messages import CoordinatorStatus, TeleopCommand, TeleopKind
from conga.scenario import Scenario
from services.common.mailbox import Mailbox, RateLimitedLog
from services.common.receive import SMALL_MESSAGE_BYTES, decoding_callback
from services.common.runner import ServiceArgs, common_parser, run_service
from services.telemetry import Telemetry
from services.teleop.keyboard import (
    MAX_SPEED_MPS,
    KeyBindings,
    KeyboardError,
    KeyboardReader,
    KeyboardSource,
)
from services.teleop.script import Planned, ScriptPlayer, ScriptSource

log = logging.getLogger(__name__)

PROCESS = "teleop"


class Source(Protocol):
    name: str
    waits_for_input: bool
    """True: poll() blocks up to its timeout; False: poll() returns at once (the loop waits)."""
    finished: bool
    """True once the source wants the process to end (the keyboard's quit key)."""

    def start(self) -> None: ...

    def poll(self, now_ns: int | None, timeout_s: float) -> list[Planned]: ...

    def close(self) -> None: ...


class TeleopLoop:
    """Publishes a source's commands; ``now_ns`` is the fleet clock (None before the first
    coordinator status)."""

    def __init__(
        self,
        *,
        session: zenoh.Session,
        fleet: str,
        telemetry: Telemetry,
        source: Source,
        problems: RateLimitedLog | None = None,
    ) -> None:
        self._session = session
        self._fleet = fleet
        self._telemetry = telemetry
        self._source = source
        self.problems = problems or RateLimitedLog(log)
        self._mail = Mailbox()
        self._statuses = StreamOrder(MESSAGES)
        self._version = 0
        self._declared: list[Any] = []
        self._pub: Any = None
        # The coordinator drops a command whose seq is not above the last one it took from the
        # same source (a replay); each process is a source of its own, so a restart counts anew.
        self._seq = 0
        self._source_id = f"{source.name}-{secrets.token_hex(4)}"
        self._pending: deque[Planned] = deque()
        self._holding = False
        self._closed = False

    def start(self) -> None:
        self._declared.append(
            self._session.declare_subscriber(
                keys.coordinator_status(self._fleet),
                decoding_callback(
                    CoordinatorStatus, self._on_status, self.problems, max_bytes=SMALL_MESSAGE_BYTES
                ),
            )
        )
        self._pub = self._session.declare_publisher(keys.teleop(self._fleet))
        self._source.start()
        log.info("teleop: %s mode on %s", self._source.name, keys.teleop(self._fleet))

    def _on_status(self, msg: CoordinatorStatus) -> None:
        verdict = self._statuses.offer(msg.epoch, msg.seq, msg.stamp_ns, time.monotonic())
        if verdict is Verdict.ACCEPT:
            self._mail.put_latest("status", msg)
        else:
            self.problems.warning(
                f"status_{verdict}", "dropped a coordinator status (seq %d): %s", msg.seq, verdict
            )

    @property
    def status(self) -> CoordinatorStatus | None:
        """The newest coordinator status (the fleet's clock and line)."""
        status: CoordinatorStatus | None = self._mail.latest("status")
        return status

    def now_ns(self) -> int | None:
        status = self.status
        return None if status is None else status.stamp_ns

    def step(self, timeout_s: float) -> bool:
        if not self._source.waits_for_input:
            self._version = self._mail.wait(self._version, timeout_s)
        # Sources count from the run's start (a script's t_s); the fleet clock may be a site's
        # UNIX time: the coordinator's status says where the run started.
        status = self.status
        origin = 0 if status is None else status.origin_ns
        now = None if status is None else status.stamp_ns - origin
        for planned in self._source.poll(now, timeout_s):
            self._pending.append(dataclasses.replace(planned, stamp_ns=planned.stamp_ns + origin))
        if self._pending and not self._pub.matching_status.matching:
            if not self._holding:
                log.warning("no subscriber on %s yet: holding commands", keys.teleop(self._fleet))
            self._holding = True
            return not self._source.finished
        self._holding = False
        while self._pending:
            self._publish(self._pending.popleft())
        return not self._source.finished

    def _publish(self, planned: Planned) -> None:
        msg = TeleopCommand(
            seq=self._seq,
            stamp_ns=planned.stamp_ns,
            kind=planned.kind,
            value=planned.value,
            source=self._source_id,
        )
        self._seq += 1
        self._pub.put(msg.encode())
        now_ns = self.now_ns()
        if now_ns is not None:
            self._telemetry.set_time(now_ns)
        text = f"{planned.kind} {planned.value:g} (due {planned.stamp_ns * 1e-9:.3f} s)"
        self._telemetry.log_event("teleop", f"sent {text}")
        log.info("sent %s", text)

    def close(self) -> None:
        """Restore the source (the terminal), publish "stop", leave the bus; safe twice."""
        if self._closed:
            return
        self._closed = True
        try:
            self._source.close()
        finally:
            try:
                if self._pub is not None:
                    self._publish(
                        Planned(kind=TeleopKind.STOP, value=0.0, stamp_ns=self._stop_ns())
                    )
            finally:
                for declared in (*self._declared, self._pub):
                    if declared is not None:
                        declared.undeclare()
                self._declared.clear()
                self._pub = None
                log.info("teleop closed; dropped %s", dict(sorted(self.problems.counts.items())))

    def _stop_ns(self) -> int:
        now_ns = self.now_ns()
        return 0 if now_ns is None else now_ns


def build_parser() -> argparse.ArgumentParser:
    p = common_parser("conga-teleop", "Steer the fleet: the scenario's script, or the keyboard.")
    p.add_argument("--keyboard", action="store_true", help="steer from this terminal")
    p.add_argument("--turn-step-rad", type=float, default=0.2, help="turn per left/right key")
    p.add_argument("--speed-step-mps", type=float, default=0.02, help="change per up/down key")
    return p


def bindings_from(ns: argparse.Namespace, scenario: Scenario | None = None) -> KeyBindings:
    """The keys' steps, and the fastest the keyboard may ask: the line's slowest robot's limit."""
    top = (
        MAX_SPEED_MPS if scenario is None else line_speed_limit_mps(r.kind for r in scenario.robots)
    )
    return KeyBindings(
        turn_step_rad=ns.turn_step_rad, speed_step_mps=ns.speed_step_mps, max_speed_mps=top
    )


def make_source(args: ServiceArgs) -> Source:
    ns = args.extra
    if not ns.keyboard:
        return ScriptSource(ScriptPlayer(args.scenario.teleop))
    bindings = bindings_from(ns, args.scenario)
    speed = min(args.scenario.fleet.speed_mps, bindings.max_speed_mps)
    return KeyboardSource(KeyboardReader(sys.stdin.fileno()), bindings, speed)


def make_loop(args: ServiceArgs, session: zenoh.Session, telemetry: Telemetry) -> TeleopLoop:
    return TeleopLoop(
        session=session, fleet=args.fleet, telemetry=telemetry, source=make_source(args)
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    try:  # fail fast, before any session or recording opens
        bindings_from(ns)
        if ns.keyboard and not sys.stdin.isatty():
            raise KeyboardError("--keyboard needs a terminal on stdin")
    except KeyboardError as exc:
        log.error("conga-teleop: %s", exc)
        return 2
    return run_service(PROCESS, parser, make_loop, argv)
