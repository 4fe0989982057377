"""A scenario's fleet in one process: the simulated world, the real cores, no Zenoh.

``python -m services.inprocess.fleet SCENARIO.toml --law frenet --out DIR``

The same code as ``conga launch`` minus the transport: the PyBullet world with every robot's
body and firmware (:class:`services.simulation.plant.Plant`), the localisation model and its
frames (:mod:`services.simulation.frames`), the coordinator core and one agent core per robot,
in lockstep frame by frame (odometry and frames of tick k -> references of each frame -> commands
-> physics to k+1), logging what the processes log to one Rerun file, and the report's metrics.
For comparing laws on a loaded machine (a run cannot lose a robot to a missed liveliness lease,
and it costs only the physics) and as the single-process lower bound of the benchmarks. Faults are
ignored (they need processes).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from conga import events
from conga.agent import AgentCore
from conga.agent.config import from_scenario as agent_config
from conga.coordinator import CoordinatorCore
from conga.messages import TeleopCommand, TeleopKind
from conga.scenario import Scenario, load
from services.report import compute_metrics, format_table, json_safe
from services.simulation.frames import FrameMaker
from services.simulation.noise import NS_PER_S, MocapModel, NoiseConfig
from services.simulation.plant import Plant
from services.simulation.robots import check_supported
from services.telemetry import Telemetry, read_recording
from services.telemetry.fleet import log_frame_output

SETTLE_S = 0.2  # mocap_sim's settle before tick 0


def run(
    scenario: Scenario,
    scenario_path: Path,
    rrd: Path | None,
    *,
    law: str | None = None,
    duration_s: float | None = None,
) -> dict[str, Any]:
    """Run the scenario in-process; return the report's metrics plus the real-time factor
    (``rrd`` None: no recording, no metrics, only the timing)."""
    check_supported(scenario)
    ids = scenario.robot_ids
    dt_ns = round(NS_PER_S / scenario.mocap.rate_hz)
    end_tick = -(-round((duration_s or scenario.run.duration_s) * NS_PER_S) // dt_ns)
    model = MocapModel(NoiseConfig.from_spec(scenario.mocap), ids, dt_ns=dt_ns)
    maker = FrameMaker(ids, dt_ns=dt_ns, epoch=0)
    coordinator = CoordinatorCore.from_scenario(scenario)
    agents = {rid: AgentCore(agent_config(scenario, rid, law=law)) for rid in ids}
    tel = Telemetry(run_id=f"{scenario.name}-inprocess", process="fleet", rrd_path=rrd)
    for i, step in enumerate(scenario.teleop):  # teleop publishes ahead; the coordinator queues
        cmd = TeleopCommand(
            seq=i,
            stamp_ns=round(step.t_s * NS_PER_S),
            kind=TeleopKind(step.kind),
            value=step.value,
            source="script",
        )
        coordinator.on_teleop(cmd)
    for rid in ids:
        coordinator.on_alive(rid, True)
    plant = Plant(scenario, dt_ns=dt_ns, settle_s=SETTLE_S, gui=False, epoch=0)
    try:
        tel.log_scene({r.robot_id: r.kind for r in scenario.robots})
        started = time.perf_counter()
        cpu_started = time.process_time()
        commands: dict[str, tuple[float, float]] = {}
        for k in range(end_tick):
            stamp_ns = k * dt_ns
            tel.set_time(stamp_ns)
            truths = plant.truths()
            for rid in plant.new_falls():
                fall = events.fall(rid, stamp_ns / NS_PER_S)
                tel.log_event(fall.category, fall.text)
            for odom in plant.odometry(k):
                agents[odom.robot_id].on_odometry(
                    odom.stamp_ns, (odom.x_m, odom.y_m, odom.theta_rad), epoch=odom.epoch
                )
            commands = {}
            for frame in maker.frames(k, model.step(k, truths), model.frames_due):
                out = coordinator.on_frame(frame)
                log_frame_output(tel, out)
                refs = out.references
                for rid, agent in agents.items():
                    mine = refs.of(rid)
                    cmd, _, law_out = agent.on_frame(
                        stamp_ns=frame.stamp_ns,
                        measured=frame.body(rid),
                        reference=mine,
                        reference_stamp_ns=refs.stamp_ns if mine is not None else None,
                    )
                    if law_out is not None:
                        tel.log_errors(rid, law_out.e1, law_out.e2, law_out.e3)
                    tel.log_command(rid, cmd.u_mps, cmd.omega_radps)
                    commands[rid] = (cmd.u_mps, cmd.omega_radps)
                coordinator.after_frame()
            tel.set_time(stamp_ns)
            for rid, (x, y, th) in truths.items():
                tel.log_truth(rid, x, y, th)
            plant.advance(k, commands)
        wall_s = time.perf_counter() - started
        cpu_s = time.process_time() - cpu_started
    finally:
        plant.close()
        tel.close()
    metrics: dict[str, Any] = {}
    if rrd is not None:
        metrics = compute_metrics(read_recording(rrd), scenario, "lockstep")
    metrics["inprocess"] = {
        "law": law or "scenario",
        "wall_s": wall_s,
        "cpu_s": cpu_s,
        "frames": end_tick,
        "real_time_factor": end_tick * dt_ns / NS_PER_S / wall_s,
    }
    return metrics


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("scenario", type=Path)
    ap.add_argument("--law", choices=("paper", "frenet"), default=None)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--out", type=Path, required=True, help="directory for recording + metrics")
    ns = ap.parse_args(argv)
    ns.out.mkdir(parents=True, exist_ok=True)
    scenario = load(ns.scenario)
    metrics = run(
        scenario, ns.scenario, ns.out / "recording.rrd", law=ns.law, duration_s=ns.duration
    )
    (ns.out / "metrics.json").write_text(json.dumps(json_safe(metrics), indent=2))
    print(format_table(metrics))
    print(f"real-time factor {metrics['inprocess']['real_time_factor']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
