"""The coordinator's messages: one References per frame, the path and the roster when they change
(and once per ``republish_s``, so a late joiner and a restarted coordinator find them)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from conga.messages import (
    BodyPose,
    Frame,
    PathMessage,
    References,
    RobotRef,
    RobotState,
    Role,
    Roster,
    Segment,
)
from conga.path import Path
from conga.propagation import RobotReference

_MAX_DISPLAY_SAMPLES = 2000


def lost_body(robot_id: str) -> BodyPose:
    """The "not seen" entry of a robot that was not in a frame."""
    return BodyPose(robot_id=robot_id, x_m=0.0, y_m=0.0, theta_rad=0.0, valid=False)


def robot_ref(r: RobotReference, role: Role, measured: BodyPose) -> RobotRef:
    return RobotRef(
        robot_id=r.robot_id,
        index=r.index,
        role=role,
        s_m=r.s_m,
        x_m=r.x_m,
        y_m=r.y_m,
        theta_rad=r.theta_rad,
        u_mps=r.u_mps,
        omega_radps=r.omega_radps,
        kappa_per_m=r.kappa_per_m,
        measured=measured,
    )


def hold_ref(
    robot_id: str,
    index: int,
    s_m: float,
    pose: tuple[float, float, float],
    measured: BodyPose,
) -> RobotRef:
    """A robot out of the line whose agent is alive: it stays where it left the line."""
    return RobotRef(
        robot_id=robot_id,
        index=index,
        role=Role.HOLD,
        s_m=s_m,
        x_m=pose[0],
        y_m=pose[1],
        theta_rad=pose[2],
        u_mps=0.0,
        omega_radps=0.0,
        kappa_per_m=0.0,
        measured=measured,
    )


def references(
    *,
    seq: int,
    epoch: int,
    frame: Frame,
    path_id: int,
    v_cmd_mps: float,
    v_line_mps: float,
    estop: bool,
    refs: Sequence[RobotRef],
) -> References:
    return References(
        seq=seq,
        stamp_ns=frame.stamp_ns,
        epoch=epoch,
        frame_source=frame.source,
        frame_epoch=frame.epoch,
        frame=frame.frame,
        frame_sent_ns=frame.sent_ns,
        frame_wall_ns=frame.wall_ns,
        path_id=path_id,
        v_cmd_mps=v_cmd_mps,
        v_line_mps=v_line_mps,
        estop=estop,
        refs=tuple(refs),
    )


class PathOut:
    """The path message of the current path (its segments and display polyline, cached)."""

    def __init__(self, sample_step_m: float) -> None:
        self._step_m = sample_step_m
        self._cache: dict[str, Any] = {}
        self._for: Path | None = None

    def message(
        self, path: Path, *, seq: int, epoch: int, path_id: int, now_ns: int
    ) -> PathMessage:
        if self._for is not path:
            step_m = max(self._step_m, path.length_m / (_MAX_DISPLAY_SAMPLES - 1))
            self._cache = {
                "segments": tuple(segment(d) for d in path.to_dicts()),
                "samples_xy": tuple((float(x), float(y)) for x, y in path.samples(step_m)),
            }
            self._for = path
        return PathMessage(
            seq=seq,
            stamp_ns=now_ns,
            epoch=epoch,
            path_id=path_id,
            s_start_m=path.s_start_m,
            s_end_m=path.s_end_m,
            segments=self._cache["segments"],
            samples_xy=self._cache["samples_xy"],
        )


def segment(d: Mapping[str, Any]) -> Segment:
    """A path segment description (:meth:`conga.path.Segment.to_dict`) as its wire struct."""
    return Segment(
        kind=str(d["kind"]),
        k=int(d["k"]),
        periodic=bool(d["periodic"]),
        knots=tuple(float(v) for v in d["knots"]),
        coeffs=tuple((float(a), float(b)) for a, b in d["coeffs"]),
        u_lo=float(d["u_lo"]),
        u_hi=float(d["u_hi"]),
        s0_m=float(d["s0_m"]),
        length_m=float(d["length_m"]),
    )


def roster(
    *,
    seq: int,
    epoch: int,
    now_ns: int,
    order: tuple[str, ...],
    states: Mapping[str, RobotState],
    spacing_m: float,
    speed_mps: float,
) -> Roster:
    return Roster(
        seq=seq,
        stamp_ns=now_ns,
        epoch=epoch,
        order=order,
        leader=order[0] if order else "",
        states=dict(states),
        spacing_m=spacing_m,
        speed_mps=speed_mps,
    )
