"""The launcher's check of a site without ground truth: every robot seen, in line order.

On a real site (or the simulator standing in for one) the line starts where the robots are
measured (:func:`conga.startup.path_from_poses`), so before it trusts the run the launcher
watches the frames: a robot not seen within ``see_timeout_s`` of the first frame, or robots not
in line order, end the launch with a message saying which robot and what to do.
"""

from __future__ import annotations

import threading
import time

import zenoh

from conga.geometry import Pose2D
from conga.messages import DecodeError, Frame
from conga.scenario import Scenario
from conga.startup import path_from_poses
from conga.tomlcheck import ScenarioError

FIRST_FRAME_S = 30.0
"""How long the localisation may take to send its first frame."""


class SiteCheck:
    def __init__(self, scenario: Scenario) -> None:
        self._scenario = scenario
        self._lock = threading.Lock()
        self._poses: dict[str, Pose2D] = {}
        self._first_s: float | None = None
        self.verdict: str | None = None
        """None while undecided; "" when the site is fine; else why the launch is refused."""

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            frame = Frame.decode(sample.payload.to_bytes())
        except DecodeError:
            return
        with self._lock:
            if self._first_s is None:
                self._first_s = time.monotonic()
            for body in frame.bodies:
                if body.valid and body.robot_id in self._scenario.robot_ids:
                    self._poses.setdefault(
                        body.robot_id, Pose2D(body.x_m, body.y_m, body.theta_rad)
                    )

    def decide(self, started_s: float) -> str | None:
        """The verdict so far (call it while waiting; None: not decided yet)."""
        if self.verdict is not None:
            return self.verdict
        sc = self._scenario
        now = time.monotonic()
        with self._lock:
            seen, first = dict(self._poses), self._first_s
        if first is None:
            if now - started_s > FIRST_FRAME_S:
                self.verdict = (
                    f"no localisation frame in {FIRST_FRAME_S:.0f} s: check the motion-capture "
                    "system and [localisation] (see localisation.log)"
                )
            return self.verdict
        missing = [rid for rid in sc.robot_ids if rid not in seen]
        if missing:
            if now - first > sc.localisation.see_timeout_s:
                names = ", ".join(f"{r} (body {sc.localisation.body_of(r)!r})" for r in missing)
                self.verdict = (
                    f"robots not seen by the localisation for {sc.localisation.see_timeout_s:.1f} "
                    f"s: {names}; check the bodies are tracked and named as [localisation] bodies "
                    "says"
                )
            return self.verdict
        try:
            path_from_poses(sc, seen)
        except ScenarioError as exc:
            self.verdict = str(exc)
            return self.verdict
        self.verdict = ""
        return self.verdict
