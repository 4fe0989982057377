"""The coordinator process: :class:`~conga.coordinator.CoordinatorCore` wired to Zenoh.

Every subscriber (frames, odometry, teleop, the agents' liveliness) feeds one
:class:`~services.common.inbox.Inbox` in link order; ``step`` decodes and handles each sample on
the loop's own thread, where every put and every telemetry call happens too. Each frame is checked for order (:data:`conga.freshness.FRAMES`: replays, frames far ahead
and strangers' streams are dropped and counted; a restarted source is followed again), computed
at once, and answered with one References message; the path and roster follow when due, and a
CoordinatorStatus (the fleet's clock and line for operators) ten times a second of frame time.
Then, below the agents' priority (:class:`~services.common.yielding.Yielding`: they are still
computing their commands for this frame), the frame's telemetry and the next frame's path work
(:meth:`~conga.coordinator.CoordinatorCore.after_frame`).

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
from typing import Any

import zenoh

from conga import input_record as ir
from conga import keys
from conga.agent_state import AgentSnapshot
from conga.coordinator import CoordinatorCore, FrameOutput
from conga.coordinator.restore import from_snapshots
from conga.freshness import FRAMES, StreamOrder, Verdict
from conga.geometry import Pose2D
from conga.liveliness_gate import LivelinessGate
from conga.messages import Frame, Odometry, PathMessage, TeleopCommand
from conga.scenario import Scenario
from conga.startup import path_from_poses
from conga.tomlcheck import ScenarioError
from services.common.agent_query import query_agents
from services.common.inbox import Inbox
from services.common.input_log import InputLog, path_for
from services.common.mailbox import RateLimitedLog
from services.common.receive import SMALL_MESSAGE_BYTES, decoding_callback
from services.common.runner import ServiceArgs
from services.common.yielding import Yielding
from services.coordinator.status import StatusKeeper
from services.telemetry import Telemetry
from services.telemetry.fleet import log_frame_output

log = logging.getLogger(__name__)

# Deep enough for seconds of a stalled loop; a teleop command must never be pushed out.
_INBOX_DEPTH = 65536

Query = Callable[[zenoh.Session, str, float], dict[str, AgentSnapshot]]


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
        measured_start: Scenario | None = None,
        input_log: InputLog | None = None,
    ) -> None:
        self.core = core
        self._input_log = input_log
        """Every call into the core, for ``conga replay --out`` (:mod:`conga.input_record`)."""
        self._measured_start = measured_start
        """A site without a simulator: the line starts where the robots are first measured
        (until then ``core`` is a placeholder and no references go out)."""
        self._seen: dict[str, Pose2D] = {}
        self._alive_now: dict[str, bool] = {}
        self._gate = LivelinessGate()  # the router's loss is not every agent's death
        self._early_teleop: list[TeleopCommand] = []
        self.restored = False
        """Whether start() took over a running fleet (agents held a path)."""
        self._query = query
        self._session = session
        self._telemetry = telemetry
        self._fleet = keys.check_id(fleet, "fleet id")
        self._wall_s = wall_clock_s
        self._inbox = Inbox(max_queued=_INBOX_DEPTH)
        self._problems = RateLimitedLog(log)
        self._frames = StreamOrder(FRAMES)
        self._status = StatusKeeper(core.cfg.status_period_s)
        self._yielding = Yielding()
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
            s.liveliness().declare_subscriber(
                keys.all_alive(f), self._inbox.callback(self._on_alive), history=True
            )
        )
        info = getattr(s, "info", None)  # a test's fake session has no router to lose
        if info is not None:
            self._declared.append(
                info.declare_transport_events_listener(
                    self._inbox.callback(self._on_transport), history=True
                )
            )
        self._restore()
        if self._input_log is not None:
            how = "restored" if self.restored else "scenario"
            self._input_log.add(ir.CoreStart(how=how, epoch=self.core.epoch))
        # BLOCK, not the default DROP: under CPU load a dropped reference stalls every agent (and
        # the lockstep clock with them) for their wait budget; a put that waits costs less.
        block = zenoh.CongestionControl.BLOCK
        self._references_pub = s.declare_publisher(
            keys.references(f), express=True, congestion_control=block
        )
        self._path_pub = s.declare_publisher(keys.path(f), congestion_control=block)
        self._roster_pub = s.declare_publisher(keys.roster(f), congestion_control=block)
        self._status_pub = s.declare_publisher(keys.coordinator_status(f))
        inbox, problems = self._inbox, self._problems
        small = {"max_bytes": SMALL_MESSAGE_BYTES}
        self._declared += [
            inbox.subscribe(
                s, keys.frames(f), decoding_callback(Frame, self._on_frame, problems, **small)
            ),
            *(
                [
                    inbox.subscribe(
                        s,
                        keys.all_odom(f),
                        decoding_callback(
                            Odometry, self._on_odometry, problems, robot_key=True, **small
                        ),
                    )
                ]
                if self.core.cfg.filters_poses
                else []
            ),
            inbox.subscribe(
                s,
                keys.teleop(f),
                decoding_callback(TeleopCommand, self._on_teleop, problems, **small),
            ),
        ]
        if self.restored:
            self._measured_start = None  # the running fleet's path, not a new one
        if not self.restored and self._measured_start is None:
            # a restored core publishes both at its first frame; a site's once it has a path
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
        self._inbox.pump(timeout_s)
        self._release_tokens(at_frame=False)
        return True

    def _release_tokens(self, *, at_frame: bool) -> None:
        """Agents' token DELETEs the gate no longer holds go to the core (a lost router's stay)."""
        for robot in self._gate.due(self._wall_s(), at_frame=at_frame):
            self._tell_alive(robot, False)

    def _on_teleop(self, cmd: TeleopCommand) -> None:
        if self._measured_start is not None:
            self._early_teleop.append(cmd)  # offered to the real core when it exists
        now_s = self._wall_s()
        if self._input_log is not None:
            self._input_log.add(ir.CoordinatorTeleop(now_s=now_s, cmd=cmd))
        why = self.core.on_teleop(cmd, now_s=now_s)
        if why is None:
            log.info("teleop %s %s queued for t=%.3f s", cmd.kind, cmd.value, cmd.stamp_ns * 1e-9)
        else:
            self._problems.warning(
                why, "dropped a teleop command (%s seq %d): %s", cmd.source, cmd.seq, why
            )

    def _on_odometry(self, msg: Odometry) -> None:
        if self._input_log is not None:
            self._input_log.add(ir.CoordinatorOdometry(odom=msg))
        if not self.core.on_odometry(msg):
            self._problems.warning("odometry", "dropped odometry of robot %r", msg.robot_id)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            robot = keys.robot_from_key(str(sample.key_expr))
        except ValueError:
            self._problems.warning("alive", "liveliness on a bad key %s", sample.key_expr)
            return
        alive = sample.kind == zenoh.SampleKind.PUT
        self._alive_now[robot] = alive
        if self._gate.token(robot, alive, self._wall_s()):
            self._tell_alive(robot, alive)

    def _tell_alive(self, robot: str, alive: bool) -> None:
        if self._input_log is not None:
            self._input_log.add(ir.CoordinatorAlive(robot_id=robot, alive=alive))
        if not self.core.on_alive(robot, alive):
            self._problems.warning("alive", "liveliness of unknown robot %r", robot)

    def _on_transport(self, event: Any) -> None:
        if event.transport.whatami != zenoh.WhatAmI.ROUTER:
            return
        up = event.kind == zenoh.SampleKind.PUT
        self._gate.router(str(event.transport.zid), up, self._wall_s())
        if self._gate.cut_off:
            log.warning("lost the router: the agents' tokens went with it, not the agents")
        elif up:
            log.info("router %s connected", event.transport.zid)

    def _on_frame(self, frame: Frame) -> None:
        arrived_s = self._wall_s()
        verdict = self._frames.offer(
            (frame.source, frame.epoch), frame.frame, frame.stamp_ns, arrived_s
        )
        if verdict is not Verdict.ACCEPT:
            self._problems.warning(
                f"frame_{verdict}",
                "dropped frame %d of %s/%d: %s (following %s, frame %s)",
                frame.frame, frame.source, frame.epoch, verdict, self._frames.epoch,
                self._frames.number,
            )  # fmt: skip
            return
        self._release_tokens(at_frame=True)
        if self._measured_start is not None and not self._start_from(frame):
            return
        started = time.perf_counter()
        out = self.core.on_frame(frame)
        if self._input_log is not None:
            self._input_log.add(ir.CoordinatorFrame(frame=frame, references=out.references))
        self._publish(out)
        self._status.frame_done(
            stamp_ns=frame.stamp_ns,
            arrived_s=arrived_s,
            done_s=self._wall_s(),
            compute_s=time.perf_counter() - started,
        )
        self._publish_status(frame)
        # What is not for this frame runs below the agents still computing their commands for
        # it: the telemetry, and the next frame's path work (a turn's re-plan, road ahead,
        # pruning; the replay calls after_frame at the same point).
        with self._yielding:
            self._log_output(out)
            self.core.after_frame()

    def _start_from(self, frame: Frame) -> bool:
        """A site's line starts from the robots' measured poses: once every robot has been seen
        (and they stand in line order), the real core replaces the placeholder."""
        scenario = self._measured_start
        assert scenario is not None
        for body in frame.bodies:
            if body.valid and body.robot_id in self.core.cfg.robot_ids:
                self._seen[body.robot_id] = Pose2D(body.x_m, body.y_m, body.theta_rad)
        try:
            path, s_lead = path_from_poses(scenario, self._seen)
        except ScenarioError as exc:
            self._problems.warning("start", "waiting to start the line: %s", exc)
            return False
        old = self.core
        self.core = CoordinatorCore(old.cfg, path, s_lead, epoch=old.epoch)
        self._measured_start = None
        now_s = self._wall_s()
        if self._input_log is not None:
            poses = {rid: (p.x_m, p.y_m, p.theta_rad) for rid, p in self._seen.items()}
            self._input_log.add(ir.CoreStart(how="measured", epoch=old.epoch, now_s=now_s,
                                             poses=poses, alive=dict(self._alive_now)))  # fmt: skip
        for rid, alive in self._alive_now.items():
            self.core.on_alive(rid, alive)
        for cmd in self._early_teleop:
            self.core.on_teleop(cmd, now_s=now_s)
        self._early_teleop.clear()
        self._publish_path(self.core.path_message(), changed=True)
        log.info(
            "line starts where the robots stand: path s 0..%.2f m, leader %s at s %.2f m",
            path.s_end_m, self.core.order[0], s_lead,
        )  # fmt: skip
        return True

    def close(self) -> None:
        """Withdraw the liveliness token first, so agents and mocap_sim notice at once."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for sub in self._declared:
            sub.undeclare()
        self._declared.clear()
        self._inbox.drain()  # nothing handled after close
        for pub in (self._references_pub, self._path_pub, self._roster_pub, self._status_pub):
            if pub is not None:
                pub.undeclare()
        self._references_pub = self._path_pub = self._roster_pub = self._status_pub = None
        if self._input_log is not None:
            self._input_log.close()
        log.info(
            "coordinator closed after %d frames; dropped %s",
            self._frames_done,
            self.problem_counts(),
        )

    # --- loop thread --------------------------------------------------------------------------------

    def _publish(self, out: FrameOutput) -> None:
        self._frames_done += 1
        if self._references_pub is not None:
            self._references_pub.put(out.references.encode())
        if out.path is not None:
            self._publish_path(out.path, changed=False)  # the map's path: in _log_output
        if out.roster is not None:
            self._publish_roster(out.roster.encode())

    def _log_output(self, out: FrameOutput) -> None:
        tm = self._telemetry
        tm.set_time(out.stamp_ns)
        log_frame_output(tm, out)
        if out.path is not None and out.path_changed:
            self._telemetry.log_path(out.path.samples_xy)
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
    scenario = args.scenario
    core = CoordinatorCore.from_scenario(scenario, epoch=time.time_ns())
    measured = scenario if scenario.localisation.source != "sim" else None
    header = ir.Header(
        version=ir.FORMAT_VERSION, role="coordinator", process=args.process, clock=args.clock
    )
    return CoordinatorLoop(
        core=core,
        session=session,
        telemetry=telemetry,
        fleet=args.fleet,
        measured_start=measured,
        input_log=InputLog(path_for(args.run_dir, args.process), header),
    )
