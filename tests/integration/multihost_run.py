"""The multi-host run of test_multihost.py (one module fixture, ``run``): a secured fleet across
Linux network namespaces, a base station (router, coordinator, teleop, the observer), one
namespace per robot (its agent), one for the simulator, and an intruder.

The site file is written here with the namespaces' addresses; certificates and configs come from
``conga certs`` and ``conga deploy``; each process is started as its systemd unit would start it
(:mod:`conga.hostplan`), inside its host's namespace. The run goes through clean tracking with
the attacks, 30 ms of delay and 5 % loss on tb2's link, a router restart, and a 3 s partition of
tb2's host. Every process is stopped (by PID) and every namespace removed before the tests look
at the results.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from bus_attacker import attack_configs
from multihost import (
    Clock,
    Figures,
    Tracking,
    cm,
    first_after,
    lines_between,
    log_times,
    ms,
    rosters,
    zenoh_log_times,
)
from netlab import BASE_ADDRESS, Lan, NetlabError
from sitefleet import SiteFleet

from conga.hostplan import SYSCTL_FILE, Paths
from services.report import format_table, report
from services.telemetry import merge_recordings

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
PORT, RELAY_PORT = 17447, 17448
ROBOTS = ("tb1", "tb2", "tb3")
VICTIM = "tb2"
HOSTS = {"simhost": "10.77.0.10", "tb1h": "10.77.0.11", "tb2h": "10.77.0.12",
         "tb3h": "10.77.0.13", "intruder": "10.77.0.66"}  # fmt: skip
ROLE_HOST = {"router": "base", "coordinator": "base", "teleop": "base", "sim": "simhost",
             **{f"agent-{r}": f"{r}h" for r in ROBOTS}}  # fmt: skip


def _site() -> str:
    robots = "".join(f'[[robots]]\nid = "{r}"\n' for r in ROBOTS)
    hosts = "".join(
        f'[[hosts]]\nname = "{r}h"\naddress = "{HOSTS[r + "h"]}"\nrobots = ["{r}"]\n'
        for r in ROBOTS
    )
    return f"""name = "multihost"
[fleet]
spacing_m = 1.0
speed_mps = 0.18
{robots}
[mocap]
profile = "optical"
rate_hz = 60.0
seed = 5
[teleop]
script = [{{ t_s = 4.0, turn_rad = 0.3 }}, {{ t_s = 13.0, turn_rad = -0.3 }}]
[run]
duration_s = 600.0
clock = "realtime"
physics_hz = 120.0
[deploy]
router_port = {PORT}
install_dir = "{REPO}"
[[hosts]]
name = "base"
address = "{BASE_ADDRESS}"
services = ["router", "coordinator", "teleop", "viewer"]
[[hosts]]
name = "simhost"
address = "{HOSTS["simhost"]}"
services = ["sim"]
{hosts}"""


ACL_LOG = "warn,zenoh::net::routing::interceptor::access_control=debug"
DELAY_MS, LOSS_PERCENT, PARTITION_S = 30, 5, 3.0
ATTACK_S = 3.0
ROUTER_DOWN_S = 1.0
REFUSALS = {
    "no_certificate": "peer sent no certificates",
    "other_ca_certificate": "invalid peer certificate: UnknownIssuer",
    "plain_tcp": "received corrupt message of type InvalidContentType",
}
"""What the router's TLS listener says about each client it refuses."""
FORGED = {
    "references": "a References giving tb2 another reference (`line/references`)",
    "cmd_vel": "a VelocityCommand on `robot/tb2/cmd_vel`",
    "roster": "a Roster, the order reversed (`line/roster`)",
    "teleop": "a TeleopCommand estop (`teleop/cmd`)",
    "frames": "a localisation Frame moving tb2 (`loc/frames`)",
}
SERVICES = ("coordinator", "sim", *(f"agent-{x}" for x in ROBOTS))


@dataclass
class Run:
    dir: Path
    fleet: SiteFleet
    lan: Lan
    observed: dict[str, Any] = field(default_factory=dict)
    t: dict[str, float] = field(default_factory=dict)
    """Wall times (UNIX s) of the run's moments."""
    attacks: dict[str, Any] = field(default_factory=dict)
    attack_running: dict[str, bool] = field(default_factory=dict)
    dropped: dict[str, int] = field(default_factory=dict)
    """Packets the loss and the partition rules dropped."""
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    figures: Figures = field(default_factory=Figures)
    tracking: Tracking | None = None
    clock: Clock | None = None

    def sim(self, moment: str) -> float:
        assert self.clock is not None
        return self.clock.at(self.t[moment])

    def log(self, role: str) -> Path:
        return self.dir / f"{role}.log"


def _cli(*argv: str) -> str:
    done = subprocess.run([sys.executable, "-m", "services.cli", *argv], capture_output=True,
                          text=True, cwd=REPO, check=False)  # fmt: skip
    assert done.returncode == 0, f"conga {' '.join(argv)}: {done.stdout}{done.stderr}"
    return done.stdout


def _observed(run: Run) -> dict[str, Any]:
    path = run.dir / "observed.json"
    return json.loads(path.read_text()) if path.exists() else {}


def _wait(
    what: str, ok: Callable[[], float | None], timeout_s: float, logs: tuple[Path, ...] = ()
) -> float:
    """Poll until ``ok()`` gives a wall time; that time. On a timeout the failure carries the
    last lines of ``logs`` (the run's directory is gone by the time anyone looks)."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        found = ok()
        if found is not None:
            return float(found)
        time.sleep(0.1)
    tails = [_digest(p) for p in logs]
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}\n" + "\n".join(tails))


_NOTABLE = re.compile(r"WARN|ERROR|CRITICAL|lets go|roster:|Traceback")
_DIGITS = re.compile(r"\d+")
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _digest(log_path: Path, keep: int = 10) -> str:
    """A log's last ``keep`` notable lines (warnings, errors, rosters, tracebacks), each run of
    lines alike but for their numbers shown once (its last) with a count, then its first stall
    dump whole: CI shows only the head and the tail of a long failure, so every log must fit."""
    lines = log_path.read_text(errors="replace").splitlines() if log_path.exists() else []
    shapes: list[str] = []
    shown: list[tuple[str, int]] = []  # (last line of a run, its length)
    for line in (_ANSI.sub("", raw) for raw in lines):
        if not _NOTABLE.search(line):
            continue
        shape = _DIGITS.sub("#", line.split(": ", 1)[-1])
        if shapes and shapes[-1] == shape:
            shown[-1] = (line, shown[-1][1] + 1)
        else:
            shapes.append(shape)
            shown.append((line, 1))
    out = [line + (f"  (x{n})" if n > 1 else "") for line, n in shown[-keep:]]
    dump = next((i for i, line in enumerate(lines) if line.startswith("Timeout (")), None)
    if dump is not None:  # a stalled loop's stacks (services.common.stall_dump): the first, whole
        out += ["(the first stall dump)", *lines[dump : dump + 40]]
    return f"--- {log_path.name} ({len(lines)} lines; the last notable)\n" + "\n".join(out)


def _helper(run: Run, host: str, name: str, script: str, *args: str) -> subprocess.Popen[str]:
    argv = [*run.lan.exec_prefix(host), sys.executable, str(HERE / script), *args]
    with (run.dir / f"{name}.log").open("w") as log:  # the child keeps its own descriptor
        return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=log, text=True)


def _attack(run: Run, configs: dict[str, Path]) -> None:
    procs = {}
    for name, cfg in configs.items():
        host = "tb1h" if name == "agent_tb1_certificate" else "intruder"
        procs[name] = _helper(run, host, f"attack_{name}", "bus_attacker.py", str(cfg), "default",
                              str(run.dir / f"attack_{name}.json"), str(ATTACK_S))  # fmt: skip
    try:
        for name, p in procs.items():
            p.wait(60)
            run.attacks[name] = json.loads((run.dir / f"attack_{name}.json").read_text())
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    run.attack_running = run.fleet.running()


def _timeline(run: Run, configs: dict[str, Path], relay: subprocess.Popen[str]) -> None:
    f, lan = run.fleet, run.lan
    assert f.wait_log("sim", "agents alive: starting", 90), "the simulator never started"
    run.t["start"] = time.time()
    time.sleep(2.5)
    run.t["attack"] = time.time()
    _attack(run, configs)
    run.t["attack_end"] = time.time()
    time.sleep(max(0.0, run.t["start"] + 7.5 - time.time()))
    # 30 ms each way through the relay, 5 % of packets dropped each way on tb2's link
    run.t["delay"] = time.time()
    relay.send_signal(signal.SIGUSR1)
    lan.loss(f"{VICTIM}h", LOSS_PERCENT)
    time.sleep(6.0)
    run.dropped["loss"] = lan.dropped(f"{VICTIM}h", "loss")
    lan.heal(f"{VICTIM}h", "loss")
    relay.send_signal(signal.SIGUSR2)
    run.t["delay_end"] = time.time()
    time.sleep(1.0)
    offset = f.log_size("router")
    run.t["router_kill"] = kill = time.time()
    f.kill("router")
    # Down for a while, as a router host that reboots: back within the agents' 250 ms watchdog
    # (it restarted in ~200 ms on a quiet machine), not every robot would have to stop.
    time.sleep(ROUTER_DOWN_S)
    f.start("router", env={"RUST_LOG": ACL_LOG})
    assert f.wait_log("router", "zenoh router on", 30, offset=offset)
    opened = first_after(zenoh_log_times(run.log("router"), "Access control is enabled"), kill)
    run.t["router_back"] = kill + (opened if opened is not None else time.time() - kill)
    coordinator = run.log("coordinator")

    def line_back() -> float | None:  # every agent has frames and references again
        back = [first_after(log_times(run.log(f"agent-{x}"), "watchdog lets go"), kill)
                for x in ROBOTS]  # fmt: skip
        return None if None in back else kill + max(b or 0.0 for b in back)

    diagnose = (run.log("router"), coordinator, run.log("sim"),
                *(run.log(f"agent-{x}") for x in ROBOTS))  # fmt: skip
    run.t["line_back"] = _wait(
        "the agents' inputs after the router restart", line_back, 30, diagnose
    )
    time.sleep(2.5)
    run.t["partition"] = time.time()
    lan.partition(f"{VICTIM}h")
    time.sleep(PARTITION_S)
    run.dropped["cut"] = lan.dropped(f"{VICTIM}h", "cut")
    lan.heal(f"{VICTIM}h", "cut")
    run.t["heal"] = time.time()

    def at_tail() -> float | None:
        later = [(t, c) for t, c in rosters(coordinator) if t > run.t["heal"]]
        return next((t for t, c in later if c["order"][-1:] == [VICTIM]), None)

    run.t["joined"] = _wait(f"{VICTIM} joining at the tail", at_tail, 40, diagnose)
    time.sleep(2.0)
    run.t["end"] = time.time()


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """The run, measured (the namespaces are gone by the time a test sees it)."""
    lan = Lan()
    work = tmp_path_factory.mktemp("multihost")
    try:
        lan.up(HOSTS)
    except NetlabError as exc:
        lan.down()
        pytest.fail(f"cannot build the namespaces' LAN (this test needs root, iproute2 and "
                    f"nftables; `make test` installs nftables): {exc}")  # fmt: skip
    try:
        r = _execute(lan, work)
    finally:
        errors = lan.down()
        assert not errors and not lan.left_over(), errors
    r.observed = _observed(r)
    (r.dir / "scenario.toml").write_text(_site())
    _write_faults(r)
    merge_recordings(sorted(r.dir.glob("*.rrd")), r.dir / "recording.rrd")
    r.metrics = report(r.dir, clock="realtime")
    r.tracking = Tracking.of(r.dir, ROBOTS)
    _figures(r)
    table = attack_table(r)
    print(format_table(r.metrics), r.figures.table(), table, sep="\n")
    (work / "figures.txt").write_text(r.figures.table() + "\n\n" + table + "\n")
    return r


def _execute(lan: Lan, work: Path) -> Run:
    helpers: list[subprocess.Popen[str]] = []
    site, certs, out = work / "site.toml", work / "certs", work / "out"
    site.write_text(_site())
    _cli("certs", str(certs), "--site", str(site))
    _cli("deploy", str(site), "--out", str(out), "--certs", str(certs))
    lan.sysctl(out / "sysctl" / SYSCTL_FILE)  # every host installs the deployment's TCP tuning
    fleet = SiteFleet(paths=Paths(out=str(out), certs=str(certs), install_dir=str(REPO)),
                      run_dir=work / "run", run_id="multihost",
                      netns={role: lan.ns(h) for role, h in ROLE_HOST.items()})  # fmt: skip
    r = Run(dir=fleet.run_dir, fleet=fleet, lan=lan)
    r.dir.mkdir(parents=True)
    configs = attack_configs(out / "agent-tb1.json5", r.dir, f"tcp/{BASE_ADDRESS}:{PORT}")
    try:
        fleet.start("router", env={"RUST_LOG": ACL_LOG})
        assert fleet.wait_log("router", "zenoh router on", 30), r.log("router").read_text()
        relay = _helper(r, "base", "relay", "delay_relay.py", BASE_ADDRESS, str(RELAY_PORT),
                        BASE_ADDRESS, str(PORT), str(DELAY_MS))  # fmt: skip
        helpers.append(relay)
        assert relay.stdout is not None and relay.stdout.readline().strip() == "READY"
        lan.redirect(f"{VICTIM}h", RELAY_PORT, PORT)
        observer = _helper(r, "base", "observer", "bus_observer.py", str(out / "observer.json5"),
                           "default", str(r.dir / "observed.json"))  # fmt: skip
        helpers.append(observer)
        for role in ("coordinator", *(f"agent-{x}" for x in ROBOTS), "teleop", "sim"):
            fleet.start(role)
        _timeline(r, configs, relay)
    finally:
        r.exit_codes = fleet.stop_all()
        for p in helpers:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    return r


def _write_faults(r: Run) -> None:
    r.clock = Clock.of(r.observed)
    faults = [("delay", "delay_loss", VICTIM), ("router_kill", "router_restart", ""),
              ("partition", "partition", VICTIM)]  # fmt: skip
    records = [{"t_s": r.sim(m), "executed_s": r.sim(m), "kind": k, "robot": rid, "params": {}}
               for m, k, rid in faults]  # fmt: skip
    (r.dir / "run.json").write_text(json.dumps({"clock": "realtime", "faults": records}))


def _figures(r: Run) -> None:
    assert r.tracking is not None
    fig = r.figures
    base = r.tracking.window(2.0, r.sim("delay"))
    fig.add("clean tracking, pos RMS per robot", {k: cm(v["rms_m"]) for k, v in base.items()})
    bad = r.tracking.window(r.sim("delay"), r.sim("delay_end"))
    fig.add("relay", r.log("relay").read_text().strip())
    fig.add("packets dropped by nft (5 % loss / partition)", r.dropped)
    fig.add(f"{DELAY_MS} ms + {LOSS_PERCENT} % loss on {VICTIM}: pos RMS / max",
            {k: f"{cm(v['rms_m'])} / {cm(v['max_m'])}" for k, v in bad.items()})  # fmt: skip
    kill = r.t["router_kill"]
    stops = {a: first_after(log_times(r.log(f"agent-{a}"), "watchdog stop"), kill) for a in ROBOTS}
    fig.add(
        "router restart: agent watchdog stop after the kill", {k: ms(v) for k, v in stops.items()}
    )
    fig.add("router restart: router process back after the kill", ms(r.t["router_back"] - kill))
    fig.add(
        "router restart: every agent has frames and references again", ms(r.t["line_back"] - kill)
    )
    part = r.t["partition"]
    fig.add(
        f"partition of {VICTIM}: agent watchdog stop",
        ms(first_after(log_times(r.log(f"agent-{VICTIM}"), "watchdog stop"), part)),
    )
    firmware = log_times(r.log("sim"), f"{VICTIM}: no command for 0.5 s, firmware stopped")
    fig.add(
        f"partition of {VICTIM}: its base's firmware stops the wheels (no commands arrive)",
        ms(first_after(firmware, part)),
    )
    fig.add(
        f"partition of {VICTIM}: robot at a standstill (truth, fleet clock)",
        ms(r.tracking.standstill_after(VICTIM, r.sim("partition"))),
    )
    fig.add(
        f"partition of {VICTIM}: coordinator declares it lost",
        ms(first_after(log_times(r.log("coordinator"), f"robot {VICTIM} lost"), part)),
    )
    fig.add(
        f"partition of {VICTIM}: joined at the tail after the heal", ms(r.t["joined"] - r.t["heal"])
    )
    fig.add("tracking windows (fleet clock, s)", {
        "clean": [2.0, round(r.sim("delay"), 2)],
        "delay+loss": [round(r.sim("delay"), 2), round(r.sim("delay_end"), 2)],
    })  # fmt: skip
    for f in r.metrics["faults"]:
        fig.add(
            f"report: {f['kind']} recovered_s / gap_closed_s",
            f"{f['recovered_s']} / {f['gap_closed_s']}",
        )
    fig.add("min distance live robot to a lost one", cm(r.metrics["min_distance_to_lost_m"]))


def service_drops(r: Run) -> dict[str, list[str]]:
    """Per service, the lines it logged about a dropped message during the attacks."""
    t0, t1 = r.t["attack"], r.t["attack_end"] + 0.5
    return {x: lines_between(r.log(x), t0, t1, ("dropped", "not stored")) for x in SERVICES}


def attack_table(r: Run) -> str:
    """The README's table: attack, expected, observed (this run's numbers)."""
    rows = ["| attack | expected | observed |", "|---|---|---|"]
    router_log = r.log("router").read_text(errors="replace")
    names = {"no_certificate": "TLS client without a certificate",
             "other_ca_certificate": "certificate of another CA (CN `coordinator`)",
             "plain_tcp": "plain TCP client on the router's port"}  # fmt: skip
    for attack, reason in REFUSALS.items():
        res = r.attacks[attack]
        said = "yes" if reason in router_log else "NO"
        seen = "no session" if not res["opened"] else "SESSION OPENED"
        rows.append(f"| {names[attack]} | refused | {seen} ({res.get('error', '')}); router log: "
                    f"\"{reason}\" ({said}) |")  # fmt: skip
    insider = r.attacks["agent_tb1_certificate"]
    sent = insider.get("sent", {})
    marks = [m["mark"] for m in r.observed.get("marks", [])]
    drops = sum(len(v) for v in service_drops(r).values())
    for what, text in FORGED.items():
        rows.append(f"| valid `agent-tb1` certificate puts {text} | reaches no one | "
                    f"{sent.get(what, 0)} sent; heard by the observer: {marks.count(what)}; "
                    f"dropped-message log lines in the services: {drops} |")  # fmt: skip
    rows.append(f"| `agent-tb1` subscribes to tb2's cmd_vel and odometry, and `robot/*/cmd_vel` "
                f"| hears nothing | {sent.get('heard_forbidden', 0)} samples heard |")  # fmt: skip
    running = r.attack_running
    rows.append(f"| (all of the above) | every process keeps running | "
                f"{sum(running.values())}/{len(running)} running after the attacks |")  # fmt: skip
    return "\n".join(rows)
