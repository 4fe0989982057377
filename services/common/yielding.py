"""Work after a deadline, below the processes still racing theirs.

The launcher raises the control processes by stage (``SCHED_FIFO``: mocap_sim above the
coordinator above the agents, :mod:`services.priority`), so a frame flows down the line without
being preempted by work behind it. A stage's own work that is *not* for this frame (the
coordinator's next-frame path work and its telemetry, once the references are out) would then
still run above every agent: a 3-4 ms re-plan at priority 11 held one of the two cores while the
four agents shared the other, and every robot missed that frame; an agent's own telemetry, at the
agents' shared priority, ran before the next agent's command (``SCHED_FIFO`` does not time-slice
equals). :class:`Yielding` runs such work at the lowest real-time priority (``SCHED_FIFO`` 1:
below every stage, still above ordinary processes, so a busy machine's other work cannot hold a
stage up for long), then puts the thread back where it was.

Only a ``SCHED_FIFO`` thread changes anything (an ordinary one runs the block as it is). Lowering
is always permitted; going back needs what raised the process in the first place (root,
``CAP_SYS_NICE`` or ``RLIMIT_RTPRIO``, inherited from the launcher). If going back is refused the
thread stays ordinary, says so once, and stops yielding: a control loop never ends up below its
own telemetry for good without a word.

The GIL: while the yielded block runs it holds the GIL at priority 1, so the process's own Zenoh
receive threads (still at the stage's priority) wait for it when a message comes, i.e. until the
higher stages are idle. That is the intended order (this process has nothing for the current
frame left to do), and it is bounded: those stages go idle once their frame's work is done, and
one that never does is demoted by the launcher's guard (:class:`services.priority.HogGuard`).
"""

from __future__ import annotations

import logging
import os
from types import TracebackType

log = logging.getLogger(__name__)
YIELD_FIFO = 1
"""The priority a ``SCHED_FIFO`` thread yields to (the stages run at 10 and above)."""


class Yielding:
    """``with yielding:`` runs the block at ``SCHED_FIFO`` :data:`YIELD_FIFO` if this thread is
    ``SCHED_FIFO`` above it.

    One object per loop thread (Linux scheduling is per thread: ``0`` is the calling one)."""

    def __init__(self) -> None:
        self.enabled = hasattr(os, "sched_setscheduler")
        self.yields = 0
        self._saved: os.sched_param | None = None

    def __enter__(self) -> Yielding:
        self._saved = None
        if not self.enabled:
            return self
        try:
            if os.sched_getscheduler(0) != os.SCHED_FIFO:
                return self
            saved = os.sched_getparam(0)
            if saved.sched_priority <= YIELD_FIFO:
                return self
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(YIELD_FIFO))
        except OSError:
            return self
        self._saved = saved
        self.yields += 1
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        saved, self._saved = self._saved, None
        if saved is None:
            return
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, saved)
        except OSError as err:
            self.enabled = False
            log.warning(
                "could not return to SCHED_FIFO %d after yielding (%s): this loop runs as an "
                "ordinary thread from now on",
                saved.sched_priority,
                err,
            )
