"""One robot's agent: filter the pose, run the tracking law, guard the inputs, drive the base.

:class:`AgentCore` is the pure logic (no Zenoh, no clock): the complementary pose filter (predict
with measured odometry increments, correct with mocap, the measurement moved forward by the
odometry seen since it was taken), the paper law's per-robot working frame, the stale-input
watchdogs (ages in simulation time) and the emergency-stop latch. :class:`AgentService` is the
process around it: Zenoh inputs into a :class:`Mailbox`, one computation per tick, the command out
through a :class:`Driver`, AgentStatus at ~10 Hz of simulation time, telemetry.

When to compute tick k: once the agent holds ``Tick(k)`` (so its own pose of tick k, published
before the tick on the same link, is in) and the ``Reference`` of tick k. It does not wait for the
reference when the coordinator's liveliness token is gone, when the latest reference is already
stale, or after ``reference_wait_s`` of wall time (and then not again until a reference comes on
time); the watchdogs decide what to command. In lockstep the simulator waits for every live
agent's command, so an agent must answer every tick.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict, deque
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
from conga.geometry import rotate, wrap
from conga.messages import (
    AgentStatus,
    Message,
    Odometry,
    Pose,
    Reference,
    Status,
    TeleopCommand,
    TeleopKind,
    Tick,
)
from conga.pose_filter import PoseEstimate, correct, odometry_increment, predict, seed
from conga.telemetry import Telemetry
from services.common.bus import Mailbox, RateLimitedLog, decoding_callback, in_link_order
from services.robot_agent.config import AgentConfig
from services.robot_agent.drivers import Driver

log = logging.getLogger(__name__)

NO_INPUT_AGE_MS = 1e9
"""AgentStatus age reported for an input never received (the field must be finite)."""
_ODOM_HISTORY = 256  # ticks of odometry kept to move delayed measurements forward

XYT = tuple[float, float, float]


def _xyt(m: Odometry | Pose) -> XYT:
    return (m.x_m, m.y_m, m.theta_rad)


class AgentCore:
    """The agent's decisions for one robot, fed one tick at a time."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self._law = get_law(cfg.law)
        self._estimate: PoseEstimate | None = None
        self._used_pose: tuple[int, int] | None = None  # (tick, seq) of the last pose corrected
        self._odom: Odometry | None = None
        self._odom_history: OrderedDict[int, XYT] = OrderedDict()
        self._frame_rad: float | None = None
        self._estop = False
        self._teleop: deque[TeleopCommand] = deque()
        self._stale: dict[str, bool | None] = {"pose": None, "reference": None}
        self.rejected = 0
        """Mocap measurements the filter's gate rejected as outliers."""
        self.pose_age_s: float | None = None
        self.reference_age_s: float | None = None

    @property
    def estimate(self) -> PoseEstimate | None:
        return self._estimate

    @property
    def estopped(self) -> bool:
        return self._estop

    @property
    def frame_rad(self) -> float | None:
        return self._frame_rad

    def teleop(self, cmd: TeleopCommand) -> None:
        """Queue an operator command; estop / release apply at the first tick stamped >= it."""
        if cmd.kind in (TeleopKind.ESTOP, TeleopKind.RELEASE):
            self._teleop.append(cmd)

    def on_tick(
        self,
        *,
        stamp_ns: int,
        pose: Pose | None,
        reference: Reference | None,
        odometry: Odometry | None,
    ) -> tuple[Command, Status, LawOutput | None]:
        """The command for the tick stamped ``stamp_ns`` from the latest inputs (None: none yet)."""
        self._apply_teleop(stamp_ns)
        self._update_filter(pose, odometry)
        pose_ok, self.pose_age_s = self._watch("pose", pose, stamp_ns)
        ref_ok, self.reference_age_s = self._watch("reference", reference, stamp_ns)
        frame = 0.0 if reference is None else self._select_frame(reference.theta_rad)
        if self._estop:
            return ZERO, Status.ESTOP, None
        if not pose_ok or self._estimate is None:
            return ZERO, Status.STALE_POSE, None
        if not ref_ok or reference is None:
            return ZERO, Status.STALE_REFERENCE, None
        est = self._estimate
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

    def _apply_teleop(self, stamp_ns: int) -> None:
        while self._teleop and self._teleop[0].stamp_ns <= stamp_ns:
            cmd = self._teleop.popleft()
            latch = cmd.kind is TeleopKind.ESTOP
            if latch and not self._estop:
                log.warning("%s: emergency stop (from %s): latched", self.cfg.robot_id, cmd.source)
            elif not latch and self._estop:
                log.info("%s: emergency stop released (by %s)", self.cfg.robot_id, cmd.source)
            self._estop = latch

    def _update_filter(self, pose: Pose | None, odometry: Odometry | None) -> None:
        if odometry is not None and (self._odom is None or odometry.tick != self._odom.tick):
            if self._odom is not None and odometry.tick < self._odom.tick:
                self._odom_history.clear()  # the base restarted: its odometry frame is new
            elif self._odom is not None and self._estimate is not None:
                increment = odometry_increment(_xyt(self._odom), _xyt(odometry))
                self._estimate = predict(self._estimate, increment, odometry.stamp_ns)
            self._odom = odometry
            self._odom_history[odometry.tick] = _xyt(odometry)
            while len(self._odom_history) > _ODOM_HISTORY:
                self._odom_history.popitem(last=False)
        if pose is None or (pose.tick, pose.seq) == self._used_pose:
            return
        self._used_pose = (pose.tick, pose.seq)
        x, y, th = self._brought_forward(pose)
        if self._estimate is None:
            self._estimate = seed(x, y, th, pose.stamp_ns)
            return
        self._estimate, accepted = correct(self._estimate, x, y, th, pose.stamp_ns, self.cfg.filter)
        if not accepted:
            self.rejected += 1

    def _brought_forward(self, pose: Pose) -> XYT:
        """The measurement moved by the odometry since its tick (mocap latency, in sim time)."""
        then = self._odom_history.get(pose.tick)
        if then is None or self._odom is None or self._odom.tick <= pose.tick:
            return _xyt(pose)
        dx, dy, dth = odometry_increment(then, _xyt(self._odom))
        ox, oy = rotate(dx, dy, pose.theta_rad)
        return pose.x_m + ox, pose.y_m + oy, wrap(pose.theta_rad + dth)

    def _watch(self, what: str, msg: Message | None, stamp_ns: int) -> tuple[bool, float | None]:
        """Whether ``msg`` is fresh at ``stamp_ns``, and its age; log each change once."""
        age_s = None if msg is None else max(0, stamp_ns - msg.stamp_ns) * 1e-9
        fresh = msg is not None and stamp_ns - msg.stamp_ns <= self.cfg.stale_ns
        was_stale, rid = self._stale[what], self.cfg.robot_id
        if not fresh and was_stale is None:
            log.info("%s: no fresh %s yet: commanding zero", rid, what)
        elif not fresh and not was_stale:
            shown = "none received" if age_s is None else f"age {age_s:.3f} s"
            log.warning(
                "%s: %s stale (%s > %.3f s): commanding zero", rid, what, shown, self.cfg.stale_s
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
        mail = self._mail
        # In link order: a Tick must reach the loop after the poses published before it.
        self._declared += [
            s.declare_subscriber(
                keys.pose(f, rid),
                in_link_order(decoding_callback(Pose, self._mine("pose"), problems)),
            ),
            s.declare_subscriber(
                keys.reference(f, rid),
                in_link_order(decoding_callback(Reference, self._mine("reference"), problems)),
            ),
            s.declare_subscriber(
                keys.tick(f),
                in_link_order(
                    decoding_callback(Tick, lambda m: mail.put_latest("tick", m), problems)
                ),
            ),
            s.declare_subscriber(
                keys.teleop(f),
                in_link_order(
                    decoding_callback(TeleopCommand, lambda m: mail.push("teleop", m), problems)
                ),
            ),
            s.liveliness().declare_subscriber(
                keys.coordinator_alive(f), self._on_coordinator, history=True
            ),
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

    def _mine(self, slot: str) -> Callable[[Pose | Reference], None]:
        def deliver(msg: Pose | Reference) -> None:
            if msg.robot_id != self._cfg.robot_id:
                self.problems.warning(
                    "unknown_robot", "dropped a %s of robot %r", type(msg).__name__, msg.robot_id
                )
                return
            self._mail.put_latest(slot, msg)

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

    def _on_coordinator(self, sample: zenoh.Sample) -> None:
        self._mail.put_latest("coordinator_alive", sample.kind == zenoh.SampleKind.PUT)

    def step(self, timeout_s: float) -> bool:
        self._version = self._mail.wait(self._version, timeout_s)
        for cmd in self._mail.drain("teleop"):
            self.core.teleop(cmd)
        tick: Tick | None = self._mail.latest("tick")
        if tick is None or tick.tick == self._done_tick:
            return True
        if tick.tick != self._pending_tick:
            self._pending_tick, self._pending_since_s = tick.tick, self._wall_s()
        reference: Reference | None = self._mail.latest("reference")
        if self._ready(tick, reference):
            self._compute(tick, reference)
        return True

    def _ready(self, tick: Tick, ref: Reference | None) -> bool:
        if ref is not None and ref.tick == tick.tick:
            self._reference_late = False
            return True
        if ref is not None and ref.tick > tick.tick:
            return False  # a newer reference: its Tick is on the way
        if self._reference_late or self.coordinator_alive is False:
            return True  # waited in vain last time: do not slow every tick down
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
        pose: Pose | None = self._mail.latest("pose")
        cmd, status, out = self.core.on_tick(
            stamp_ns=tick.stamp_ns, pose=pose, reference=ref, odometry=self._driver.odometry()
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
        last = self._status_sent_ns
        due = last is None or not 0 <= stamp_ns - last < self._cfg.status_period_ns
        if (changed or due) and self._status_pub is not None:
            self._publish_status(stamp_ns, status)
        self._status = status

    def _publish_status(self, stamp_ns: int, status: Status) -> None:
        ref: Reference | None = self._mail.latest("reference")
        pose_age, ref_age = self.core.pose_age_s, self.core.reference_age_s
        msg = AgentStatus(
            seq=self._status_seq,
            stamp_ns=stamp_ns,
            robot_id=self._cfg.robot_id,
            kind=self._cfg.kind,
            status=status,
            last_s_m=0.0 if ref is None else ref.s_m,
            pose_age_ms=NO_INPUT_AGE_MS if pose_age is None else pose_age * 1e3,
            reference_age_ms=NO_INPUT_AGE_MS if ref_age is None else ref_age * 1e3,
        )
        self._status_seq += 1
        self._status_sent_ns = stamp_ns
        self._status_pub.put(msg.encode())

    def close(self) -> None:
        """Send a zero command (status stopped), then leave the bus; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        tick: Tick | None = self._mail.latest("tick")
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
            log.info("%s: stopped (zero command sent at tick %d)", self._cfg.robot_id, number)
        finally:
            for declared in reversed(self._declared):
                declared.undeclare()
            self._declared.clear()
            if self._status_pub is not None:
                self._status_pub.undeclare()
                self._status_pub = None
            self._driver.close()
