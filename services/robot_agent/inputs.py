"""Which inputs the agent uses: replayed, duplicated, foreign and implausible messages stop here.

The agent's loop offers each decoded message with its arrival (wall) time; :class:`AgentInputs`
keeps it (the loop reads the newest from here) or returns why not, for the agent's rate-limited,
counted log. Rules:

* ``Frame``: one stream, in order (:data:`conga.freshness.FRAMES`): per source and epoch, a frame
  number above the last and not implausibly far ahead; a restarted source (new epoch) is followed
  again once the old stream has been silent a moment. A frame that does not track this robot is
  still a frame (the clock), the robot is just not seen in it.
* ``References``: one coordinator's stream (:data:`conga.freshness.MESSAGES`, its epoch and
  ``seq``); a restarted coordinator is followed once the old one fell silent. References without
  this robot's reference are not this robot's concern (counted, dropped).
* ``PathMessage`` and ``Roster`` are only stored (for a restarted coordinator's state query),
  and only those of the coordinator whose references are followed (same epoch; before the first
  references, any, until the references say whose), newest first, and not implausibly far
  ahead of the held one (:data:`MAX_AHEAD`).

Messages are authenticated by nobody (issue [4/4] adds that): a well-formed forgery of the current
frame cannot be told apart from the real thing, so these rules stop replays, garbage and the
lasting damage of a single absurd message, not an adversary.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

from conga.freshness import FRAMES, MESSAGES, StreamOrder, Verdict
from conga.messages import Frame, PathMessage, References, RobotRef, Roster

NOT_MINE = "not_mine"
OTHER_COORDINATOR = "other_coordinator"
OLD_MESSAGE = "old_message"
AHEAD_MESSAGE = "ahead_message"
MAX_AHEAD = 100_000
"""How far a path's or roster's seq (or path id) may move past the held one in one message: the
coordinator counts them one by one, and an agent misses few."""


@dataclass(frozen=True, kw_only=True)
class Held:
    """A message and when it arrived (the caller's wall clock)."""

    wall_s: float


@dataclass(frozen=True, kw_only=True)
class HeldFrame(Held):
    frame: Frame


@dataclass(frozen=True, kw_only=True)
class HeldReferences(Held):
    references: References
    mine: RobotRef


class AgentInputs:
    """The newest usable input of each kind, for one robot; thread-safe."""

    def __init__(self, robot_id: str) -> None:
        self._robot_id = robot_id
        self._lock = threading.Lock()
        self._frames = StreamOrder(FRAMES)
        self._refs = StreamOrder(MESSAGES)
        self._frame: HeldFrame | None = None
        self._references: HeldReferences | None = None
        self._path: PathMessage | None = None
        self._roster: Roster | None = None
        self.frames_seen = 0

    @property
    def frame(self) -> HeldFrame | None:
        with self._lock:
            return self._frame

    @property
    def references(self) -> HeldReferences | None:
        with self._lock:
            return self._references

    @property
    def path(self) -> PathMessage | None:
        with self._lock:
            return self._path

    @property
    def roster(self) -> Roster | None:
        with self._lock:
            return self._roster

    def forget_frame(self) -> None:
        """Drop the held frame (the frames were unsubscribed); their order is kept, so frames
        subscribed again later go on from the same stream."""
        with self._lock:
            self._frame = None

    def offer_frame(self, msg: Frame, wall_s: float) -> str | None:
        """None if ``msg`` is now the newest frame, else why it was dropped."""
        with self._lock:
            verdict = self._frames.offer((msg.source, msg.epoch), msg.frame, msg.stamp_ns, wall_s)
            if verdict is not Verdict.ACCEPT:
                return f"frame_{verdict}"
            self._frame = HeldFrame(frame=msg, wall_s=wall_s)
            self.frames_seen += 1
            return None

    def offer_references(self, msg: References, wall_s: float) -> str | None:
        with self._lock:
            mine = msg.of(self._robot_id)
            if mine is None:
                return NOT_MINE
            # One stream per coordinator run and frame source run: a restarted localisation
            # (its stamps may start again) is followed again like a restarted coordinator.
            stream = (msg.epoch, msg.frame_source, msg.frame_epoch)
            verdict = self._refs.offer(stream, msg.seq, msg.stamp_ns, wall_s)
            if verdict is not Verdict.ACCEPT:
                return f"references_{verdict}"
            if self._path is not None and self._path.epoch != msg.epoch:
                self._path = None  # another coordinator's (the old one, or one never followed)
            if self._roster is not None and self._roster.epoch != msg.epoch:
                self._roster = None
            self._references = HeldReferences(references=msg, mine=mine, wall_s=wall_s)
            return None

    @property
    def _coordinator(self) -> int | None:
        """The epoch of the coordinator whose references are followed (None: none yet)."""
        stream = self._refs.epoch
        return None if stream is None else stream[0]  # type: ignore[index,no-any-return]

    def offer_path(self, msg: PathMessage) -> str | None:
        with self._lock:
            if self._coordinator is not None and msg.epoch != self._coordinator:
                return OTHER_COORDINATOR
            held = self._path
            if held is not None and held.epoch == msg.epoch:
                if (msg.path_id, msg.seq) <= (held.path_id, held.seq):
                    return OLD_MESSAGE
                if _far_ahead(msg.seq, held.seq) or _far_ahead(msg.path_id, held.path_id):
                    return AHEAD_MESSAGE
            self._path = msg
            return None

    def offer_roster(self, msg: Roster) -> str | None:
        with self._lock:
            if self._coordinator is not None and msg.epoch != self._coordinator:
                return OTHER_COORDINATOR
            held = self._roster
            if held is not None and held.epoch == msg.epoch:
                if msg.seq <= held.seq:
                    return OLD_MESSAGE
                if _far_ahead(msg.seq, held.seq):
                    return AHEAD_MESSAGE
            self._roster = msg
            return None


def _far_ahead(counter: int, held: int) -> bool:
    """A path or roster counter implausibly far past the held one (a forgery would otherwise be
    kept, and every genuine message after it dropped as old)."""
    return counter - held > MAX_AHEAD
