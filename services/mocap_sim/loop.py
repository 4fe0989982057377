"""mocap_sim's loop: the simulated world, its motion-capture system, and the simulated bases.

Per tick k (sim time t_k = k * dt, dt = 1 / [mocap] rate_hz):

1. apply the faults now due; read ground truth (into this process's recording only: truth never
   travels on the bus) and every base's odometry; publish the odometry (one message per simulated
   base: what its ROS driver would publish);
2. publish the frames due now (:mod:`.frames`: usually one, measured ``latency`` ago);
3. lockstep: wait until every agent that was live when the last frame went out has answered it, or
   ``lockstep_timeout_s`` (wall) has passed (each missing answer is lost); realtime: wait for the
   wall deadline of tick k+1 (a tick whose own work overran its period counts an overrun);
4. hand each robot its command (:mod:`.commands`), step physics to t_{k+1}, k += 1.

A tick with no frame due (a delay window holding frames back) is stepped without waiting: the
bases keep their last command, as real ones would. Faults: ``FaultEvent`` mocap_dropout /
mocap_delay / stall on ``keys.faults`` take effect at the first tick stamped at or after the event
(:mod:`.fault_events`). Bad input: garbage, oversized and other robots' commands, replays and
absurd counters are dropped and counted, never applied, never answers or latency samples.

``step()`` does at most one tick and waits at most its ``timeout_s``, so the runner can stop it
promptly. It returns False once t_k >= duration_s, after logging the summary.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import zenoh

from conga import entities, events, keys
from conga.geometry import Pose2D
from conga.messages import DecodeError, FaultEvent, Frame, VelocityCommand
from conga.scenario import CLOCKS, Scenario
from services.common.inbox import Inbox
from services.common.mailbox import RateLimitedLog
from services.common.receive import SMALL_MESSAGE_BYTES, decoding_callback
from services.common.yielding import Yielding
from services.mocap_sim import fault_events
from services.mocap_sim.commands import Arrived, CommandIntake
from services.mocap_sim.config import MocapSimConfig
from services.mocap_sim.standin import RosStandIn
from services.simulation.frames import FrameMaker
from services.simulation.noise import NS_PER_S, MocapModel, NoiseConfig
from services.simulation.plant import Plant
from services.simulation.robots import check_supported
from services.telemetry import Telemetry

log = logging.getLogger(__name__)

PROCESS = "mocap_sim"


class MocapSimError(RuntimeError):
    """A loop call out of order, or a setting the loop cannot run with."""


@dataclass(frozen=True, kw_only=True)
class MocapStats:
    """Counters of a run so far (latency over every command that named its frame's wall time)."""

    ticks: int
    frames: int
    lost_commands: int
    late_commands: int
    deadline_misses: int
    overruns: int
    garbage_messages: int
    unknown_robot_messages: int
    replayed_commands: int
    fault_events: int
    faults_applied: int
    bad_faults: int
    latency_samples: int
    latency_p50_ms: float
    latency_p99_ms: float
    first_tick_wall_ns: int = 0
    """``time.time_ns()`` when frame 0 went out (0: not yet)."""
    ticking_s: float = 0.0
    """Wall seconds from frame 0 going out to the newest frame going out (monotonic clock)."""

    def summary(self) -> str:
        return (
            f"ticks={self.ticks} frames={self.frames} lost_commands={self.lost_commands} "
            f"late_commands={self.late_commands} deadline_misses={self.deadline_misses} "
            f"overruns={self.overruns} garbage={self.garbage_messages} "
            f"unknown_robot={self.unknown_robot_messages} replayed={self.replayed_commands} "
            f"faults={self.faults_applied} bad_faults={self.bad_faults} latency_ms "
            f"p50={self.latency_p50_ms:.2f} p99={self.latency_p99_ms:.2f} "
            f"(n={self.latency_samples}) ticking_s={self.ticking_s:.3f} "
            f"first_tick_wall_ns={self.first_tick_wall_ns}"
        )


class MocapSimLoop:
    """The mocap_sim service object: ``start()``, ``step(timeout_s)``, ``close()``."""

    def __init__(
        self,
        *,
        scenario: Scenario,
        session: zenoh.Session,
        telemetry: Telemetry,
        fleet: str = keys.DEFAULT_FLEET,
        clock: str | None = None,
        duration_s: float | None = None,
        config: MocapSimConfig | None = None,
    ) -> None:
        check_supported(scenario)
        self._clock = clock or scenario.run.clock
        if scenario.sim.stand_in and self._clock != "realtime":
            raise MocapSimError(
                "[sim] stand_in: the simulator stands in for ROS 2 robots in realtime only "
                "(their commands name no frame for a lockstep clock); use --clock realtime"
            )
        if self._clock not in CLOCKS:
            raise MocapSimError(f"clock must be one of {', '.join(CLOCKS)}, got {self._clock!r}")
        duration = scenario.run.duration_s if duration_s is None else duration_s
        if not (math.isfinite(duration) and duration > 0.0):
            raise MocapSimError(f"duration_s must be finite and > 0, got {duration!r}")
        self._scenario = scenario
        self._session = session
        self._telemetry = telemetry
        self._fleet = keys.check_id(fleet, "fleet id")
        self._cfg = config or MocapSimConfig()
        self._ids = scenario.robot_ids
        self._dt_ns = round(NS_PER_S / scenario.mocap.rate_hz)
        self._end_tick = -(-round(duration * NS_PER_S) // self._dt_ns)  # first k with t_k >= T
        self._model = MocapModel(
            NoiseConfig.from_spec(scenario.mocap), self._ids, dt_ns=self._dt_ns
        )
        self._epoch = time.time_ns()
        self._maker = FrameMaker(self._ids, dt_ns=self._dt_ns, epoch=self._epoch)
        self._inbox = Inbox(max_queued=4096)
        self._alive: dict[str, bool] = {}
        self._coordinator_alive = False
        self._fault_queue: list[FaultEvent] = []
        self._problems = RateLimitedLog(log)
        self._yielding = Yielding()
        self._intake = CommandIntake(self._ids, self._problems)
        self._plant: Plant | None = None
        self._declared: list[zenoh.Subscriber[None]] = []
        self._frames_pub: zenoh.Publisher | None = None
        self._standin: RosStandIn | None = None
        self._odom_pubs: dict[str, zenoh.Publisher] = {}
        # clock state
        self._tick: int | None = None
        self._frame: Frame | None = None  # the last frame published
        self._frame_sent_this_tick = False
        self._finished = False
        self._closed = False
        self._start_wall_s = 0.0
        self._tick_wall_s = 0.0  # monotonic, when the current tick's frames went out
        self._deadline_wall_s = 0.0  # realtime: when the next tick is due
        self._live: set[str] = set()
        self._waiting_logged = False
        self._faults = fault_events.FaultSchedule()
        self._faults_applied = 0
        self._fault_events = 0  # received and decoded (counted on zenoh's thread)
        self._ticks = 0
        self._first_tick_s = 0.0
        self._first_tick_wall_ns = 0
        self._frames = 0
        self._overruns = 0

    # -- public view ---------------------------------------------------------------------------

    @property
    def tick(self) -> int | None:
        """The tick last published (None before tick 0)."""
        return self._tick

    @property
    def dt_ns(self) -> int:
        return self._dt_ns

    @property
    def end_tick(self) -> int:
        """The first tick at or after duration_s (it is never published)."""
        return self._end_tick

    @property
    def finished(self) -> bool:
        return self._finished

    @property
    def model(self) -> MocapModel:
        return self._model

    @property
    def epoch(self) -> int:
        return self._epoch

    def truth(self, robot_id: str) -> Pose2D:
        """Ground truth of a robot after the last physics step."""
        if self._plant is None or robot_id not in self._plant.robot_ids:
            raise MocapSimError(f"robot {robot_id!r} is not simulated (did start() run?)")
        return self._plant.truth(robot_id)

    def stats(self) -> MocapStats:
        counts = self._problems.counts
        p50, p99 = self._intake.latency_percentiles()
        return MocapStats(
            ticks=self._ticks,
            frames=self._frames,
            lost_commands=self._intake.lost,
            late_commands=self._intake.late,
            # Every answer not here when its frame's time was up: in lockstep the wait timed
            # out, in realtime it came late (``late_commands``, counted when it arrives) or never.
            deadline_misses=self._intake.lost,
            overruns=self._overruns,
            garbage_messages=counts.get("garbage", 0),
            unknown_robot_messages=counts.get("unknown_robot", 0),
            replayed_commands=counts.get("command_old", 0),
            fault_events=self._fault_events,
            faults_applied=self._faults_applied,
            bad_faults=counts.get("bad_fault", 0) + counts.get("decode", 0),
            latency_samples=len(self._intake.latency_ms),
            latency_p50_ms=p50,
            latency_p99_ms=p99,
            first_tick_wall_ns=self._first_tick_wall_ns,
            ticking_s=self._tick_wall_s - self._first_tick_s if self._ticks else 0.0,
        )

    def inject_dropout(self, robot_id: str, until_s: float) -> None:
        """Fault: no mocap frames for ``robot_id`` measured before sim time ``until_s``."""
        self._model.set_dropout(robot_id, until_s)
        self._telemetry.log_event("fault", f"mocap dropout {robot_id} until {until_s:.3f} s")

    def inject_delay(self, delay_ms: float, until_s: float) -> None:
        """Fault: ``delay_ms`` extra mocap latency for frames measured before ``until_s``."""
        self._model.set_extra_delay(delay_ms, until_s)
        self._telemetry.log_event("fault", f"mocap delay +{delay_ms:.1f} ms until {until_s:.3f} s")

    def inject_stall(self, robot_id: str, until_s: float) -> None:
        """Fault: ``robot_id``'s wheels are held still until sim time ``until_s`` (its agent keeps
        commanding; its odometry sees the wheels stopped), e.g. a robot blocked by an obstacle."""
        assert self._plant is not None
        self._plant.stall(robot_id, until_s)
        self._telemetry.log_event("fault", f"{robot_id} stalled until {until_s:.3f} s")

    # -- service protocol ----------------------------------------------------------------------

    def start(self) -> None:
        if self._plant is not None:
            raise MocapSimError("start() called twice")
        self._plant = Plant(
            self._scenario,
            dt_ns=self._dt_ns,
            settle_s=self._cfg.settle_s,
            gui=self._cfg.gui,
            epoch=self._epoch,
        )
        self._declare()
        self._telemetry.log_scene({r.robot_id: r.kind for r in self._scenario.robots})
        self._start_wall_s = time.monotonic()
        log.info(
            "%s: %d robots, %s clock, dt %.2f ms, %d ticks, physics %.0f Hz, latency %d ticks, "
            "epoch %d",
            self._scenario.name, len(self._ids), self._clock, self._dt_ns / 1e6, self._end_tick,
            self._scenario.run.physics_hz, self._model.base_latency_ticks(), self._epoch,
        )  # fmt: skip

    def step(self, timeout_s: float) -> bool:
        if self._plant is None or self._closed:
            raise MocapSimError("step() needs start() and must not follow close()")
        if self._finished:
            return False
        step_end_s = time.monotonic() + max(0.0, timeout_s)
        if self._tick is None:
            if self._wait_ready(step_end_s):
                self._publish_tick(0)
            return True
        if not self._wait_commands(step_end_s):
            return True
        self._advance()
        next_tick = self._tick + 1
        if next_tick >= self._end_tick:
            self._finish(next_tick)
            return False
        self._publish_tick(next_tick)
        return True

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._tick is not None and not self._finished:
            self._log_summary(self._tick, "stopped early")
        for sub in self._declared:
            sub.undeclare()
        self._declared.clear()
        for pub in (self._frames_pub, *self._odom_pubs.values()):
            if pub is not None:
                pub.undeclare()
        if self._standin is not None:
            self._standin.close()
            self._standin = None
        self._frames_pub = None
        self._odom_pubs.clear()
        if self._plant is not None:
            self._plant.close()

    # -- wiring --------------------------------------------------------------------------------

    def _declare(self) -> None:
        fleet, session = self._fleet, self._session
        block = zenoh.CongestionControl.BLOCK  # never lose a frame; one session keeps the order
        self._frames_pub = session.declare_publisher(
            keys.frames(fleet), congestion_control=block, express=True
        )
        for rid in self._ids:
            self._odom_pubs[rid] = session.declare_publisher(
                keys.odom(fleet, rid), congestion_control=block, express=True
            )
        live = session.liveliness()
        if self._scenario.sim.stand_in:
            self._standin = RosStandIn(session, self._scenario, self._problems)
        inbox = self._inbox
        self._declared += [
            inbox.subscribe(session, keys.all_commands(fleet), self._on_command),
            live.declare_subscriber(
                keys.all_alive(fleet), inbox.callback(self._on_agent_alive), history=True
            ),
            live.declare_subscriber(
                keys.coordinator_alive(fleet),
                inbox.callback(self._on_coordinator_alive),
                history=True,
            ),
            inbox.subscribe(
                session,
                keys.faults(fleet),
                decoding_callback(
                    FaultEvent, self._on_fault, self._problems, max_bytes=SMALL_MESSAGE_BYTES
                ),
            ),
        ]

    # inbox deliveries (on the loop thread, in link order)

    def _on_command(self, sample: zenoh.Sample) -> None:
        arrival_ns = time.time_ns()
        key = str(sample.key_expr)
        try:
            cmd = VelocityCommand.decode(sample.payload.to_bytes(), max_bytes=SMALL_MESSAGE_BYTES)
            robot = keys.robot_from_key(key)
        except (DecodeError, ValueError) as exc:
            self._problems.warning("garbage", "dropped a bad command on %s: %s", key, exc)
            return
        if cmd.robot_id != robot:
            self._problems.warning(
                "garbage", "dropped a command for %r on %s's key", cmd.robot_id, robot
            )
            return
        samples = len(self._intake.latency_ms)
        self._intake.offer(Arrived(command=cmd, wall_ns=arrival_ns), time.monotonic())
        for latency_ms in self._intake.latency_ms[samples:]:
            self._telemetry.log_scalar(entities.LATENCY, latency_ms)

    def _on_fault(self, event: FaultEvent) -> None:
        self._fault_events += 1
        self._fault_queue.append(event)

    def _on_agent_alive(self, sample: zenoh.Sample) -> None:
        try:
            robot = keys.robot_from_key(str(sample.key_expr))
        except ValueError:
            return
        self._alive[robot] = sample.kind == zenoh.SampleKind.PUT

    def _on_coordinator_alive(self, sample: zenoh.Sample) -> None:
        self._coordinator_alive = sample.kind == zenoh.SampleKind.PUT

    # -- clock ---------------------------------------------------------------------------------

    def _live_agents(self) -> set[str]:
        live = {rid for rid in self._ids if self._alive.get(rid)}
        for rid in sorted(live ^ self._live):
            change = "alive" if rid in live else "gone"
            log.info("agent %s %s", rid, change)
            self._telemetry.log_event("clock", f"agent {rid} {change}")
        self._live = live
        return live

    def _wait_ready(self, step_end_s: float) -> bool:
        """Before tick 0: wait for the coordinator and every agent (or the startup timeout)."""
        give_up_s = self._start_wall_s + self._cfg.startup_timeout_s
        self._inbox.drain()
        while True:
            missing = sorted(set(self._ids) - self._live_agents())
            if not self._coordinator_alive:
                missing.insert(0, "coordinator")
            if not missing:
                log.info("coordinator and %d agents alive: starting", len(self._ids))
                return True
            now = time.monotonic()
            if now >= give_up_s:
                log.warning(
                    "starting without %s after %.1f s", ", ".join(missing), now - self._start_wall_s
                )
                self._telemetry.log_event("clock", f"started without {', '.join(missing)}")
                return True
            if not self._waiting_logged:
                self._waiting_logged = True
                log.info("waiting for liveliness of %s", ", ".join(missing))
            if now >= step_end_s:
                return False
            self._inbox.pump(min(step_end_s, give_up_s) - now)

    def _wait_commands(self, step_end_s: float) -> bool:
        """True when tick k may end: every answer in (lockstep), or its time is up."""
        assert self._tick is not None
        lockstep = self._clock == "lockstep"
        if lockstep and self._frame_sent_this_tick is False:
            self._drain()
            return True  # no frame went out this tick: nothing to wait for
        tick_end_s = (
            self._tick_wall_s + self._cfg.lockstep_timeout_s if lockstep else self._deadline_wall_s
        )
        while True:
            self._drain()
            live = self._live_agents()
            self._intake.forget(set(self._ids) - live)  # an agent that died is not waited for
            if lockstep and self._intake.all_answered():
                return True
            now = time.monotonic()
            if now >= tick_end_s:
                if self._frame_sent_this_tick:
                    self._count_lost()
                return True
            if now >= step_end_s:
                return False
            self._inbox.pump(min(step_end_s, tick_end_s) - now)

    def _count_lost(self) -> None:
        frame = -1 if self._frame is None else self._frame.frame
        missing = self._intake.count_missing(self._clock == "lockstep", frame)
        if self._clock == "lockstep":
            for rid in missing:
                self._telemetry.log_event("clock", f"lost command {rid} frame {frame}")

    def _drain(self) -> None:
        """Handle everything that came (commands, liveliness, fault events), without waiting."""
        self._inbox.drain()

    def drain_inputs(self) -> None:
        """Handle what came (counted in :meth:`stats`) without moving the clock."""
        self._drain()

    def _advance(self) -> None:
        """Apply the commands at t_k and step physics to t_{k+1}."""
        assert self._tick is not None and self._plant is not None
        commands = self._intake.to_apply(self._clock == "lockstep")
        if self._standin is not None:
            commands.update(self._standin.commands())
        for rid in self._plant.advance(self._tick, commands):
            log.info("%s: no command for 0.5 s, firmware stopped the wheels", rid)
            self._telemetry.log_event("fault", f"{rid} firmware command timeout: stopped")

    def _publish_tick(self, k: int) -> None:
        assert self._plant is not None and self._frames_pub is not None
        stamp_ns = k * self._dt_ns
        tel = self._telemetry
        tel.set_time(stamp_ns, send=False)  # the recording's sends wait until the frame is out
        self._apply_faults(stamp_ns)
        truths = self._plant.truths()
        for rid in self._plant.new_falls():
            log.error("%s fell over at t=%.3f s", rid, stamp_ns / NS_PER_S)
            fall = events.fall(rid, stamp_ns / NS_PER_S)
            tel.log_event(fall.category, fall.text)
        # What the fleet needs (the bases' odometry, then the frames) goes out first; telemetry,
        # for the recording only, after it: off every command's path.
        odometry = self._plant.odometry(k)
        standin = self._standin
        if standin is not None:
            standin.publish_odometry(odometry)
        else:
            for odom in odometry:
                self._odom_pubs[odom.robot_id].put(odom.encode())
        frames = self._maker.frames(k, self._model.step(k, truths), self._model.frames_due)
        for frame in frames:
            if standin is not None and standin.publishes_poses:
                standin.publish_poses(frame)
            else:
                self._frames_pub.put(frame.encode())
        self._mark_published(k, frames)
        # The recording waits for the stages below (services.common.yielding): the frame is out.
        with self._yielding:
            tel.set_time(stamp_ns)
            for frame in frames:
                for body in frame.bodies:
                    if body.valid:
                        tel.log_measured_pose(body.robot_id, body.x_m, body.y_m, body.theta_rad)
            for rid, (x, y, theta) in truths.items():
                tel.log_truth(rid, x, y, theta)

    def _apply_faults(self, stamp_ns: int) -> None:
        """Schedule the FaultEvents that came in; start those due at this tick."""
        events_in, self._fault_queue = self._fault_queue, []
        for event in events_in:
            try:
                fault = fault_events.parse(event, frozenset(self._ids))
            except fault_events.FaultEventError as exc:
                self._problems.warning("bad_fault", "dropped a fault event: %s", exc)
                continue
            if fault is not None and not self._faults.add(fault):
                self._problems.warning("bad_fault", "too many pending fault events: dropped one")
        now_s = stamp_ns / NS_PER_S
        for fault in self._faults.due(stamp_ns):
            if fault.until_s <= now_s:
                self._problems.warning(
                    "bad_fault", "dropped a %s that ended at %.3f s (now %.3f s)",
                    fault.kind, fault.until_s, now_s,
                )  # fmt: skip
                continue
            self._faults_applied += 1
            log.info("t=%.3f s: %s %s until %.3f s", now_s, fault.kind, fault.robot_id,
                     fault.until_s)  # fmt: skip
            if fault.kind == fault_events.DROPOUT:
                self.inject_dropout(fault.robot_id, fault.until_s)
            elif fault.kind == fault_events.STALL:
                self.inject_stall(fault.robot_id, fault.until_s)
            else:
                self.inject_delay(fault.delay_ms, fault.until_s)

    def _mark_published(self, k: int, frames: list[Frame]) -> None:
        now = time.monotonic()
        self._tick, self._ticks = k, self._ticks + 1
        self._tick_wall_s = now
        self._frame_sent_this_tick = bool(frames)
        if frames:
            self._frame = frames[-1]
            self._frames += len(frames)
            # ROS 2 robots' commands name no frame: nothing is owed by them (no deadline count).
            live = set() if self._standin is not None else self._live_agents()
            self._intake.published(frames[-1], live, time.time_ns())
        dt_s = self._dt_ns / NS_PER_S
        if k == 0:
            self._first_tick_s, self._first_tick_wall_ns = now, time.time_ns()
            self._telemetry.log_event("clock", f"tick 0: agents {sorted(self._live)}")
            self._deadline_wall_s = now + dt_s
            return
        self._deadline_wall_s += dt_s
        if self._clock == "realtime" and now > self._deadline_wall_s:
            # This tick's work took longer than its period; restart the schedule from now so
            # agents still get a whole period instead of a burst of back-to-back ticks.
            self._overruns += 1
            self._problems.warning("overrun", "tick %d overran its %.1f ms period", k, dt_s * 1e3)
            self._deadline_wall_s = now + dt_s

    def _finish(self, end_tick: int) -> None:
        self._finished = True
        self._log_summary(end_tick, "finished")

    def _log_summary(self, tick: int, how: str) -> None:
        stats = self.stats()
        tel = self._telemetry
        tel.set_time(tick * self._dt_ns)
        tel.log_scalar(entities.DEADLINE_MISSES, stats.deadline_misses)
        tel.log_scalar(entities.LOST_COMMANDS, stats.lost_commands)
        tel.log_event("clock", f"{how}: {stats.summary()}")
        log.info("%s at t=%.3f s: %s", how, tick * self._dt_ns / NS_PER_S, stats.summary())
