"""Process priorities for a realtime run: the control processes get the CPU first.

On a shared two-core computer the fleet's processes compete with everything else; a frame's
command is late when the coordinator or an agent waits for a core. The launcher may therefore
raise the priority of the control processes (``--priority``), where the OS permits it:

* ``realtime``: ``SCHED_FIFO`` — they preempt every ordinary process as soon as a message wakes
  them. Earlier stages of a frame's path rank higher: the frame source (mocap_sim, which is also
  the robots' world here, or the localisation bridge) above the coordinator above the agents, so
  the references every robot waits for are never held up by one agent's work, and a woken agent
  does not preempt the coordinator halfway through handing the references to the other peers.
  Measured on this 2-core machine, 4 TurtleBot3s at 120 Hz, two 12 s runs each, minutes apart:
  this order 5.7 / 6.4 % of commands missed their frame (p50 3.7 ms); all three equal 5.9 / 6.5 %
  (p50 4.2 ms); the frame source first and the agents equal to the coordinator 8.4 / 13.2 % (p50
  4.4 ms); agents above the coordinator above the frame source 26.7 % (one run). Linux keeps 5 %
  of each second for ordinary processes (``kernel.sched_rt_runtime_us``) whatever they do.
* ``nice``: nice -10 (the same order by weight, without preemption);
* ``normal``: nothing;
* ``auto`` (default): ``realtime`` if permitted (root or ``RLIMIT_RTPRIO``) and the kernel
  throttles realtime tasks, else ``nice`` if permitted, else ``normal``.

Lockstep runs are never raised (they are not real time, and would take the whole machine). Teleop
and the launcher stay ordinary. A raised process that keeps a core busy (over 90 % for 2 s: a
fault, or more work than the computer has; watched from 8 s after its start, since starting up
takes a core for a second or two) is put back to an ordinary one by the launcher
(:class:`HogGuard`), so a realtime fleet can never take a computer over. Every thread of the process is changed (zenoh's and rerun's
threads too), and threads it starts later inherit it. What was done is logged and written into
``run.json``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

PRIORITIES = ("auto", "realtime", "nice", "normal")
FIFO_BASE = 10
"""SCHED_FIFO priority of stage 0; stage n runs at FIFO_BASE + n."""
NICE = -10
_STAGES = {"mocap_sim": 2, "localisation": 2, "coordinator": 1, "robot_agent": 0}
GUARD_FIFO = FIFO_BASE + 10
"""SCHED_FIFO priority of the launcher's hog guard thread: above every process it guards, or a
spinning agent would starve the very thread meant to demote it."""
GUARD_PERIOD_S = 0.25
STARTUP_GRACE_S = 8.0
"""A raised process is watched from this long after it started: before, it imports and builds."""

log = logging.getLogger("conga.priority")


@dataclass(frozen=True, kw_only=True)
class Applied:
    """What was done to one process."""

    process: str
    policy: str  # "SCHED_FIFO", "nice", "normal"
    value: int  # the FIFO priority or the nice value (0: normal)
    error: str | None = None

    def to_json(self) -> dict[str, object]:
        out: dict[str, object] = {
            "process": self.process,
            "policy": self.policy,
            "value": self.value,
        }
        if self.error is not None:
            out["error"] = self.error
        return out


def stage(process: str) -> int | None:
    """The process's stage along a frame's path (None: not a control process)."""
    for prefix, rank in _STAGES.items():
        if process == prefix or process.startswith(prefix + "_"):
            return rank
    return None


def _fifo_permitted() -> bool:
    if os.geteuid() == 0:
        return True
    soft, _ = _rtprio_limit()
    return soft >= FIFO_BASE + max(_STAGES.values())


def _rtprio_limit() -> tuple[int, int]:
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return int(soft), int(hard)


def _nice_permitted() -> bool:
    if os.geteuid() == 0:
        return True
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_NICE)  # 20 - soft is the lowest nice allowed
    return 20 - int(soft) <= NICE


def resolve(priority: str, clock: str) -> str:
    """The policy a run will use: ``realtime``, ``nice`` or ``normal``."""
    if priority not in PRIORITIES:
        raise ValueError(f"priority must be one of {', '.join(PRIORITIES)}, got {priority!r}")
    if clock != "realtime" or priority == "normal":
        return "normal"
    if priority == "auto":
        if _fifo_permitted() and rt_share() is not None:  # never without the kernel's 5 % valve
            return "realtime"
        return "nice" if _nice_permitted() else "normal"
    return priority


def _threads(pid: int) -> list[int]:
    try:
        return [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return [pid]


def apply(pid: int, process: str, policy: str) -> Applied:
    """Raise ``pid`` (every thread of it) per ``policy`` if it is a control process."""
    rank = stage(process)
    if rank is None or policy == "normal":
        return Applied(process=process, policy="normal", value=0)
    try:
        if policy == "realtime":
            value = FIFO_BASE + rank
            param = os.sched_param(value)
            for tid in _threads(pid):
                os.sched_setscheduler(tid, os.SCHED_FIFO, param)
            return Applied(process=process, policy="SCHED_FIFO", value=value)
        for tid in _threads(pid):
            os.setpriority(os.PRIO_PROCESS, tid, NICE)
        return Applied(process=process, policy="nice", value=NICE)
    except OSError as exc:  # not permitted after all, or the process is already gone
        return Applied(process=process, policy="normal", value=0, error=str(exc))


def rt_share() -> float | None:
    """The share of each period the kernel grants SCHED_FIFO tasks (None: no limit or unknown)."""
    try:
        runtime = int(Path("/proc/sys/kernel/sched_rt_runtime_us").read_text())
        period = int(Path("/proc/sys/kernel/sched_rt_period_us").read_text())
    except (OSError, ValueError):
        return None
    return None if runtime < 0 or period <= 0 else runtime / period


def restore(pid: int) -> None:
    """Back to an ordinary process (SCHED_OTHER, nice 0), every thread; errors ignored."""
    for tid in _threads(pid):
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            os.setpriority(os.PRIO_PROCESS, tid, 0)
        except OSError:
            continue


_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            stat = f.read()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / _TICKS_PER_S


@dataclass
class _Watched:
    process: str
    since_s: float
    cpu_s: float | None  # None: still starting (the window opens at since_s)


class HogGuard:
    """Demotes a raised process whose CPU stays above ``limit`` of a core for ``window_s``.

    :meth:`check` may be called from any loop; :meth:`start` runs it on a thread of its own which,
    in a realtime run, ranks above every guarded process (:data:`GUARD_FIFO`).
    """

    def __init__(
        self, *, limit: float = 0.9, window_s: float = 2.0, grace_s: float = STARTUP_GRACE_S
    ) -> None:
        self._limit = limit
        self._window_s = window_s
        self._grace_s = grace_s
        self._watched: dict[int, _Watched] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.demoted: list[str] = []
        self.guard_tid: int | None = None
        self.guard_policy = "none"
        """How the guard thread ran: ``SCHED_FIFO <n>``, ``normal`` (not permitted) or ``none``."""

    def watch(self, pid: int, process: str, now_s: float) -> None:
        """Watch ``pid`` from ``grace_s`` after ``now_s`` (a process starting up imports and
        builds at full speed for a second or two: that is not hogging)."""
        with self._lock:
            self._watched[pid] = _Watched(process, now_s + self._grace_s, None)

    def check(self, now_s: float) -> list[str]:
        """Demote what hogged over the last window; the processes demoted now."""
        out = []
        with self._lock:
            for pid, w in list(self._watched.items()):
                if w.cpu_s is None:
                    if now_s < w.since_s:
                        continue
                    cpu = _cpu_s(pid)
                    if cpu is None:
                        del self._watched[pid]
                    else:  # started: the first window opens now
                        self._watched[pid] = _Watched(w.process, now_s, cpu)
                    continue
                if now_s - w.since_s < self._window_s:
                    continue
                cpu = _cpu_s(pid)
                if cpu is None:
                    del self._watched[pid]
                    continue
                share = (cpu - w.cpu_s) / (now_s - w.since_s)
                if share > self._limit:
                    restore(pid)
                    del self._watched[pid]
                    self.demoted.append(w.process)
                    out.append(f"{w.process} ({100 * share:.0f} % of a core)")
                else:
                    self._watched[pid] = _Watched(w.process, now_s, cpu)
        return out

    def start(self, *, fifo: bool, period_s: float = GUARD_PERIOD_S) -> None:
        """Check every ``period_s`` on a thread of its own (``fifo``: raised to GUARD_FIFO)."""
        if self._thread is not None:
            return
        self._stop.clear()
        ready = threading.Event()

        def guard() -> None:
            self.guard_tid = threading.get_native_id()
            self.guard_policy = "normal"
            if fifo:
                try:  # tid 0: this thread only (Linux schedules threads, not processes)
                    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(GUARD_FIFO))
                    self.guard_policy = f"SCHED_FIFO {GUARD_FIFO}"
                except OSError as exc:
                    log.warning("hog guard not raised (%s): a spinning agent may starve it", exc)
            ready.set()
            while not self._stop.wait(period_s):
                for hog in self.check(time.monotonic()):
                    log.warning("%s kept a core busy: back to an ordinary priority", hog)

        self._thread = threading.Thread(target=guard, name="conga-hog-guard", daemon=True)
        self._thread.start()
        ready.wait(5.0)

    def stop(self) -> None:
        if self._thread is None:
            return
        self._stop.set()
        self._thread.join(5.0)
        self._thread = None
