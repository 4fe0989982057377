"""Fault injection for `conga launch`: the scenario's ``[faults] events``, executed at simulation time.

Process faults act on the launcher's own children, by PID: ``kill_agent`` (SIGKILL), ``hang_agent``
(SIGSTOP, then SIGCONT after ``for_s`` of simulation time if given), ``restart_agent`` (SIGKILL, then a
new agent process for the same robot), ``kill_coordinator`` / ``restart_coordinator``. Localisation
faults go to mocap_sim as :class:`FaultEvent` messages stamped with the time they are due at:
``mocap_dropout`` (``robot``, ``for_s``) and ``mocap_delay`` (``ms``, ``for_s``). ``garbage`` publishes
``count`` malformed messages on one of the fleet's keys (``key`` = odom | cmd_vel | status | frames |
references | teleop | path | roster | line_status | faults; per-robot keys need ``robot``).

The launcher watches the clock (the frames) and runs each event at the first frame at or after its
``t_s``; with the lockstep clock that is within a frame or two (the launcher does not hold the
clock).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from conga import keys
from conga.messages import BodyPose, Frame, TeleopCommand
from conga.scenario import FaultSpec, ScenarioError

PER_ROBOT_KEYS: dict[str, Callable[[str, str], str]] = {
    "odom": keys.odom,
    "cmd_vel": keys.command,
    "status": keys.agent_status,
}
FLEET_KEYS: dict[str, Callable[[str], str]] = {
    "frames": keys.frames,
    "references": keys.references,
    "teleop": keys.teleop,
    "path": keys.path,
    "roster": keys.roster,
    "line_status": keys.coordinator_status,
    "faults": keys.faults,
}


def validate(fault: FaultSpec) -> None:
    """What the scenario parser cannot check alone: the garbage key's name and robot."""
    if fault.kind != "garbage":
        return
    where = f"[faults] garbage@{fault.t_s}s"
    key = fault.params.get("key")
    if key not in PER_ROBOT_KEYS and key not in FLEET_KEYS:
        known = ", ".join([*PER_ROBOT_KEYS, *FLEET_KEYS])
        raise ScenarioError(f"{where} key: must be one of {known}, got {key!r}")
    if key in PER_ROBOT_KEYS and not fault.robot_id:
        raise ScenarioError(f"{where}: key {key!r} is per robot; needs robot = <id>")


def garbage_key(fault: FaultSpec, fleet: str) -> str:
    key = str(fault.params["key"])
    if key in PER_ROBOT_KEYS:
        return PER_ROBOT_KEYS[key](fleet, fault.robot_id)
    return FLEET_KEYS[key](fleet)


def garbage_payloads(fault: FaultSpec, stamp_ns: int) -> list[bytes]:
    """``count`` bad payloads: random bytes, truncated and wrong-schema messages, NaN fields."""
    rng = np.random.default_rng(int(fault.params.get("seed", 0)))
    count = int(fault.params.get("count", 50))
    body = BodyPose(fault.robot_id or "nobody", 0.5, 0.5, 0.0, True)
    valid = Frame(
        seq=0, stamp_ns=stamp_ns, source="fuzz", epoch=0, frame=0, sent_ns=stamp_ns, wall_ns=0,
        bodies=(body,),
    ).encode()  # fmt: skip
    wrong_schema = TeleopCommand(seq=0, stamp_ns=stamp_ns, kind="stop", value=0.0, source="fuzz")
    samples: list[bytes] = []
    for i in range(count):
        pick = i % 4
        if pick == 0:
            samples.append(rng.bytes(int(rng.integers(0, 256))))
        elif pick == 1:
            samples.append(valid[: int(rng.integers(0, len(valid)))])
        elif pick == 2:
            samples.append(wrong_schema.encode())
        else:
            samples.append(valid.replace(b"\xcb", b"\xcb\x7f\xf8\x00\x00\x00\x00\x00\x00", 1))
    return samples


def mocap_detail(fault: FaultSpec) -> str:
    return json.dumps({k: fault.params[k] for k in ("ms", "for_s") if k in fault.params})


@dataclass
class FaultRecord:
    """One executed fault, as it goes into run.json and metrics.json."""

    t_s: float
    kind: str
    robot: str
    executed_s: float
    params: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"t_s": self.t_s, "kind": self.kind, "robot": self.robot,
                "executed_s": self.executed_s, **dict(self.params)}  # fmt: skip


@dataclass
class Schedule:
    """The scenario's faults in time order, plus the SIGCONTs that hangs schedule."""

    pending: list[FaultSpec]
    resumes: list[tuple[float, str]] = field(default_factory=list)

    def due(self, t_s: float) -> list[FaultSpec]:
        out = [f for f in self.pending if f.t_s <= t_s + 1e-9]
        self.pending = [f for f in self.pending if f.t_s > t_s + 1e-9]
        return out

    def due_resumes(self, t_s: float) -> list[str]:
        out = [rid for t, rid in self.resumes if t <= t_s + 1e-9]
        self.resumes = [(t, rid) for t, rid in self.resumes if t > t_s + 1e-9]
        return out
