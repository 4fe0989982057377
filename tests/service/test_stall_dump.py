"""A loop that stops coming round leaves every thread's stack in the log (faulthandler's C
watchdog, re-armed by the loop); a stop signal takes that watchdog over for its longer deadline."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from services.common import stall_dump
from services.common.stall_dump import STALL_DUMP_S, StallDump

REPO = Path(__file__).resolve().parents[2]
SCENARIO = REPO / "deploy" / "scenarios" / "tb3_conga.toml"

PROBE = textwrap.dedent(
    """
    import sys, time
    from services.common.runner import common_parser, run_service
    from services.common.zenoh_config import endpoint, free_ports

    class Probe:
        steps = 0
        def start(self): pass
        def close(self): pass
        def step(self, timeout_s):
            Probe.steps += 1
            if Probe.steps == 3:
                stuck_in_a_step()
            return Probe.steps < 5

    def stuck_in_a_step():
        time.sleep(float(sys.argv[2]))

    (port,) = free_ports(1)
    argv = [sys.argv[1], "--no-rrd", "--run-dir", sys.argv[3], "--listen", endpoint(port)]
    code = run_service("probe", common_parser("probe", "probe"), lambda a, s, t: Probe(), argv)
    print("steps", Probe.steps, "code", code)
    """
)


def _run_probe(tmp_path: Path, stuck_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", PROBE, str(SCENARIO), str(stuck_s), str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def test_a_loop_stuck_in_a_step_leaves_its_stack_in_the_log_and_goes_on(tmp_path: Path) -> None:
    done = _run_probe(tmp_path, STALL_DUMP_S + 1.5)
    assert done.returncode == 0, done.stderr
    assert "steps 5 code 0" in done.stdout  # the loop went on after the stall
    err = done.stderr
    header = f"Timeout (0:00:0{STALL_DUMP_S:.0f})!"
    assert err.count(header) == 1, err  # one dump per stall
    dump = err[err.index(header) :]
    assert "in stuck_in_a_step" in dump and "in step" in dump and "in run_service" in dump, dump


class _Recorder:
    def __init__(self) -> None:
        self.calls: list[tuple[str, float | None]] = []

    def later(self, seconds: float, exit: bool = False, **_: object) -> None:
        assert exit is False  # a dump, never an exit
        self.calls.append(("arm", seconds))

    def cancel(self) -> None:
        self.calls.append(("cancel", None))


@pytest.fixture
def recorder(monkeypatch: pytest.MonkeyPatch) -> tuple[_Recorder, list[float]]:
    rec, now = _Recorder(), [100.0]
    monkeypatch.setattr(stall_dump.faulthandler, "dump_traceback_later", rec.later)
    monkeypatch.setattr(stall_dump.faulthandler, "cancel_dump_traceback_later", rec.cancel)
    monkeypatch.setattr(stall_dump.time, "monotonic", lambda: now[0])
    return rec, now


def test_the_deadline_is_pushed_out_at_most_twice_per_deadline(
    recorder: tuple[_Recorder, list[float]],
) -> None:
    rec, now = recorder
    s = StallDump(2.0)
    for _ in range(8):  # a loop coming round every 0.125 s (exact in binary) for 1 s
        s.tick()
        now[0] += 0.125
    assert rec.calls == [("arm", 2.0)]  # armed once; the next at 1 s (half the deadline)
    s.tick()
    assert rec.calls == [("arm", 2.0), ("arm", 2.0)]
    s.close()
    assert rec.calls[-1] == ("cancel", None)


def test_a_stop_signal_takes_the_watchdog_over_and_keeps_its_deadline(
    recorder: tuple[_Recorder, list[float]],
) -> None:
    rec, now = recorder
    s = StallDump(1.0)
    s.tick()
    s.stopping(10.0)
    now[0] += 5.0
    s.tick()  # the loop's last round after the signal: no re-arm over the stop's deadline
    s.close()  # and the stop's deadline is not cancelled
    assert rec.calls == [("arm", 1.0), ("arm", 10.0)]


def test_a_deadline_must_be_positive() -> None:
    with pytest.raises(ValueError, match="positive"):
        StallDump(0.0)
