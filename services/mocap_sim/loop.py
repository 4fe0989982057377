"""mocap_sim's loop: the simulation clock, the PyBullet world, and the mocap / odometry publisher.

Per tick k (sim time t_k = k * dt, dt = 1 / [mocap] rate_hz), see the shared fleet design:

1. read ground truth and wheel encoders; publish the measured poses now due (noise, dropouts and
   latency from :mod:`.noise`), every robot's Odometry and its ground truth;
2. publish ``Tick(k)`` (after the poses, on the same session, so a subscriber holding Tick(k) holds
   every pose of tick k);
3. lockstep: wait until every agent that was live when Tick(k) went out has answered tick k, or
   ``lockstep_timeout_s`` (wall) has passed (each missing command counts as lost); realtime: wait
   for the wall deadline of tick k+1 (a tick whose own work overran its period counts an overrun);
4. hand each robot's newest command to its firmware, step physics to t_{k+1}, k += 1.

Faults: ``FaultEvent`` mocap_dropout / mocap_delay / stall on ``keys.faults`` take effect at the
first tick stamped at or after the event (:mod:`.fault_events`), through
:meth:`MocapSimLoop.inject_dropout`, :meth:`MocapSimLoop.inject_delay` and
:meth:`MocapSimLoop.inject_stall`. Bad input: garbage, oversized and other robots' commands,
and replays (a command not newer, by (tick, seq), than the robot's last one) are dropped and
counted, never applied and never counted as answers, late commands or latency samples.

``step()`` does at most one tick and waits at most its ``timeout_s``, so the runner can stop it
promptly. It returns False once t_k >= duration_s, after logging the summary.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import zenoh

from conga import keys
from conga.messages import DecodeError, FaultEvent, Pose, Tick, VelocityCommand
from conga.scenario import CLOCKS, Scenario
from conga.telemetry import Telemetry
from services.common.bus import SMALL_MESSAGE_BYTES, Mailbox, RateLimitedLog, decoding_callback
from services.mocap_sim import fault_events
from services.mocap_sim.config import MocapSimConfig
from services.mocap_sim.firmware import DiffDriveFirmware
from services.mocap_sim.noise import NS_PER_S, MocapModel, NoiseConfig
from services.mocap_sim.robots import (
    SPAWNERS,
    DrivenRobot,
    Pose2,
    check_supported,
    has_fallen,
    spawn_poses,
)
from services.mocap_sim.world import World
from services.report import fall_event

log = logging.getLogger(__name__)

PROCESS = "mocap_sim"
LATENCY_ENTITY = "latency/pose_to_cmd_ms"
_COMMANDS = "commands"
_FAULTS = "faults"
_ALIVE = "alive/"
_COORDINATOR = "coordinator"
_KEEP_PUBLISH_TIMES = 64
_MAX_LATENCY_SAMPLES = 1_000_000


class MocapSimError(RuntimeError):
    """A loop call out of order, or a setting the loop cannot run with."""


@dataclass(frozen=True, kw_only=True)
class MocapStats:
    """Counters of a run so far (latency over every command that carried a pose stamp)."""

    ticks: int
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

    def summary(self) -> str:
        return (
            f"ticks={self.ticks} lost_commands={self.lost_commands} "
            f"late_commands={self.late_commands} deadline_misses={self.deadline_misses} "
            f"overruns={self.overruns} garbage={self.garbage_messages} "
            f"unknown_robot={self.unknown_robot_messages} replayed={self.replayed_commands} "
            f"faults={self.faults_applied} bad_faults={self.bad_faults} latency_ms "
            f"p50={self.latency_p50_ms:.2f} p99={self.latency_p99_ms:.2f} "
            f"(n={self.latency_samples})"
        )


@dataclass
class _Sim:
    body: DrivenRobot
    firmware: DiffDriveFirmware
    timeouts_seen: int = 0
    fell: bool = False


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
        self._id_set = frozenset(self._ids)  # read by the command callback
        self._dt_ns = round(NS_PER_S / scenario.mocap.rate_hz)
        self._end_tick = -(-round(duration * NS_PER_S) // self._dt_ns)  # first k with t_k >= T
        self._physics_hz = scenario.run.physics_hz
        self._spawn = spawn_poses(scenario)
        self._model = MocapModel(
            NoiseConfig.from_spec(scenario.mocap), self._ids, dt_ns=self._dt_ns
        )
        self._mailbox = Mailbox(fifo_depth=4096)
        self._problems = RateLimitedLog(log)
        self._world: World | None = None
        self._sims: dict[str, _Sim] = {}
        self._subscribers: list[zenoh.Subscriber[None]] = []
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._seq: dict[str, int] = {}
        # clock state
        self._tick: int | None = None
        self._finished = False
        self._closed = False
        self._start_wall_s = 0.0
        self._tick_wall_s = 0.0  # monotonic, when the current tick went out
        self._deadline_wall_s = 0.0  # realtime: when the next tick is due
        self._publish_wall_ns: deque[tuple[int, int]] = deque(maxlen=_KEEP_PUBLISH_TIMES)
        self._required: set[str] = set()
        self._answered: set[str] = set()
        self._latest: dict[str, VelocityCommand] = {}
        self._fresh: set[str] = set()
        self._live: set[str] = set()
        self._waiting_logged = False
        self._faults = fault_events.FaultSchedule()
        self._faults_applied = 0
        self._stalled_until_s: dict[str, float] = {}
        self._fault_events = 0  # received and decoded (counted on zenoh's thread)
        # counters
        self._ticks = 0
        self._lost = 0
        self._late = 0
        self._overruns = 0
        self._latency_ms: list[float] = []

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

    def truth(self, robot_id: str) -> Pose2:
        """Ground truth of a robot after the last physics step."""
        if robot_id not in self._sims:
            raise MocapSimError(f"robot {robot_id!r} is not simulated (did start() run?)")
        return self._sims[robot_id].body.truth()

    def stats(self) -> MocapStats:
        counts = self._problems.counts
        lat = np.array(self._latency_ms) if self._latency_ms else np.array([math.nan])
        return MocapStats(
            ticks=self._ticks,
            lost_commands=self._lost,
            late_commands=self._late,
            # Every command not here when its tick ended: in lockstep the wait timed out, in
            # realtime it came late (``late_commands``, counted when it arrives) or never.
            deadline_misses=self._lost,
            overruns=self._overruns,
            garbage_messages=counts.get("garbage", 0),
            unknown_robot_messages=counts.get("unknown_robot", 0),
            replayed_commands=counts.get("old_command", 0),
            fault_events=self._fault_events,
            faults_applied=self._faults_applied,
            bad_faults=counts.get("bad_fault", 0) + counts.get("decode", 0),
            latency_samples=len(self._latency_ms),
            latency_p50_ms=float(np.percentile(lat, 50)),
            latency_p99_ms=float(np.percentile(lat, 99)),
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
        self._stalled_until_s[robot_id] = until_s
        self._telemetry.log_event("fault", f"{robot_id} stalled until {until_s:.3f} s")

    # -- service protocol ----------------------------------------------------------------------

    def start(self) -> None:
        if self._world is not None:
            raise MocapSimError("start() called twice")
        self._world = World(dt_s=1.0 / self._physics_hz, gui=self._cfg.gui)
        for robot in self._scenario.robots:
            body, firmware = SPAWNERS[robot.kind](
                self._world, robot.robot_id, self._spawn[robot.robot_id]
            )
            self._world.add(body)
            self._sims[robot.robot_id] = _Sim(body=body, firmware=firmware)
        self._world.step(round(self._cfg.settle_s * self._physics_hz))
        for sim in self._sims.values():
            x, y, theta = sim.body.truth()
            sim.firmware.reset_odometry(x_m=x, y_m=y, theta_rad=theta)
        self._declare()
        self._telemetry.log_scene({r.robot_id: r.kind for r in self._scenario.robots})
        self._start_wall_s = time.monotonic()
        log.info(
            "%s: %d robots, %s clock, dt %.2f ms, %d ticks, physics %.0f Hz, latency %d ticks",
            self._scenario.name,
            len(self._ids),
            self._clock,
            self._dt_ns / 1e6,
            self._end_tick,
            self._physics_hz,
            self._model.base_latency_ticks(),
        )

    def step(self, timeout_s: float) -> bool:
        if self._world is None or self._closed:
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
        for sub in self._subscribers:
            sub.undeclare()
        for pub in self._publishers.values():
            pub.undeclare()
        self._subscribers.clear()
        self._publishers.clear()
        if self._world is not None:
            self._world.close()

    # -- wiring --------------------------------------------------------------------------------

    def _declare(self) -> None:
        fleet, session = self._fleet, self._session
        block = zenoh.CongestionControl.BLOCK  # never lose a Tick; same pipeline keeps order

        def publisher(key: str) -> None:
            self._publishers[key] = session.declare_publisher(key, congestion_control=block)

        for rid in self._ids:
            for key in (keys.pose(fleet, rid), keys.odom(fleet, rid), keys.truth(fleet, rid)):
                publisher(key)
        publisher(keys.tick(fleet))
        live = session.liveliness()
        self._subscribers += [
            session.declare_subscriber(keys.all_commands(fleet), self._on_command),
            live.declare_subscriber(keys.all_alive(fleet), self._on_agent_alive, history=True),
            live.declare_subscriber(
                keys.coordinator_alive(fleet), self._on_coordinator_alive, history=True
            ),
            session.declare_subscriber(
                keys.faults(fleet),
                decoding_callback(
                    FaultEvent, self._on_fault, self._problems, max_bytes=SMALL_MESSAGE_BYTES
                ),
            ),
        ]

    def _put(self, key: str, data: bytes) -> None:
        self._publishers[key].put(data)

    def _next_seq(self, key: str) -> int:
        seq = self._seq.get(key, 0)
        self._seq[key] = seq + 1
        return seq

    # zenoh callbacks: decode, count, hand over; never block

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
        elif robot not in self._id_set:
            self._problems.warning("unknown_robot", "dropped a command for unknown %r", robot)
        else:
            self._mailbox.push(_COMMANDS, (cmd, arrival_ns))

    def _on_fault(self, event: FaultEvent) -> None:
        self._fault_events += 1
        self._mailbox.push(_FAULTS, event)

    def _on_agent_alive(self, sample: zenoh.Sample) -> None:
        try:
            robot = keys.robot_from_key(str(sample.key_expr))
        except ValueError:
            return
        self._mailbox.put_latest(_ALIVE + robot, sample.kind == zenoh.SampleKind.PUT)

    def _on_coordinator_alive(self, sample: zenoh.Sample) -> None:
        self._mailbox.put_latest(_COORDINATOR, sample.kind == zenoh.SampleKind.PUT)

    # -- clock ---------------------------------------------------------------------------------

    def _live_agents(self) -> set[str]:
        alive = self._mailbox.snapshot(_ALIVE)
        live = {rid for rid in self._ids if alive.get(_ALIVE + rid)}
        for rid in sorted(live ^ self._live):
            change = "alive" if rid in live else "gone"
            log.info("agent %s %s", rid, change)
            self._telemetry.log_event("clock", f"agent {rid} {change}")
        self._live = live
        return live

    def _wait_ready(self, step_end_s: float) -> bool:
        """Before tick 0: wait for the coordinator and every agent (or the startup timeout)."""
        give_up_s = self._start_wall_s + self._cfg.startup_timeout_s
        version = self._mailbox.wait(-1, 0.0)
        while True:
            missing = sorted(set(self._ids) - self._live_agents())
            if not self._mailbox.latest(_COORDINATOR):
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
            version = self._mailbox.wait(version, min(step_end_s, give_up_s) - now)

    def _wait_commands(self, step_end_s: float) -> bool:
        """True when tick k may end: all commands in (lockstep), or its deadline passed."""
        assert self._tick is not None
        lockstep = self._clock == "lockstep"
        tick_end_s = (
            self._tick_wall_s + self._cfg.lockstep_timeout_s if lockstep else self._deadline_wall_s
        )
        version = self._mailbox.wait(-1, 0.0)
        while True:
            self._drain_commands()
            self._required &= self._live_agents()  # an agent that died is not waited for
            if lockstep and self._required <= self._answered:
                return True
            now = time.monotonic()
            if now >= tick_end_s:
                self._count_lost()
                return True
            if now >= step_end_s:
                return False
            version = self._mailbox.wait(version, min(step_end_s, tick_end_s) - now)

    def _count_lost(self) -> None:
        missing = sorted(self._required - self._answered)
        self._lost += len(missing)
        for rid in missing:
            self._problems.warning("lost", "no command from %s for tick %s", rid, self._tick)
            if self._clock == "lockstep":
                self._telemetry.log_event("clock", f"lost command {rid} tick {self._tick}")

    def _drain_commands(self) -> None:
        assert self._tick is not None
        for cmd, arrival_ns in self._mailbox.drain(_COMMANDS):
            rid = cmd.robot_id
            if cmd.tick > self._tick:
                self._problems.warning(
                    "future_tick", "%s sent tick %d during %d", rid, cmd.tick, self._tick
                )
                continue
            last = self._latest.get(rid)
            if last is not None and (cmd.tick, cmd.seq) <= (last.tick, last.seq):
                self._problems.warning(
                    "old_command",
                    "dropped a replayed command of %s (tick %d seq %d; last tick %d seq %d)",
                    rid, cmd.tick, cmd.seq, last.tick, last.seq,
                )  # fmt: skip
                continue
            if (
                0 < cmd.pose_sent_wall_ns <= arrival_ns
                and len(self._latency_ms) < _MAX_LATENCY_SAMPLES
            ):
                latency_ms = (arrival_ns - cmd.pose_sent_wall_ns) / 1e6
                self._latency_ms.append(latency_ms)
                self._telemetry.log_scalar(LATENCY_ENTITY, latency_ms)
            if cmd.tick < self._tick and self._arrived_late(cmd.tick, arrival_ns):
                self._late += 1
            if cmd.tick == self._tick:
                self._answered.add(rid)
            self._latest[rid] = cmd
            self._fresh.add(rid)

    def _arrived_late(self, tick: int, arrival_ns: int) -> bool:
        """Whether a command for ``tick`` arrived after tick + 1 was published."""
        for published, wall_ns in self._publish_wall_ns:
            if published == tick + 1:
                return arrival_ns > wall_ns
        return True  # older than anything remembered

    def _advance(self) -> None:
        """Apply the newest commands at t_k and step physics to t_{k+1}."""
        assert self._tick is not None and self._world is not None
        k = self._tick
        now_s = k * self._dt_ns / NS_PER_S
        for rid, sim in self._sims.items():
            if rid in self._fresh:
                cmd = self._latest[rid]
                sim.firmware.command(cmd.u_mps, cmd.omega_radps, now_s)
            targets = sim.firmware.wheel_targets(now_s)
            if now_s < self._stalled_until_s.get(rid, -math.inf):
                targets = (0.0, 0.0)  # a stall fault: the wheels are blocked
            sim.body.set_wheel_targets(*targets)
            if sim.firmware.timeout_count > sim.timeouts_seen:
                sim.timeouts_seen = sim.firmware.timeout_count
                log.info("%s: no command for 0.5 s, firmware stopped the wheels", rid)
                self._telemetry.log_event("fault", f"{rid} firmware command timeout: stopped")
        self._fresh.clear()
        self._world.step(self._physics_steps(k + 1) - self._physics_steps(k))

    def _physics_steps(self, tick: int) -> int:
        """Physics steps from t_0 to t_tick; any physics_hz / rate_hz ratio, no drift."""
        return round(tick * self._dt_ns * self._physics_hz / NS_PER_S)

    def _publish_tick(self, k: int) -> None:
        fleet, stamp_ns = self._fleet, k * self._dt_ns
        now_s = stamp_ns / NS_PER_S
        tel = self._telemetry
        tel.set_time(stamp_ns)
        self._apply_faults(stamp_ns)
        truths = {rid: sim.body.truth() for rid, sim in self._sims.items()}
        self._report_falls(now_s)
        frames = self._model.step(k, truths)
        wall_ns = time.time_ns()
        # What the fleet needs for tick k (poses, odometry, then the Tick) goes out first; ground
        # truth and telemetry, for the recording only, after it: off every command's path.
        for f in frames:
            key = keys.pose(fleet, f.robot_id)
            pose = Pose(
                seq=self._next_seq(key),
                stamp_ns=f.tick * self._dt_ns,
                robot_id=f.robot_id,
                x_m=f.x_m,
                y_m=f.y_m,
                theta_rad=f.theta_rad,
                tick=f.tick,
                sent_wall_ns=wall_ns,
            )
            self._put(key, pose.encode())
        for rid, sim in self._sims.items():
            odom = sim.firmware.update_odometry(*sim.body.wheel_angles(), now_s)
            key = keys.odom(fleet, rid)
            msg = odom.message(rid, seq=self._next_seq(key), stamp_ns=stamp_ns, tick=k)
            self._put(key, msg.encode())
        self._put(
            keys.tick(fleet), Tick(seq=k, stamp_ns=stamp_ns, tick=k, dt_ns=self._dt_ns).encode()
        )
        self._mark_published(k)
        for f in frames:
            tel.log_measured_pose(f.robot_id, f.x_m, f.y_m, f.theta_rad)
        for rid, (x, y, theta) in truths.items():
            key = keys.truth(fleet, rid)
            truth = Pose(
                seq=self._next_seq(key),
                stamp_ns=stamp_ns,
                robot_id=rid,
                x_m=x,
                y_m=y,
                theta_rad=theta,
                tick=k,
                sent_wall_ns=wall_ns,
            )
            self._put(key, truth.encode())
            tel.log_truth(rid, x, y, theta)

    def _apply_faults(self, stamp_ns: int) -> None:
        """Schedule the FaultEvents that came in; start those due at this tick."""
        for event in self._mailbox.drain(_FAULTS):
            try:
                fault = fault_events.parse(event, self._id_set)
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

    def _mark_published(self, k: int) -> None:
        now = time.monotonic()
        self._publish_wall_ns.append((k, time.time_ns()))
        self._tick, self._ticks = k, self._ticks + 1
        self._tick_wall_s = now
        self._required = set(self._live_agents())
        self._answered = set()
        dt_s = self._dt_ns / NS_PER_S
        if k == 0:
            self._telemetry.log_event("clock", f"tick 0: agents {sorted(self._required)}")
            self._deadline_wall_s = now + dt_s
            return
        self._deadline_wall_s += dt_s
        if self._clock == "realtime" and now > self._deadline_wall_s:
            # This tick's work took longer than its period; restart the schedule from now so
            # agents still get a whole period instead of a burst of back-to-back ticks.
            self._overruns += 1
            self._problems.warning("overrun", "tick %d overran its %.1f ms period", k, dt_s * 1e3)
            self._deadline_wall_s = now + dt_s

    def _report_falls(self, now_s: float) -> None:
        """A walking robot that fell is a failure of the run: say so once (the report reads it)."""
        for rid, sim in self._sims.items():
            if not sim.fell and has_fallen(sim.body):
                sim.fell = True
                log.error("%s fell over at t=%.3f s", rid, now_s)
                self._telemetry.log_event("fault", fall_event(rid, now_s))

    def _finish(self, end_tick: int) -> None:
        self._finished = True
        self._log_summary(end_tick, "finished")

    def _log_summary(self, tick: int, how: str) -> None:
        stats = self.stats()
        tel = self._telemetry
        tel.set_time(tick * self._dt_ns)
        tel.log_scalar("meta/deadline_misses", stats.deadline_misses)
        tel.log_scalar("meta/lost_commands", stats.lost_commands)
        tel.log_event("clock", f"{how}: {stats.summary()}")
        log.info("%s at t=%.3f s: %s", how, tick * self._dt_ns / NS_PER_S, stats.summary())
