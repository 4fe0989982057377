"""A scenario's fleet in one process: mocap_sim's world and firmware, the real cores, no Zenoh.

``python -m services.mocap_sim.locomotion_fleet SCENARIO.toml --law frenet --out DIR``

The same code as ``conga launch`` minus the transport: the PyBullet world with every robot's
spawner and firmware (:mod:`.robots`), the mocap noise model, :class:`CoordinatorCore` and one
:class:`AgentCore` per robot, in lockstep tick by tick (poses of tick k -> references of tick k ->
commands of tick k -> physics to k+1), logging what the processes log to one Rerun file, and the
report's own metrics. For comparing laws on a loaded machine: a run cannot lose a robot to a missed
liveliness lease, and it costs only the physics. Faults are ignored (they need processes).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from conga.messages import Pose, Reference, TeleopCommand, TeleopKind, Tick
from conga.scenario import Scenario, load
from conga.telemetry import Telemetry, read_recording
from services.coordinator.core import CoordinatorCore
from services.coordinator.loop import log_tick_output
from services.mocap_sim.config import MocapSimConfig
from services.mocap_sim.noise import NS_PER_S, MocapModel, NoiseConfig
from services.mocap_sim.robots import SPAWNERS, check_supported, has_fallen, spawn_poses
from services.mocap_sim.world import World
from services.report import compute_metrics, fall_event, format_table, json_safe
from services.robot_agent.agent import AgentCore
from services.robot_agent.config import from_scenario


def run(
    scenario: Scenario,
    scenario_path: Path,
    rrd: Path,
    *,
    law: str | None = None,
    duration_s: float | None = None,
) -> dict[str, Any]:
    """Run the scenario in-process; return the report's metrics plus the real-time factor."""
    check_supported(scenario)
    ids = scenario.robot_ids
    dt_ns = round(NS_PER_S / scenario.mocap.rate_hz)
    end_tick = -(-round((duration_s or scenario.run.duration_s) * NS_PER_S) // dt_ns)
    hz = scenario.run.physics_hz
    model = MocapModel(NoiseConfig.from_spec(scenario.mocap), ids, dt_ns=dt_ns)
    coordinator = CoordinatorCore.from_scenario(scenario)
    agents = {rid: AgentCore(from_scenario(scenario, scenario_path, rid, law=law)) for rid in ids}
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
    fell: set[str] = set()
    with World(dt_s=1.0 / hz) as world:
        sims = {}
        for rid, pose in spawn_poses(scenario).items():
            kind = scenario.robot(rid).kind
            body, firmware = SPAWNERS[kind](world, rid, pose)
            world.add(body)
            sims[rid] = (body, firmware)
        world.step(round(MocapSimConfig().settle_s * hz))  # mocap_sim's settle before tick 0
        for body, firmware in sims.values():
            x, y, th = body.truth()
            firmware.reset_odometry(x_m=x, y_m=y, theta_rad=th)
        tel.log_scene({r.robot_id: r.kind for r in scenario.robots})
        latest: dict[str, Pose] = {}
        started = time.perf_counter()
        for k in range(end_tick):
            stamp_ns, now_s = k * dt_ns, k * dt_ns / NS_PER_S
            tel.set_time(stamp_ns)
            truths = {rid: body.truth() for rid, (body, _) in sims.items()}
            for rid, (body, _) in sims.items():
                if rid not in fell and has_fallen(body):
                    fell.add(rid)
                    tel.log_event("fault", fall_event(rid, now_s))
            for f in model.step(k, truths):
                pose = Pose(
                    seq=k,
                    stamp_ns=f.tick * dt_ns,
                    robot_id=f.robot_id,
                    x_m=f.x_m,
                    y_m=f.y_m,
                    theta_rad=f.theta_rad,
                    tick=f.tick,
                    sent_wall_ns=0,
                )
                latest[f.robot_id] = pose
                coordinator.on_pose(pose)
            for rid, (x, y, th) in truths.items():
                tel.log_truth(rid, x, y, th)
            out = coordinator.on_tick(Tick(seq=k, stamp_ns=stamp_ns, tick=k, dt_ns=dt_ns))
            refs: dict[str, Reference] = {}
            if out is not None:
                refs = {r.robot_id: r for r in out.references}
                log_tick_output(tel, out)
            for rid, (body, firmware) in sims.items():
                odom = firmware.update_odometry(*body.wheel_angles(), now_s)
                msg = odom.message(rid, seq=k, stamp_ns=stamp_ns, tick=k)
                cmd, _, law_out = agents[rid].on_tick(
                    stamp_ns=stamp_ns, pose=latest.get(rid), reference=refs.get(rid), odometry=msg
                )
                if law_out is not None:
                    tel.log_errors(rid, law_out.e1, law_out.e2, law_out.e3)
                tel.log_command(rid, cmd.u_mps, cmd.omega_radps)
                firmware.command(cmd.u_mps, cmd.omega_radps, now_s)
                body.set_wheel_targets(*firmware.wheel_targets(now_s))
            steps = round((k + 1) * dt_ns * hz / NS_PER_S) - round(k * dt_ns * hz / NS_PER_S)
            world.step(steps)
        wall_s = time.perf_counter() - started
    tel.close()
    metrics = compute_metrics(read_recording(rrd), scenario, "lockstep")
    metrics["inprocess"] = {
        "law": law or "scenario",
        "wall_s": wall_s,
        "real_time_factor": end_tick * dt_ns / NS_PER_S / wall_s,
    }
    return metrics


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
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
