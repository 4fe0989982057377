"""A `conga launch` that also measures: ``python -m services.bench.fleet_child SCENARIO ...``.

It is the ordinary launcher (:class:`services.launch.Launch`, same children, same hub, same report)
plus, in this process, three observers that write into the run directory:

* ``bench_procs.json``: CPU time and RSS of every child, sampled from ``/proc`` every 0.5 s;
* ``bench_observer.json``: the wall arrival time (``time.time_ns``) of every ``Frame``, every
  ``References`` and every ``VelocityCommand`` on the bus, from one extra zenoh peer that connects
  to the hub (so every one of those goes to one more subscriber than in a plain run);
* ``profile_<process>.txt``: py-spy stacks (collapsed "raw" format) of the named children, recorded
  for ``--profile-s`` once the clock has ticked ``--profile-delay-s``.

``--mocap-arg`` / ``--agent-arg`` append arguments to those children (e.g. a longer startup
timeout for a large fleet, or ``--no-rrd`` to measure what the recording costs);
``--agent-hosts N`` runs the agents in N processes of :mod:`.agent_host` instead of one each.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import shutil
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from conga import keys
from conga.scenario import ScenarioError, load
from services import launch, priority
from services.bench.procstat import Sampler
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session

log = logging.getLogger("conga.bench.fleet")

STOP_GRACE_S = 30.0
PROCS_FILE = "bench_procs.json"
OBSERVER_FILE = "bench_observer.json"


def profile_file(process: str) -> str:
    return f"profile_{process}.txt"


@dataclass
class _Observer:
    """Arrival times of frames ("ticks"), references and commands; the callbacks only append
    (decoding comes later)."""

    ticks: list[tuple[int, bytes]] = field(default_factory=list)
    commands: list[tuple[int, str, bytes]] = field(default_factory=list)
    references: list[tuple[int, str, bytes]] = field(default_factory=list)
    first_tick: threading.Event = field(default_factory=threading.Event)

    def on_tick(self, sample: zenoh.Sample) -> None:
        self.ticks.append((time.time_ns(), sample.payload.to_bytes()))
        self.first_tick.set()

    def on_command(self, sample: zenoh.Sample) -> None:
        self.commands.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    def on_reference(self, sample: zenoh.Sample) -> None:
        self.references.append((time.time_ns(), str(sample.key_expr), sample.payload.to_bytes()))

    def to_json(self) -> dict[str, Any]:
        from conga.messages import DecodeError, Frame, References, VelocityCommand

        ticks = []
        for t_ns, payload in self.ticks:
            try:
                ticks.append([t_ns, Frame.decode(payload).frame])
            except DecodeError:
                continue
        commands: dict[str, list[list[int]]] = {}
        for t_ns, key, payload in self.commands:
            try:
                cmd = VelocityCommand.decode(payload)
            except DecodeError:
                continue
            row = [t_ns, cmd.frame, cmd.frame_wall_ns]
            commands.setdefault(keys.robot_from_key(key), []).append(row)
        references: dict[str, list[list[int]]] = {}
        for t_ns, _key, payload in self.references:
            try:
                refs = References.decode(payload)
            except DecodeError:
                continue
            for ref in refs.refs:
                references.setdefault(ref.robot_id, []).append([t_ns, refs.frame])
        return {"ticks": ticks, "commands": commands, "references": references}


@dataclass
class BenchLaunch(launch.Launch):
    mocap_args: list[str] = field(default_factory=list)
    agent_args: list[str] = field(default_factory=list)
    profile: list[str] = field(default_factory=list)
    profile_s: float = 6.0
    profile_rate_hz: int = 100
    profile_delay_s: float = 2.0
    agent_hosts: int = 0
    no_rrd: bool = False
    observe: bool = True
    observer: _Observer = field(default_factory=_Observer)
    _pids: dict[str, int] = field(default_factory=dict)
    _sampler: Sampler | None = None
    _obs_session: Any = None
    _profilers: list[threading.Thread] = field(default_factory=list)

    def plan(self) -> None:
        super().plan()
        for child in self.children:
            if child.name == "mocap_sim":
                child.argv += self.mocap_args
            elif child.name.startswith("robot_agent_"):
                child.argv += self.agent_args
            if self.no_rrd:
                child.argv.append("--no-rrd")
        if self.no_rrd:
            self.report_run = False  # nothing recorded: the run's figures are the observer's
        if self.agent_hosts > 0:
            self._host_agents()

    def _host_agents(self) -> None:
        """Replace the agent processes by ``agent_hosts`` processes of :mod:`.agent_host`."""
        agents = [c for c in self.children if c.name.startswith("robot_agent_")]
        k = min(self.agent_hosts, len(agents))
        hosts = []
        for i in range(k):
            group = agents[i::k]
            ids = [c.name.removeprefix("robot_agent_") for c in group]
            argv = list(group[0].argv)
            argv[argv.index("services.robot_agent")] = "services.bench.agent_host"
            name = f"robot_agent_host{i}"
            argv += ["--robots", ",".join(ids), "--host-name", name]
            hosts.append(launch.Child(name=name, argv=argv, log_path=self.run_dir / f"{name}.log"))
        self.children = [c for c in self.children if c not in agents] + hosts

    def spawn(self, child: launch.Child) -> None:
        if self._obs_session is None:
            self._start_observing()
        super().spawn(child)
        if child.proc is not None:
            self._pids[launch.label(child)] = child.proc.pid

    def _start_observing(self) -> None:
        # The observer ranks with the agents: raised control processes must not make it see a
        # frame's references after that frame's commands (its times are the stage breakdown).
        priority.apply(os.getpid(), "robot_agent", self._policy)
        (port,) = free_ports(1)
        cfg = BusConfig(listen=(endpoint(port),), connect=(endpoint(self.hub_port),))
        if self.observe:
            self._obs_session = open_session(cfg)
            s, obs = self._obs_session, self.observer
            s.declare_subscriber(keys.frames(self.fleet), obs.on_tick)
            s.declare_subscriber(keys.all_commands(self.fleet), obs.on_command)
            s.declare_subscriber(keys.references(self.fleet), obs.on_reference)
        self._sampler = Sampler(pids=lambda: dict(self._pids))
        self._sampler.start()
        if self.profile:
            t = threading.Thread(target=self._run_profilers, name="profilers", daemon=True)
            t.start()
            self._profilers.append(t)

    def _run_profilers(self) -> None:
        spy = shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy")
        if not Path(spy).exists():
            log.warning("py-spy not installed: no profile (pip install py-spy)")
            return
        if not self.observer.first_tick.wait(300.0):
            log.warning("profile: the clock never ticked")
            return
        time.sleep(self.profile_delay_s)
        log.info("profiling %s for %.1f s", ", ".join(self.profile), self.profile_s)
        procs = []
        for name in self.profile:
            pid = self._pids.get(name)
            if pid is None:
                log.warning("profile: no process %s", name)
                continue
            out = self.run_dir / profile_file(name)
            argv = [
                spy,
                "record",
                "--pid",
                str(pid),
                "--duration",
                str(max(1, round(self.profile_s))),
            ]
            argv += ["--rate", str(self.profile_rate_hz), "--format", "raw", "--output", str(out)]
            argv += ["--nonblocking"]
            err = (self.run_dir / f"{profile_file(name)}.log").open("wb")
            procs.append(subprocess.Popen(argv, stdout=err, stderr=subprocess.STDOUT))
        for p in procs:
            try:
                p.wait(self.profile_s + 60.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def finish_observing(self) -> None:
        for t in self._profilers:
            t.join(120.0)
        if self._sampler is not None:
            self._sampler.stop()
            procs = {
                name: [[s.t_s, s.cpu_s, s.rss_mb] for s in samples]
                for name, samples in self._sampler.samples.items()
            }
            (self.run_dir / PROCS_FILE).write_text(json.dumps(procs))
        if self._obs_session is not None:
            self._obs_session.close()
            (self.run_dir / OBSERVER_FILE).write_text(json.dumps(self.observer.to_json()))


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.bench.fleet_child", description=__doc__)
    launch.add_arguments(p)
    p.add_argument("--mocap-arg", action="append", default=[], help="extra mocap_sim argument")
    p.add_argument("--agent-arg", action="append", default=[], help="extra robot_agent argument")
    p.add_argument("--profile", action="append", default=[], help="process to profile (py-spy)")
    p.add_argument("--profile-s", type=float, default=6.0)
    p.add_argument("--profile-rate", type=int, default=100)
    p.add_argument("--profile-delay-s", type=float, default=2.0)
    p.add_argument("--agent-hosts", type=int, default=0, help="run the agents in N processes")
    p.add_argument("--no-rrd", action="store_true", help="no child writes a recording")
    p.add_argument(
        "--no-observer", action="store_true", help="no observer peer (mocap_sim's figures only)"
    )
    ns = p.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s launcher %(levelname)s: %(message)s"
    )
    try:
        scenario = load(ns.scenario)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # On a loaded machine a child's Rerun flush can outlast the launcher's stop grace
    # (launch.STOP_GRACE_S) and the child is SIGKILLed with its recording's tail lost; the bench
    # waits longer (this process only).
    launch.STOP_GRACE_S = STOP_GRACE_S
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    run = BenchLaunch(
        scenario_path=ns.scenario,
        scenario=scenario,
        run_dir=ns.run_dir,
        run_id=f"{scenario.name}-{stamp}-{uuid.uuid4().hex[:6]}",
        clock=ns.clock or scenario.run.clock,
        duration_s=scenario.run.duration_s if ns.duration is None else ns.duration,
        mocap_args=ns.mocap_arg,
        agent_args=ns.agent_arg,
        profile=ns.profile,
        profile_s=ns.profile_s,
        profile_rate_hz=ns.profile_rate,
        profile_delay_s=ns.profile_delay_s,
        agent_hosts=ns.agent_hosts,
        priority=ns.priority,
        no_rrd=ns.no_rrd,
        observe=not ns.no_observer,
    )
    try:
        return run.run()
    finally:
        run.finish_observing()


if __name__ == "__main__":
    sys.exit(main())
