"""A deployed site's processes, started as its systemd units would start them (the commands of
:mod:`conga.hostplan`), each optionally inside a network namespace; stopped by PID, always.

Used by the multi-host test: ``SiteFleet.start(role)`` runs the role's command (``ip netns exec
NS`` first when the role's host is a namespace), output to ``RUN_DIR/<role>.log``;
``stop_all()`` stops them in the launcher's stages (the simulator first, then the coordinator
and teleop, the agents, the router last): SIGTERM, wait, SIGKILL, by PID.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from conga import acl
from conga.hostplan import Paths, command

STOP_GRACE_S = 20.0


@dataclass
class Proc:
    role: str
    argv: list[str]
    popen: subprocess.Popen[bytes]
    log: IO[bytes]
    returncode: int | None = None


@dataclass
class SiteFleet:
    paths: Paths
    run_dir: Path
    run_id: str
    netns: dict[str, str] = field(default_factory=dict)
    """Role -> the namespace its host is (none: this machine's root namespace)."""
    env: dict[str, str] = field(default_factory=dict)
    procs: list[Proc] = field(default_factory=list)

    def argv(self, role: str, *extra: str) -> list[str]:
        argv = command(role, self.paths, run_id=self.run_id, run_dir=str(self.run_dir))
        argv = [*argv, *extra]
        ns = self.netns.get(role)
        return ["ip", "netns", "exec", ns, *argv] if ns else argv

    def start(self, role: str, *extra: str, env: dict[str, str] | None = None) -> Proc:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        log = (self.run_dir / f"{role}.log").open("ab")
        argv = self.argv(role, *extra)
        full_env = dict(os.environ, RERUN_ANALYTICS="0", PYTHONUNBUFFERED="1", **self.env)
        full_env.update(env or {})
        popen = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=log, stderr=log, env=full_env
        )
        proc = Proc(role=role, argv=argv, popen=popen, log=log)
        self.procs.append(proc)
        return proc

    def current(self, role: str) -> Proc | None:
        found = [p for p in self.procs if p.role == role]
        return found[-1] if found else None

    def kill(self, role: str) -> int:
        """SIGKILL the role's newest process (by PID) and reap it; its exit code."""
        proc = self.current(role)
        assert proc is not None and proc.popen.poll() is None, f"{role} is not running"
        proc.popen.kill()
        proc.returncode = proc.popen.wait()
        return proc.returncode

    def running(self) -> dict[str, bool]:
        return {p.role: p.popen.poll() is None for p in self.procs if p.returncode is None}

    def log_size(self, role: str) -> int:
        path = self.run_dir / f"{role}.log"
        return path.stat().st_size if path.exists() else 0

    def wait_log(self, role: str, text: str, timeout_s: float, *, offset: int = 0) -> bool:
        """Until ``text`` shows in the role's log (past ``offset`` bytes); False if it did not
        in time or the process ended."""
        path = self.run_dir / f"{role}.log"
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if path.exists() and text.encode() in path.read_bytes()[offset:]:
                return True
            proc = self.current(role)
            if proc is not None and proc.popen.poll() is not None:
                return False
            time.sleep(0.05)
        return False

    def stop_all(self) -> dict[str, int | None]:
        """Stop every process in stages; the exit code of each (a restarted role's later
        processes as ``<role>-again``; one the test killed: its signal, negative)."""

        def stage(p: Proc) -> int:
            if p.role == acl.SIM:
                return 0
            if p.role == acl.ROUTER:
                return 3
            return 2 if acl.robot_of_role(p.role) else 1

        deadline = time.monotonic() + STOP_GRACE_S
        for k in range(4):
            group = [p for p in self.procs if stage(p) == k and p.returncode is None]
            for p in group:
                if p.popen.poll() is None:
                    p.popen.send_signal(signal.SIGTERM)
            for p in group:
                try:
                    p.returncode = p.popen.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    p.popen.kill()
                    p.returncode = p.popen.wait()
        for p in self.procs:
            p.log.close()
        codes: dict[str, int | None] = {}
        for p in self.procs:
            codes[p.role if p.role not in codes else f"{p.role}-again"] = p.returncode
        return codes
