"""A census of the bus: how many publications of each kind a run carried (``conga launch
--census``), so the messages per frame can be checked on a running fleet.

The launcher's hub session subscribes to every key of the fleet and counts each sample by its
kind (:func:`conga.keys.kind_of`); the callback only counts. What counts is the running fleet:
from the first frame to the last one (the start-up zero commands before it and the watchdogs'
stops after the clock ended are not the fleet's steady traffic). At the end the census goes into
``run.json``: the counts, the frames seen, and the per-frame publications (frames, references,
commands, odometry: at most 2N + 2 per frame) against the low-rate ones.
"""

from __future__ import annotations

import threading
from collections import Counter
from typing import Any

import zenoh

from conga import keys


class BusCensus:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[str] = Counter()
        self._at_first: Counter[str] | None = None  # the counts when the first frame came
        self._at_last: Counter[str] = Counter()  # ... and when the last one came

    def on_sample(self, sample: zenoh.Sample) -> None:
        kind = keys.kind_of(str(sample.key_expr)) or "other"
        with self._lock:
            if kind == "frames" and self._at_first is None:
                self._at_first = Counter(self._counts)
            self._counts[kind] += 1
            if kind == "frames":
                self._at_last = Counter(self._counts)

    def to_json(self, robots: int) -> dict[str, Any]:
        with self._lock:
            counts = dict(self._at_last - (self._at_first or Counter()))
        frames = counts.get("frames", 0)
        per_frame = sum(n for kind, n in counts.items() if kind in keys.PER_FRAME_KINDS)
        return {
            "counts": counts,
            "frames": frames,
            "robots": robots,
            "per_frame_publications": per_frame / frames if frames else None,
            "per_frame_limit": 2 * robots + 2,
        }
