"""The coordinator process: :class:`~conga.coordinator.CoordinatorCore` wired to Zenoh.

Callbacks only decode and hand messages to the :class:`Mailbox`: frames, odometry and the agents'
liveliness changes share one FIFO, filled on zenoh's receiving thread in link order; teleop
commands have their own FIFO. Every put and every telemetry call happens in ``step`` on the loop
thread. Each frame is checked for order (:data:`conga.freshness.FRAMES`: replays, frames far ahead
and strangers' streams are dropped and counted; a restarted source is followed again), computed
at once, and answered with one References message; the path and roster follow when due, and a
CoordinatorStatus (the fleet's clock and line for operators) ten times a second of frame time.

Start-up doubles as restart: before it subscribes to frames, ``start`` asks every agent for its
state (:func:`services.common.agent_query.query_agents`, bounded by ``restore_timeout_s``). If an
agent holds a path, the fleet is already running and the coordinator takes it over, cross-checked
(:mod:`conga.coordinator.restore`); otherwise it starts the scenario's line. Its liveliness token
comes last, so agents and mocap_sim only count on it once it can answer.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from conga import keys
from conga.agent_state import AgentSnapshot
from conga.coordinator import CoordinatorCore, FrameOutput
from conga.coordinator.restore import from_snapshots
from conga.freshness import FRAMES, StreamOrder, Verdict
from conga.messages import Frame, Message, Odometry, PathMessage, TeleopCommand
from services.common.agent_query import query_agents
from services.common.mailbox import Mailbox, RateLimitedLog
from services.common.receive import SMALL_MESSAGE_BYTES, decoding_callback, in_link_order
from services.common.runner import ServiceArgs
from services.coordinator.status import StatusKeeper
from services.telemetry import Telemetry
from services.telemetry.fleet import log_frame_output

log = logging.getLogger(__name__)

_INBOX = "inbox"
_TELEOP = "teleop"
# Deep enough for seconds of a stalled loop; a teleop command must never be pushed out.
_FIFO_DEPTH = 65536

Query = Callable[[zenoh.Session, str, float], dict[str, AgentSnapshot]]


@dataclass(frozen=True)
class _Alive:
    """An agent's liveliness token appeared or went (from the liveliness subscriber)."""

    robot_id: str
    alive: bool


@dataclass(frozen=True)
class _Arrived:
    """A frame and the wall time it arrived."""

    frame: Frame
    wall_s: float


class CoordinatorLoop:
    """The Service (start / step / close) of the coordinator."""

    def __init__(
        self,
        *,
        core: CoordinatorCore,
        session: zenoh.Session,
        telemetry: Telemetry,
        fleet: str,
        query: Query = query_agents,
        wall_clock_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self.core = core
        self.restored = False
        """Whether start() took over a running fleet (agents held a path)."""
        self._query = query
        self._session = session
        self._telemetry = telemetry
        self._fleet = keys.check_id(fleet, "fleet id")
        self._wall_s = wall_clock_s
        self._mailbox = Mailbox(fifo_depth=_FIFO_DEPTH)
        self._problems = RateLimitedLog(log)
        self._frames = StreamOrder(FRAMES)
        self._status = StatusKeeper(core.cfg.status_period_s)
        self._version = 0
        self._declared: list[Any] = []
        self._references_pub: zenoh.Publisher | None = None
        self._path_pub: zenoh.Publisher | None = None
        self._roster_pub: zenoh.Publisher | None = None
        self._status_pub: zenoh.Publisher | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._frames_done = 0

    @property
    def frames_processed(self) -> int:
        return self._frames_done

    def problem_counts(self) -> dict[str, int]:
        """Everything dropped so far: bad bytes (decode), frame order, and the core's reasons."""
        return {**self._problems.counts, **self.core.dropped}

    # --- Service ---------------------------------------------------------------------------------

    def start(self) -> None:
        s, f = self._session, self._fleet
        self._declared.append(
            s.liveliness().declare_subscriber(keys.all_alive(f), self._on_alive, history=True)
        )
        self._restore()
        # BLOCK, not the default DROP: under CPU load a dropped reference stalls every agent (and
        # the lockstep clock with them) for their wait budget; a put that waits costs less.
        block = zenoh.CongestionControl.BLOCK
        self._references_pub = s.declare_publisher(
            keys.references(f), express=True, congestion_control=block
        )
        self._path_pub = s.declare_publisher(keys.path(f), congestion_control=block)
        self._roster_pub = s.declare_publisher(keys.roster(f), congestion_control=block)
        self._status_pub = s.declare_publisher(keys.coordinator_status(f))
        inbox, problems = self._push_inbox, self._problems
        small = {"max_bytes": SMALL_MESSAGE_BYTES}
        self._declared += [
            s.declare_subscriber(
                keys.frames(f),
                in_link_order(decoding_callback(Frame, self._on_frame, problems, **small)),
            ),
            *(
                [
                    s.declare_subscriber(
                        keys.all_odom(f),
                        in_link_order(
                            decoding_callback(Odometry, inbox, problems, robot_key=True, **small)
                        ),
                    )
                ]
                if self.core.cfg.filters_poses
                else []
            ),
            s.declare_subscriber(
                keys.teleop(f),
                decoding_callback(TeleopCommand, self._push_teleop, problems, **small),
            ),
        ]
        if not self.restored:  # a restored core publishes both at its first frame, stamped then
            self._telemetry.set_time(0)
            self._publish_path(self.core.path_message(), changed=True)
            self._publish_roster(self.core.roster_message().encode())
        self._token = s.liveliness().declare_token(keys.coordinator_alive(f))
        log.info(
            "coordinator up (%s): fleet %s, epoch %d, line %s, path %d s %.2f..%.2f m",
            "took over a running fleet" if self.restored else "fresh start",
            f,
            self.core.epoch,
            " ".join(self.core.order),
            self.core.path_id,
            self.core.path.s_start_m,
            self.core.path.s_end_m,
        )

    def _restore(self) -> None:
        """Ask the agents what they hold; take the running fleet over if they hold a path."""
        cfg = self.core.cfg
        try:
            snapshots = self._query(self._session, self._fleet, cfg.restore_timeout_s)
        except zenoh.ZError as exc:
            log.warning("agent state query failed (%s): starting afresh", exc)
            return
        resume = from_snapshots(snapshots, cfg)
        if resume is None:
            log.info("%d agents answered, none holds a path: fresh start", len(snapshots))
            return
        for why in resume.rejected:
            log.warning("restart: not taken from the agents' state: %s", why)
        self.core = CoordinatorCore.resumed(cfg, resume, epoch=self.core.epoch)
        self.restored = True
        log.warning(
            "restart: %d agents answered; path %d, line %s, estop %s, stopped %s",
            len(snapshots),
            resume.path_id,
            " ".join(resume.order) or "empty",
            resume.estop,
            resume.stopped,
        )

    def step(self, timeout_s: float) -> bool:
        self._version = self._mailbox.wait(self._version, timeout_s)
        now_s = self._wall_s()
        for cmd in self._mailbox.drain(_TELEOP):
            why = self.core.on_teleop(cmd, now_s=now_s)
            if why is None:
                log.info(
                    "teleop %s %s queued for t=%.3f s", cmd.kind, cmd.value, cmd.stamp_ns * 1e-9
                )
            else:
                self._problems.warning(
                    why, "dropped a teleop command (%s seq %d): %s", cmd.source, cmd.seq, why
                )
        for msg in self._mailbox.drain(_INBOX):
            if isinstance(msg, _Alive):
                if not self.core.on_alive(msg.robot_id, msg.alive):
                    self._problems.warning("alive", "liveliness of unknown robot %r", msg.robot_id)
            elif isinstance(msg, _Arrived):
                self._frame(msg)
            elif isinstance(msg, Odometry) and not self.core.on_odometry(msg):
                self._problems.warning("odometry", "dropped odometry of robot %r", msg.robot_id)
        return True

    def _frame(self, arrived: _Arrived) -> None:
        frame = arrived.frame
        verdict = self._frames.offer(
            (frame.source, frame.epoch), frame.frame, frame.stamp_ns, self._wall_s()
        )
        if verdict is not Verdict.ACCEPT:
            self._problems.warning(
                f"frame_{verdict}",
                "dropped frame %d of %s/%d: %s (following %s, frame %s)",
                frame.frame, frame.source, frame.epoch, verdict, self._frames.epoch,
                self._frames.number,
            )  # fmt: skip
            return
        started = time.perf_counter()
        out = self.core.on_frame(frame)
        self._publish(out)
        self._status.frame_done(
            stamp_ns=frame.stamp_ns,
            arrived_s=arrived.wall_s,
            done_s=self._wall_s(),
            compute_s=time.perf_counter() - started,
        )
        self._publish_status(frame)

    def close(self) -> None:
        """Withdraw the liveliness token first, so agents and mocap_sim notice at once."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for sub in self._declared:
            sub.undeclare()
        self._declared.clear()
        for pub in (self._references_pub, self._path_pub, self._roster_pub, self._status_pub):
            if pub is not None:
                pub.undeclare()
        self._references_pub = self._path_pub = self._roster_pub = self._status_pub = None
        log.info(
            "coordinator closed after %d frames; dropped %s",
            self._frames_done,
            self.problem_counts(),
        )

    # --- callbacks (zenoh threads: hand over, never block) ----------------------------------------

    def _on_frame(self, frame: Frame) -> None:
        self._mailbox.push(_INBOX, _Arrived(frame, self._wall_s()))

    def _push_inbox(self, msg: Message) -> None:
        self._mailbox.push(_INBOX, msg)

    def _push_teleop(self, msg: TeleopCommand) -> None:
        self._mailbox.push(_TELEOP, msg)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            robot = keys.robot_from_key(str(sample.key_expr))
        except ValueError:
            self._problems.warning("alive", "liveliness on a bad key %s", sample.key_expr)
            return
        self._mailbox.push(_INBOX, _Alive(robot, sample.kind == zenoh.SampleKind.PUT))

    # --- loop thread --------------------------------------------------------------------------------

    def _publish(self, out: FrameOutput) -> None:
        self._frames_done += 1
        if self._references_pub is not None:
            self._references_pub.put(out.references.encode())
        if out.path is not None:
            self._publish_path(out.path, changed=out.path_changed)
        if out.roster is not None:
            self._publish_roster(out.roster.encode())
        tm = self._telemetry
        tm.set_time(out.stamp_ns)
        log_frame_output(tm, out)
        for event in out.events:
            log.info("t=%.3f s %s: %s", out.stamp_ns * 1e-9, event.category, event.text)

    def _publish_path(self, msg: PathMessage, *, changed: bool) -> None:
        if self._path_pub is not None:
            self._path_pub.put(msg.encode())
        if changed:
            self._telemetry.log_path(msg.samples_xy)

    def _publish_roster(self, data: bytes) -> None:
        if self._roster_pub is not None:
            self._roster_pub.put(data)

    def _publish_status(self, frame: Frame) -> None:
        core = self.core
        msg = self._status.message_if_due(
            epoch=core.epoch,
            frame=frame,
            origin_ns=core.origin_ns or 0,
            order=core.order,
            v_cmd_mps=core.v_cmd_mps,
            v_line_mps=core.v_line_mps,
            estop=core.estopped,
            stopped=core.stopped,
        )
        if msg is not None and self._status_pub is not None:
            self._status_pub.put(msg.encode())


def build(args: ServiceArgs, session: zenoh.Session, telemetry: Telemetry) -> CoordinatorLoop:
    """The factory :func:`services.common.runner.run_service` calls."""
    core = CoordinatorCore.from_scenario(args.scenario, epoch=time.time_ns())
    return CoordinatorLoop(core=core, session=session, telemetry=telemetry, fleet=args.fleet)
