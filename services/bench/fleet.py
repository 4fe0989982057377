"""Run the real fleet for a benchmark and read back what it measured.

Scenarios are written into the bench's work directory from a template (a scenario file of
``deploy/scenarios`` loaded as data, changed, written back as TOML), so larger fleets never clutter
``deploy/``. :func:`start` spawns :mod:`services.bench.fleet_child` (the launcher plus the /proc
sampler, the command observer and py-spy); :meth:`FleetHandle.wait` reaps it and returns a
:class:`FleetResult` with the report's metrics, mocap_sim's counters, the latency samples and the
per-process CPU and memory over the ticking window.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from services.bench import fleet_child
from services.bench.procstat import MACHINE, ProcSample, window_usage
from services.bench.table import BenchError, load_text
from services.telemetry import TelemetryError, read_recording

REPO = Path(__file__).resolve().parents[2]
SCENARIOS = REPO / "deploy" / "scenarios"
DEMO = SCENARIOS / "tb3_conga.toml"
LATENCY_ENTITY = "latency/pose_to_cmd_ms"
_SUMMARY = re.compile(r"(finished|stopped early) at t=([0-9.]+) s: (.*)$")
_LOST = re.compile(r"robot (\S+) lost \(")
_STOP_GRACE_S = 60.0


# --- scenario templates -----------------------------------------------------------------------


def load_template(path: Path = DEMO) -> dict[str, Any]:
    with path.open("rb") as f:
        return tomllib.load(f)


def with_robots(data: Mapping[str, Any], n: int, *, kind: str = "turtlebot3") -> dict[str, Any]:
    """``data`` with a line of ``n`` robots ``tb0..`` of ``kind`` (the first leads)."""
    out = dict(data)
    robots = []
    for i in range(n):
        robots.append({"id": f"tb{i}", "kind": kind})
    out["robots"] = robots
    return out


def with_law(data: Mapping[str, Any], law: str) -> dict[str, Any]:
    out = dict(data)
    out["robots"] = [{**r, "law": law} for r in data["robots"]]
    return out


def patched(data: Mapping[str, Any], **tables: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` with keys of its tables replaced: ``patched(d, fleet={"propagation": "time"})``."""
    out = dict(data)
    for name, values in tables.items():
        out[name] = {**dict(data.get(name, {})), **dict(values)}
    return out


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        if isinstance(v, float) and not math.isfinite(v):
            raise BenchError(f"cannot write {v!r} into a scenario")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{k} = {_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, Sequence):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise BenchError(f"cannot write {type(v).__name__} into a scenario")


def dump_toml(data: Mapping[str, Any]) -> str:
    """The subset of TOML a scenario uses: top-level keys, tables, the [[robots]] array."""
    lines: list[str] = []
    tables: list[tuple[str, Mapping[str, Any]]] = []
    arrays: list[tuple[str, Sequence[Mapping[str, Any]]]] = []
    for k, v in data.items():
        if isinstance(v, Mapping):
            tables.append((k, v))
        elif isinstance(v, list) and v and all(isinstance(x, Mapping) for x in v):
            arrays.append((k, v))
        else:
            lines.append(f"{k} = {_value(v)}")
    for k, rows in arrays:
        for row in rows:
            lines += ["", f"[[{k}]]", *(f"{rk} = {_value(rv)}" for rk, rv in row.items())]
    for k, table in tables:
        lines += ["", f"[{k}]", *(f"{tk} = {_value(tv)}" for tk, tv in table.items())]
    return "\n".join(lines) + "\n"


def write_scenario(work_dir: Path, name: str, data: Mapping[str, Any]) -> Path:
    path = work_dir / "scenarios" / f"{name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dump_toml({**dict(data), "name": name}))
    return path


# --- running --------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class FleetOptions:
    clock: str
    duration_s: float
    mocap_args: tuple[str, ...] = ()
    agent_args: tuple[str, ...] = ()
    profile: tuple[str, ...] = ()
    profile_s: float = 6.0
    profile_delay_s: float = 2.0
    agent_hosts: int = 0
    priority: str = "auto"
    no_rrd: bool = False
    """No process writes a recording (the telemetry-cost comparison)."""
    observe: bool = True
    """The bench's observer peer (frames, references, commands: ~6 receives per frame on the
    same 2 cores); False for the runs whose figures are mocap_sim's own."""
    timeout_s: float = 900.0


@dataclass
class FleetHandle:
    name: str
    run_dir: Path
    options: FleetOptions
    proc: subprocess.Popen[bytes]
    out: IO[bytes]
    started_s: float
    load_before: str

    def wait(self) -> FleetResult:
        try:
            code = self.proc.wait(self.options.timeout_s)
        except subprocess.TimeoutExpired:
            code = self.stop()
        except BaseException:  # Ctrl-C / SIGTERM of the bench: stop the run (it stops its own)
            self.stop()
            raise
        finally:
            self.out.close()
        return read_result(self, code, time.monotonic() - self.started_s)

    def stop(self) -> int:
        """SIGTERM the launcher (it stops its children in order), SIGKILL after a grace period."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(_STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


def start(work_dir: Path, name: str, scenario: Path, options: FleetOptions) -> FleetHandle:
    run_dir = work_dir / "runs" / name
    shutil.rmtree(run_dir, ignore_errors=True)
    run_dir.mkdir(parents=True)
    argv = [sys.executable, "-m", "services.bench.fleet_child", str(scenario)]
    argv += ["--run-dir", str(run_dir), "--clock", options.clock]
    argv += ["--duration", repr(options.duration_s)]
    argv += [f"--mocap-arg={a}" for a in options.mocap_args]
    argv += [f"--agent-arg={a}" for a in options.agent_args]
    for p in options.profile:
        argv += ["--profile", p]
    argv += ["--profile-s", repr(options.profile_s)]
    argv += ["--profile-delay-s", repr(options.profile_delay_s)]
    argv += ["--agent-hosts", str(options.agent_hosts)]
    argv += ["--priority", options.priority]
    if options.no_rrd:
        argv.append("--no-rrd")
    if not options.observe:
        argv.append("--no-observer")
    env = dict(os.environ, RERUN_ANALYTICS="0", RERUN_TELEMETRY_ENABLED="false")
    out = (run_dir / "bench_launcher.log").open("wb")
    load_before = load_text()
    proc = subprocess.Popen(
        argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=REPO
    )
    return FleetHandle(
        name=name,
        run_dir=run_dir,
        options=options,
        proc=proc,
        out=out,
        started_s=time.monotonic(),
        load_before=load_before,
    )


# --- reading back ---------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class Usage:
    cpu_pct: float
    rss_mb: float


@dataclass(frozen=True, kw_only=True)
class FleetResult:
    name: str
    run_dir: Path
    returncode: int
    wall_s: float
    load_before: str
    metrics: dict[str, Any]
    mocap: dict[str, float]
    """mocap_sim's final counters (ticks, lost_commands, late_commands, overruns, ...)."""
    latency_ms: np.ndarray
    tick_wall_ns: np.ndarray
    """Wall arrival time of each Tick at the observer, in tick order."""
    tick_numbers: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """The tick number of each of ``tick_wall_ns``."""
    commands: dict[str, np.ndarray] = field(default_factory=dict)
    """Per robot, rows (wall arrival ns, tick, pose_sent_wall_ns) of its commands at the
    observer."""
    references: dict[str, np.ndarray] = field(default_factory=dict)
    """Per robot, rows (wall arrival ns, tick) of its references at the observer."""
    usage: dict[str, Usage] = field(default_factory=dict)
    losses: list[str] = field(default_factory=list)
    """Robots the coordinator declared lost (in a run without faults: false losses)."""

    @property
    def ok(self) -> bool:
        """The scenario ran to its end and was reported (children killed at the stop aside)."""
        return bool(self.metrics) and self.mocap.get("finished", 0.0) == 1.0

    @property
    def window_ns(self) -> tuple[int, int]:
        """The ticking window less its first second (start-up transients): where CPU, rates and
        intervals are measured. Without an observer: mocap_sim's own window (frame 0 out to the
        last frame out)."""
        t = self.tick_wall_ns
        if len(t) >= 2:
            return int(t[0]) + 1_000_000_000, int(t[-1])
        t0, span = self.mocap.get("first_tick_wall_ns", 0.0), self.mocap.get("ticking_s", 0.0)
        if t0 > 0 and span > 1.0:
            return int(t0) + 1_000_000_000, int(t0 + span * 1e9)
        return 0, 0

    @property
    def tick_count(self) -> int:
        """Frames in :attr:`ticking_s` (the observer's, else mocap_sim's)."""
        if len(self.tick_wall_ns) >= 2:
            return len(self.tick_wall_ns)
        return int(self.mocap.get("ticks", 0)) if self.mocap.get("ticking_s", 0.0) > 0 else 0

    @property
    def fleet_cpu_pct(self) -> float:
        """CPU % (of one core) of the fleet's own processes over the window."""
        return sum(u.cpu_pct for k, u in self.usage.items() if k != MACHINE)

    @property
    def speed(self) -> float | None:
        """Simulated seconds per wall second while ticking (None: the run did not finish)."""
        sim_s = self.mocap.get("sim_end_s")
        return sim_s / self.ticking_s if self.ok and sim_s and self.ticking_s else None

    @property
    def status(self) -> str:
        return "ok" if self.ok else f"failed (exit {self.returncode}): {self.run_dir}"

    @property
    def ticking_s(self) -> float:
        """Wall seconds from the first to the last Tick the observer saw; without an observer,
        mocap_sim's own (frame 0 out to the last frame out, its monotonic clock)."""
        if len(self.tick_wall_ns) >= 2:
            return float(self.tick_wall_ns[-1] - self.tick_wall_ns[0]) * 1e-9
        span = self.mocap.get("ticking_s", 0.0)
        return span if span > 0 else math.nan

    @property
    def robots(self) -> int:
        return len(self.metrics.get("robots", {}))

    def miss_fraction(self) -> float:
        """Commands not at mocap_sim by their deadline (late or never sent), of all expected.

        Lockstep: lost commands (the wait timed out). Realtime: a command for tick k counts as in
        time when it arrived before tick k+1 went out; mocap_sim counts the others as lost (and
        as ``deadline_misses``; ``late_commands`` are those of them that did arrive, late).
        """
        expected = self.mocap.get("ticks", 0) * max(1, self.robots)
        return self.mocap.get("lost_commands", 0) / expected if expected else math.nan

    def overrun_fraction(self) -> float:
        ticks = self.mocap.get("ticks", 0)
        return self.mocap.get("overruns", 0) / ticks if ticks else math.nan


def _mocap_summary(log_path: Path) -> dict[str, float]:
    if not log_path.exists():
        return {}
    for line in reversed(log_path.read_text(errors="replace").splitlines()):
        m = _SUMMARY.search(line)
        if m is None:
            continue
        out: dict[str, float] = {
            "sim_end_s": float(m.group(2)),
            "finished": 1.0 if m.group(1) == "finished" else 0.0,
        }
        for part in m.group(3).split():
            k, _, v = part.strip("()").partition("=")
            try:
                out[k] = float(v)
            except ValueError:
                continue
        return out
    return {}


def _losses(log_path: Path) -> list[str]:
    if not log_path.exists():
        return []
    return _LOST.findall(log_path.read_text(errors="replace"))


def _latency(run_dir: Path) -> np.ndarray:
    rrd = run_dir / "recording.rrd"
    if not rrd.exists():
        return np.zeros(0)
    try:
        rec = read_recording(rrd)
    except TelemetryError:
        return np.zeros(0)
    if LATENCY_ENTITY not in rec.series_entities():
        return np.zeros(0)
    return np.asarray(rec.series(LATENCY_ENTITY)[1], dtype=float)


def _usage(run_dir: Path, t0_s: float, t1_s: float) -> dict[str, Usage]:
    path = run_dir / fleet_child.PROCS_FILE
    if not path.exists() or not t1_s > t0_s:
        return {}
    raw = json.loads(path.read_text())
    out = {}
    for name, rows in raw.items():
        samples = [ProcSample(t_s=r[0], cpu_s=r[1], rss_mb=r[2]) for r in rows]
        got = window_usage(samples, t0_s, t1_s)
        if got is not None:
            out[name] = Usage(cpu_pct=got[0], rss_mb=got[1])
    return out


def read_result(handle: FleetHandle, code: int, wall_s: float) -> FleetResult:
    run_dir = handle.run_dir
    metrics_path = run_dir / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.exists() else {}
    obs_path = run_dir / fleet_child.OBSERVER_FILE
    obs = json.loads(obs_path.read_text()) if obs_path.exists() else {"ticks": [], "commands": {}}
    ticks = sorted(obs["ticks"], key=lambda r: r[1])
    tick_ns = np.array([t for t, _ in ticks], dtype=np.int64)
    tick_numbers = np.array([k for _, k in ticks], dtype=np.int64)
    commands = {rid: np.array(rows, dtype=np.int64) for rid, rows in obs["commands"].items()}
    references = {
        rid: np.array(rows, dtype=np.int64) for rid, rows in obs.get("references", {}).items()
    }
    result = FleetResult(
        name=handle.name,
        run_dir=run_dir,
        returncode=code,
        wall_s=wall_s,
        load_before=handle.load_before,
        metrics=metrics,
        mocap=_mocap_summary(run_dir / "mocap_sim.log"),
        latency_ms=_latency(run_dir),
        tick_wall_ns=tick_ns,
        tick_numbers=tick_numbers,
        commands=commands,
        references=references,
        losses=_losses(run_dir / "coordinator.log"),
    )
    t0, t1 = (v * 1e-9 for v in result.window_ns)
    return dataclasses.replace(result, usage=_usage(run_dir, t0, t1))


def require(result: FleetResult) -> FleetResult:
    """The result, or BenchError naming the run directory to look in."""
    if not result.ok:
        raise BenchError(
            f"fleet run {result.name} did not finish (exit {result.returncode}); "
            f"see {result.run_dir}/bench_launcher.log"
        )
    return result
