"""``conga-coordinator``: the shared path, the roster and every robot's reference, over Zenoh."""

from __future__ import annotations

from collections.abc import Sequence

from services.common.runner import common_parser, run_service
from services.coordinator.loop import build

PROCESS = "coordinator"


def main(argv: Sequence[str] | None = None) -> int:
    parser = common_parser(
        "conga-coordinator",
        "Project measured poses on the shared path, propagate references, apply teleop.",
    )
    return run_service(PROCESS, parser, build, argv)
