"""Summaries of py-spy profiles (``--format raw``: one ``frame;frame;...;leaf count`` per line).

Each sample is put in one category by its innermost frame outside numpy/scipy (time spent in
numpy counts for the code that called it). Samples whose innermost frame is a wait (a Condition,
an Event, a sleep, or a thread in native code with no Python frame) are idle, not work. The
process's CPU% from /proc is the authority on how busy it is; the profile says on what.
"""

from __future__ import annotations

import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

_FRAME = re.compile(r"^(?P<func>.*) \((?P<file>[^():]*)(?::\d+)?\)$")
_PASS_THROUGH = ("numpy/", "scipy/", "<__array_function__", "<frozen")
# (category, substrings of "function (file)"), first match wins.
CATEGORIES: tuple[tuple[str, tuple[str, ...]], ...] = (
    # A thread whose innermost Python frame is Thread.run is in native code (zenoh's handler
    # threads block there on a channel); py-spy cannot tell blocked from busy, so it is not work.
    (
        "idle",
        (
            "Condition.wait",
            "Event.wait",
            "sleep",
            "select",
            "Thread.join",
            "Thread.run (",
            "SimpleQueue.get",
            "Inbox.pump (",
        ),
    ),
    ("telemetry (rerun)", ("services/telemetry/", "rerun")),
    (
        "physics (pybullet)",
        ("simulation/world.py", "simulation/turtlebot3.py", "simulation/laikago.py", "pybullet"),
    ),
    ("msgpack codec", ("conga/messages.py", "msgpack", "msgspec")),
    ("zenoh put", ("_put ", ".put ", "put (", "send (", "_publish", "Driver.send")),
    (
        "callback hand-off",
        ("common/mailbox.py", "common/receive.py", "common/inbox.py", "threading.py"),
    ),
    ("logging", ("logging/",)),
    (
        "conga maths",
        (
            "conga/path.py",
            "conga/propagation.py",
            "conga/control.py",
            "conga/pose_filter.py",
            "conga/replan.py",
            "conga/geometry.py",
            "conga/kinematics.py",
            "conga/coordinator/",
            "conga/agent/",
            "simulation/noise.py",
            "simulation/firmware.py",
        ),
    ),
)
OTHER = "service logic"


@dataclass(frozen=True, kw_only=True)
class ProfileSummary:
    process: str
    samples: int
    active: int
    busy_pct: float
    """Active samples over the samples a fully busy single thread would give (100 % = one core)."""
    categories: dict[str, float]
    """Share of the active samples per category, in %, largest first."""
    top_leaves: list[tuple[str, float]]


def _frames(stack: str) -> list[str]:
    return [f for f in stack.split(";") if f]


def _effective_leaf(frames: list[str]) -> str:
    for frame in reversed(frames):
        if not any(p in frame for p in _PASS_THROUGH):
            return frame
    return frames[-1] if frames else "?"


def categorize(frame: str) -> str:
    for name, needles in CATEGORIES:
        if any(n in frame for n in needles):
            return name
    return OTHER


def summarize(path: Path, *, process: str, rate_hz: float, duration_s: float) -> ProfileSummary:
    cats: Counter[str] = Counter()
    leaves: Counter[str] = Counter()
    total = 0
    for line in path.read_text(errors="replace").splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        n = int(count)
        total += n
        leaf = _effective_leaf(_frames(stack))
        cat = categorize(leaf)
        cats[cat] += n
        if cat != "idle":
            m = _FRAME.match(leaf)
            leaves[m.group("func") if m else leaf] += n
    active = total - cats.pop("idle", 0)
    share = {k: 100.0 * v / active for k, v in cats.most_common()} if active else {}
    top = [(k, 100.0 * v / active) for k, v in leaves.most_common(3)] if active else []
    return ProfileSummary(
        process=process,
        samples=total,
        active=active,
        busy_pct=100.0 * active / (rate_hz * duration_s),
        categories=share,
        top_leaves=top,
    )
