"""Fuzz a running fleet: random and mutated messages on every subscribed key, nothing may give.

A real 2-robot lockstep fleet (``python -m services.cli launch``) runs a long scenario; once it is
past the report's convergence window this test joins the launcher's Zenoh hub with its own session,
records the genuine traffic, and lets hypothesis send garbage to every key some service
subscribes to: random bytes, truncated and bit-flipped messages, other schemas, NaN / inf fields,
missing and extra fields, wrong types, unknown robot ids, replays of old messages (old ticks),
oversized payloads, and fault events no simulator may act on. Every candidate is one a correct
service must reject (:func:`rejectable` checks that before sending), so the bars of a clean run
still hold afterwards: every child exits 0 on SIGTERM and the tracking error stays normal.
"""

from __future__ import annotations

import ast
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from conga import keys
from conga.messages import (
    MAX_MESSAGE_BYTES,
    AgentStatus,
    DecodeError,
    FaultEvent,
    Message,
    Odometry,
    PathMessage,
    Pose,
    Reference,
    Roster,
    TeleopCommand,
    Tick,
    VelocityCommand,
    decode_any,
)
from conga.telemetry import read_recording
from services.common.bus import BusConfig, open_session
from services.mocap_sim import fault_events
from services.robot_agent.state import query_agents

pytestmark = pytest.mark.integration

FLEET = keys.DEFAULT_FLEET
ROBOTS = ("a", "b")
STRANGER = "zz"
RATE_HZ = 120.0
CHILDREN = {"coordinator", "mocap_sim", "teleop", *(f"robot_agent_{r}" for r in ROBOTS)}
START_S = 2.5  # past the report's 2 s convergence window, so the fuzzed time is measured
AFTER_S = 2.0  # sim time the fleet runs on after the fuzz, so late effects show in the errors
OLD_TICKS = 10  # a message this many ticks older than the clock is a replay
WALL_LIMIT_S = 120.0

SCENARIO = """
name = "fuzz"
[fleet]
spacing_m = 1.0
speed_mps = 0.15
[[robots]]
id = "a"
[[robots]]
id = "b"
[mocap]
profile = "optical"
seed = 11
[teleop]
script = [{ t_s = 1.0, speed_mps = 0.15 }]
[run]
duration_s = 3600.0
clock = "lockstep"
"""


def _per_robot(make: Callable[[str, str], str]) -> list[str]:
    return [make(FLEET, r) for r in (*ROBOTS, STRANGER)]


_PER_ROBOT_KEYS = (keys.pose, keys.odom, keys.reference, keys.command, keys.agent_status)
TARGETS: list[str] = [
    *(key for make in _PER_ROBOT_KEYS for key in _per_robot(make)),
    keys.teleop(FLEET),
    keys.path(FLEET),
    keys.roster(FLEET),
    keys.tick(FLEET),
    keys.faults(FLEET),
]
"""Every key a service of the fleet subscribes to (and the same keys of a robot nobody knows)."""


class Traffic:
    """The fleet's genuine messages as this test's session saw them, and the clock."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.tick = -1
        self._seen: dict[str, deque[tuple[bytes, Message]]] = {}

    def on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        try:
            msg = decode_any(payload)
        except DecodeError:
            return  # our own garbage
        with self._lock:
            if isinstance(msg, Tick):
                self.tick = max(self.tick, msg.tick)
            ring = self._seen.setdefault(str(sample.key_expr), deque(maxlen=400))
            if not ring or msg.seq % 10 == 0:  # keep a sparse history, so some of it is old
                ring.append((payload, msg))

    def genuine(self, key: str) -> list[tuple[bytes, Message]]:
        with self._lock:
            return list(self._seen.get(key, ()))


def _robot_of(key: str) -> str | None:
    try:
        return keys.robot_from_key(key)
    except ValueError:
        return None


def _expected_type(key: str) -> type[Message]:
    fleet_keys: dict[str, type[Message]] = {
        keys.teleop(FLEET): TeleopCommand,
        keys.path(FLEET): PathMessage,
        keys.roster(FLEET): Roster,
        keys.tick(FLEET): Tick,
        keys.faults(FLEET): FaultEvent,
    }
    if key in fleet_keys:
        return fleet_keys[key]
    robot = _robot_of(key)
    assert robot is not None, key
    per_robot: dict[str, type[Message]] = {
        keys.pose(FLEET, robot): Pose,
        keys.odom(FLEET, robot): Odometry,
        keys.reference(FLEET, robot): Reference,
        keys.command(FLEET, robot): VelocityCommand,
        keys.agent_status(FLEET, robot): AgentStatus,
    }
    return per_robot[key]


def rejectable(key: str, payload: bytes, traffic: Traffic) -> bool:
    """Whether every correct subscriber of ``key`` must drop ``payload`` (so it may be sent).

    Undecodable as the key's type: yes. Decodable: only if it is about a robot nobody knows or
    not the key's robot, older than the clock (a replay), an exact copy of a genuine message, or a
    fault event no simulator acts on. A well-formed message of the current tick is a command the
    fleet must obey, so it is never sent.
    """
    if len(payload) > MAX_MESSAGE_BYTES:
        return True
    try:
        msg = _expected_type(key).decode(payload)
    except DecodeError:
        return True
    if any(payload == p for p, _ in traffic.genuine(key)):
        return True  # an exact replay
    if isinstance(msg, FaultEvent):
        try:
            fault = fault_events.parse(msg, ROBOTS)
        except fault_events.FaultEventError:
            return True
        return fault is None or fault.until_s < traffic.tick / RATE_HZ - 1.0
    robot = getattr(msg, "robot_id", None)
    if robot is not None and (robot != _robot_of(key) or robot not in ROBOTS):
        return True
    tick = getattr(msg, "tick", None)
    return tick is not None and tick <= traffic.tick - OLD_TICKS


# --- strategies ------------------------------------------------------------------------------------
# Hypothesis draws a plan of plain values, the same shape every time (it insists that generation
# does not depend on outside state); build() then applies the plan to the traffic seen so far.

MUTATIONS = ("nan", "wrong_type", "missing", "extra", "robot", "old", "version", "tag", "truncate")
KINDS = ("bytes", "mutated", "mutated", "mutated", "replay", "other", "oversized", "flip", "fault")
FAULT_DETAILS = (
    "{",
    "[]",
    '{"for_s": NaN}',
    '{"for_s": -1}',
    '{"for_s": 1e9}',
    '{"ms": "80", "for_s": 1}',
    '{"ms": 1e12, "for_s": 1}',
    '{"for_s": 0.5, "ms": 50}',  # well-formed: only ever sent with a stamp long past
)
_INDEX = st.integers(min_value=0, max_value=2**16)

plans = st.fixed_dictionaries(
    {
        "key": st.sampled_from(TARGETS),
        "kind": st.sampled_from(KINDS),
        "pick": _INDEX,
        "how": st.sampled_from(MUTATIONS),
        "field": _INDEX,
        "bad": st.sampled_from([math.nan, math.inf, -math.inf]),
        # (msgpack packs ints of at most 64 bits: larger ones could not be sent at all)
        "junk": st.one_of(
            st.text(max_size=5),
            st.lists(st.integers(-(2**63), 2**64 - 1), max_size=3),
            st.none(),
        ),
        "extra": st.text(min_size=1, max_size=8),
        "robot": st.sampled_from([STRANGER, "ghost-7", "", "a/b", "*", *ROBOTS]),
        "back": st.integers(min_value=OLD_TICKS, max_value=10_000),
        "version": st.sampled_from([0, 2, "1", None]),
        "tag": st.sampled_from(["pose", "tick", "reference", "nope", 7]),
        "cut": _INDEX,
        "flip": st.integers(min_value=1, max_value=255),
        "bytes": st.binary(max_size=300),
        "pad": st.integers(min_value=1, max_value=4096),
        "fault_kind": st.sampled_from(["mocap_dropout", "mocap_delay", "kill_agent", "nonsense"]),
        "fault_detail": st.sampled_from(FAULT_DETAILS),
        "fault_ago_s": st.integers(min_value=2, max_value=30),
    }
)


def _mutate(payload: bytes, plan: dict[str, Any]) -> bytes:
    body: dict[Any, Any] = msgpack.unpackb(payload, raw=False)
    fields = sorted(k for k in body if k not in ("v", "t"))
    how = plan["how"]
    if how == "nan":
        floats = [k for k in fields if isinstance(body[k], float)] or fields
        body[floats[plan["field"] % len(floats)]] = plan["bad"]
    elif how == "wrong_type":
        body[fields[plan["field"] % len(fields)]] = plan["junk"]
    elif how == "missing":
        del body[fields[plan["field"] % len(fields)]]
    elif how == "extra":
        body["x_" + plan["extra"]] = 1
    elif how == "robot":
        for name in ("robot_id", "source"):
            if name in body:
                body[name] = plan["robot"]
    elif how == "old":
        back = plan["back"]
        for name in ("tick", "seq"):
            if isinstance(body.get(name), int):
                body[name] = max(0, body[name] - back)
        if isinstance(body.get("stamp_ns"), int):
            body["stamp_ns"] = max(0, body["stamp_ns"] - round(back * 1e9 / RATE_HZ))
    elif how == "version":
        body["v"] = plan["version"]
    elif how == "tag":
        body["t"] = plan["tag"]
    data: bytes = msgpack.packb(body, use_bin_type=True)
    if how == "truncate":
        data = data[: plan["cut"] % len(data)]
    return data


def sweep_plans() -> list[dict[str, Any]]:
    """One plan of every kind (and every mutation) for every key: each key gets each class."""
    base = {
        "pick": 0, "field": 1, "bad": math.nan, "junk": "x", "extra": "k", "robot": STRANGER,
        "back": 50, "version": 2, "tag": "nope", "cut": 7, "flip": 0x40, "bytes": b"\xc1garbage",
        "pad": 1, "fault_kind": "mocap_dropout", "fault_detail": FAULT_DETAILS[2],
        "fault_ago_s": 5, "how": "nan",
    }  # fmt: skip
    out = []
    for key in TARGETS:
        for kind in dict.fromkeys(KINDS):
            if kind == "mutated":
                out += [{**base, "key": key, "kind": kind, "how": how} for how in MUTATIONS]
            elif kind != "fault":
                out.append({**base, "key": key, "kind": kind})
    out += [{**base, "key": "", "kind": "fault", "fault_detail": d} for d in FAULT_DETAILS]
    return out


def build(plan: dict[str, Any], traffic: Traffic) -> bytes:
    """The payload ``plan`` describes, made from the traffic seen so far."""
    key, kind = plan["key"], plan["kind"]
    # Nobody publishes for the stranger: start from robot a's traffic of the same kind.
    base = {make(FLEET, STRANGER): make(FLEET, ROBOTS[0]) for make in _PER_ROBOT_KEYS}
    genuine = traffic.genuine(base.get(key, key)) or traffic.genuine(keys.pose(FLEET, ROBOTS[0]))
    if kind == "bytes" or not genuine:
        return bytes(plan["bytes"])
    payload, _ = genuine[plan["pick"] % len(genuine)]
    if kind == "mutated":
        return _mutate(payload, plan)
    if kind == "replay":
        return payload
    if kind == "other":  # another schema, e.g. a Tick on a pose key
        others = [g for k in TARGETS for g in traffic.genuine(k)[:3]]
        return others[plan["field"] % len(others)][0]
    if kind == "oversized":
        size = MAX_MESSAGE_BYTES + plan["pad"]
        return bytes(msgpack.packb({"v": 1, "t": "pose", "pad": "x" * size}, use_bin_type=True))
    if kind == "flip":
        i = plan["cut"] % len(payload)
        return payload[:i] + bytes([payload[i] ^ plan["flip"]]) + payload[i + 1 :]
    # "fault": a well-formed FaultEvent no simulator may act on
    now_ns = max(0, traffic.tick) * round(1e9 / RATE_HZ)
    event = FaultEvent(
        seq=plan["pick"],
        stamp_ns=max(0, now_ns - plan["fault_ago_s"] * 1_000_000_000),
        kind=plan["fault_kind"],
        robot_id=plan["robot"] if keys.is_valid_id(plan["robot"]) else "",
        detail=plan["fault_detail"],
    )
    return event.encode()


# --- the run ---------------------------------------------------------------------------------------


def wait_for(done: Callable[[], bool], what: str, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + WALL_LIMIT_S
    while not done():
        assert proc.poll() is None, f"the launcher exited ({proc.returncode}) while {what}"
        assert time.monotonic() < deadline, f"timed out {what}"
        time.sleep(0.05)


def stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(90)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_fuzzed_fleet_keeps_tracking_and_exits_cleanly(tmp_path: Path) -> None:
    scenario = tmp_path / "fuzz.toml"
    scenario.write_text(SCENARIO)
    run_dir = tmp_path / "run"
    out_path = tmp_path / "launcher.out"
    env = dict(os.environ, RERUN_ANALYTICS="0", RERUN_TELEMETRY_ENABLED="false")
    with out_path.open("wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "launch", str(scenario), "--run-dir",
             str(run_dir)],
            stdout=out, stderr=subprocess.STDOUT, env=env,
        )  # fmt: skip
    traffic = Traffic()
    tried: dict[str, int] = {}
    sent: dict[str, int] = {}
    try:
        wait_for(lambda: (run_dir / "run.json").exists(), "waiting for run.json", proc)
        hub = json.loads((run_dir / "run.json").read_text())["hub"]
        with open_session(BusConfig(connect=(hub,))) as session:
            sub = session.declare_subscriber(keys.everything(FLEET), traffic.on_sample)
            wait_for(lambda: traffic.tick >= START_S * RATE_HZ, "waiting for ticks", proc)

            # The state queryable of every agent answers (the restarted-coordinator contract).
            snapshots = query_agents(session, FLEET, timeout_s=10.0, robots=ROBOTS)
            assert set(snapshots) == set(ROBOTS)
            for rid, snap in snapshots.items():
                assert snap.reference is not None and snap.reference.robot_id == rid
                assert snap.path is not None and snap.roster is not None
                assert snap.reference.tick > START_S * RATE_HZ - OLD_TICKS

            def send(plan: dict[str, Any]) -> None:
                key = keys.faults(FLEET) if plan["kind"] == "fault" else plan["key"]
                payload = build(plan, traffic)
                tried[key] = tried.get(key, 0) + 1
                if rejectable(key, payload, traffic):
                    session.put(key, payload)
                    sent[key] = sent.get(key, 0) + 1

            tick_before = traffic.tick
            for plan in sweep_plans():
                send(plan)
                time.sleep(0.002)

            @settings(
                max_examples=150,
                deadline=None,
                database=None,
                phases=[Phase.generate],
                suppress_health_check=list(HealthCheck),
            )
            @given(data=st.data())
            def fuzz(data: st.DataObject) -> None:
                assert proc.poll() is None, "a child crashed: the launcher ended the run"
                for plan in data.draw(st.lists(plans, min_size=1, max_size=8), label="batch"):
                    send(plan)
                time.sleep(0.01)

            fuzz()
            fuzzed_until = traffic.tick
            wait_for(lambda: traffic.tick >= fuzzed_until + AFTER_S * RATE_HZ, "running on", proc)
            sub.undeclare()
        stop(proc)
    finally:
        stop(proc)
    output = out_path.read_text(errors="replace")
    print(f"fuzz: sent {sum(sent.values())} of {sum(tried.values())} candidates: {sent}")
    assert sum(sent.values()) >= 500, sent
    assert all(sent.get(k, 0) >= 10 for k in TARGETS), f"keys barely fuzzed: {sent}"
    assert fuzzed_until > tick_before, "the clock stood still while fuzzed"
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["exit_codes"] == dict.fromkeys(CHILDREN, 0), output
    assert proc.returncode == 0, output
    for name in CHILDREN:
        text = (run_dir / f"{name}.log").read_text(errors="replace")
        assert "Traceback" not in text and "crashed" not in text, name
    for rid in ROBOTS:  # the agents saw the garbage, logged it (rate-limited) and counted it
        text = (run_dir / f"robot_agent_{rid}.log").read_text(errors="replace")
        assert "dropped a bad message" in text and "so far" in text, rid
        final = re.search(r"dropped (\{.*?\}); odometry", text)
        assert final is not None, rid
        counts = ast.literal_eval(final.group(1))
        print(f"robot_agent_{rid} dropped {counts}")
        assert {"decode", "old_tick", "unknown_robot", "old_odometry"} <= set(counts), counts
    summary = re.search(r"garbage=(\d+) unknown_robot=(\d+) replayed=(\d+) faults=(\d+) "
                        r"bad_faults=(\d+)", (run_dir / "mocap_sim.log").read_text())  # fmt: skip
    assert summary is not None
    garbage, unknown, replayed, applied, bad = map(int, summary.groups())
    print(f"mocap_sim dropped garbage={garbage} unknown_robot={unknown} replayed={replayed} "
          f"bad_faults={bad}; applied faults={applied}")  # fmt: skip
    assert garbage > 0 and unknown > 0 and replayed > 0 and bad > 0 and applied == 0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    for rid in ROBOTS:
        robot = metrics["robots"][rid]
        assert robot["pos_err_max_m"] < 0.05, (rid, robot)
    assert [metrics["robots"][r]["final_role"] for r in ROBOTS] == ["leader", "follower"]
    assert metrics["deadline_misses"] == 0  # nothing held up the lockstep clock
    # Nothing made an agent stop tracking: no stale input, no estop, until the final stop.
    statuses = [text.split() for _, entity, text in read_recording(run_dir / "recording.rrd")
                .text_events() if entity == "events/status"]  # fmt: skip
    for rid in ROBOTS:
        assert [st for r, st in statuses if r == rid] == ["tracking", "stopped"], statuses
