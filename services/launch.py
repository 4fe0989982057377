"""`conga launch SCENARIO.toml`: spawn one process per service and robot, wait, stop, report.

The launcher is the zenoh hub of the run: it listens on a free 127.0.0.1 port and every child connects
to it (and listens on its own free port, so gossip links the children directly). Children run in a
process group of their own (Ctrl-C reaches the launcher, which then stops them in order); each one's
output goes to ``RUN_DIR/<process>.log``. The run ends when mocap_sim finishes the scenario's duration
(or on SIGINT/SIGTERM, or when a child crashes): every child gets SIGTERM (the clock first, then the
coordinator and teleop, the agents last, each stage waited for), then SIGKILL after a grace period,
always by PID. Then the per-process ``.rrd`` files are merged and compacted into
``recording.rrd`` (``rerun rrd optimize``; the parts are removed once it is written) and the
report is written.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any

from conga import keys
from conga.messages import DecodeError, FaultEvent, Frame
from conga.scenario import CLOCKS, FaultSpec, Scenario, ScenarioError, load
from services import faults as fault_lib
from services import launch_plan
from services import priority as priority_lib
from services.census import BusCensus
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session
from services.report import ReportError, format_table, report
from services.site_check import SiteCheck
from services.telemetry import (
    Telemetry,
    TelemetryError,
    merge_recordings,
    start_viewer_server,
    viewer_url,
)
from services.telemetry.blueprint import frame_from_scenario

log = logging.getLogger("conga.launch")

# Generous: on a loaded 2-core machine a Python child can take several seconds to flush and exit.
STOP_GRACE_S = 15.0
AGENT_LEASE_MS = launch_plan.AGENT_LEASE_MS


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    log_file: IO[bytes] | None = None
    returncode: int | None = None
    stopped_by_us: bool = False
    killed_by_fault: bool = False
    hung: bool = False
    incarnation: int = 0


@dataclass
class Launch:
    scenario_path: Path
    scenario: Scenario
    run_dir: Path
    run_id: str
    clock: str
    duration_s: float
    gui: bool = False
    keyboard: bool = False
    report_run: bool = True
    """Report on the run at its end (False: no child recorded anything to report on)."""
    connect: str | None = None
    """An existing router to join (``--connect``); None: the launcher's own loopback hub."""
    census: BusCensus | None = None
    viewer_port: int | None = None
    priority: str = "auto"
    """``--priority`` (:mod:`services.priority`); resolved against the clock in ``run``."""
    _policy: str = "normal"
    _priorities: list[priority_lib.Applied] = field(default_factory=list)
    _hogs: priority_lib.HogGuard = field(default_factory=priority_lib.HogGuard)
    children: list[Child] = field(default_factory=list)
    hub_port: int = 0
    fleet: str = keys.DEFAULT_FLEET
    _pgid: int | None = None
    _stop_requested: bool = False
    _sim_ns: int = -1
    _tick_event: threading.Event = field(default_factory=threading.Event)
    _first_sent_ns: int | None = None
    _fault_records: list[fault_lib.FaultRecord] = field(default_factory=list)
    site_check: SiteCheck | None = None
    refused: str = ""
    _started_s: float = 0.0
    _session: Any = None  # the hub's zenoh session, while the run is up
    _telemetry: Any = None

    # --- spawning --------------------------------------------------------------------------

    def plan(self) -> None:
        if self.connect is None:
            (self.hub_port,) = free_ports(1)
        planned = launch_plan.plan(
            self.scenario,
            scenario_copy=self.run_dir / "scenario.toml",
            run_dir=self.run_dir,
            run_id=self.run_id,
            clock=self.clock,
            duration_s=self.duration_s,
            hub=None if self.connect else endpoint(self.hub_port),
            connect=self.connect,
            viewer_url=None if self.viewer_port is None else viewer_url(self.viewer_port),
            gui=self.gui,
            keyboard=self.keyboard,
        )
        for p in planned:
            self.children.append(
                Child(name=p.name, argv=p.argv, log_path=self.run_dir / f"{p.name}.log")
            )

    def spawn(self, child: Child) -> None:
        env = dict(os.environ, RERUN_ANALYTICS="0", PYTHONUNBUFFERED="1")
        keyboard = child.name == "teleop" and self.keyboard
        child.log_file = child.log_path.open("ab")
        # The keyboard teleop stays in the terminal's foreground group so it can read keys; every
        # other child lives in the run's own process group, away from the terminal's Ctrl-C.
        child.proc = subprocess.Popen(
            child.argv,
            stdin=None if keyboard else subprocess.DEVNULL,
            stdout=child.log_file,
            stderr=child.log_file,
            env=env,
            process_group=None if keyboard else (self._pgid or 0),
        )
        if not keyboard and self._pgid is None:
            self._pgid = child.proc.pid
        applied = priority_lib.apply(child.proc.pid, child.name, self._policy)
        self._priorities.append(applied)
        if applied.policy != "normal":
            self._hogs.watch(child.proc.pid, child.name, time.monotonic())
        if applied.error is not None:
            log.warning("%s: priority not raised: %s", child.name, applied.error)
        raised = "" if applied.policy == "normal" else f", {applied.policy} {applied.value}"
        log.info("started %s (pid %d%s)", child.name, child.proc.pid, raised)

    # --- running ---------------------------------------------------------------------------

    def run(self) -> int:
        for fault in self.scenario.faults:
            fault_lib.validate(fault)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(self.scenario_path, self.run_dir / "scenario.toml")
        self._policy = priority_lib.resolve(self.priority, self.clock)
        share = priority_lib.rt_share()
        log.info(
            "priority %s -> %s for the control processes (mocap_sim/localisation, coordinator, "
            "agents)%s", self.priority, self._policy,
            f"; the kernel keeps {100 * (1 - share):.0f} % for others"
            if self._policy == "realtime" and share is not None else "",
        )  # fmt: skip
        self.plan()
        bus = self.connect or endpoint(self.hub_port)
        meta = {"run_id": self.run_id, "clock": self.clock, "scenario": self.scenario.name,
                "duration_s": self.duration_s, "hub": bus}  # fmt: skip
        (self.run_dir / "run.json").write_text(json.dumps(meta, indent=2))
        viewer = start_viewer_server(self.viewer_port) if self.viewer_port is not None else None
        if viewer is not None:
            print(
                f"live viewer: rerun --bind 127.0.0.1 --connect {viewer_url(self.viewer_port or 0)}"
            )
        telemetry = Telemetry(
            run_id=self.run_id,
            process="launcher",
            rrd_path=self.run_dir / "launcher.rrd",
            viewer_url=None if self.viewer_port is None else viewer_url(self.viewer_port),
        )
        telemetry.send_blueprint(list(self.scenario.robot_ids), frame_from_scenario(self.scenario))
        telemetry.log_scene({r.robot_id: r.kind for r in self.scenario.robots})
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        crashed: list[str] = []
        try:
            if self.connect is not None:
                hub = BusConfig(mode="client", connect=(self.connect,))
            else:
                hub = BusConfig(listen=(endpoint(self.hub_port),))
            with open_session(hub) as session:
                if self.scenario.faults:  # the faults run on the fleet's clock: the frames
                    session.declare_subscriber(keys.frames(self.fleet), self._on_frame)
                if self.site_check is not None:
                    session.declare_subscriber(keys.frames(self.fleet), self.site_check.on_sample)
                if self.census is not None:
                    session.declare_subscriber(keys.everything(self.fleet), self.census.on_sample)
                self._session = session
                self._telemetry = telemetry
                if self._policy != "normal":
                    self._hogs.start(fifo=self._policy == "realtime")
                for child in list(self.children):
                    self.spawn(child)
                self._started_s = time.monotonic()
                crashed = self._wait()
                self._stop_all()
        finally:
            self._hogs.stop()
            for s, h in previous.items():
                signal.signal(s, h)
            telemetry.close()
            if viewer is not None:
                _stop_process(viewer)
        for child in self.children:
            if child.killed_by_fault:
                continue
            if child.returncode not in (0, None) and child.name not in crashed:
                crashed.append(child.name)
        exit_codes = {label(c): c.returncode for c in self.children}
        meta["exit_codes"] = exit_codes
        meta["faults"] = [r.to_json() for r in self._fault_records]
        if self.census is not None:
            meta["census"] = self.census.to_json(len(self.scenario.robots))
        meta["priority"] = {
            "asked": self.priority,
            "policy": self._policy,
            "processes": [a.to_json() for a in self._priorities],
            "demoted": list(self._hogs.demoted),
            "guard": self._hogs.guard_policy,
        }
        (self.run_dir / "run.json").write_text(json.dumps(meta, indent=2))
        self._merge()
        code = 0
        if self.refused:
            print(f"launch refused: {self.refused}", file=sys.stderr)
            return 2
        if crashed:
            for name in crashed:
                print(
                    f"child {name} failed (exit {exit_codes[name]}); see {self.run_dir / name}.log"
                )
            code = 1
        if not self.report_run:
            return code
        try:
            metrics = report(self.run_dir, clock=self.clock)
            print(format_table(metrics))
            if any(r.get("fell") for r in metrics["robots"].values()):
                code = 1  # a fallen robot is a failed run, not only a line in the table
            print(f"run dir: {self.run_dir}  (replay: conga replay {self.run_dir})")
        except (ReportError, TelemetryError) as exc:
            print(f"report failed: {exc}")
            code = code or 1
        return code

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        log.info("%s: stopping the run", signal.Signals(signum).name)
        self._stop_requested = True

    def _on_frame(self, sample: object) -> None:
        try:
            frame = Frame.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        except DecodeError:
            return
        if self._first_sent_ns is None:
            self._first_sent_ns = frame.sent_ns  # faults count from the run's first frame
        self._sim_ns = max(self._sim_ns, frame.sent_ns - self._first_sent_ns)
        self._tick_event.set()

    def _wait(self) -> list[str]:
        """Until the scenario ends (mocap_sim finishes it; without a simulator, its duration of
        wall time), a child fails, the site is refused, or we are asked to stop."""
        schedule = fault_lib.Schedule(pending=list(self.scenario.faults))
        while not self._stop_requested:
            self._tick_event.wait(0.02)
            self._tick_event.clear()
            if self._sim_ns >= 0:
                self._run_faults(schedule, self._sim_ns)
            if self.site_check is not None:
                verdict = self.site_check.decide(self._started_s)
                if verdict:
                    log.error("site refused: %s", verdict)
                    self.refused = verdict
                    return []
            simulated = any(c.name == "mocap_sim" for c in self.children)
            if not simulated and time.monotonic() - self._started_s >= self.duration_s:
                log.info("the run's %.0f s are up", self.duration_s)
                return []
            for child in list(self.children):
                assert child.proc is not None
                if child.returncode is not None:
                    continue
                rc = child.proc.poll()
                if rc is None:
                    continue
                child.returncode = rc
                if child.killed_by_fault:
                    continue
                if child.name == "mocap_sim" and rc == 0:
                    log.info("scenario finished")
                    return []
                if child.name == "teleop" and self.keyboard and rc == 0:
                    log.info("keyboard teleop quit: ending the run")
                    return []
                log.error("%s exited with %s", child.name, rc)
                return [child.name]
        return []

    # --- faults ----------------------------------------------------------------------------

    def _run_faults(self, schedule: fault_lib.Schedule, sim_ns: int) -> None:
        t_s = sim_ns * 1e-9
        for rid in schedule.due_resumes(t_s):
            child = self._current(f"robot_agent_{rid}")
            if child is not None and child.proc is not None and child.hung:
                child.proc.send_signal(signal.SIGCONT)
                child.hung = False
                self._log_fault(sim_ns, "resume_agent", rid, "SIGCONT")
        for fault in schedule.due(t_s):
            self._execute(fault, sim_ns, schedule)
            params = dict(fault.params)
            self._fault_records.append(
                fault_lib.FaultRecord(t_s=fault.t_s, kind=fault.kind, robot=fault.robot_id,
                                      executed_s=t_s, params=params)
            )  # fmt: skip

    def _execute(self, fault: FaultSpec, sim_ns: int, schedule: fault_lib.Schedule) -> None:
        kind, rid = fault.kind, fault.robot_id
        if kind in ("kill_agent", "restart_agent", "hang_agent"):
            target = self._current(f"robot_agent_{rid}")
        elif kind in ("kill_coordinator", "restart_coordinator"):
            target = self._current("coordinator")
        else:
            target = None
        if kind in ("kill_agent", "kill_coordinator", "restart_agent", "restart_coordinator"):
            if target is not None and target.proc is not None and target.proc.poll() is None:
                target.killed_by_fault = True
                if target.hung:
                    target.proc.send_signal(signal.SIGCONT)
                target.proc.kill()
                target.returncode = target.proc.wait()
            if kind.startswith("restart") and target is not None:
                again = Child(
                    name=target.name,
                    argv=[*target.argv, "--incarnation", str(target.incarnation + 1)],
                    log_path=target.log_path,
                    incarnation=target.incarnation + 1,
                )
                self.children.append(again)
                self.spawn(again)
        elif kind == "hang_agent":
            if target is not None and target.proc is not None and target.proc.poll() is None:
                target.proc.send_signal(signal.SIGSTOP)
                target.hung = True
                if "for_s" in fault.params:
                    schedule.resumes.append((fault.t_s + float(fault.params["for_s"]), rid))
        elif kind == "garbage":
            key = fault_lib.garbage_key(fault, self.fleet)
            for payload in fault_lib.garbage_payloads(fault, sim_ns):
                self._session.put(key, payload)
        self._log_fault(sim_ns, kind, rid, fault_lib.mocap_detail(fault))

    def _log_fault(self, sim_ns: int, kind: str, robot: str, detail: str) -> None:
        event = FaultEvent(
            seq=len(self._fault_records), stamp_ns=sim_ns, kind=kind, robot_id=robot, detail=detail
        )
        self._session.put(keys.faults(self.fleet), event.encode())
        self._telemetry.set_time(sim_ns)
        self._telemetry.log_event("fault", f"{kind} {robot} {detail}".strip())
        log.info("fault at %.3f s: %s %s %s", sim_ns * 1e-9, kind, robot, detail)

    def _current(self, name: str) -> Child | None:
        """The newest incarnation of a child."""
        found = [c for c in self.children if c.name == name]
        return found[-1] if found else None

    def _stop_all(self) -> None:
        """SIGTERM in stages, each waited for: the clock (mocap_sim) first, so no tick goes out
        after the coordinator has left (agents would report a stale reference); then teleop and
        the coordinator; the agents last. SIGKILL for whatever outlives the shared grace."""
        deadline = time.monotonic() + STOP_GRACE_S
        for stage in _stop_stages(self.children):
            for child in stage:
                if child.proc is not None and child.proc.poll() is None:
                    child.stopped_by_us = True
                    if child.hung:
                        child.proc.send_signal(signal.SIGCONT)
                        child.hung = False
                    child.proc.send_signal(signal.SIGTERM)
            for child in stage:
                assert child.proc is not None
                if child.returncode is not None and child.killed_by_fault:
                    continue
                try:
                    child.returncode = child.proc.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.error("%s did not stop within %.0f s: SIGKILL", child.name, STOP_GRACE_S)
                    child.proc.kill()
                    child.returncode = child.proc.wait()
                if child.log_file is not None:
                    child.log_file.close()

    def _merge(self) -> None:
        parts = sorted(p for p in self.run_dir.glob("*.rrd") if p.name != "recording.rrd")
        if parts:
            merge_recordings(parts, self.run_dir / "recording.rrd")
            for part in parts:  # all of them are in recording.rrd now
                part.unlink()


def _stop_stages(children: list[Child]) -> list[list[Child]]:
    """The clock, then the other services, then the agents (each list in launch order)."""

    def stage(child: Child) -> int:
        if child.name == "mocap_sim":
            return 0
        return 2 if child.name.startswith("robot_agent") else 1

    return [[c for c in children if stage(c) == k] for k in range(3)]


def label(child: Child) -> str:
    return child.name if child.incarnation == 0 else f"{child.name}-r{child.incarnation}"


def _stop_process(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(STOP_GRACE_S)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", type=Path)
    p.add_argument("--run-dir", type=Path, default=None, help="default: runs/<timestamp>/")
    p.add_argument("--clock", choices=CLOCKS, default=None, help="override [run] clock")
    p.add_argument("--duration", type=float, default=None, help="override [run] duration_s")
    p.add_argument("--viewer", action="store_true", help="stream live to a Rerun viewer server")
    p.add_argument("--viewer-port", type=int, default=9876)
    p.add_argument("--gui", action="store_true", help="PyBullet GUI window (needs a display)")
    p.add_argument("--keyboard", action="store_true", help="steer the leader from this terminal")
    p.add_argument(
        "--connect",
        default=None,
        metavar="ENDPOINT",
        help="join this Zenoh router (e.g. tcp/10.0.0.1:7447 from `conga router`) instead of a "
        "private loopback hub; every child is a client of it and nothing of ours listens",
    )
    p.add_argument(
        "--census", action="store_true", help="count every publication by kind into run.json"
    )
    p.add_argument(
        "--priority",
        choices=priority_lib.PRIORITIES,
        default="auto",
        help="realtime runs: raise the control processes (realtime = SCHED_FIFO, nice = -10; "
        "auto = the strongest the OS permits); written into run.json",
    )


def main(ns: argparse.Namespace) -> int:
    fmt = "%(asctime)s launcher %(levelname)s: %(message)s"
    if ns.keyboard and sys.stderr.isatty():
        fmt = "\r\x1b[K" + fmt  # over the keyboard's status line (it redraws below)
    logging.basicConfig(level=logging.INFO, format=fmt)
    try:
        scenario = load(ns.scenario)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    duration = scenario.run.duration_s if ns.duration is None else ns.duration
    if not duration > 0:
        print(f"error: --duration must be > 0, got {duration}", file=sys.stderr)
        return 2
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    run_dir = ns.run_dir or Path("runs") / f"{stamp}-{scenario.name}"
    clock = launch_plan.clock_of(scenario, ns.clock)
    if ns.clock == "lockstep" and clock != "lockstep":
        print(
            "error: --clock lockstep needs the simulator as the whole world; this site runs "
            "in realtime (real robots, a real localisation, or the simulator standing in)",
            file=sys.stderr,
        )
        return 2
    real = scenario.localisation.source != "sim"
    launch = Launch(
        scenario_path=ns.scenario,
        scenario=scenario,
        run_dir=run_dir,
        run_id=f"{scenario.name}-{stamp}-{uuid.uuid4().hex[:6]}",
        clock=clock,
        connect=ns.connect,
        site_check=SiteCheck(scenario) if real else None,
        duration_s=duration,
        gui=ns.gui,
        keyboard=ns.keyboard,
        census=BusCensus() if ns.census else None,
        viewer_port=ns.viewer_port if ns.viewer else None,
        priority=ns.priority,
    )
    return launch.run()
