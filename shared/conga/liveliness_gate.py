"""Telling an agent's death from the coordinator's own loss of the router.

When the coordinator's link to the router goes (the router restarts, the base station's network
hiccups), Zenoh drops every liveliness token it learnt through that link at once: every agent
looks dead, and is back a moment after the link is. Taken at face value the whole line is lost,
then re-formed in whatever order the tokens happen to return (a follower first becomes the
leader, and the others wait for it to pass them).

The gate holds each agent token's DELETE until the coordinator's next frame or ``settle_s``,
whichever comes first, which costs nothing (the core applies liveliness at frames; Zenoh reports
the router's transport closing just after the tokens it carried, and no frame can come between
over a dead link). A DELETE that came with the loss of a router transport (within ``window_s`` of
it) is held until the router is back and ``grace_s`` more have passed, and forgotten if the token
returns meanwhile: the agent never left. Any other DELETE (an agent killed, a robot host cut off
while the coordinator keeps its router) goes to the core then. Without a router (peers on one
machine) no DELETE is excused. Times are the caller's wall clock in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class LivelinessGate:
    grace_s: float = 1.0
    window_s: float = 0.5
    settle_s: float = 0.05
    _held: dict[str, float] = field(default_factory=dict)
    _routers: set[str] = field(default_factory=set)
    _lost_s: float | None = None
    _back_s: float | None = None

    def router(self, zid: str, up: bool, now_s: float) -> None:
        """A transport to a router opened (``up``) or closed."""
        if up:
            if not self._routers:
                self._back_s = now_s
            self._routers.add(zid)
        else:
            self._routers.discard(zid)
            if not self._routers:
                self._lost_s = now_s

    def token(self, robot: str, alive: bool, now_s: float) -> bool:
        """An agent's token came (``alive``) or went; whether to tell the core now (a token
        that comes always is; one that goes waits for :meth:`due`)."""
        if alive:
            self._held.pop(robot, None)
            return True
        self._held.setdefault(robot, now_s)
        return False

    @property
    def cut_off(self) -> bool:
        """Whether the router that was there is gone now."""
        return self._lost_s is not None and not self._routers

    def due(self, now_s: float, *, at_frame: bool) -> list[str]:
        """The robots whose token DELETE goes to the core now (call before each frame, and
        between frames)."""
        out = []
        for robot, went_s in list(self._held.items()):
            with_loss = self._lost_s is not None and abs(went_s - self._lost_s) <= self.window_s
            if with_loss and (self.cut_off or now_s - (self._back_s or now_s) < self.grace_s):
                continue
            if not with_loss and not at_frame and now_s - went_s < self.settle_s:
                continue
            del self._held[robot]
            out.append(robot)
        return out
