"""The multi-host test's eyes on the bus: a client with the site's ``observer`` identity (it may
hear every key of the fleet and say nothing), run inside the base station's namespace:

    python bus_observer.py ZENOH_CONFIG FLEET OUT.json

Counts what it hears per kind (the positive control: it does hear the fleet) and every forged
message carrying an attack mark of :mod:`bus_attacker` (there must be none), and keeps (frame
stamp, frame wall time) pairs, which place wall times on the fleet's clock. Only the kinds a
forgery could hide in are decoded (CPU is scarce on a shared machine); ``last_frame_wall_s`` says
how far it got (a starved observer lags behind the bus). Writes OUT.json every 0.25 s and once
more on SIGTERM.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
from bus_attacker import MARK_OMEGA, MARK_SOURCE, MARK_SPACING, MARK_X, VICTIM

from conga import keys
from conga.messages import (
    DecodeError,
    Frame,
    References,
    Roster,
    TeleopCommand,
    VelocityCommand,
    decode_any,
)

_DECODED = frozenset({"frames", "references", "roster", "teleop", "other"})


class Observer:
    def __init__(self, fleet: str) -> None:
        self.lock = threading.Lock()
        self.counts: dict[str, int] = {}
        self.marks: list[dict[str, Any]] = []
        self.frames: list[tuple[int, int]] = []
        self.last_frame_wall_ns = 0
        self._kinds: dict[str, str] = {}
        self._victim_command = keys.command(fleet, VICTIM)
        self._last_pair_s = 0.0

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        kind = self._kinds.get(key)
        if kind is None:
            kind = self._kinds[key] = keys.kind_of(key) or "other"
        msg = None
        if kind in _DECODED or key == self._victim_command:
            with contextlib.suppress(DecodeError):
                msg = decode_any(sample.payload.to_bytes())
        with self.lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1
            mark = _mark(msg)
            if mark is not None:
                self.marks.append({"wall_s": time.time(), "key": key, "mark": mark})
            if isinstance(msg, Frame) and mark is None:
                self.last_frame_wall_ns = max(self.last_frame_wall_ns, msg.wall_ns)
                if msg.wall_ns * 1e-9 - self._last_pair_s >= 0.25:
                    self._last_pair_s = msg.wall_ns * 1e-9
                    self.frames.append((msg.stamp_ns, msg.wall_ns))

    def dump(self, path: Path) -> None:
        with self.lock:
            data = {
                "counts": dict(self.counts),
                "marks": list(self.marks),
                "frames": list(self.frames),
                "last_frame_wall_s": self.last_frame_wall_ns * 1e-9,
            }
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data))
        os.replace(tmp, path)


def _mark(msg: object) -> str | None:
    if isinstance(msg, References) and any(r.x_m == MARK_X for r in msg.refs):
        return "references"
    if isinstance(msg, VelocityCommand) and msg.omega_radps == MARK_OMEGA:
        return "cmd_vel"
    if isinstance(msg, Roster) and msg.spacing_m == MARK_SPACING:
        return "roster"
    if isinstance(msg, TeleopCommand) and msg.source == MARK_SOURCE:
        return "teleop"
    if isinstance(msg, Frame) and msg.source == MARK_SOURCE:
        return "frames"
    return None


def main() -> int:
    config, fleet, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    obs = Observer(fleet)
    with zenoh.open(zenoh.Config.from_file(config)) as session:
        session.declare_subscriber(keys.everything(fleet), obs.on_sample)
        while not stop.wait(0.25):
            obs.dump(out)
    obs.dump(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
