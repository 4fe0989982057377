"""Fuzz a running fleet: random and mutated messages on every subscribed key, nothing may give.

A real 2-robot lockstep fleet (``python -m services.cli launch``) runs a long scenario; once it is
past the report's convergence window this test joins the launcher's Zenoh hub with its own session,
records the genuine traffic, and lets hypothesis send garbage to every key some service
subscribes to (Frames, References, VelocityCommands, Odometry, TeleopCommands, PathMessages,
Rosters, AgentStatus, CoordinatorStatus, FaultEvents): random bytes, truncated, bit-flipped and
deeply nested payloads, other schemas, NaN / inf and physically absurd fields, missing and extra
fields, wrong types, unknown and wrong robots (in the message and inside a frame's bodies), another
frame source, replays and counters gone back, counters and stamps far ahead (the issue's forged
frame 10^7 ahead), oversized payloads, and fault events no simulator may act on. Every candidate
is one a correct service must reject (:func:`rejectable` checks that before sending), so the bars
of a clean run still hold afterwards: every child exits 0 on SIGTERM, no lockstep frame waited for
a command, and the tracking error stays normal.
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
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from conga import keys
from conga.coordinator.teleop import MAX_LEAD_NS
from conga.messages import (
    MAX_MESSAGE_BYTES,
    AgentStatus,
    CoordinatorStatus,
    DecodeError,
    FaultEvent,
    Frame,
    Message,
    Odometry,
    PathMessage,
    References,
    Roster,
    TeleopCommand,
    TeleopKind,
    VelocityCommand,
    decode_any,
)
from services.common.agent_query import query_agents
from services.common.receive import SMALL_MESSAGE_BYTES
from services.common.zenoh_config import BusConfig, open_session
from services.mocap_sim import fault_events
from services.robot_agent.service import ROSTER_BYTES
from services.telemetry import read_recording

pytestmark = pytest.mark.integration

FLEET = keys.DEFAULT_FLEET
ROBOTS = ("a", "b")
STRANGER = "zz"
RATE_HZ = 120.0
DT_NS = round(1e9 / RATE_HZ)
CHILDREN = {"coordinator", "mocap_sim", "teleop", *(f"robot_agent_{r}" for r in ROBOTS)}
START_S = 2.5  # past the report's 2 s convergence window, so the fuzzed time is measured
AFTER_S = 2.0  # sim time the fleet runs on after the fuzz, so late effects show in the errors
OLD = 10  # a counter this far below the newest genuine one is a replay to every receiver
FAR = 10**6  # ... this far above it (or a stamp FAR_NS after), implausible to every receiver
FAR_NS = 1000 * 1_000_000_000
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


_PER_ROBOT_KEYS = (keys.odom, keys.command, keys.agent_status)
_FLEET_KEYS: dict[str, type[Message]] = {
    keys.frames(FLEET): Frame,
    keys.references(FLEET): References,
    keys.coordinator_status(FLEET): CoordinatorStatus,
    keys.teleop(FLEET): TeleopCommand,
    keys.path(FLEET): PathMessage,
    keys.roster(FLEET): Roster,
    keys.faults(FLEET): FaultEvent,
}
TARGETS: list[str] = [
    *(key for make in _PER_ROBOT_KEYS for key in _per_robot(make)),
    *_FLEET_KEYS,
]
"""Every key a service of the fleet subscribes to (and the same keys of a robot nobody knows)."""


def _robot_of(key: str) -> str | None:
    try:
        return keys.robot_from_key(key)
    except ValueError:
        return None


def _expected_type(key: str) -> type[Message]:
    if key in _FLEET_KEYS:
        return _FLEET_KEYS[key]
    robot = _robot_of(key)
    assert robot is not None, key
    per_robot: dict[str, type[Message]] = {
        keys.odom(FLEET, robot): Odometry,
        keys.command(FLEET, robot): VelocityCommand,
        keys.agent_status(FLEET, robot): AgentStatus,
    }
    return per_robot[key]


def size_limit(key: str) -> int:
    """The largest payload the key's subscribers decode (the per-frame kinds: a small one)."""
    if key == keys.path(FLEET) or key in _per_robot(keys.agent_status):
        return MAX_MESSAGE_BYTES
    if key == keys.roster(FLEET):
        return ROSTER_BYTES
    return SMALL_MESSAGE_BYTES


Counter = tuple[int, ...]


def order_of(msg: Message) -> tuple[Hashable, Counter, int] | None:
    """How the receivers order ``msg``: (its stream, its counter, its stamp); None: no order."""
    if isinstance(msg, Frame):
        return (msg.source, msg.epoch), (msg.frame,), msg.stamp_ns
    if isinstance(msg, PathMessage):
        return msg.epoch, (msg.path_id, msg.seq), msg.stamp_ns
    if isinstance(msg, References | Roster | CoordinatorStatus):
        return msg.epoch, (msg.seq,), msg.stamp_ns
    if isinstance(msg, VelocityCommand | Odometry | AgentStatus):
        return (msg.robot_id, msg.epoch), (msg.seq,), msg.stamp_ns
    if isinstance(msg, TeleopCommand):
        return msg.source, (msg.seq,), 0
    return None


@dataclass
class Newest:
    counter: Counter
    stamp_ns: int


class Traffic:
    """The fleet's genuine messages as this test's session saw them (remote ones only, so never
    our own), the newest of each stream, and the clock (the newest frame)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.frame = -1
        self.now_ns = 0
        self._seen: dict[str, deque[tuple[bytes, Message]]] = {}
        self._newest: dict[tuple[str, Hashable], Newest] = {}

    def on_sample(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        key = str(sample.key_expr)
        try:
            msg = decode_any(payload)
        except DecodeError:
            return
        order = order_of(msg)
        with self._lock:
            if isinstance(msg, Frame) and key == keys.frames(FLEET):
                self.frame = max(self.frame, msg.frame)
                self.now_ns = max(self.now_ns, msg.stamp_ns)
            if order is not None:
                stream, counter, stamp_ns = order
                seen = self._newest.get((key, stream))
                if seen is None:
                    self._newest[key, stream] = Newest(counter, stamp_ns)
                else:
                    seen.counter = max(seen.counter, counter)
                    seen.stamp_ns = max(seen.stamp_ns, stamp_ns)
            ring = self._seen.setdefault(key, deque(maxlen=400))
            if not ring or msg.seq % 10 == 0:  # keep a sparse history, so some of it is old
                ring.append((payload, msg))

    def genuine(self, key: str) -> list[tuple[bytes, Message]]:
        with self._lock:
            return list(self._seen.get(key, ()))

    def newest(self, key: str, stream: Hashable) -> Newest | None:
        with self._lock:
            seen = self._newest.get((key, stream))
            return None if seen is None else Newest(seen.counter, seen.stamp_ns)


def rejectable(key: str, payload: bytes, traffic: Traffic) -> bool:
    """Whether every correct subscriber of ``key`` must drop ``payload`` (so it may be sent).

    Undecodable as the key's type, or bigger than its subscribers take: yes. Decodable: only if
    it is about a robot nobody knows or not the key's robot, an exact copy of a genuine message,
    a fault event no simulator acts on, or, in its stream's order (per source / epoch), well
    behind the newest genuine message (a replay) or implausibly far ahead of it; a frame of
    another source, while the real one runs. A well-formed message a receiver would take as the
    next one is a command the fleet must obey, so it is never sent (nor any emergency stop: it is
    always taken). Path and roster are stored newest first without an ahead bound, so only their
    old ones go.
    """
    limit = size_limit(key)
    if len(payload) > limit:
        return True
    try:
        msg = _expected_type(key).decode(payload, max_bytes=limit)
    except DecodeError:
        return True
    if any(payload == p for p, _ in traffic.genuine(key)):
        return True  # an exact replay
    if isinstance(msg, FaultEvent):
        try:
            fault = fault_events.parse(msg, ROBOTS)
        except fault_events.FaultEventError:
            return True
        return fault is None or fault.until_s < traffic.now_ns / 1e9 - 1.0
    robot = getattr(msg, "robot_id", None)
    if robot is not None and (robot != _robot_of(key) or robot not in ROBOTS):
        return True
    order = order_of(msg)
    assert order is not None, msg
    stream, counter, stamp_ns = order
    newest = traffic.newest(key, stream)
    if isinstance(msg, TeleopCommand):
        if msg.kind is TeleopKind.ESTOP:
            return False
        if msg.stamp_ns > traffic.now_ns + MAX_LEAD_NS + FAR_NS:
            return True  # the coordinator drops it unseen; agents only act on estop / release
        return newest is not None and counter <= newest.counter
    if newest is None:
        return isinstance(msg, Frame)
    behind = all(c <= n for c, n in zip(counter[:-1], newest.counter[:-1], strict=True))
    if behind and counter[-1] <= newest.counter[-1] - OLD:
        return True
    if isinstance(msg, PathMessage | Roster):
        return False
    return counter[-1] >= newest.counter[-1] + FAR or stamp_ns >= newest.stamp_ns + FAR_NS


# --- strategies ------------------------------------------------------------------------------------
# Hypothesis draws a plan of plain values, the same shape every time (it insists that generation
# does not depend on outside state); build() then applies the plan to the traffic seen so far.

MUTATIONS = (
    "nan", "absurd", "wrong_type", "missing", "extra", "robot", "old", "ahead", "version", "tag",
    "truncate",
)  # fmt: skip
KINDS = (
    "bytes", "mutated", "mutated", "mutated", "replay", "other", "oversized", "flip", "nested",
    "fault",
)  # fmt: skip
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
_COUNTERS = ("frame", "seq")
_STAMPS = ("stamp_ns", "sent_ns", "frame_sent_ns")

plans = st.fixed_dictionaries(
    {
        "key": st.sampled_from(TARGETS),
        "kind": st.sampled_from(KINDS),
        "pick": _INDEX,
        "how": st.sampled_from(MUTATIONS),
        "field": _INDEX,
        "bad": st.sampled_from([math.nan, math.inf, -math.inf]),
        "huge": st.sampled_from([1e300, -1e300, 2.0e4, -1.0e9, 30.0, 7.0]),
        # (msgpack packs ints of at most 64 bits: larger ones could not be sent at all)
        "junk": st.one_of(
            st.text(max_size=5),
            st.lists(st.integers(-(2**63), 2**64 - 1), max_size=3),
            st.none(),
        ),
        "extra": st.text(min_size=1, max_size=8),
        "robot": st.sampled_from([STRANGER, "ghost-7", "", "a/b", "*", *ROBOTS]),
        "back": st.integers(min_value=OLD, max_value=10_000),
        "jump": st.integers(min_value=FAR, max_value=10**9),
        "version": st.sampled_from([0, 1, 3, "2", None]),
        "tag": st.sampled_from(["pose", "tick", "reference", "frame", "roster", "nope", 7]),
        "cut": _INDEX,
        "flip": st.integers(min_value=1, max_value=255),
        "bytes": st.binary(max_size=300),
        "pad": st.integers(min_value=1, max_value=4096),
        "depth": st.integers(min_value=50, max_value=20_000),
        "fault_kind": st.sampled_from(["mocap_dropout", "mocap_delay", "kill_agent", "nonsense"]),
        "fault_detail": st.sampled_from(FAULT_DETAILS),
        "fault_ago_s": st.integers(min_value=2, max_value=30),
    }
)


def _shift(body: dict[Any, Any], steps: int) -> None:
    """Move every counter by ``steps`` and every stamp by as many frame periods (not below 0)."""
    for name in _COUNTERS:
        if isinstance(body.get(name), int):
            body[name] = max(0, body[name] + steps)
    for name in _STAMPS:
        if isinstance(body.get(name), int):
            body[name] = max(0, body[name] + steps * DT_NS)


def _mutate(payload: bytes, plan: dict[str, Any]) -> bytes:
    body: dict[Any, Any] = msgpack.unpackb(payload, raw=False)
    fields = sorted(k for k in body if k not in ("v", "t"))
    how = plan["how"]
    if how in ("nan", "absurd"):
        floats = [k for k in fields if isinstance(body[k], float)] or fields
        body[floats[plan["field"] % len(floats)]] = plan["bad" if how == "nan" else "huge"]
    elif how == "wrong_type":
        body[fields[plan["field"] % len(fields)]] = plan["junk"]
    elif how == "missing":
        del body[fields[plan["field"] % len(fields)]]
    elif how == "extra":
        body["x_" + plan["extra"]] = 1
    elif how == "robot":  # a stranger or the other robot: as the sender, and inside the line
        for name in ("robot_id", "source"):
            if name in body:
                body[name] = plan["robot"]
        for name in ("bodies", "refs"):  # array-like entries: the robot id comes first
            if body.get(name):
                body[name][0][0] = plan["robot"]
    elif how == "old":
        _shift(body, -plan["back"])
    elif how == "ahead":
        _shift(body, plan["jump"])
    elif how == "version":
        body["v"] = plan["version"]
    elif how == "tag":
        body["t"] = plan["tag"]
    data: bytes = msgpack.packb(body, use_bin_type=True)
    if how == "truncate":
        data = data[: plan["cut"] % len(data)]
    return data


def _nested(payload: bytes, plan: dict[str, Any]) -> bytes:
    """A message whose one field (or the whole payload) is ``depth`` arrays deep."""
    deep = b"\x91" * plan["depth"] + b"\xc0"
    if plan["pick"] % 2:
        return deep
    body: dict[Any, Any] = msgpack.unpackb(payload, raw=False)
    fields = sorted(k for k in body if k not in ("v", "t"))
    marker = "\x00deep\x00"
    body[fields[plan["field"] % len(fields)]] = marker
    packed = msgpack.packb(marker, use_bin_type=True)
    return bytes(msgpack.packb(body, use_bin_type=True).replace(packed, deep, 1))


def sweep_plans() -> list[dict[str, Any]]:
    """One plan of every kind (and every mutation) for every key: each key gets each class."""
    base = {
        "pick": 0, "field": 1, "bad": math.nan, "huge": 1e300, "junk": "x", "extra": "k",
        "robot": STRANGER, "back": 50, "jump": 10**7, "version": 3, "tag": "nope", "cut": 7,
        "flip": 0x40, "bytes": b"\xc1garbage", "pad": 1, "depth": 5000,
        "fault_kind": "mocap_dropout", "fault_detail": FAULT_DETAILS[2], "fault_ago_s": 5,
        "how": "nan",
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
    genuine = traffic.genuine(base.get(key, key)) or traffic.genuine(keys.frames(FLEET))
    if kind == "bytes" or not genuine:
        return bytes(plan["bytes"])
    payload, _ = genuine[plan["pick"] % len(genuine)]
    if kind == "mutated":
        return _mutate(payload, plan)
    if kind == "replay":
        return payload
    if kind == "other":  # another schema, e.g. a Frame on a command key
        others = [g for k in TARGETS for g in traffic.genuine(k)[:3]]
        return others[plan["field"] % len(others)][0]
    if kind == "oversized":  # beyond the per-frame kinds' limit, or beyond any message's
        size = (SMALL_MESSAGE_BYTES if plan["pick"] % 2 else MAX_MESSAGE_BYTES) + plan["pad"]
        return bytes(msgpack.packb({"v": 2, "t": "frame", "pad": "x" * size}, use_bin_type=True))
    if kind == "flip":
        i = plan["cut"] % len(payload)
        return payload[:i] + bytes([payload[i] ^ plan["flip"]]) + payload[i + 1 :]
    if kind == "nested":
        return _nested(payload, plan)
    # "fault": a well-formed FaultEvent no simulator may act on
    event = FaultEvent(
        seq=plan["pick"],
        stamp_ns=max(0, traffic.now_ns - plan["fault_ago_s"] * 1_000_000_000),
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
            sub = session.declare_subscriber(
                keys.everything(FLEET), traffic.on_sample, allowed_origin=zenoh.Locality.REMOTE
            )
            wait_for(lambda: traffic.frame >= START_S * RATE_HZ, "waiting for frames", proc)

            # The state queryable of every agent answers (the restarted-coordinator contract).
            snapshots = query_agents(session, FLEET, timeout_s=10.0, robots=ROBOTS)
            assert set(snapshots) == set(ROBOTS)
            for rid, snap in snapshots.items():
                assert snap.references is not None and snap.references.of(rid) is not None
                assert snap.path is not None and snap.roster is not None
                assert snap.references.frame > START_S * RATE_HZ - OLD
                assert snap.status.robot_id == rid

            def send(plan: dict[str, Any]) -> None:
                key = keys.faults(FLEET) if plan["kind"] == "fault" else plan["key"]
                payload = build(plan, traffic)
                tried[key] = tried.get(key, 0) + 1
                if rejectable(key, payload, traffic):
                    session.put(key, payload)
                    sent[key] = sent.get(key, 0) + 1

            frame_before = traffic.frame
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
            fuzzed_until = traffic.frame
            wait_for(lambda: traffic.frame >= fuzzed_until + AFTER_S * RATE_HZ, "running on", proc)
            sub.undeclare()
        stop(proc)
    finally:
        stop(proc)
    output = out_path.read_text(errors="replace")
    print(f"fuzz: sent {sum(sent.values())} of {sum(tried.values())} candidates: {sent}")
    assert sum(sent.values()) >= 500, sent
    assert all(sent.get(k, 0) >= 10 for k in TARGETS), f"keys barely fuzzed: {sent}"
    assert fuzzed_until > frame_before, "the clock stood still while fuzzed"
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["exit_codes"] == dict.fromkeys(CHILDREN, 0), output
    assert proc.returncode == 0, output
    for name in CHILDREN:
        text = (run_dir / f"{name}.log").read_text(errors="replace")
        assert "Traceback" not in text and "crashed" not in text, name
    text = (run_dir / "coordinator.log").read_text(errors="replace")  # (each reason logged once)
    assert "dropped a bad message" in text
    frame_drops = set(re.findall(r"dropped frame \d+ of \S+: (\w+)", text))
    assert {"old", "ahead", "other_epoch"} <= frame_drops, frame_drops
    teleop_drops = set(re.findall(r"dropped a teleop command \(.*?\): (\w+)", text))
    assert {"old_teleop", "teleop_ahead"} <= teleop_drops, teleop_drops
    for rid in ROBOTS:  # the agents saw the garbage, logged it (rate-limited) and counted it
        text = (run_dir / f"robot_agent_{rid}.log").read_text(errors="replace")
        assert "dropped a bad message" in text and "so far" in text, rid
        final = re.search(r"dropped (\{.*?\}); watchdog stops (\d+)", text)
        assert final is not None, rid
        counts = ast.literal_eval(final.group(1))
        # (the wall-clock watchdog may stop a robot when this busy machine stalls the fleet for
        # 0.25 s: that is a timing, not asserted; the frame-clock statuses below are)
        print(f"robot_agent_{rid} dropped {counts}; watchdog stops {final.group(2)}")
        assert {
            "decode",  # garbage of every kind
            "frame_old", "frame_ahead", "frame_other_epoch",  # replayed, forged, another source
            "references_old", "references_ahead",
            "odometry_old", "odometry_ahead", "key_mismatch",  # (another robot's on our key)
            "old_message",  # a path or roster replayed
        } <= set(counts), counts  # fmt: skip
    text = (run_dir / "teleop.log").read_text(errors="replace")
    final = re.search(r"teleop closed; dropped (\{.*?\})", text)
    assert final is not None
    counts = ast.literal_eval(final.group(1))
    print(f"teleop dropped {counts}")
    assert {"decode", "status_old", "status_ahead"} <= set(counts), counts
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
    # Nothing made an agent stop tracking: no stale input on the frame clock, no estop, from its
    # first tracking command (frame 0 or 1: it may answer frame 0 before its references came)
    # until the final stop. A watchdog stop in between is no event ("tracking" is logged again
    # after it) and one at the end is the clock stopping first: both are the machine's timing.
    statuses = [text.split() for _, entity, text in read_recording(run_dir / "recording.rrd")
                .text_events() if entity == "events/status"]  # fmt: skip
    for rid in ROBOTS:
        mine = [st for r, st in statuses if r == rid]
        assert "tracking" in mine and set(mine[: mine.index("tracking")]) <= {"stale_reference"}
        mine = mine[mine.index("tracking") :]
        assert [st for i, st in enumerate(mine) if i == 0 or mine[i - 1] != st] == [
            "tracking",
            "stopped",
        ], statuses
