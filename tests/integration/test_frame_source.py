"""The fleet driven by a frame source that is not mocap_sim: the test itself.

The test process is the hub and plays the world: it integrates one unicycle per robot from the
commands it receives, publishes each base's odometry and one Frame per period in wall time (60 Hz,
source "double"), and records every References and command. The real coordinator and three real
agents run as processes (realtime). Checked: the line tracks; when the frames stop, every robot is
sent zero within 0.3 s by its own watchdog; a source restarted from frame 0 with a new epoch is
followed again within 1 s.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from conga import keys
from conga.control import Command
from conga.geometry import Pose2D
from conga.kinematics import unicycle_step
from conga.messages import BodyPose, Frame, Odometry, References, Status, VelocityCommand
from conga.scenario import initial_path, load
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session

pytestmark = pytest.mark.integration

RATE_HZ = 60.0
IDS = ("tb0", "tb1", "tb2")
SCENARIO = """
name = "double"
[fleet]
spacing_m = 1.0
speed_mps = 0.15
[[robots]]
id = "tb0"
[[robots]]
id = "tb1"
[[robots]]
id = "tb2"
[mocap]
rate_hz = 60.0
[run]
clock = "realtime"
duration_s = 600.0
"""


@dataclass
class World:
    """The double: unicycles, commands in, frames and odometry out, everything recorded."""

    poses: dict[str, Pose2D]
    commands: dict[str, Command] = field(default_factory=dict)
    received: list[tuple[float, VelocityCommand]] = field(default_factory=list)
    references: list[tuple[float, References]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_command(self, sample: object) -> None:
        cmd = VelocityCommand.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        with self.lock:
            self.received.append((time.monotonic(), cmd))
            self.commands[cmd.robot_id] = Command(u_mps=cmd.u_mps, omega_radps=cmd.omega_radps)

    def on_references(self, sample: object) -> None:
        refs = References.decode(sample.payload.to_bytes())  # type: ignore[attr-defined]
        with self.lock:
            self.references.append((time.monotonic(), refs))


def _spawn(argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    env = dict(os.environ, RERUN_ANALYTICS="0", PYTHONUNBUFFERED="1")
    out = log.open("wb")
    return subprocess.Popen(argv, stdout=out, stderr=out, stdin=subprocess.DEVNULL, env=env)


def _stop(procs: list[subprocess.Popen[bytes]]) -> list[int]:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    codes = []
    for p in procs:
        try:
            codes.append(p.wait(30))
        except subprocess.TimeoutExpired:
            p.kill()
            codes.append(p.wait())
    return codes


def _publish(world: World, session: object, epoch: int, seconds: float) -> int:
    """Run the world for ``seconds`` of wall time: step, odometry, frame; the last frame's wall."""
    put = session.put  # type: ignore[attr-defined]
    dt = 1.0 / RATE_HZ
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < seconds:
        now_ns = time.time_ns()
        with world.lock:
            for rid in IDS:
                cmd = world.commands.get(rid, Command(u_mps=0.0, omega_radps=0.0))
                world.poses[rid] = unicycle_step(world.poses[rid], cmd, dt)
            poses = dict(world.poses)
        for rid, p in poses.items():
            odom = Odometry(seq=k, stamp_ns=now_ns, robot_id=rid, epoch=epoch, x_m=p.x_m,
                            y_m=p.y_m, theta_rad=p.theta_rad, v_mps=0.0, omega_radps=0.0)  # fmt: skip
            put(keys.odom("default", rid), odom.encode())
        bodies = tuple(BodyPose(rid, p.x_m, p.y_m, p.theta_rad, True) for rid, p in poses.items())
        frame = Frame(seq=k, stamp_ns=now_ns, source="double", epoch=epoch, frame=k,
                      sent_ns=now_ns, wall_ns=now_ns, bodies=bodies)  # fmt: skip
        put(keys.frames("default"), frame.encode())
        k += 1
        time.sleep(max(0.0, start + k * dt - time.monotonic()))
    return k


def test_a_frame_source_that_is_not_the_simulator_drives_the_line(tmp_path: Path) -> None:
    scenario_file = tmp_path / "double.toml"
    scenario_file.write_text(SCENARIO)
    scenario = load(scenario_file)
    path, s_lead = initial_path(scenario)
    at = path.evaluate(np.array([s_lead - i * 1.0 for i in range(len(IDS))]))
    poses = {
        rid: Pose2D(float(at.x_m[i]), float(at.y_m[i]), float(at.theta_rad[i]))
        for i, rid in enumerate(IDS)
    }
    world = World(poses=poses)
    hub_port, *ports = free_ports(1 + 1 + len(IDS))
    common = [str(scenario_file), "--run-dir", str(tmp_path), "--run-id", "double",
              "--connect", endpoint(hub_port), "--no-rrd"]  # fmt: skip
    argvs = [[sys.executable, "-m", "services.robot_agent", *common, "--robot", rid,
              "--listen", endpoint(port)] for rid, port in zip(IDS, ports[1:], strict=True)]  # fmt: skip
    argvs.append([sys.executable, "-m", "services.coordinator", *common,
                  "--listen", endpoint(ports[0])])  # fmt: skip
    alive: set[str] = set()
    with open_session(BusConfig(listen=(endpoint(hub_port),))) as session:
        session.declare_subscriber(keys.all_commands("default"), world.on_command)
        session.declare_subscriber(keys.references("default"), world.on_references)
        session.liveliness().declare_subscriber(
            keys.everything("default"), lambda s: alive.add(str(s.key_expr)), history=True
        )
        procs = [_spawn(argv, tmp_path / f"p{i}.log") for i, argv in enumerate(argvs)]
        try:
            deadline = time.monotonic() + 60
            want = {
                keys.coordinator_alive("default"),
                *(keys.agent_alive("default", r) for r in IDS),
            }
            while not want <= alive and time.monotonic() < deadline:
                time.sleep(0.05)
            assert want <= alive, f"services did not come up; alive: {sorted(alive)}"
            _publish(world, session, epoch=1, seconds=10.0)
            t_stop = time.monotonic()
            time.sleep(1.0)
            with world.lock:
                refs = list(world.references)
                cmds = list(world.received)
            # --- the line tracked: every robot near its reference after the start-up
            late = [(t, r) for t, r in refs if t > t_stop - 4.0 and t < t_stop]
            assert late, "no references in the last seconds"
            worst = 0.0
            for _t, r in late:
                for ref in r.refs:
                    m = ref.measured
                    worst = max(worst, float(np.hypot(m.x_m - ref.x_m, m.y_m - ref.y_m)))
            assert worst < 0.03, f"worst position error {worst:.3f} m"
            first, last = late[0][1], late[-1][1]
            assert last.refs[0].s_m - first.refs[0].s_m > 0.3  # the line moved on
            # --- frames stopped: each robot is sent zero by its own watchdog within 0.3 s
            for rid in IDS:
                after = [(t, c) for t, c in cmds if c.robot_id == rid and t > t_stop]
                zero = [t for t, c in after if c.u_mps == 0.0 and c.omega_radps == 0.0
                        and c.status is Status.STALE_POSE]  # fmt: skip
                assert zero, f"{rid}: no zero command after the frames stopped"
                assert zero[0] - t_stop <= 0.3, f"{rid}: zero after {zero[0] - t_stop:.3f} s"
            # --- the source restarts from frame 0 (a new epoch): followed again within 1 s
            t_restart = time.monotonic()
            _publish(world, session, epoch=2, seconds=3.0)
            with world.lock:
                cmds = [(t, c) for t, c in world.received if t > t_restart]
            for rid in IDS:
                moving = [t for t, c in cmds if c.robot_id == rid and c.status is Status.TRACKING]
                assert moving, f"{rid}: never tracking again after the restart"
                assert moving[0] - t_restart <= 1.0, (
                    f"{rid}: tracking again after {moving[0] - t_restart:.3f} s"
                )
        finally:
            codes = _stop(procs)
    assert codes == [0] * len(procs), codes
