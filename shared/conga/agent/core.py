"""One robot's agent: filter the pose, run the tracking law, judge the inputs' freshness.

:class:`AgentCore` is pure (no Zenoh, no clock): odometry predicts the pose as it comes
(:meth:`AgentCore.on_odometry`, the driver's samples, by stamp); each frame corrects it with the
robot's measurement (brought forward by the odometry since it was measured) and computes the
command from the frame's reference (:meth:`AgentCore.on_frame`). Freshness is judged on the frame
clock: a measurement or a reference older than ``stale_s`` than the frame being computed (or
stamped that far after it: not real) is stale, and the command is zero. The emergency-stop latch
(:mod:`.estop`) applies operator estop / release commands at their stamps. The wall-clock watchdog
(inputs that stop coming at all) is the service's: a core that is not called cannot decide.

The paper law's per-robot working frame changes with the reference heading
(:func:`conga.control.select_frame`).
"""

from __future__ import annotations

import logging
import math

from conga.agent.config import AgentConfig
from conga.agent.estop import EstopLatch
from conga.control import ZERO, Command, LawOutput, RefState, get_law, select_frame
from conga.geometry import Pose2D
from conga.kinematics import unicycle_step
from conga.messages import BodyPose, RobotRef, Status, TeleopCommand
from conga.pose_filter import XYT, PoseEstimate, PoseTracker

log = logging.getLogger(__name__)


class AgentCore:
    """The agent's decisions for one robot, fed its odometry and one frame at a time."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self._law = get_law(cfg.law)
        self._tracker = PoseTracker(
            cfg.filter, u_max_mps=cfg.limits.u_max_mps, omega_max_radps=cfg.limits.omega_max_radps
        )
        self._measured_ns: int | None = None  # stamp of the last measurement corrected with
        self._odom_epoch: int | None = None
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
        """Measurements the filter's gate rejected as outliers."""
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
        """Queue an operator command (estop / release apply at the first frame stamped >= it).

        Returns None, or why the command was dropped (a replay, a release older than the stop).
        """
        return self._estop.offer(cmd)

    def on_odometry(self, stamp_ns: int, pose: XYT, *, epoch: int = 0) -> None:
        """Predict with the base's odometry pose measured at ``stamp_ns`` (its driver's epoch: a
        restarted driver counts in a new odometry frame)."""
        tracker = self._tracker
        if self._odom_epoch is not None and epoch != self._odom_epoch:
            tracker.reset_odometry()
        self._odom_epoch = epoch
        skipped = tracker.on_odometry(stamp_ns, pose)
        if skipped is not None:
            log.warning(
                "%s: odometry jumped %.3f m / %.3f rad at %.3f s: not used (%d so far)",
                self.cfg.robot_id,
                math.hypot(skipped[0], skipped[1]),
                skipped[2],
                stamp_ns * 1e-9,
                tracker.odometry_jumps,
            )

    def on_frame(
        self,
        *,
        stamp_ns: int,
        measured: BodyPose | None,
        reference: RobotRef | None,
        reference_stamp_ns: int | None,
        coordinator_alive: bool = True,
    ) -> tuple[Command, Status, LawOutput | None]:
        """The command for the frame stamped ``stamp_ns``.

        ``measured``: this robot in that frame (None: not in it); ``reference`` and
        ``reference_stamp_ns``: the newest reference held and the stamp of the frame it was
        computed from (None: none yet). ``coordinator_alive`` False (its liveliness token is
        gone): the reference is stale now.
        """
        estop = self._estop.update(stamp_ns)
        if measured is not None and measured.valid and stamp_ns != self._measured_ns:
            self._measured_ns = stamp_ns
            self._tracker.on_measurement(stamp_ns, (measured.x_m, measured.y_m, measured.theta_rad))
        pose_ok, self.pose_age_s = self._watch("pose", self._measured_ns, stamp_ns)
        ref_ok, self.reference_age_s = self._watch(
            "reference",
            None if reference is None else reference_stamp_ns,
            stamp_ns,
            gone=not coordinator_alive,
        )
        frame = 0.0 if reference is None else self._select_frame(reference.theta_rad)
        if estop:
            return ZERO, Status.ESTOP, None
        est = self._tracker.estimate
        if not pose_ok or est is None:
            return ZERO, Status.STALE_POSE, None
        if not ref_ok or reference is None:
            return ZERO, Status.STALE_REFERENCE, None
        ref = _brought_forward(reference, est.stamp_ns - (reference_stamp_ns or est.stamp_ns),
                               self.cfg.stale_ns)  # fmt: skip
        out = self._law(
            Pose2D(x_m=est.x_m, y_m=est.y_m, theta_rad=est.theta_rad),
            ref,
            self.cfg.gains,
            self.cfg.limits,
            frame_rad=frame,
        )
        return out.sent, Status.TRACKING, out

    def _watch(
        self, what: str, msg_ns: int | None, stamp_ns: int, *, gone: bool = False
    ) -> tuple[bool, float | None]:
        """Whether an input stamped ``msg_ns`` is fresh at ``stamp_ns``, and its age; log each
        change once. Fresh: at most ``stale_s`` old, and not stamped more than that after the
        frame (a message from the future is not real). ``gone``: its source left."""
        age_s = None if msg_ns is None else max(0, stamp_ns - msg_ns) * 1e-9
        stale_ns = self.cfg.stale_ns
        fresh = not gone and msg_ns is not None and -stale_ns <= stamp_ns - msg_ns <= stale_ns
        was_stale, rid = self._stale[what], self.cfg.robot_id
        if not fresh and was_stale is None:
            log.info("%s: no fresh %s yet: commanding zero", rid, what)
        elif not fresh and not was_stale:
            if gone:
                shown = "its source is gone"
            elif msg_ns is None:
                shown = "none received"
            elif msg_ns > stamp_ns:
                shown = f"stamped {(msg_ns - stamp_ns) * 1e-9:.3f} s ahead"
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
        if self.cfg.law != "paper" or not self.cfg.frame_change:
            return 0.0
        current = 0.0 if self._frame_rad is None else self._frame_rad
        self._frame_rad = select_frame(
            theta_ref_rad,
            current,
            step_rad=self.cfg.frame_step_rad,
            switch_rad=self.cfg.frame_switch_rad,
        )
        return self._frame_rad


def _brought_forward(reference: RobotRef, dt_ns: int, max_ns: int) -> RefState:
    """The reference at the estimate's instant: the virtual unicycle driven on along its (u*, w*)
    for the time the estimate is ahead of the frame the reference was computed from (the
    localisation's latency: the estimate is brought forward by odometry, so must the reference)."""
    ref = RefState(
        x_m=reference.x_m,
        y_m=reference.y_m,
        theta_rad=reference.theta_rad,
        u_mps=reference.u_mps,
        omega_radps=reference.omega_radps,
    )
    if dt_ns <= 0:
        return ref
    dt_s = min(dt_ns, max_ns) * 1e-9
    moved = unicycle_step(
        Pose2D(ref.x_m, ref.y_m, ref.theta_rad),
        Command(u_mps=ref.u_mps, omega_radps=ref.omega_radps),
        dt_s,
    )
    return RefState(
        x_m=moved.x_m,
        y_m=moved.y_m,
        theta_rad=moved.theta_rad,
        u_mps=ref.u_mps,
        omega_radps=ref.omega_radps,
    )
