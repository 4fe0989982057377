"""`conga replay RUN_DIR --out NEW_DIR [--law L] [--gains NAME=VALUE ...] [--filter F]`.

Feeds a run's input logs (``RUN_DIR/inputs/*.msgpack``, written by the coordinator and every
agent: :mod:`services.common.input_log`) through fresh cores (:mod:`.cores`), open-loop, and
writes what they would have sent beside what was sent: ``NEW_DIR/replay.rrd`` (the replayed u/ω
as the drivers send them on the usual ``robots/<id>/cmd`` series, the recorded ones and the
differences under ``replay/<id>/``, the replayed references and errors) and
``NEW_DIR/replay.json`` (per robot: the core's command difference RMS / max for u and ω, frames
whose status differs, where they first part by more than :data:`TOLERANCE`, whether the commands
as sent are identical too; per robot the coordinator's reference difference in s, x, y).

With the recorded settings a lockstep run replays bit for bit (its cores were fed exactly these
calls). A realtime run replays the cores' decisions on the same inputs at the same (recorded)
moments; what a new law's compute time would have changed in the timing is not replayed. The
overrides change the agents only (``--law``, ``--gains``, ``--filter``); the coordinator is
replayed with the run's scenario.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from conga import entities
from conga import input_record as ir
from conga.agent import AgentConfig
from conga.control import LAWS, ControlError, Gains
from conga.pose_filter import FilterConfig
from conga.scenario import ScenarioError, load
from services.common import input_log
from services.replay.cores import (
    AgentRow,
    CoordinatorReplay,
    ReplayError,
    recorded_agent_config,
    replay_agent,
    replay_coordinator,
)
from services.telemetry import Telemetry

log = logging.getLogger(__name__)

TOLERANCE = 1e-9
"""Commands (m/s, rad/s) and references (m) further apart than this have parted."""
FILTERS = {"optical": FilterConfig.for_noise(0.001), "uwb": FilterConfig.for_noise(0.1)}
"""``--filter`` presets: the pose filter the scenario picks for that localisation's noise."""
GAIN_NAMES = tuple(f.name for f in dataclasses.fields(Gains))
FILTER_FIELDS = {f.name: f.type for f in dataclasses.fields(FilterConfig)}


@dataclasses.dataclass(frozen=True, kw_only=True)
class Overrides:
    law: str | None = None
    gains: dict[str, dict[str, float]] = dataclasses.field(default_factory=dict)
    """Per robot id ("" for every robot): gain name -> value."""
    filter: FilterConfig | dict[str, float] | None = None
    """A preset, or fields to change in each robot's filter."""
    described: str = ""
    """The overrides as asked (for the table)."""

    def apply(self, cfg: AgentConfig) -> AgentConfig:
        changes: dict[str, Any] = {}
        if self.law is not None:
            changes["law"] = self.law
        gains = {**self.gains.get("", {}), **self.gains.get(cfg.robot_id, {})}
        if gains:
            changes["gains"] = dataclasses.replace(cfg.gains, **gains)
        if isinstance(self.filter, FilterConfig):
            changes["filter"] = self.filter
        elif self.filter:
            changes["filter"] = dataclasses.replace(cfg.filter, **self.filter)
        return dataclasses.replace(cfg, **changes) if changes else cfg

    def to_json(self) -> dict[str, Any]:
        f = self.filter
        return {
            "law": self.law,
            "gains": self.gains,
            "filter": dataclasses.asdict(f) if isinstance(f, FilterConfig) else f,
            "described": self.described,
        }


def parse_overrides(ns: argparse.Namespace, robot_ids: Sequence[str]) -> Overrides:
    """``--law``, ``--gains`` and ``--filter``, checked (ReplayError naming the bad one)."""
    if ns.law is not None and ns.law not in LAWS:
        raise ReplayError(f"--law: unknown law {ns.law!r}; known: {', '.join(sorted(LAWS))}")
    gains: dict[str, dict[str, float]] = {}
    for item in ns.gains:
        name, value = _name_value("--gains", item)
        robot, _, gain = name.rpartition(".")
        if gain not in GAIN_NAMES:
            raise ReplayError(
                f"--gains {item!r}: unknown gain {gain!r}; known: {', '.join(GAIN_NAMES)} "
                "(ROBOT.NAME=VALUE for one robot)"
            )
        if robot and robot not in robot_ids:
            raise ReplayError(
                f"--gains {item!r}: robot {robot!r} is not in the run; known: "
                f"{', '.join(robot_ids)}"
            )
        gains.setdefault(robot, {})[gain] = value
    asked = [f"law {ns.law}"] if ns.law else []
    asked += [f"gains {' '.join(ns.gains)}"] if ns.gains else []
    asked += [f"filter {ns.filter}"] if ns.filter else []
    return Overrides(law=ns.law, gains=gains, filter=_filter(ns.filter), described="; ".join(asked))


def _name_value(flag: str, item: str) -> tuple[str, float]:
    name, eq, text = item.partition("=")
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not eq or not name or not math.isfinite(value):
        raise ReplayError(f"{flag} {item!r}: expected NAME=VALUE with a finite number")
    return name.strip(), value


def _filter(text: str | None) -> FilterConfig | dict[str, float] | None:
    if text is None:
        return None
    if text in FILTERS:
        return FILTERS[text]
    fields: dict[str, float] = {}
    for item in text.split(","):
        name = item.partition("=")[0].strip()
        if name not in FILTER_FIELDS:
            raise ReplayError(
                f"--filter {item!r}: not a preset ({', '.join(FILTERS)}) nor a filter field "
                f"({', '.join(FILTER_FIELDS)})"
            )
        value = _name_value("--filter", item)[1]
        fields[name] = int(value) if name == "max_rejections" else value
    return fields


# --- loading -----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, kw_only=True)
class Log:
    header: ir.Header
    records: list[ir.Record]
    torn_bytes: int


def load_logs(run_dir: Path) -> list[Log]:
    if not run_dir.is_dir():
        raise ReplayError(f"{run_dir}: no such run directory")
    paths = sorted((run_dir / input_log.DIR).glob(f"*{input_log.SUFFIX}"))
    if not paths:
        raise ReplayError(
            f"{run_dir}: this run has no input log ({input_log.DIR}/): it was recorded before "
            "input logs existed; re-record it with this version"
        )
    logs = []
    for path in paths:
        try:
            records, torn = input_log.read(path)
            logs.append(Log(header=ir.header_of(records), records=records, torn_bytes=torn))
        except ir.InputLogError as exc:
            raise ReplayError(f"{path}: {exc}") from None
        if torn:
            log.warning("%s: its last %d bytes are a torn record (the writer died)", path, torn)
    return logs


# --- comparing ---------------------------------------------------------------------------------


def _rms(xs: Sequence[float]) -> float:
    return math.sqrt(sum(x * x for x in xs) / len(xs)) if xs else 0.0


def command_metrics(rows: Sequence[AgentRow]) -> dict[str, Any]:
    du = [r.u_mps - r.recorded_u_mps for r in rows]
    dw = [r.omega_radps - r.recorded_omega_radps for r in rows]
    parted = next(
        (
            i
            for i, r in enumerate(rows)
            if abs(du[i]) > TOLERANCE or abs(dw[i]) > TOLERANCE or r.status != r.recorded_status
        ),
        None,
    )
    return {
        "frames": len(rows),
        "identical": all(
            r.u_mps == r.recorded_u_mps
            and r.omega_radps == r.recorded_omega_radps
            and r.status == r.recorded_status
            for r in rows
        ),
        "sent_identical": all(r.sent == r.recorded_sent for r in rows),
        "u_diff_rms_mps": _rms(du),
        "u_diff_max_mps": max(map(abs, du), default=0.0),
        "omega_diff_rms_radps": _rms(dw),
        "omega_diff_max_radps": max(map(abs, dw), default=0.0),
        "status_differs": sum(r.status != r.recorded_status for r in rows),
        "recorded_reference_used": sum(r.from_recorded_reference for r in rows),
        "parted": None if parted is None else _at(parted, rows[parted].stamp_ns),
    }


def reference_metrics(coord: CoordinatorReplay, robot_ids: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for rid in robot_ids:
        diffs: dict[str, list[float]] = {"s": [], "x": [], "y": []}
        missing, parted = 0, None
        for i, fid in enumerate(coord.order):
            a, b = coord.recorded[fid].of(rid), coord.replayed[fid].of(rid)
            if a is None or b is None:
                missing += (a is None) != (b is None)
                if (a is None) != (b is None) and parted is None:
                    parted = _at(i, coord.recorded[fid].stamp_ns)
                continue
            d = {"s": b.s_m - a.s_m, "x": b.x_m - a.x_m, "y": b.y_m - a.y_m}
            for k, v in d.items():
                diffs[k].append(v)
            if parted is None and max(map(abs, d.values())) > TOLERANCE:
                parted = _at(i, coord.recorded[fid].stamp_ns)
        out[rid] = {
            **{f"{k}_diff_rms_m": _rms(v) for k, v in diffs.items()},
            **{f"{k}_diff_max_m": max(map(abs, v), default=0.0) for k, v in diffs.items()},
            "frames": len(diffs["s"]),
            "only_one_has_it": missing,
            "parted": parted,
        }
    return out


def _at(index: int, stamp_ns: int) -> dict[str, Any]:
    return {"frame_index": index, "stamp_ns": stamp_ns, "t_s": stamp_ns * 1e-9}


# --- running -----------------------------------------------------------------------------------


def run(run_dir: Path, out_dir: Path, ns: argparse.Namespace) -> dict[str, Any]:
    """Replay ``run_dir`` into ``out_dir``; the metrics written to ``replay.json``."""
    if not run_dir.is_dir():
        raise ReplayError(f"{run_dir}: no such run directory")
    scenario_path = run_dir / "scenario.toml"
    if not scenario_path.is_file():
        raise ReplayError(f"{run_dir}: no scenario.toml (not a run directory of `conga launch`)")
    try:
        scenario = load(scenario_path)
    except ScenarioError as exc:
        raise ReplayError(f"{scenario_path}: {exc}") from None
    overrides = parse_overrides(ns, scenario.robot_ids)
    logs = load_logs(run_dir)
    coordinators = [lg for lg in logs if lg.header.role == "coordinator"]
    if len(coordinators) != 1:
        names = [lg.header.process for lg in coordinators]
        raise ReplayError(f"{run_dir}: expected one coordinator log, found {names or 'none'}")
    coord = replay_coordinator(scenario, coordinators[0].records)
    rows: dict[str, list[AgentRow]] = {}
    configs: dict[str, dict[str, Any]] = {}
    for lg in sorted((lg for lg in logs if lg.header.role == "agent"), key=_incarnation):
        try:
            cfg = overrides.apply(recorded_agent_config(lg.header))
        except (ControlError, ValueError) as exc:
            raise ReplayError(f"{lg.header.process}: {exc}") from None
        configs.setdefault(cfg.robot_id, dataclasses.asdict(cfg))
        rows.setdefault(cfg.robot_id, []).extend(replay_agent(cfg, lg.records, coord.replayed))
    refs = reference_metrics(coord, scenario.robot_ids)
    robots = {
        rid: {**command_metrics(r), "settings": configs[rid], "reference": refs.get(rid)}
        for rid, r in rows.items()
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_recording(out_dir / "replay.rrd", scenario, rows, f"replay-{run_dir.name}")
    metrics = {
        "schema": 1,
        "run_dir": str(run_dir),
        "scenario": scenario.name,
        "clock": coordinators[0].header.clock,
        "overrides": overrides.to_json(),
        "tolerance": TOLERANCE,
        "coordinator_frames": len(coord.order),
        "exact": all(r["identical"] and r["sent_identical"] for r in robots.values()),
        "torn_bytes": {lg.header.process: lg.torn_bytes for lg in logs if lg.torn_bytes},
        "robots": robots,
    }
    (out_dir / "replay.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def _incarnation(lg: Log) -> tuple[str, int]:
    name, _, n = lg.header.process.partition("-r")
    return name, int(n) if n.isdigit() else 0


def _write_recording(
    path: Path, scenario: Any, rows: dict[str, list[AgentRow]], run_id: str
) -> None:
    tm = Telemetry(run_id=run_id, process="replay", rrd_path=path)
    try:
        tm.send_blueprint(list(rows))
        tm.log_scene({r.robot_id: r.kind for r in scenario.robots})
        merged = sorted(((row.stamp_ns, rid, row) for rid, rs in rows.items() for row in rs),
                        key=lambda t: t[0])  # fmt: skip
        for stamp_ns, rid, row in merged:
            tm.set_time(stamp_ns)
            tm.log_command(rid, *row.sent)
            if row.errors is not None:
                tm.log_errors(rid, *row.errors)
            ref = row.reference
            if ref is not None:
                tm.log_reference(rid, ref.x_m, ref.y_m, ref.theta_rad, ref.s_m)
            base = f"replay/{entities.part(rid, 'robot id')}"
            tm.log_scalar(f"{base}/u_recorded", row.recorded_sent[0])
            tm.log_scalar(f"{base}/omega_recorded", row.recorded_sent[1])
            tm.log_scalar(f"{base}/u_diff", row.sent[0] - row.recorded_sent[0])
            tm.log_scalar(f"{base}/omega_diff", row.sent[1] - row.recorded_sent[1])
    finally:
        tm.close()


def format_table(metrics: dict[str, Any]) -> str:
    changed = metrics["overrides"]["described"] or "the recorded settings"
    lines = [
        f"replay of {metrics['run_dir']} ({metrics['clock']}) with {changed}: "
        f"{'identical to the run' if metrics['exact'] else 'differs from the run'}",
        f"{'robot':<8}{'frames':>7}{'u rms':>10}{'u max':>10}{'w rms':>10}{'w max':>10}"
        f"{'ref s max':>11}{'status':>8}  parted at",
    ]
    for rid, r in metrics["robots"].items():
        parted = r["parted"]
        ref = r["reference"] or {}
        lines.append(
            f"{rid:<8}{r['frames']:>7}{r['u_diff_rms_mps']:>10.2e}{r['u_diff_max_mps']:>10.2e}"
            f"{r['omega_diff_rms_radps']:>10.2e}{r['omega_diff_max_radps']:>10.2e}"
            f"{ref.get('s_diff_max_m', 0.0):>11.2e}{r['status_differs']:>8}  "
            + (
                "-"
                if parted is None
                else f"t={parted['t_s']:.3f} s (frame {parted['frame_index']})"
            )
        )
    lines.append("u in m/s, w (omega) in rad/s, s in m; differences are replayed - recorded")
    return "\n".join(lines)


def main(ns: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        metrics = run(ns.run_dir, ns.out, ns)
    except ReplayError as exc:
        print(f"conga replay: {exc}", file=sys.stderr)
        return 2
    print(format_table(metrics))
    print(f"wrote {ns.out / 'replay.json'} and {ns.out / 'replay.rrd'}")
    return 0
