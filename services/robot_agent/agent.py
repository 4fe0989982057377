"""One robot's agent: filter the pose, run the tracking law, guard the inputs, drive the base.

:class:`AgentCore` is the pure logic (no Zenoh, no clock): the complementary pose filter (predict
with measured odometry increments, correct with mocap, the measurement moved forward by the
odometry seen since it was taken), the paper law's per-robot working frame, the stale-input
watchdogs (ages in simulation time) and the emergency-stop latch (:mod:`.estop`).
:class:`AgentService` is the process around it: Zenoh inputs through :class:`.inputs.AgentInputs`
(replays, duplicates and other robots' messages dropped and counted), one computation per tick,
the command out through a :class:`Driver`, AgentStatus at ~10 Hz of simulation time, telemetry,
and the state queryable a restarted coordinator asks (:mod:`.state`).

Faults: when the coordinator's liveliness token goes (killed: seen in tens of ms) the reference
counts as stale at once, so the robot is commanded zero from the next tick on; a hung coordinator
is caught by the stale-reference watchdog (``stale_s`` of simulation time). Fresh references from
a coordinator that comes back resume tracking. Odometry that jumps further than the robot can
drive in the time between two samples is not used to predict (a forged or restarted base).

When to compute tick k: once the agent holds ``Tick(k)`` (so its own pose of tick k, published
before the tick on the same link, is in) and the ``Reference`` of tick k. It does not wait for the
reference when the coordinator's liveliness token is gone, when the latest reference is already
stale, or after ``reference_wait_s`` of wall time (and then not again until a reference comes on
time); the watchdogs decide what to command. In lockstep the simulator waits for every live
agent's command, so an agent must answer every tick.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

import zenoh

from conga import keys
from conga.control import (
    ZERO,
    Command,
    LawOutput,
    Pose2D,
    RefState,
    get_law,
    select_frame,
)
from conga.messages import (
    AgentStatus,
    Message,
    Odometry,
    PathMessage,
    Pose,
    Reference,
    Roster,
    Status,
    TeleopCommand,
    TeleopKind,
    Tick,
)
from conga.pose_filter import XYT, PoseEstimate, PoseTracker
from conga.telemetry import Telemetry
from services.common.bus import (
    SMALL_MESSAGE_BYTES,
    Mailbox,
    RateLimitedLog,
    decoding_callback,
    in_link_order,
)
from services.robot_agent.config import AgentConfig
from services.robot_agent.drivers import Driver
from services.robot_agent.estop import EstopLatch
from services.robot_agent.inputs import AgentInputs
from services.robot_agent.state import replies

log = logging.getLogger(__name__)

NO_INPUT_AGE_MS = 1e9
"""AgentStatus age reported for an input never received (the field must be finite)."""
ROSTER_BYTES = 64 * 1024
_QUERIES = "queries"


def _xyt(m: Odometry | Pose) -> XYT:
    return (m.x_m, m.y_m, m.theta_rad)


class AgentCore:
    """The agent's decisions for one robot, fed one tick at a time."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self._law = get_law(cfg.law)
        self._tracker = PoseTracker(
            cfg.filter, u_max_mps=cfg.limits.u_max_mps, omega_max_radps=cfg.limits.omega_max_radps
        )
        self._used_pose: tuple[int, int] | None = None  # (tick, seq) of the last pose corrected
        self._frame_rad: float | None = None
        self._estop = EstopLatch(cfg.robot_id, log)
        self._stale: dict[str, bool | None] = {"pose": None, "reference": None}
        self.pose_age_s: float | None = None
        self.reference_age_s: float | None = None

    @property
    def estimate(self) -> PoseEstimate | None:
        return self._tracker.estimate

    @property
    def rejected(self) -> int:
        """Mocap measurements the filter's gate rejected as outliers."""
        return self._tracker.rejected

    @property
    def odometry_jumps(self) -> int:
        """Odometry steps too long for the base to have driven (not used to predict)."""
        return self._tracker.odometry_jumps

    @property
    def estopped(self) -> bool:
        return self._estop.latched

    @property
    def frame_rad(self) -> float | None:
        return self._frame_rad

    def teleop(self, cmd: TeleopCommand) -> str | None:
        """Queue an operator command (estop / release apply at the first tick stamped >= it).

        Returns None, or why the command was dropped (a replay, a release older than the stop).
        """
        return self._estop.offer(cmd)

    def on_tick(
        self,
        *,
        stamp_ns: int,
        pose: Pose | None,
        reference: Reference | None,
        odometry: Odometry | None,
        coordinator_alive: bool = True,
    ) -> tuple[Command, Status, LawOutput | None]:
        """The command for the tick stamped ``stamp_ns`` from the latest inputs (None: none yet).

        ``coordinator_alive`` False (its liveliness token is gone): the reference is stale now.
        """
        estop = self._estop.update(stamp_ns)
        self._update_filter(stamp_ns, pose, odometry)
        pose_ok, self.pose_age_s = self._watch("pose", pose, stamp_ns)
        ref_ok, self.reference_age_s = self._watch(
            "reference", reference, stamp_ns, gone=not coordinator_alive
        )
        frame = 0.0 if reference is None else self._select_frame(reference.theta_rad)
        if estop:
            return ZERO, Status.ESTOP, None
        est = self._tracker.estimate
        if not pose_ok or est is None:
            return ZERO, Status.STALE_POSE, None
        if not ref_ok or reference is None:
            return ZERO, Status.STALE_REFERENCE, None
        out = self._law(
            Pose2D(x_m=est.x_m, y_m=est.y_m, theta_rad=est.theta_rad),
            RefState(
                x_m=reference.x_m,
                y_m=reference.y_m,
                theta_rad=reference.theta_rad,
                u_mps=reference.u_mps,
                omega_radps=reference.omega_radps,
            ),
            self.cfg.gains,
            self.cfg.limits,
            frame_rad=frame,
        )
        return out.sent, Status.TRACKING, out

    def _update_filter(self, stamp_ns: int, pose: Pose | None, odometry: Odometry | None) -> None:
        tracker = self._tracker
        if odometry is not None:
            skipped = tracker.on_odometry(odometry.tick, odometry.stamp_ns, _xyt(odometry))
            if skipped is not None:
                log.warning(
                    "%s: odometry jumped %.3f m / %.3f rad at tick %d: not used (%d so far)",
                    self.cfg.robot_id,
                    math.hypot(skipped[0], skipped[1]),
                    skipped[2],
                    odometry.tick,
                    tracker.odometry_jumps,
                )
        if pose is None or (pose.tick, pose.seq) == self._used_pose:
            return
        if pose.stamp_ns > stamp_ns + self.cfg.stale_ns:
            return  # measured "after" this tick by more than the watchdog allows: not real
        self._used_pose = (pose.tick, pose.seq)
        tracker.on_measurement(pose.tick, pose.stamp_ns, _xyt(pose))

    def _watch(
        self, what: str, msg: Message | None, stamp_ns: int, *, gone: bool = False
    ) -> tuple[bool, float | None]:
        """Whether ``msg`` is fresh at ``stamp_ns``, and its age; log each change once.

        Fresh: at most ``stale_s`` old, and not stamped more than that after the tick (a message
        from the future is not real). ``gone``: its source left, so nothing is fresh.
        """
        age_s = None if msg is None else max(0, stamp_ns - msg.stamp_ns) * 1e-9
        stale_ns = self.cfg.stale_ns
        fresh = not gone and msg is not None and -stale_ns <= stamp_ns - msg.stamp_ns <= stale_ns
        was_stale, rid = self._stale[what], self.cfg.robot_id
        if not fresh and was_stale is None:
            log.info("%s: no fresh %s yet: commanding zero", rid, what)
        elif not fresh and not was_stale:
            if gone:
                shown = "its source is gone"
            elif msg is None:
                shown = "none received"
            elif msg.stamp_ns > stamp_ns:
                shown = f"stamped {(msg.stamp_ns - stamp_ns) * 1e-9:.3f} s ahead"
            else:
                shown = f"age {age_s:.3f} s"
            log.warning(
                "%s: %s stale (%s; limit %.3f s): commanding zero",
                rid,
                what,
                shown,
                self.cfg.stale_s,
            )
        elif fresh and was_stale:
            log.info("%s: %s fresh again (age %.3f s)", rid, what, age_s)
        self._stale[what] = not fresh
        return fresh, age_s

    def _select_frame(self, theta_ref_rad: float) -> float:
        if self.cfg.law != "paper":
            return 0.0
        current = 0.0 if self._frame_rad is None else self._frame_rad
        self._frame_rad = select_frame(
            theta_ref_rad,
            current,
            step_rad=self.cfg.frame_step_rad,
            switch_rad=self.cfg.frame_switch_rad,
        )
        return self._frame_rad


class AgentService:
    """The robot_agent process loop (see the module docstring for when it computes)."""

    def __init__(
        self,
        cfg: AgentConfig,
        *,
        fleet: str,
        session: zenoh.Session,
        telemetry: Telemetry,
        driver: Driver,
        problems: RateLimitedLog | None = None,
        wall_clock_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self.core = AgentCore(cfg)
        self.problems = problems or RateLimitedLog(log)
        self.inputs = AgentInputs(cfg.robot_id, future_ns=cfg.stale_ns)
        self._cfg = cfg
        self._fleet = fleet
        self._session = session
        self._telemetry = telemetry
        self._driver = driver
        self._wall_s = wall_clock_s
        self._mail = Mailbox()
        self._version = 0
        self._declared: list[Any] = []
        self._status_pub: Any = None
        self._done_tick: int | None = None
        self._pending_tick: int | None = None
        self._pending_since_s = 0.0
        self._reference_late = False
        self._status: Status | None = None
        self._status_seq = 0
        self._status_sent_ns: int | None = None
        self._closed = False

    def start(self) -> None:
        s, f, rid, problems = self._session, self._fleet, self._cfg.robot_id, self.problems
        inputs, mail = self.inputs, self._mail

        def small(cls: type[Any], deliver: Callable[[Any], None]) -> Any:
            # In link order: a Tick must reach the loop after the poses published before it (and
            # an estop after the tick its sender had seen).
            return in_link_order(
                decoding_callback(cls, deliver, problems, max_bytes=SMALL_MESSAGE_BYTES)
            )

        self._declared += [
            s.declare_subscriber(
                keys.pose(f, rid), small(Pose, self._offer(inputs.offer_pose, wake=False))
            ),
            s.declare_subscriber(
                keys.reference(f, rid), small(Reference, self._offer(inputs.offer_reference))
            ),
            s.declare_subscriber(keys.tick(f), small(Tick, self._offer(inputs.offer_tick))),
            s.declare_subscriber(keys.teleop(f), small(TeleopCommand, self._on_teleop)),
            s.declare_subscriber(
                keys.path(f),
                decoding_callback(PathMessage, self._offer(inputs.offer_path), problems),
            ),
            s.declare_subscriber(
                keys.roster(f),
                decoding_callback(
                    Roster, self._offer(inputs.offer_roster), problems, max_bytes=ROSTER_BYTES
                ),
            ),
            s.liveliness().declare_subscriber(
                keys.coordinator_alive(f), self._on_coordinator, history=True
            ),
            s.declare_queryable(keys.agent_state(f, rid), lambda q: mail.push(_QUERIES, q)),
        ]
        self._status_pub = s.declare_publisher(keys.agent_status(f, rid))
        # The token last: mocap_sim waits for it, so everything above is in place by tick 0.
        self._declared.append(s.liveliness().declare_token(keys.agent_alive(f, rid)))
        log.info(
            "%s: %s law, gains %s, stale after %.3f s, filter %s",
            rid,
            self._cfg.law,
            self._cfg.gains,
            self._cfg.stale_s,
            self._cfg.filter,
        )

    def _offer(
        self, offer: Callable[[Any], str | None], *, wake: bool = True
    ) -> Callable[[Any], None]:
        """A delivery callback: keep the message if ``offer`` takes it, else count why not.

        ``wake=False``: do not wake the loop for it (a pose alone never completes a tick; the
        Tick after it does), which saves a thread hand-off per message.
        """
        rid = self._cfg.robot_id

        def deliver(msg: Message) -> None:
            why = offer(msg)
            if why is None:
                if wake:
                    self._mail.notify()
                return
            robot = getattr(msg, "robot_id", None)
            tick = getattr(msg, "tick", getattr(msg, "path_id", None))
            self.problems.warning(
                why, "%s: dropped a %s (robot %r, tick %s): %s", rid, type(msg).__name__, robot,
                tick, why,
            )  # fmt: skip

        return deliver

    @property
    def waiting_tick(self) -> int | None:
        """The tick held back waiting for its reference, if any."""
        pending = self._pending_tick
        return None if pending is None or pending == self._done_tick else pending

    @property
    def coordinator_alive(self) -> bool | None:
        """The coordinator's liveliness token: present, gone, or None (not heard of yet)."""
        alive: bool | None = self._mail.latest("coordinator_alive")
        return alive

    def _on_teleop(self, cmd: TeleopCommand) -> None:
        # Only what the agent acts on is queued, so a flood of other kinds cannot push out an estop.
        if cmd.kind in (TeleopKind.ESTOP, TeleopKind.RELEASE):
            self._mail.push("teleop", cmd)

    def _on_coordinator(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        if alive:
            self.inputs.coordinator_back()
        self._mail.put_latest("coordinator_alive", alive)

    def step(self, timeout_s: float) -> bool:
        self._version = self._mail.wait(self._version, timeout_s)
        for query in self._mail.drain(_QUERIES):
            self._answer(query)
        for cmd in self._mail.drain("teleop"):
            why = self.core.teleop(cmd)
            if why is not None:
                self.problems.warning(
                    why, "%s: dropped a %s teleop command (seq %d): %s", self._cfg.robot_id,
                    cmd.kind, cmd.seq, why,
                )  # fmt: skip
        tick = self.inputs.tick
        if tick is None or tick.tick == self._done_tick:
            return True
        if tick.tick != self._pending_tick:
            self._pending_tick, self._pending_since_s = tick.tick, self._wall_s()
        reference = self.inputs.reference
        if self._ready(tick, reference):
            self._compute(tick, reference)
        return True

    def _ready(self, tick: Tick, ref: Reference | None) -> bool:
        if ref is not None and ref.tick == tick.tick:
            self._reference_late = False
            return True
        if ref is not None and ref.tick > tick.tick:
            # A newer reference: its Tick is on the way, unless it is too far ahead to be real
            # (then the watchdog calls it stale and the next real one replaces it).
            return ref.stamp_ns - tick.stamp_ns > self._cfg.stale_ns
        if self._reference_late or self.coordinator_alive is False:
            return True  # waited in vain last time / nobody to wait for: do not slow ticks down
        ref_stamp_ns = 0 if ref is None else ref.stamp_ns
        if tick.stamp_ns - ref_stamp_ns > self._cfg.stale_ns:
            return True
        if self._wall_s() - self._pending_since_s < self._cfg.reference_wait_s:
            return False
        log.warning(
            "%s: no reference for tick %d after %.2f s: using the latest (tick %s)",
            self._cfg.robot_id,
            tick.tick,
            self._cfg.reference_wait_s,
            None if ref is None else ref.tick,
        )
        self._reference_late = True
        return True

    def _compute(self, tick: Tick, ref: Reference | None) -> None:
        pose = self.inputs.pose
        cmd, status, out = self.core.on_tick(
            stamp_ns=tick.stamp_ns,
            pose=pose,
            reference=ref,
            odometry=self._driver.odometry(),
            coordinator_alive=self.coordinator_alive is not False,
        )
        if ref is not None:
            wall_ns = ref.pose_sent_wall_ns
        else:
            wall_ns = 0 if pose is None else pose.sent_wall_ns
        sent = self._driver.send(
            cmd,
            tick=tick.tick,
            stamp_ns=tick.stamp_ns,
            pose_sent_wall_ns=wall_ns,
            status=status,
        )
        self._done_tick = tick.tick
        self._record(tick.stamp_ns, sent, status, out)

    def _record(
        self, stamp_ns: int, sent: Command, status: Status, out: LawOutput | None = None
    ) -> None:
        rid, tm = self._cfg.robot_id, self._telemetry
        tm.set_time(stamp_ns)
        if out is not None:
            tm.log_errors(rid, out.e1, out.e2, out.e3)
        tm.log_command(rid, sent.u_mps, sent.omega_radps)
        changed = status != self._status
        if changed:
            tm.log_event("status", f"{rid} {status}")
        self._status = status
        last = self._status_sent_ns
        due = last is None or not 0 <= stamp_ns - last < self._cfg.status_period_ns
        if (changed or due) and self._status_pub is not None:
            self._status_pub.put(self._status_message(stamp_ns).encode())
            self._status_sent_ns = stamp_ns

    def _status_message(self, stamp_ns: int) -> AgentStatus:
        ref = self.inputs.reference
        pose_age, ref_age = self.core.pose_age_s, self.core.reference_age_s
        msg = AgentStatus(
            seq=self._status_seq,
            stamp_ns=stamp_ns,
            robot_id=self._cfg.robot_id,
            kind=self._cfg.kind,
            status=Status.STALE_POSE if self._status is None else self._status,
            last_s_m=0.0 if ref is None else ref.s_m,
            pose_age_ms=NO_INPUT_AGE_MS if pose_age is None else pose_age * 1e3,
            reference_age_ms=NO_INPUT_AGE_MS if ref_age is None else ref_age * 1e3,
        )
        self._status_seq += 1
        return msg

    def _answer(self, query: zenoh.Query) -> None:
        """Reply to a state query (the contract is in :mod:`.state`)."""
        tick = self.inputs.tick
        status = self._status_message(0 if tick is None else tick.stamp_ns)
        key = keys.agent_state(self._fleet, self._cfg.robot_id)
        try:
            for payload in replies(
                status, self.inputs.reference, self.inputs.path, self.inputs.roster
            ):
                query.reply(key, payload)
        except zenoh.ZError as exc:  # the querier left, or its selector does not match the key
            self.problems.warning("query", "could not answer a state query: %s", exc)
        finally:
            query.drop()

    def close(self) -> None:
        """Send a zero command (status stopped), then leave the bus; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        tick = self.inputs.tick
        number, stamp_ns = (0, 0) if tick is None else (tick.tick, tick.stamp_ns)
        try:
            sent = self._driver.send(
                ZERO,
                tick=number,
                stamp_ns=stamp_ns,
                pose_sent_wall_ns=0,  # 0: carries no latency sample
                status=Status.STOPPED,
            )
            self._record(stamp_ns, sent, Status.STOPPED)
            log.info(
                "%s: stopped (zero command sent at tick %d); dropped %s; odometry jumps %d, "
                "outliers rejected %d",
                self._cfg.robot_id, number, dict(sorted(self.problems.counts.items())),
                self.core.odometry_jumps, self.core.rejected,
            )  # fmt: skip
        finally:
            for query in self._mail.drain(_QUERIES):
                query.drop()
            for declared in reversed(self._declared):
                declared.undeclare()
            self._declared.clear()
            if self._status_pub is not None:
                self._status_pub.undeclare()
                self._status_pub = None
            self._driver.close()
