"""Process priorities of a realtime run (services.priority): which policy, applied to every
thread, and a process that hogs a core put back to an ordinary one."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from services import priority

IDLE = "import threading, time; threading.Thread(target=time.sleep, args=(60,)).start(); time.sleep(60)"
SPIN = "import time\nend = time.monotonic() + 30\nwhile time.monotonic() < end: pass"


@pytest.fixture
def child() -> Iterator[subprocess.Popen[bytes]]:
    procs: list[subprocess.Popen[bytes]] = []

    def start(code: str) -> subprocess.Popen[bytes]:
        procs.append(subprocess.Popen([sys.executable, "-c", code]))
        return procs[-1]

    yield start  # type: ignore[misc]
    for p in procs:
        p.kill()
        p.wait()


def threads(pid: int) -> list[int]:
    return [int(t) for t in os.listdir(f"/proc/{pid}/task")]


def wait_threads(pid: int, n: int) -> None:
    deadline = time.monotonic() + 10.0
    while len(threads(pid)) < n:
        assert time.monotonic() < deadline
        time.sleep(0.01)


def test_the_policy_follows_the_clock_and_the_request() -> None:
    assert priority.resolve("auto", "lockstep") == "normal"  # never raised: not real time
    assert priority.resolve("realtime", "lockstep") == "normal"
    assert priority.resolve("normal", "realtime") == "normal"
    assert priority.resolve("nice", "realtime") == "nice"
    assert priority.resolve("realtime", "realtime") == "realtime"
    if os.geteuid() == 0 and priority.rt_share() is not None:
        assert priority.resolve("auto", "realtime") == "realtime"
    with pytest.raises(ValueError, match="priority must be one of"):
        priority.resolve("high", "realtime")


def test_earlier_stages_of_the_frames_path_rank_higher() -> None:
    assert priority.stage("mocap_sim") == priority.stage("localisation") == 2
    assert priority.stage("coordinator") == 1
    assert priority.stage("robot_agent_tb3") == 0
    assert priority.stage("teleop") is None and priority.stage("launcher") is None
    assert priority.stage("robot_agentish") is None


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root here")
def test_realtime_raises_every_thread_by_stage_and_restore_undoes_it(child: object) -> None:
    proc = child(IDLE)  # type: ignore[operator]
    wait_threads(proc.pid, 2)
    got = priority.apply(proc.pid, "robot_agent_tb0", "realtime")
    agent_fifo = priority.FIFO_BASE
    assert (got.policy, got.value, got.error) == ("SCHED_FIFO", agent_fifo, None)
    for tid in threads(proc.pid):
        assert os.sched_getscheduler(tid) == os.SCHED_FIFO
        assert os.sched_getparam(tid).sched_priority == agent_fifo
    priority.restore(proc.pid)
    for tid in threads(proc.pid):
        assert os.sched_getscheduler(tid) == os.SCHED_OTHER
        assert os.getpriority(os.PRIO_PROCESS, tid) == 0


def test_nice_and_not_a_control_process(child: object) -> None:
    proc = child(IDLE)  # type: ignore[operator]
    wait_threads(proc.pid, 2)
    assert priority.apply(proc.pid, "teleop", "realtime").policy == "normal"
    assert os.sched_getscheduler(proc.pid) == os.SCHED_OTHER
    if os.geteuid() == 0:
        got = priority.apply(proc.pid, "coordinator", "nice")
        assert (got.policy, got.value) == ("nice", priority.NICE)
        assert {os.getpriority(os.PRIO_PROCESS, t) for t in threads(proc.pid)} == {priority.NICE}
    gone = priority.apply(2**22 + 12345, "coordinator", "nice")  # no such process
    assert gone.policy == "normal" and gone.error is not None


@pytest.mark.skipif(os.geteuid() != 0, reason="raising needs root here")
def test_a_raised_process_that_hogs_a_core_is_put_back(child: object) -> None:
    hog = child(SPIN)  # type: ignore[operator]
    idle = child(IDLE)  # type: ignore[operator]
    guard = priority.HogGuard(limit=0.5, window_s=1.0, grace_s=0.5)
    for proc, name in ((hog, "robot_agent_hog"), (idle, "coordinator")):
        priority.apply(proc.pid, name, "nice")  # nice, not FIFO: a spinning FIFO test is unkind
        guard.watch(proc.pid, name, time.monotonic())
    demoted: list[str] = []
    deadline = time.monotonic() + 20.0
    while not demoted:
        assert time.monotonic() < deadline, "the spinning process was never demoted"
        time.sleep(0.2)
        demoted = guard.check(time.monotonic())
    assert len(demoted) == 1 and demoted[0].startswith("robot_agent_hog (")
    assert guard.demoted == ["robot_agent_hog"]
    assert os.getpriority(os.PRIO_PROCESS, hog.pid) == 0
    assert os.getpriority(os.PRIO_PROCESS, idle.pid) == priority.NICE  # the idle one stays


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root here")
def test_the_guard_thread_ranks_above_what_it_guards_and_demotes_on_its_own(child: object) -> None:
    hog = child(SPIN)  # type: ignore[operator]
    guard = priority.HogGuard(limit=0.5, window_s=1.0, grace_s=0.5)
    priority.apply(hog.pid, "robot_agent_hog", "nice")
    guard.watch(hog.pid, "robot_agent_hog", time.monotonic())
    guard.start(fifo=True, period_s=0.1)
    try:
        assert guard.guard_policy == f"SCHED_FIFO {priority.GUARD_FIFO}"
        assert priority.GUARD_FIFO > priority.FIFO_BASE + 2  # above every stage's rank
        assert guard.guard_tid is not None and guard.guard_tid != threading.get_native_id()
        assert os.sched_getscheduler(guard.guard_tid) == os.SCHED_FIFO
        assert os.sched_getparam(guard.guard_tid).sched_priority == priority.GUARD_FIFO
        assert os.sched_getscheduler(0) == os.SCHED_OTHER  # only the guard thread was raised
        deadline = time.monotonic() + 20.0
        while not guard.demoted:  # nobody calls check(): the thread does
            assert time.monotonic() < deadline, "the guard thread never demoted the hog"
            time.sleep(0.1)
    finally:
        guard.stop()
    assert guard.demoted == ["robot_agent_hog"]
    assert os.getpriority(os.PRIO_PROCESS, hog.pid) == 0


STARTS_BUSY = (
    "import time\nend = time.monotonic() + 1.5\nwhile time.monotonic() < end: pass\ntime.sleep(60)"
)


@pytest.mark.skipif(os.geteuid() != 0, reason="raising needs root here")
def test_a_busy_start_up_is_not_hogging(child: object) -> None:
    """Imports and set-up take a core for a second or two: the guard looks only after its grace
    (the coordinator was demoted at every start before it had one)."""
    starting = child(STARTS_BUSY)  # type: ignore[operator]
    spinner = child(SPIN)  # type: ignore[operator]
    guard = priority.HogGuard(limit=0.5, window_s=1.0, grace_s=2.0)
    t0 = time.monotonic()
    for proc, name in ((starting, "coordinator"), (spinner, "robot_agent_hog")):
        priority.apply(proc.pid, name, "nice")
        guard.watch(proc.pid, name, t0)
    demoted: list[str] = []
    while time.monotonic() - t0 < 2.0:  # within the grace nobody is judged, not even a spinner
        demoted += guard.check(time.monotonic())
        time.sleep(0.1)
    assert demoted == []
    deadline = time.monotonic() + 20.0
    while "robot_agent_hog" not in guard.demoted:
        assert time.monotonic() < deadline, "the spinner was never demoted after the grace"
        guard.check(time.monotonic())
        time.sleep(0.1)
    for _ in range(15):  # 1.5 s more: windows over the idle one after its busy start
        guard.check(time.monotonic())
        time.sleep(0.1)
    assert guard.demoted == ["robot_agent_hog"]
    assert os.getpriority(os.PRIO_PROCESS, starting.pid) == priority.NICE


_RECORDING_CHILD = """
import os, pathlib, sys
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(12))  # as the launcher raises it
from services.telemetry import Telemetry
tel = Telemetry(run_id="r", process="p", rrd_path=pathlib.Path(sys.argv[1]))
for tid in os.listdir(f"/proc/{os.getpid()}/task"):
    name = open(f"/proc/{os.getpid()}/task/{tid}/comm").read().strip()
    print(name, os.sched_getscheduler(int(tid)), os.getpriority(os.PRIO_PROCESS, int(tid)))
tel.close()
"""


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root here")
def test_a_raised_process_keeps_its_recording_threads_ordinary(tmp_path: Path) -> None:
    """The control thread stays SCHED_FIFO; rerun's batcher and file writer do not (a recording
    must never preempt a command)."""
    out = subprocess.run(
        [sys.executable, "-c", _RECORDING_CHILD, str(tmp_path / "p.rrd")],
        capture_output=True, text=True, check=True, timeout=60,
    )  # fmt: skip
    rows = [line.split() for line in out.stdout.splitlines()]
    policy = {name: (int(p), int(n)) for name, p, n in rows}
    assert policy["python"][0] == os.SCHED_FIFO  # the main thread (and zenoh's, if any)
    for name in ("ChunkBatcher::c", "RecordingStream", "file_writer"):
        assert policy[name] == (os.SCHED_OTHER, 10), (name, policy)
