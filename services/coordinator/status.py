"""The coordinator's status for operators and tools: how well it keeps up with the frames.

Per frame the loop reports when the frame arrived, when its references went out and how long the
computing took; :class:`StatusKeeper` turns that into a CoordinatorStatus every
``status_period_s`` of frame time: compute p50/p99 over the last frames, frames whose references
went out later than one frame period after the frame arrived (the period estimated from the
frames' stamps), and how far the frame clock lags the wall clock since the first frame.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from conga.messages import CoordinatorStatus, Frame

_WINDOW = 1200  # frames the percentiles look back over (10 s at 120 Hz)
_NS_PER_S = 1_000_000_000


class StatusKeeper:
    def __init__(self, period_s: float) -> None:
        self._period_ns = round(period_s * _NS_PER_S)
        self._compute_ms: deque[float] = deque(maxlen=_WINDOW)
        self._frames = 0
        self._late = 0
        self._first: tuple[int, float] | None = None  # (stamp_ns, wall_s) of the first frame
        self._last_stamp_ns: int | None = None
        self._dt_s: float | None = None  # the frame period, smoothed
        self._sent_ns: int | None = None
        self._seq = 0
        self._lag_ms = 0.0

    @property
    def late_frames(self) -> int:
        return self._late

    def frame_done(
        self, *, stamp_ns: int, arrived_s: float, done_s: float, compute_s: float
    ) -> None:
        self._frames += 1
        self._compute_ms.append(compute_s * 1e3)
        if self._first is None:
            self._first = (stamp_ns, arrived_s)
        last = self._last_stamp_ns
        if last is not None and stamp_ns > last:
            dt = (stamp_ns - last) / _NS_PER_S
            self._dt_s = dt if self._dt_s is None else self._dt_s + 0.05 * (dt - self._dt_s)
        self._last_stamp_ns = stamp_ns
        if self._dt_s is not None and done_s - arrived_s > self._dt_s:
            self._late += 1
        first_ns, first_s = self._first
        self._lag_ms = ((done_s - first_s) - (stamp_ns - first_ns) / _NS_PER_S) * 1e3

    def message_if_due(
        self,
        *,
        epoch: int,
        frame: Frame,
        origin_ns: int,
        order: tuple[str, ...],
        v_cmd_mps: float,
        v_line_mps: float,
        estop: bool,
        stopped: bool,
    ) -> CoordinatorStatus | None:
        now = frame.stamp_ns
        if self._sent_ns is not None and 0 <= now - self._sent_ns < self._period_ns:
            return None
        self._sent_ns = now
        self._seq += 1
        ms = np.array(self._compute_ms) if self._compute_ms else np.zeros(1)
        return CoordinatorStatus(
            seq=self._seq,
            stamp_ns=now,
            epoch=epoch,
            frame_source=frame.source,
            frame_epoch=frame.epoch,
            frame=frame.frame,
            origin_ns=origin_ns,
            frames=self._frames,
            late_frames=self._late,
            compute_p50_ms=float(np.percentile(ms, 50)),
            compute_p99_ms=float(np.percentile(ms, 99)),
            clock_lag_ms=self._lag_ms,
            order=order,
            v_cmd_mps=v_cmd_mps,
            v_line_mps=v_line_mps,
            estop=estop,
            stopped=stopped,
        )
