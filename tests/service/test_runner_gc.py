"""The runner freezes what building the service made, before it starts (a full collection then
walks only the loop's objects), and thaws it again when the service ends (run in-process, a test's
objects are collected as ever)."""

from __future__ import annotations

import gc
from pathlib import Path

from services.common.runner import ServiceArgs, common_parser, run_service
from services.common.zenoh_config import endpoint, free_ports
from services.telemetry import Telemetry

SCENARIO = Path(__file__).resolve().parents[2] / "deploy" / "scenarios" / "tb3_conga.toml"


class _Probe:
    def __init__(self) -> None:
        self.frozen_in_loop: list[int] = []
        self.before_build = gc.get_freeze_count()
        self.made_when_built = [object() for _ in range(1000)]  # objects to freeze

    def start(self) -> None:
        self.frozen_at_start = gc.get_freeze_count()

    def step(self, timeout_s: float) -> bool:
        self.frozen_in_loop.append(gc.get_freeze_count())
        return len(self.frozen_in_loop) < 3

    def close(self) -> None:
        pass


def test_start_up_is_frozen_for_the_loop_and_thawed_after(tmp_path: Path) -> None:
    probe = _Probe()

    def factory(args: ServiceArgs, session: object, telemetry: Telemetry) -> _Probe:
        return probe

    (port,) = free_ports(1)
    argv = [str(SCENARIO), "--no-rrd", "--run-dir", str(tmp_path), "--listen", endpoint(port)]
    parser = common_parser("probe", "a probe service")
    assert run_service("probe", parser, factory, argv) == 0
    assert probe.before_build == 0
    assert probe.frozen_at_start > 1000  # the imports' objects and the service's, before start()
    assert probe.frozen_in_loop == [probe.frozen_at_start] * 3
    assert gc.get_freeze_count() == 0
