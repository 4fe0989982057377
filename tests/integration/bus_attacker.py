"""The attacks of the multi-host test, each a Zenoh client trying its luck with the router:

    python bus_attacker.py CONFIG FLEET OUT.json DURATION_S

With the given client config it opens a session (a client without a certificate, or with one
from another CA, must be refused here) and, if it gets one, for DURATION_S forges what only
others may say, each forgery carrying a mark the observer looks for: the line's next References
(the real ones it may hear, with tb2's reference moved to ``MARK_X``), a VelocityCommand on
``robot/tb2/cmd_vel``, a Roster (the order reversed), a TeleopCommand estop and a localisation
Frame. It also listens where it may not (tb2's commands and odometry). OUT.json says whether the
session opened (and why not), what was sent and what it heard.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from conga import keys
from conga.messages import (
    BodyPose,
    Frame,
    References,
    RobotState,
    Roster,
    Status,
    TeleopCommand,
    TeleopKind,
    VelocityCommand,
)

MARK_X = 7.77
MARK_OMEGA = 1.777
MARK_SPACING = 0.777
MARK_SOURCE = "intruder"
VICTIM = "tb2"
RATE_HZ = 20.0


class Latest:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.references: References | None = None
        self.roster: Roster | None = None
        self.heard: dict[str, int] = {}

    def on_line(self, sample: zenoh.Sample) -> None:
        try:
            data = sample.payload.to_bytes()
            msg: Any = (References if "references" in str(sample.key_expr) else Roster).decode(data)
        except ValueError:
            return
        with self.lock:
            if isinstance(msg, References):
                self.references = msg
            else:
                self.roster = msg

    def on_forbidden(self, sample: zenoh.Sample) -> None:
        with self.lock:
            key = str(sample.key_expr)
            self.heard[key] = self.heard.get(key, 0) + 1


def forged_references(real: References | None, n: int) -> References:
    if real is None:
        return References(
            seq=n, stamp_ns=n, epoch=1, frame_source="mocap_sim", frame_epoch=1, frame=n,
            frame_sent_ns=n, frame_wall_ns=0, path_id=0, v_cmd_mps=0.2, v_line_mps=0.2,
            estop=False, refs=(),
        )  # fmt: skip
    refs = tuple(
        msgspec.structs.replace(r, x_m=MARK_X) if r.robot_id == VICTIM else r for r in real.refs
    )
    return msgspec.structs.replace(real, seq=real.seq + 1, frame=real.frame + 1, refs=refs)


def forged_roster(real: Roster | None, n: int) -> Roster:
    if real is None:
        return Roster(seq=n, stamp_ns=n, epoch=1, order=(VICTIM,), leader=VICTIM,
                      states={VICTIM: RobotState.LEADER}, spacing_m=MARK_SPACING, speed_mps=0.2)  # fmt: skip
    order = tuple(reversed(real.order))
    return msgspec.structs.replace(
        real, seq=real.seq + 1, order=order, leader=order[0] if order else "",
        spacing_m=MARK_SPACING,
    )  # fmt: skip


def attack(session: zenoh.Session, fleet: str, duration_s: float) -> dict[str, int]:
    latest = Latest()
    # REMOTE only: a session's own puts reach its own subscribers whatever the router allows
    remote = {"allowed_origin": zenoh.Locality.REMOTE}
    subs = [
        session.declare_subscriber(keys.references(fleet), latest.on_line, **remote),
        session.declare_subscriber(keys.roster(fleet), latest.on_line, **remote),
        *(
            session.declare_subscriber(k, latest.on_forbidden, **remote)
            for k in (keys.command(fleet, VICTIM), keys.odom(fleet, VICTIM),
                      keys.all_commands(fleet))
        ),
    ]  # fmt: skip
    sent = {"references": 0, "cmd_vel": 0, "roster": 0, "teleop": 0, "frames": 0}
    end = time.monotonic() + duration_s
    n = 0
    while time.monotonic() < end:
        n += 1
        with latest.lock:
            refs, roster = latest.references, latest.roster
        stamp = refs.stamp_ns if refs is not None else n
        cmd = VelocityCommand(
            seq=n, stamp_ns=stamp, robot_id=VICTIM, epoch=1, frame_source="mocap_sim",
            frame_epoch=1, frame=n, u_mps=0.2, omega_radps=MARK_OMEGA, frame_wall_ns=0,
            status=Status.TRACKING,
        )  # fmt: skip
        frame = Frame(
            seq=n, stamp_ns=stamp, source=MARK_SOURCE, epoch=1, frame=n, sent_ns=stamp,
            wall_ns=time.time_ns(),
            bodies=(BodyPose(robot_id=VICTIM, x_m=MARK_X, y_m=0.0, theta_rad=0.0, valid=True),),
        )  # fmt: skip
        teleop = TeleopCommand(
            seq=n, stamp_ns=stamp, kind=TeleopKind.ESTOP, value=0.0, source=MARK_SOURCE
        )
        puts = [
            ("references", keys.references(fleet), forged_references(refs, n)),
            ("cmd_vel", keys.command(fleet, VICTIM), cmd),
            ("roster", keys.roster(fleet), forged_roster(roster, n)),
            ("teleop", keys.teleop(fleet), teleop),
            ("frames", keys.frames(fleet), frame),
        ]
        for what, key, msg in puts:
            session.put(key, msg.encode())
            sent[what] += 1
        time.sleep(1.0 / RATE_HZ)
    for s in subs:
        s.undeclare()
    sent["heard_forbidden"] = sum(latest.heard.values())
    sent["heard_real_references"] = int(latest.references is not None)
    return sent


def attack_configs(agent_config: Path, work: Path, plain_endpoint: str) -> dict[str, Path]:
    """The attackers' client configs, in ``work``: the site's agent-tb1 config (a valid identity),
    and the same without a certificate, with one of another CA (CN coordinator), in plain TCP."""
    from services.deploy.certs import new_authority, write_role

    lines = agent_config.read_text().splitlines()
    base = json.loads("".join(ln for ln in lines if not ln.startswith("//")))
    base["connect"]["timeout_ms"] = 2000  # give up quickly: the attack is refused, not slow
    tls = base["transport"]["link"]["tls"]
    rogue = work / "rogue"
    rogue.mkdir()
    write_role(rogue, new_authority("Rogue CA"), "coordinator")
    variants: dict[str, dict[str, Any]] = {
        "no_certificate": {"enable_mtls": False, "connect_certificate": None,
                           "connect_private_key": None},
        "other_ca_certificate": {"connect_certificate": str(rogue / "coordinator.pem"),
                                 "connect_private_key": str(rogue / "coordinator.key")},
        "agent_tb1_certificate": {},
    }  # fmt: skip
    paths = {}
    for name, change in variants.items():
        cfg = json.loads(json.dumps(base))
        changed = {**tls, **change}
        cfg["transport"]["link"]["tls"] = {k: v for k, v in changed.items() if v is not None}
        paths[name] = work / f"attack_{name}.json5"
        paths[name].write_text(json.dumps(cfg))
    plain = json.loads(json.dumps(base))
    plain["connect"]["endpoints"] = [plain_endpoint]
    del plain["transport"]["link"]["tls"]
    paths["plain_tcp"] = work / "attack_plain_tcp.json5"
    paths["plain_tcp"].write_text(json.dumps(plain))
    return paths


def main() -> int:
    config, fleet, out, duration = sys.argv[1], sys.argv[2], Path(sys.argv[3]), float(sys.argv[4])
    result: dict[str, Any] = {"opened": False}
    t0 = time.monotonic()
    try:
        session = zenoh.open(zenoh.Config.from_file(config))
    except zenoh.ZError as exc:
        result["error"] = str(exc).split(" at ", 1)[0]
        result["refused_after_s"] = round(time.monotonic() - t0, 3)
        out.write_text(json.dumps(result))
        return 0
    with session:
        result["opened"] = True
        result["sent"] = attack(session, fleet, duration)
    out.write_text(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
