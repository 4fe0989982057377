"""mocap_sim as a localisation system: the measurements due at a tick, as Frame messages.

The localisation model (:mod:`.noise`) measures every robot at tick ``j`` and delivers the
measurement at tick ``j + latency``; the measurements of one tick make one frame: number ``j``,
stamped ``j * dt`` (the instant it was measured), sent at ``k * dt`` (the tick it comes out). A
robot without a measurement in it (a dropout) is in the frame with ``valid`` false. Latency is the
whole system's, so a tick usually delivers one frame, none while a delay window holds frames back,
and several, oldest first, when it ends.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from conga.messages import BodyPose, Frame
from services.simulation.noise import Measurement

SOURCE = "mocap_sim"


class FrameMaker:
    """Numbers and stamps frames of one mocap_sim run (one epoch)."""

    def __init__(self, robot_ids: Sequence[str], *, dt_ns: int, epoch: int) -> None:
        self._ids = tuple(robot_ids)
        self._dt_ns = dt_ns
        self.epoch = epoch
        self._seq = 0

    def frames(
        self, tick: int, due: Sequence[Measurement], frame_ticks: Sequence[int] = ()
    ) -> list[Frame]:
        """The frames that come out at ``tick``, oldest first: one per tick measured in ``due``
        and per tick of ``frame_ticks`` (a frame in which every body was lost)."""
        by_tick: dict[int, dict[str, Measurement]] = {j: {} for j in frame_ticks}
        for m in due:
            by_tick.setdefault(m.tick, {})[m.robot_id] = m
        wall_ns = time.time_ns()
        out = []
        for j in sorted(by_tick):
            seen = by_tick[j]
            bodies = tuple(
                BodyPose(rid, seen[rid].x_m, seen[rid].y_m, seen[rid].theta_rad, True)
                if rid in seen
                else BodyPose(rid, 0.0, 0.0, 0.0, False)
                for rid in self._ids
            )
            out.append(
                Frame(
                    seq=self._seq,
                    stamp_ns=j * self._dt_ns,
                    source=SOURCE,
                    epoch=self.epoch,
                    frame=j,
                    sent_ns=tick * self._dt_ns,
                    wall_ns=wall_ns,
                    bodies=bodies,
                )
            )
            self._seq += 1
        return out
