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

The keyboard also has a screen (:mod:`services.teleop.dashboard`): one status line on its terminal
with what it sent, the line from the coordinator's roster and the coordinator's status, and
``!! BEHIND REAL TIME`` when the fleet falls behind (logged once per episode). The keys may ask up
to the line's slowest kind's speed (:func:`conga.kinds.slowest_kind`).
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
from conga.kinds import slowest_kind
from conga.messages import CoordinatorStatus, Roster, TeleopCommand, TeleopKind
from conga.scenario import Scenario
from services.common.mailbox import Mailbox, RateLimitedLog
from services.common.receive import SMALL_MESSAGE_BYTES, decoding_callback
from services.common.runner import ServiceArgs, common_parser, run_service
from services.telemetry import Telemetry
from services.teleop.dashboard import Dashboard, TerminalDisplay
from services.teleop.keyboard import (
    HELP,
    KeyBindings,
    KeyboardError,
    KeyboardReader,
    KeyboardSource,
    check_steps,
)
from services.teleop.script import Planned, ScriptPlayer, ScriptSource
from services.teleop.status import BehindWatch, Change, Sent, roster_verdict

log = logging.getLogger(__name__)

PROCESS = "teleop"
ROSTER_BYTES = 64 * 1024
"""Largest roster decoded (256 robots' ids and states fit well within it)."""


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
        dashboard: Dashboard | None = None,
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
        self.dashboard = dashboard
        self._watched: CoordinatorStatus | None = None
        self._roster: Roster | None = None
        self._seen_roster: Roster | None = None

    def start(self) -> None:
        self._declared.append(
            self._session.declare_subscriber(
                keys.coordinator_status(self._fleet),
                decoding_callback(
                    CoordinatorStatus, self._on_status, self.problems, max_bytes=SMALL_MESSAGE_BYTES
                ),
            )
        )
        if self.dashboard is not None:
            self._declared.append(
                self._session.declare_subscriber(
                    keys.roster(self._fleet),
                    decoding_callback(
                        Roster,
                        lambda msg: self._mail.put_latest("roster", msg),
                        self.problems,
                        max_bytes=ROSTER_BYTES,
                    ),
                )
            )
        self._pub = self._session.declare_publisher(keys.teleop(self._fleet))
        if self.dashboard is not None:
            self.dashboard.start()
        self._source.start()
        log.info("teleop: %s mode on %s", self._source.name, keys.teleop(self._fleet))

    def _on_status(self, msg: CoordinatorStatus) -> None:
        now_s = time.monotonic()
        verdict = self._statuses.offer(msg.epoch, msg.seq, msg.stamp_ns, now_s)
        if verdict is Verdict.ACCEPT:
            self._mail.put_latest("status_at", now_s)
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
            self._show()
            return not self._source.finished
        self._holding = False
        while self._pending:
            self._publish(self._pending.popleft())
        self._show()
        return not self._source.finished

    @property
    def roster(self) -> Roster | None:
        """The newest roster of the coordinator whose status this loop follows."""
        return self._roster

    def _take_roster(self, status: CoordinatorStatus | None) -> None:
        epoch = None if status is None else status.epoch
        if self._roster is not None and epoch is not None and self._roster.epoch != epoch:
            self._roster = None  # the coordinator restarted: its line is not known yet
        msg: Roster | None = self._mail.latest("roster")
        if msg is None or msg is self._seen_roster:
            return
        self._seen_roster = msg
        why = roster_verdict(self._roster, msg, epoch)
        if why is None:
            self._roster = msg
        else:
            self.problems.warning(why, "dropped a roster (seq %d): %s", msg.seq, why)

    def _show(self, *, force: bool = False) -> None:
        """Feed the dashboard the newest status and roster, and redraw (at its own pace)."""
        dash = self.dashboard
        if dash is None:
            return
        status = self.status
        if status is not None and status is not self._watched:
            self._watched = status
            change = dash.on_status(status)
            if change is not None:
                self._behind_changed(change, status)
        self._take_roster(status)
        now_s = time.monotonic()
        arrived: float | None = self._mail.latest("status_at")
        age = None if arrived is None else now_s - arrived
        dash.draw(
            fleet=status,
            roster=self._roster,
            status_age_s=age,
            now_s=now_s,
            held=len(self._pending),
            force=force,
        )

    def _behind_changed(self, change: Change, status: CoordinatorStatus) -> None:
        assert self.dashboard is not None
        watch = self.dashboard.watch
        self._telemetry.set_time(status.stamp_ns)
        if change is Change.STARTED:
            text = f"fleet behind real time: {watch.reason}"
            log.warning("%s", text)
        else:
            text = f"fleet back in real time (behind for {watch.episode_s:.1f} s of frame time)"
            log.info("%s", text)
        self._telemetry.log_event("teleop", text)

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
        if self.dashboard is not None:
            self.dashboard.on_sent(planned.kind, planned.value)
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
                if self.dashboard is not None:
                    self._show(force=True)
                    self.dashboard.close()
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


def bindings_from(ns: argparse.Namespace, scenario: Scenario) -> KeyBindings:
    """The keys' steps, and the fastest the keyboard may ask: the line's slowest robot's limit."""
    top = slowest_kind(r.kind for r in scenario.robots).max_speed_mps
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


def make_dashboard(args: ServiceArgs, source: Source) -> Dashboard | None:
    """The keyboard's status line (None for the script: nobody watches its terminal)."""
    if not isinstance(source, KeyboardSource):
        return None
    slowest = slowest_kind(r.kind for r in args.scenario.robots)
    return Dashboard(
        TerminalDisplay(sys.stdin.fileno()),
        sent=Sent(speed_mps=source.speed_mps),
        max_speed_mps=source.bindings.max_speed_mps,
        limited_by=slowest.name,
        watch=BehindWatch(realtime=args.clock == "realtime"),
        help_text=HELP,
    )


def make_loop(args: ServiceArgs, session: zenoh.Session, telemetry: Telemetry) -> TeleopLoop:
    source = make_source(args)
    return TeleopLoop(
        session=session,
        fleet=args.fleet,
        telemetry=telemetry,
        source=source,
        dashboard=make_dashboard(args, source),
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    try:  # fail fast, before any session or recording opens
        check_steps(ns.turn_step_rad, ns.speed_step_mps)
        if ns.keyboard and not sys.stdin.isatty():
            raise KeyboardError("--keyboard needs a terminal on stdin")
    except KeyboardError as exc:
        log.error("conga-teleop: %s", exc)
        return 2
    return run_service(PROCESS, parser, make_loop, argv)
