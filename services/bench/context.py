"""What every benchmark gets: the mode (quick or full), a work directory, and shared fleet runs.

Fleet runs are cached by name, so benchmarks that need the same run (the 4-robot realtime run is
both the latency and the rate measurement) share it, and ``--only`` still runs what it needs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.bench import fleet
from services.bench.fleet import FleetHandle, FleetOptions, FleetResult

# Every bench run waits long enough for a large fleet to start on a loaded 2-core machine.
MOCAP_ARGS = ("--startup-timeout-s=240",)
LOCKSTEP_AGENT_LEASE = "--lease-ms=1000"

Job = tuple[str, Mapping[str, Any], FleetOptions]
"""(run name, scenario data, options)."""


def options(clock: str, duration_s: float, **kw: Any) -> FleetOptions:
    return FleetOptions(clock=clock, duration_s=duration_s, mocap_args=MOCAP_ARGS, **kw)


def lockstep(duration_s: float, *, agent_args: Sequence[str] = (), **kw: Any) -> FleetOptions:
    """Lockstep options; agents get a 1 s liveliness lease (the launcher gives them 500 ms) so an
    agent starved on a loaded machine is not declared lost in the middle of a measurement of
    something else (realtime runs keep the 500 ms and count such false losses; :mod:`.lease`
    measures them under load).

    No observer peer unless the run is profiled (py-spy starts on the observer's first tick):
    an observer is one more subscriber to frames, references and commands, so every publisher
    writes one more link per message, work that is the benchmark's and not the fleet's. Speed
    and CPU per frame come from mocap_sim's own ticking window then. (Measured after the change,
    the lockstep rows barely moved: 1.19x with the observer at 16:00, 1.21-1.28x without it.)"""
    kw.setdefault("observe", bool(kw.get("profile")))
    args = (LOCKSTEP_AGENT_LEASE, *agent_args)
    return options("lockstep", duration_s, agent_args=args, **kw)


@dataclass
class Context:
    quick: bool
    work_dir: Path
    runs: dict[str, FleetResult] = field(default_factory=dict)
    summary: dict[str, Any] | None = None
    """results.json's ``"summary"`` (set by :mod:`.summary`)."""

    def pick(self, full: Any, quick: Any) -> Any:
        return quick if self.quick else full

    def scenario(self, name: str, data: Mapping[str, Any]) -> Path:
        return fleet.write_scenario(self.work_dir, name, data)

    def start(self, name: str, data: Mapping[str, Any], opts: FleetOptions) -> FleetHandle:
        return fleet.start(self.work_dir, name, self.scenario(name, data), opts)

    def fleet(self, name: str, data: Mapping[str, Any], opts: FleetOptions) -> FleetResult:
        """The run called ``name`` (run now unless this bench run already has it)."""
        if name not in self.runs:
            self.runs[name] = self.start(name, data, opts).wait()
        return self.runs[name]

    def many(self, jobs: Sequence[Job], *, batch: int) -> None:
        """Runs ``batch`` at a time. Only for what does not depend on wall speed (lockstep results;
        CPU time per tick), since the runs of a batch share the machine."""
        todo = [j for j in jobs if j[0] not in self.runs]
        for i in range(0, len(todo), batch):
            handles = [self.start(name, data, opts) for name, data, opts in todo[i : i + batch]]
            try:
                for h in handles:
                    self.runs[h.name] = h.wait()
            except BaseException:  # interrupted: stop the batch's other runs too
                for h in handles:
                    h.stop()
                raise

    def realtime(self, robots: int, duration_s: float) -> FleetResult:
        """The demo scenario with ``robots`` TurtleBot3s, realtime clock (shared by name)."""
        data = fleet.with_robots(fleet.load_template(), robots)
        return self.fleet(f"rt{robots}", data, options("realtime", duration_s))
