"""Which inputs the agent uses: replayed, duplicated, foreign and implausible messages stop here.

Zenoh callbacks offer each decoded message; :class:`AgentInputs` keeps it (the loop reads the
latest from here) or returns why not, for the agent's rate-limited, counted log. Rules, with
"tick" the simulation clock tick a message belongs to:

* ``Tick``: newer than the last one used (:class:`~services.common.bus.TickOrder`, which also
  resynchronises on a run of consecutive older ticks, so a forged future tick cannot stop the clock).
* ``Pose`` and ``Reference``: this robot's only; a tick newer than the one held. The one held is
  replaced anyway when its stamp is implausibly far ahead of the clock (more than ``future_ns``),
  so a forged future message cannot block the real stream either.
* ``PathMessage``: path id and stamp not older than the held one; ``Roster``: stamp not older. A
  coordinator that comes back may count from 0 again, so :meth:`AgentInputs.coordinator_back`
  lifts both guards once. (The agent only stores these two for a restarted coordinator.)

Messages are authenticated by nobody: a well-formed forgery of the current tick cannot be told
apart from the real thing, so these rules stop replays and garbage, not an adversary.
"""

from __future__ import annotations

import threading

from conga.messages import PathMessage, Pose, Reference, Roster, Tick
from services.common.bus import TickOrder

UNKNOWN_ROBOT = "unknown_robot"
OLD_TICK = "old_tick"
OLD_MESSAGE = "old_message"


class AgentInputs:
    """The latest usable input of each kind, for one robot; thread-safe."""

    def __init__(self, robot_id: str, *, future_ns: int) -> None:
        if future_ns <= 0:
            raise ValueError(f"future_ns must be > 0, got {future_ns}")
        self._robot_id = robot_id
        self._future_ns = future_ns
        self._lock = threading.Lock()
        self._order = TickOrder()
        self._tick: Tick | None = None
        self._pose: Pose | None = None
        self._reference: Reference | None = None
        self._path: PathMessage | None = None
        self._roster: Roster | None = None
        self._path_reset = False
        self._roster_reset = False

    @property
    def tick(self) -> Tick | None:
        with self._lock:
            return self._tick

    @property
    def pose(self) -> Pose | None:
        with self._lock:
            return self._pose

    @property
    def reference(self) -> Reference | None:
        with self._lock:
            return self._reference

    @property
    def path(self) -> PathMessage | None:
        with self._lock:
            return self._path

    @property
    def roster(self) -> Roster | None:
        with self._lock:
            return self._roster

    def offer_tick(self, msg: Tick) -> str | None:
        """None if ``msg`` is now the clock, else why it was dropped."""
        with self._lock:
            if not self._order.accept(msg.tick):
                return OLD_TICK
            self._tick = msg
            return None

    def offer_pose(self, msg: Pose) -> str | None:
        with self._lock:
            why = self._why_not(msg.robot_id, msg.tick, self._pose)
            if why is None:
                self._pose = msg
            return why

    def offer_reference(self, msg: Reference) -> str | None:
        with self._lock:
            why = self._why_not(msg.robot_id, msg.tick, self._reference)
            if why is None:
                self._reference = msg
            return why

    def offer_path(self, msg: PathMessage) -> str | None:
        with self._lock:
            held = self._path
            if (
                held is None
                or self._path_reset
                or self._implausible(held.stamp_ns)
                or (msg.path_id >= held.path_id and msg.stamp_ns >= held.stamp_ns)
            ):
                self._path, self._path_reset = msg, False
                return None
            return OLD_MESSAGE

    def offer_roster(self, msg: Roster) -> str | None:
        with self._lock:
            held = self._roster
            if (
                held is None
                or self._roster_reset
                or self._implausible(held.stamp_ns)
                or msg.stamp_ns >= held.stamp_ns
            ):
                self._roster, self._roster_reset = msg, False
                return None
            return OLD_MESSAGE

    def coordinator_back(self) -> None:
        """A coordinator (re)appeared: accept its next path and roster whatever their numbers."""
        with self._lock:
            self._path_reset = self._roster_reset = True

    def _why_not(self, robot_id: str, tick: int, held: Pose | Reference | None) -> str | None:
        if robot_id != self._robot_id:
            return UNKNOWN_ROBOT
        if held is None or tick > held.tick or self._implausible(held.stamp_ns):
            return None
        return OLD_TICK

    def _implausible(self, stamp_ns: int) -> bool:
        """Whether a held message is stamped too far ahead of the clock to be real."""
        clock = self._tick
        return clock is not None and stamp_ns > clock.stamp_ns + self._future_ns
