"""The coordinator process: :class:`~services.coordinator.core.CoordinatorCore` wired to Zenoh.

Callbacks only decode and hand messages to the :class:`Mailbox`: poses and ticks share one FIFO,
filled on zenoh's receiving thread (:func:`~services.common.bus.in_link_order`), so the loop sees
them in the order mocap_sim published them (a tick's poses before its ``Tick``); agents' liveliness
changes (``keys.all_alive``, with history) go into the same FIFO; teleop commands have their own
FIFO. Every put and every telemetry call happens in ``step`` on the loop thread.

Start-up doubles as restart: before it subscribes to poses and ticks, ``start`` asks every agent
for its state (:func:`services.robot_agent.state.query_agents`, bounded by ``restore_timeout_s``).
If an agent holds a path, the fleet is already running and the coordinator takes it over
(:mod:`.restore`); otherwise it starts the scenario's line. Its liveliness token comes last, so
agents and mocap_sim only count on it once it can answer.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from conga import keys
from conga.messages import Message, Odometry, PathMessage, Pose, Roster, TeleopCommand, Tick
from conga.telemetry import Telemetry
from services.common.bus import Mailbox, RateLimitedLog, decoding_callback, in_link_order
from services.common.runner import ServiceArgs
from services.coordinator.core import CoordinatorCore, TickOutput
from services.coordinator.restore import from_snapshots
from services.robot_agent.state import AgentSnapshot, query_agents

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
    ) -> None:
        self.core = core
        self.restored = False
        """Whether start() took over a running fleet (agents held a path)."""
        self._query = query
        self._session = session
        self._telemetry = telemetry
        self._fleet = keys.check_id(fleet, "fleet id")
        self._mailbox = Mailbox(fifo_depth=_FIFO_DEPTH)
        self._problems = RateLimitedLog(log)
        self._version = 0
        self._declared: list[Any] = []
        self._reference_pubs: dict[str, zenoh.Publisher] = {}
        self._path_pub: zenoh.Publisher | None = None
        self._roster_pub: zenoh.Publisher | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._ticks = 0

    @property
    def ticks_processed(self) -> int:
        return self._ticks

    def problem_counts(self) -> dict[str, int]:
        """Everything dropped so far: bad bytes (decode) and the core's reasons."""
        return {**self._problems.counts, **self.core.dropped}

    # --- Service ---------------------------------------------------------------------------------

    def start(self) -> None:
        s, f = self._session, self._fleet
        self._declared.append(
            s.liveliness().declare_subscriber(keys.all_alive(f), self._on_alive, history=True)
        )
        self._restore()
        # BLOCK, not the default DROP: under CPU load a dropped reference stalls that robot's agent
        # (and the lockstep clock with it) for its reference_wait_s; a put that waits costs less.
        block = zenoh.CongestionControl.BLOCK
        for rid in self.core.cfg.robot_ids:
            self._reference_pubs[rid] = s.declare_publisher(
                keys.reference(f, rid), express=True, congestion_control=block
            )
        self._path_pub = s.declare_publisher(keys.path(f), congestion_control=block)
        self._roster_pub = s.declare_publisher(keys.roster(f), congestion_control=block)
        inbox, problems = self._push_inbox, self._problems
        self._declared += [
            s.declare_subscriber(
                keys.all_poses(f),
                in_link_order(decoding_callback(Pose, inbox, problems, robot_key=True)),
            ),
            s.declare_subscriber(
                keys.tick(f), in_link_order(decoding_callback(Tick, inbox, problems))
            ),
            *(
                [
                    s.declare_subscriber(
                        keys.all_odom(f),
                        in_link_order(decoding_callback(Odometry, inbox, problems, robot_key=True)),
                    )
                ]
                if self.core.cfg.filters_poses
                else []
            ),
            s.declare_subscriber(
                keys.teleop(f), decoding_callback(TeleopCommand, self._push_teleop, problems)
            ),
        ]
        if not self.restored:  # a restored core publishes both at its first tick, stamped then
            self._telemetry.set_time(0)
            self._publish_path(self.core.path_message(), changed=True)
            self._publish_roster(self.core.roster_message())
        self._token = s.liveliness().declare_token(keys.coordinator_alive(f))
        log.info(
            "coordinator up (%s): fleet %s, line %s, path %d s %.2f..%.2f m",
            "took over a running fleet" if self.restored else "fresh start",
            f,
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
        resume = from_snapshots(snapshots, cfg.robot_ids)
        if resume is None:
            log.info("%d agents answered, none holds a path: fresh start", len(snapshots))
            return
        self.core = CoordinatorCore.resumed(cfg, resume)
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
        for cmd in self._mailbox.drain(_TELEOP):
            if self.core.on_teleop(cmd):
                log.info(
                    "teleop %s %s queued for t=%.3f s", cmd.kind, cmd.value, cmd.stamp_ns * 1e-9
                )
            else:
                self._problems.warning(
                    "old_teleop",
                    "dropped a replayed teleop command (%s seq %d)",
                    cmd.source,
                    cmd.seq,
                )
        for msg in self._mailbox.drain(_INBOX):
            if isinstance(msg, _Alive):
                if not self.core.on_alive(msg.robot_id, msg.alive):
                    self._problems.warning("alive", "liveliness of unknown robot %r", msg.robot_id)
            elif isinstance(msg, Tick):
                out = self.core.on_tick(msg)
                if out is None:
                    self._problems.warning("old_tick", "ignored tick %d (not newer)", msg.tick)
                else:
                    self._publish(out)
            elif isinstance(msg, Odometry):
                if not self.core.on_odometry(msg):
                    self._problems.warning("odometry", "dropped odometry of robot %r", msg.robot_id)
            elif not self.core.on_pose(msg):
                self._problems.warning("pose", "dropped a pose of robot %r", msg.robot_id)
        return True

    def close(self) -> None:
        """Withdraw the liveliness token first, so agents and mocap_sim notice at once."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for sub in self._declared:
            sub.undeclare()
        self._declared.clear()
        for pub in (*self._reference_pubs.values(), self._path_pub, self._roster_pub):
            if pub is not None:
                pub.undeclare()
        self._reference_pubs.clear()
        self._path_pub = self._roster_pub = None
        log.info(
            "coordinator closed after %d ticks; dropped %s", self._ticks, self.problem_counts()
        )

    # --- callbacks (zenoh threads: hand over, never block) ----------------------------------------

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

    def _publish(self, out: TickOutput) -> None:
        self._ticks += 1
        for ref in out.references:
            self._reference_pubs[ref.robot_id].put(ref.encode())
        tm = self._telemetry
        tm.set_time(out.stamp_ns)
        if out.path is not None:
            self._publish_path(out.path, changed=out.path_changed)
        if out.roster is not None:
            self._publish_roster(out.roster)
        log_tick_output(tm, out)
        for event in out.events:
            log.info("t=%.3f s %s: %s", out.stamp_ns * 1e-9, event.category, event.text)

    def _publish_path(self, msg: PathMessage, *, changed: bool) -> None:
        if self._path_pub is not None:
            self._path_pub.put(msg.encode())
        if changed:
            self._telemetry.log_path(msg.samples_xy)

    def _publish_roster(self, msg: Roster) -> None:
        if self._roster_pub is not None:
            self._roster_pub.put(msg.encode())


def log_tick_output(tm: Telemetry, out: TickOutput) -> None:
    """A tick's references, measured s, gaps, speeds and events into the recording (the time
    set by the caller); shared with the in-process fleet (:mod:`services.mocap_sim.locomotion_fleet`)."""
    for ref in out.references:
        tm.log_reference(ref.robot_id, ref.x_m, ref.y_m, ref.theta_rad, ref.s_m)
    for rid, s_m in out.s_measured_m.items():
        tm.log_scalar(f"robots/{rid}/s_measured", s_m)
    for rid, gap_m in out.gaps_m.items():
        tm.log_gap(rid, gap_m)
    tm.log_scalar("teleop/v_cmd", out.v_cmd_mps)
    tm.log_scalar("fleet/v_line", out.v_line_mps)
    for event in out.events:
        tm.log_event(event.category, event.text)


def build(args: ServiceArgs, session: zenoh.Session, telemetry: Telemetry) -> CoordinatorLoop:
    """The factory :func:`services.common.runner.run_service` calls."""
    core = CoordinatorCore.from_scenario(args.scenario)
    return CoordinatorLoop(core=core, session=session, telemetry=telemetry, fleet=args.fleet)
