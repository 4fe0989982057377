"""What the keyboard operator sees: one status line, and whether the fleet keeps up with real time.

Pure: values in, a string out. The line joins what this operator has sent (:class:`Sent`), the
speed limit of the line's slowest kind, the line from the coordinator's roster (:class:`LineView`)
and the coordinator's own status (compute p50/p99, frames whose references went out late, how far
the frame clock lags the wall clock). :class:`BehindWatch` decides, on frame time, when the fleet
has fallen behind real time (and when it has caught up again): the line then starts with
``!! BEHIND REAL TIME: <why> !!``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace
from enum import StrEnum

from conga.messages import CoordinatorStatus, RobotState, Roster, TeleopKind

SILENT_S = 2.0
"""A coordinator status older than this (wall time) is called out on the line."""
_NS_PER_S = 1_000_000_000


@dataclass(frozen=True, kw_only=True)
class Sent:
    """What this operator has sent so far (None: never sent that kind of command)."""

    speed_mps: float
    last_turn_rad: float | None = None
    stop: bool | None = None
    """True after stop, False after resume."""
    estop: bool | None = None
    """True after estop, False after release."""


def after(sent: Sent, kind: TeleopKind, value: float) -> Sent:
    """``sent`` once the command ``kind``/``value`` has gone out."""
    if kind is TeleopKind.SPEED:
        return replace(sent, speed_mps=value)
    if kind is TeleopKind.TURN:
        return replace(sent, last_turn_rad=value)
    if kind is TeleopKind.STOP or kind is TeleopKind.RESUME:
        return replace(sent, stop=kind is TeleopKind.STOP)
    return replace(sent, estop=kind is TeleopKind.ESTOP)


@dataclass(frozen=True, kw_only=True)
class LineView:
    """The line as the roster has it: live robots leader first, and the ones out of it."""

    order: tuple[str, ...]
    lost: tuple[str, ...] = ()
    joining: tuple[str, ...] = ()
    hold: tuple[str, ...] = ()


def line_view(roster: Roster) -> LineView:
    def having(state: RobotState) -> tuple[str, ...]:
        return tuple(sorted(rid for rid, s in roster.states.items() if s is state))

    return LineView(
        order=roster.order,
        lost=having(RobotState.LOST),
        joining=having(RobotState.JOINING),
        hold=having(RobotState.HOLD),
    )


ROSTER_MAX_AHEAD = 1000
"""How far a roster's seq may move past the held one (a forged seq would block the genuine ones)."""


def roster_verdict(held: Roster | None, msg: Roster, status_epoch: int | None) -> str | None:
    """Why to drop ``msg`` (None: show it): another coordinator's, a replay, or far ahead."""
    if status_epoch is not None and msg.epoch != status_epoch:
        return "roster_other_epoch"
    if held is not None and held.epoch == msg.epoch:
        if msg.seq <= held.seq:
            return "roster_old"
        if msg.seq - held.seq > ROSTER_MAX_AHEAD:
            return "roster_ahead"
    return None


@dataclass(frozen=True, kw_only=True)
class StatusState:
    """Everything the status line shows."""

    sent: Sent
    max_speed_mps: float
    limited_by: str
    """The kind whose limit ``max_speed_mps`` is (a mixed line's slowest)."""
    fleet: CoordinatorStatus | None = None
    line: LineView | None = None
    status_age_s: float | None = None
    """Wall seconds since the newest coordinator status arrived (None: none yet)."""
    behind: str | None = None
    """Why the fleet is behind real time (None: it keeps up)."""
    held: int = 0
    """Commands waiting for a subscriber (none matches the teleop key: the fleet cannot hear)."""


def _mode(sent: Sent, fleet: CoordinatorStatus | None) -> str:
    """The estop / stop state: the coordinator's, and what is sent but not yet applied."""
    if fleet is not None and fleet.estop:
        return "ESTOP (release sent)" if sent.estop is False else "ESTOP"
    if sent.estop:
        return "ESTOP sent"
    if fleet is not None and fleet.stopped:
        return "STOPPED (resume sent)" if sent.stop is False else "STOPPED"
    if sent.stop:
        return "stop sent"
    return "running" if fleet is not None else "-"


def _line(line: LineView | None) -> str:
    if line is None:
        return "line ?"
    text = "line " + (">".join(line.order) if line.order else "empty")
    for label, ids in (("lost", line.lost), ("joining", line.joining), ("hold", line.hold)):
        if ids:
            every = label == "hold" and set(ids) == set(line.order)
            text += f" {label} {'all' if every else ','.join(ids)}"
    return text


def status_line(state: StatusState, width: int | None = None) -> str:
    """The one-line status (warnings first), cut to ``width - 1`` columns so it never wraps."""
    parts: list[str] = []
    fleet = state.fleet
    if state.behind is not None:
        parts.append(f"!! BEHIND REAL TIME: {state.behind} !!")
    if fleet is None:
        parts.append("waiting for the coordinator")
    elif state.status_age_s is not None and state.status_age_s > SILENT_S:
        parts.append(f"!! COORDINATOR SILENT {state.status_age_s:.0f} s !!")
    if state.held:
        parts.append(f"!! {state.held} NOT SENT: nobody subscribes to teleop !!")
    parts.append(_mode(state.sent, fleet))
    speed = f"speed {state.sent.speed_mps:.2f}/{state.max_speed_mps:.2f} m/s ({state.limited_by})"
    if fleet is not None:
        speed += f" line {fleet.v_line_mps:.2f}"
    parts.append(speed)
    turn = state.sent.last_turn_rad
    parts.append("turn -" if turn is None else f"turn {turn:+.2f} rad")
    parts.append(_line(state.line))
    if fleet is not None:
        parts.append(
            f"compute p50/p99 {fleet.compute_p50_ms:.1f}/{fleet.compute_p99_ms:.1f} ms "
            f"late {fleet.late_frames}/{fleet.frames} lag {fleet.clock_lag_ms:+.0f} ms"
        )
    text = " | ".join(parts)
    if width is not None and len(text) > width - 1:
        text = text[: max(0, width - 4)] + "..."
    return text


# --- behind real time ------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Thresholds:
    """When the fleet counts as behind real time (frame time; see :func:`behind_reason`)."""

    window_s: float = 2.0
    """Late frames are counted over this much frame time."""
    late_share: float = 0.05
    min_late: int = 3
    """Behind: at least ``min_late`` and ``late_share`` of the window's frames went out late."""
    lag_ms: float = 250.0
    """Behind (realtime clock only): the frames lag the wall clock by more than this."""
    clear_s: float = 3.0
    """An episode ends after this much frame time with no reason."""

    def __post_init__(self) -> None:
        for name in ("window_s", "late_share", "lag_ms", "clear_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: must be finite and > 0, got {value!r}")
        if self.min_late < 1:
            raise ValueError(f"min_late: must be >= 1, got {self.min_late!r}")


def behind_reason(
    first: CoordinatorStatus, last: CoordinatorStatus, *, realtime: bool, t: Thresholds
) -> str | None:
    """Why the fleet is behind real time between two statuses of one coordinator (None: it is not).

    Deadline misses (frames whose references went out more than a frame period after the frame
    came) rising; the coordinator's p99 compute time above the frame period; and, only when the
    clock is real time (a lockstep simulation may run as slowly as it likes), the frames lagging
    the wall clock.
    """
    reasons = []
    frames = last.frames - first.frames
    if frames > 0:
        late = last.late_frames - first.late_frames
        if late >= t.min_late and late >= t.late_share * frames:
            reasons.append(f"{late} of {frames} frames late")
        period_ms = (last.stamp_ns - first.stamp_ns) / frames / 1e6
        if period_ms > 0 and last.compute_p99_ms > period_ms:
            reasons.append(
                f"compute p99 {last.compute_p99_ms:.1f} ms > frame period {period_ms:.1f} ms"
            )
    if realtime and last.clock_lag_ms > t.lag_ms:
        reasons.append(f"frames {last.clock_lag_ms:.0f} ms behind the wall clock")
    return ", ".join(reasons) if reasons else None


class Change(StrEnum):
    STARTED = "started"
    CLEARED = "cleared"


class BehindWatch:
    """Episodes of falling behind real time, from the coordinator's statuses (frame time only)."""

    def __init__(self, *, realtime: bool, thresholds: Thresholds | None = None) -> None:
        self.realtime = realtime
        self.t = thresholds or Thresholds()
        self._window: deque[CoordinatorStatus] = deque()
        self.reason: str | None = None
        """The latest reason, kept until the episode ends (None: not behind)."""
        self.episodes = 0
        self._bad_ns = 0
        self._started_ns = 0

    @property
    def behind(self) -> bool:
        return self.reason is not None

    def offer(self, status: CoordinatorStatus) -> Change | None:
        """Take a newer status; STARTED / CLEARED when an episode begins or ends."""
        w = self._window
        if w and (
            status.epoch != w[-1].epoch
            or status.frames < w[-1].frames
            or status.stamp_ns < w[-1].stamp_ns
        ):
            w.clear()  # another coordinator (a restart): its counters start anew
        if w and status.stamp_ns == w[-1].stamp_ns and status.frames == w[-1].frames:
            return None  # the same status again
        w.append(status)
        window_ns = round(self.t.window_s * _NS_PER_S)
        while len(w) > 2 and status.stamp_ns - w[1].stamp_ns >= window_ns:
            w.popleft()
        reason = behind_reason(w[0], status, realtime=self.realtime, t=self.t)
        now = status.stamp_ns
        if reason is not None:
            started = self.reason is None
            self.reason, self._bad_ns = reason, now
            if started:
                self.episodes += 1
                self._started_ns = now
                return Change.STARTED
            return None
        if self.reason is not None and now - self._bad_ns >= round(self.t.clear_s * _NS_PER_S):
            self.reason = None
            return Change.CLEARED
        return None

    @property
    def episode_s(self) -> float:
        """Frame time from the current (or last) episode's start to its latest reason."""
        return (self._bad_ns - self._started_ns) / _NS_PER_S
