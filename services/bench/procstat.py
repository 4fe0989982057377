"""CPU time and memory of processes, from ``/proc`` (Linux), sampled by PID.

``/proc/<pid>/stat`` fields 14 and 15 are user and system CPU time in clock ticks;
``/proc/<pid>/status`` has ``VmRSS`` (resident now) in kB. A sampler thread records both for a set
of named PIDs, and the whole machine's busy time from ``/proc/stat``; CPU% over a window is the CPU
time spent in it over its wall length (100 % = one core).
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


@dataclass(frozen=True, kw_only=True)
class ProcSample:
    t_s: float
    """time.time() of the sample."""
    cpu_s: float
    rss_mb: float


def read(pid: int) -> tuple[float, float] | None:
    """(CPU seconds so far, resident MB) of ``pid``; None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            stat = f.read()
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            status = f.read()
    except (FileNotFoundError, ProcessLookupError, PermissionError):
        return None
    # comm (field 2) may hold spaces: split after its closing parenthesis.
    fields = stat[stat.rindex(")") + 2 :].split()
    cpu_s = (int(fields[11]) + int(fields[12])) / _TICKS_PER_S
    rss_kb = 0
    for line in status.splitlines():
        if line.startswith("VmRSS:"):
            rss_kb = int(line.split()[1])
            break
    return cpu_s, rss_kb / 1024.0


MACHINE = "machine"
"""The pseudo-process whose "CPU" is the whole machine's busy time (every process, ours or not)."""


def read_machine() -> float:
    """Busy CPU seconds of the whole machine since boot, all cores (``/proc/stat``: all but idle
    and iowait)."""
    with open("/proc/stat", encoding="ascii") as f:
        fields = f.readline().split()[1:]
    values = [int(v) for v in fields[:8]]
    idle = values[3] + values[4]
    return (sum(values) - idle) / _TICKS_PER_S


def read_cpu_times() -> tuple[int, int]:
    """(all CPU time, stolen CPU time) of the machine since boot, in clock ticks (``/proc/stat``
    line ``cpu``: user nice system idle iowait irq softirq steal ...)."""
    with open("/proc/stat", encoding="ascii") as f:
        fields = [int(v) for v in f.readline().split()[1:9]]
    return sum(fields), fields[7]


@dataclass
class StealMeter:
    """The share of CPU time the VM's host took (``steal``) between ``start`` and ``percent``."""

    _t0: tuple[int, int] = field(default_factory=read_cpu_times)

    def percent(self) -> float:
        total, steal = read_cpu_times()
        d_total = total - self._t0[0]
        return 100.0 * (steal - self._t0[1]) / d_total if d_total > 0 else 0.0


@dataclass
class Sampler:
    """Samples every PID that ``pids()`` returns (name -> pid) each ``period_s``, on a thread."""

    pids: Callable[[], dict[str, int]]
    period_s: float = 0.5
    samples: dict[str, list[ProcSample]] = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="procstat", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def sample_once(self) -> None:
        now = time.time()
        machine = ProcSample(t_s=now, cpu_s=read_machine(), rss_mb=0.0)
        self.samples.setdefault(MACHINE, []).append(machine)
        for name, pid in self.pids().items():
            got = read(pid)
            if got is not None:
                self.samples.setdefault(name, []).append(
                    ProcSample(t_s=now, cpu_s=got[0], rss_mb=got[1])
                )

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.sample_once()
            self._stop.wait(self.period_s)


def window_usage(samples: list[ProcSample], t0_s: float, t1_s: float) -> tuple[float, float] | None:
    """(CPU % of one core, max RSS MB) between the first and last sample inside [t0, t1]."""
    inside = [s for s in samples if t0_s <= s.t_s <= t1_s]
    if len(inside) < 2:
        return None
    first, last = inside[0], inside[-1]
    wall = last.t_s - first.t_s
    if wall <= 0:
        return None
    return 100.0 * (last.cpu_s - first.cpu_s) / wall, max(s.rss_mb for s in inside)
