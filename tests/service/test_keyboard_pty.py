"""The real ``conga-teleop --keyboard`` in a pseudo-terminal, as ``conga launch --keyboard`` runs
it (stdin the terminal; stdout and stderr a log file), against a fake coordinator on a loopback
Zenoh session of the test: keys go in, the commands it sends and the status line it draws on the
terminal come back; the terminal is restored after quit; a Laikago line may go faster than a
TurtleBot3's 0.22 m/s and a mixed line takes the slowest kind's limit.

No wall-clock assertions: every wait polls with a generous deadline.
"""

from __future__ import annotations

import fcntl
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from conga import keys
from conga.messages import CoordinatorStatus, RobotState, Roster, TeleopCommand, TeleopKind
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session

REPO = Path(__file__).resolve().parents[2]
SCENARIOS = REPO / "deploy" / "scenarios"
DT_NS = round(1e9 / 120)
EPOCH = 41
_STATUS = re.compile(r"\r\x1b\[K([^\r\n\x1b]*)")


class Terminal:
    """A pty whose output a thread keeps reading (so the teleop never blocks writing to it)."""

    def __init__(self, *, columns: int = 250) -> None:
        self.master, self.slave = pty.openpty()
        fcntl.ioctl(self.slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, columns, 0, 0))
        self._out = bytearray()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._stop.is_set():
            if select.select([self.master], [], [], 0.05)[0]:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    return
                with self._lock:
                    self._out += data

    @property
    def text(self) -> str:
        with self._lock:
            return self._out.decode("utf-8", errors="replace")

    def status_lines(self) -> list[str]:
        """Every status line drawn so far (redraws: carriage return, clear, the text)."""
        return [m for m in _STATUS.findall(self.text) if " | speed " in m]

    def last_status(self) -> str:
        lines = self.status_lines()
        return lines[-1] if lines else ""

    def press(self, keys_: str) -> None:
        os.write(self.master, keys_.encode())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        os.close(self.master)
        os.close(self.slave)


def lflag(fd: int) -> int:
    return int(termios.tcgetattr(fd)[3])


@dataclass
class FakeCoordinator:
    """Publishes a CoordinatorStatus per tick (0.1 s of frame time) and a Roster every 10,
    following the teleop commands it receives (speed, stop / resume, estop / release)."""

    session: zenoh.Session
    fleet: str
    order: tuple[str, ...]
    lost: tuple[str, ...] = ()
    got: list[TeleopCommand] = field(default_factory=list)
    late_per_tick: int = 0
    lag_ms: float = 3.0
    k: int = 0
    late: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _subs: list[Any] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._status = self.session.declare_publisher(keys.coordinator_status(self.fleet))
        self._roster = self.session.declare_publisher(keys.roster(self.fleet))
        self._subs.append(self.session.declare_subscriber(keys.teleop(self.fleet), self._on_cmd))

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        cmd = TeleopCommand.decode(sample.payload.to_bytes())
        with self._lock:
            self.got.append(cmd)

    def commands(self) -> list[TeleopCommand]:
        with self._lock:
            return list(self.got)

    def linked(self) -> bool:
        return bool(self._status.matching_status.matching and self._roster.matching_status.matching)

    def _state(self) -> tuple[float, bool, bool]:
        v, stopped, estop = 0.18, False, False
        for c in self.commands():
            if c.kind is TeleopKind.SPEED:
                v = c.value
            elif c.kind in (TeleopKind.STOP, TeleopKind.RESUME):
                stopped = c.kind is TeleopKind.STOP
            elif c.kind in (TeleopKind.ESTOP, TeleopKind.RELEASE):
                estop = c.kind is TeleopKind.ESTOP
        return v, stopped, estop

    def tick(self) -> None:
        v, stopped, estop = self._state()
        self.k += 12
        self.late += self.late_per_tick
        status = CoordinatorStatus(
            seq=self.k // 12,
            stamp_ns=self.k * DT_NS,
            epoch=EPOCH,
            frame_source="mocap_sim",
            frame_epoch=1,
            frame=self.k,
            origin_ns=0,
            frames=self.k + 1,
            late_frames=self.late,
            compute_p50_ms=0.4,
            compute_p99_ms=1.5,
            clock_lag_ms=self.lag_ms,
            order=self.order,
            v_cmd_mps=v,
            v_line_mps=0.0 if stopped or estop else v,
            estop=estop,
            stopped=stopped,
        )
        self._status.put(status.encode())
        if self.k % 120 == 12:
            states = {rid: RobotState.FOLLOWER for rid in self.order}
            states[self.order[0]] = RobotState.LEADER
            states.update({rid: RobotState.LOST for rid in self.lost})
            roster = Roster(
                seq=self.k // 120 + 1, stamp_ns=self.k * DT_NS, epoch=EPOCH, order=self.order,
                leader=self.order[0], states=states, spacing_m=1.0, speed_mps=v,
            )  # fmt: skip
            self._roster.put(roster.encode())
        time.sleep(0.05)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._status.undeclare()
        self._roster.undeclare()


def wait_for(
    cond: Callable[[], bool], step: Callable[[], object], what: str, why: Callable[[], str]
) -> None:
    deadline = time.monotonic() + 30.0
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}\n{why()}")
        step()


@dataclass
class Teleop:
    proc: subprocess.Popen[bytes]
    term: Terminal
    fake: FakeCoordinator
    log: Path
    before: list[Any]

    def until(self, cond: Callable[[], bool], what: str) -> None:
        def step() -> None:
            assert self.proc.poll() is None, f"teleop exited with {self.proc.returncode}"
            self.fake.tick()

        def why() -> str:
            log = self.log.read_text() if self.log.exists() else ""
            return f"last status line: {self.term.last_status()!r}\n--- teleop log:\n{log}"

        wait_for(cond, step, what, why)

    def shows(self, *parts: str) -> None:
        """Wait until the newest status line holds every one of ``parts``."""
        self.until(lambda: all(p in self.term.last_status() for p in parts), f"{parts}")

    def sent(self, n: int) -> list[TeleopCommand]:
        """Wait for ``n`` commands in all and return them."""
        self.until(lambda: len(self.fake.commands()) >= n, f"{n} commands")
        return self.fake.commands()


@pytest.fixture
def run_teleop(tmp_path: Path) -> Iterator[Callable[..., Teleop]]:
    started: list[tuple[subprocess.Popen[bytes], Terminal, FakeCoordinator, Any, Any]] = []
    stack: list[Any] = []

    def start(
        scenario: str,
        order: tuple[str, ...],
        *extra: str,
        lost: tuple[str, ...] = (),
        stderr_to_terminal: bool = False,
    ) -> Teleop:
        hub, own = free_ports(2)
        fleet = f"k{hub}"
        bus = open_session(BusConfig(listen=(endpoint(hub),)))
        session = bus.__enter__()
        stack.append(bus)
        fake = FakeCoordinator(session=session, fleet=fleet, order=order, lost=lost)
        term = Terminal()
        before = termios.tcgetattr(term.slave)
        log = tmp_path / f"teleop-{hub}.log"
        log_file = log.open("wb")
        cmd = [sys.executable, "-m", "services.teleop", str(SCENARIOS / scenario), "--keyboard"]
        cmd += ["--fleet", fleet, "--listen", endpoint(own), "--connect", endpoint(hub)]
        cmd += ["--no-rrd", "--run-dir", str(tmp_path), "--clock", "realtime", *extra]
        env = {**os.environ, "RERUN_ANALYTICS": "0", "RERUN_TELEMETRY_ENABLED": "false"}
        proc = subprocess.Popen(
            cmd,
            stdin=term.slave,
            stdout=log_file,
            stderr=term.slave if stderr_to_terminal else log_file,
            cwd=REPO,
            env=env,
        )
        started.append((proc, term, fake, log_file, bus))
        t = Teleop(proc=proc, term=term, fake=fake, log=log, before=before)
        # cbreak on (keys are read one by one) and the links up both ways
        t.until(lambda: not lflag(term.slave) & termios.ECHO, "cbreak mode")
        t.until(fake.linked, "the teleop's subscribers")
        return t

    yield start
    for proc, term, fake, log_file, bus in started:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        fake.close()
        term.close()
        log_file.close()
        bus.__exit__(None, None, None)


def values(cmds: list[TeleopCommand]) -> list[tuple[TeleopKind, float]]:
    return [(c.kind, round(c.value, 6)) for c in cmds]


def test_keys_commands_and_the_status_line(run_teleop: Callable[..., Teleop]) -> None:
    t = run_teleop("tb3_conga.toml", ("tb0", "tb1", "tb2"), lost=("tb3",))
    term = t.term
    assert "keyboard teleop:" in term.text and "EMERGENCY STOP" in term.text  # the key help
    t.shows("running", "speed 0.18/0.22 m/s (turtlebot3) line 0.18", "turn -")
    t.shows("line tb0>tb1>tb2 lost tb3", "compute p50/p99 0.4/1.5 ms late 0/", "lag +3 ms")

    term.press("w")
    assert values(t.sent(1)) == [(TeleopKind.SPEED, 0.2)]
    term.press("ww")  # the second is clipped at the TurtleBot3's limit
    assert values(t.sent(3)[1:]) == [(TeleopKind.SPEED, 0.22), (TeleopKind.SPEED, 0.22)]
    t.shows("speed 0.22/0.22 m/s (turtlebot3) line 0.22")

    term.press("a")
    assert values(t.sent(4)[3:]) == [(TeleopKind.TURN, 0.2)]
    t.shows("turn +0.20 rad")

    term.press(" ")
    assert values(t.sent(5)[4:]) == [(TeleopKind.STOP, 0.0)]
    t.shows("line 0.00")
    assert term.last_status().startswith("STOPPED | ")

    term.press("e")
    assert values(t.sent(6)[5:]) == [(TeleopKind.ESTOP, 0.0)]
    t.until(lambda: term.last_status().startswith("ESTOP |"), "ESTOP first on the line")

    # The fleet falls behind: deadline misses rise and the frames lag the wall clock.
    t.fake.late_per_tick, t.fake.lag_ms = 4, 491.0
    t.until(lambda: term.last_status().startswith("!! BEHIND REAL TIME: "), "the behind warning")
    both = re.compile(r"!! BEHIND REAL TIME: \d+ of \d+ frames late, frames 491 ms behind the wall")
    t.until(lambda: both.match(term.last_status()) is not None, "both reasons")
    assert "wall clock !! | ESTOP | " in term.last_status()
    for _ in range(20):  # the episode goes on: still one warning in the log
        t.fake.tick()
    assert t.log.read_text().count("fleet behind real time") == 1
    t.fake.late_per_tick, t.fake.lag_ms = 0, 3.0
    t.until(lambda: "fleet back in real time" in t.log.read_text(), "the all-clear")
    t.until(lambda: not term.last_status().startswith("!!"), "the warning gone")
    assert t.log.read_text().count("fleet behind real time") == 1

    term.press("x")
    assert values(t.sent(7)[6:]) == [(TeleopKind.RELEASE, 0.0)]
    t.until(lambda: term.last_status().startswith("STOPPED |"), "estop released")

    term.press("q")
    assert t.proc.wait(timeout=20) == 0, t.log.read_text()
    cmds = t.sent(8)
    assert values(cmds[7:]) == [(TeleopKind.STOP, 0.0)]  # quit tells the fleet to stop
    assert len({c.source for c in cmds}) == 1 and [c.seq for c in cmds] == list(range(8))
    assert termios.tcgetattr(term.slave) == t.before  # the terminal is restored
    assert lflag(term.slave) & termios.ECHO and lflag(term.slave) & termios.ICANON
    # the last status line is left standing, the cursor below it
    t.until(lambda: term.text.endswith("\r\n"), "the final newline")
    assert term.text.rstrip("\r\n").rsplit("\x1b[K", 1)[1] == term.last_status()
    assert "stop sent" in term.last_status() or "STOPPED" in term.last_status()


@pytest.mark.parametrize(
    ("scenario", "order", "presses", "speeds", "limit"),
    [
        # A Laikago line may ask its own 1.0 m/s (V_cmd 0.3 to start; steps of 0.25).
        (
            "laikago_conga.toml",
            ("dog0", "dog1", "dog2"),
            4,
            [0.55, 0.8, 1.0, 1.0],
            "speed 1.00/1.00 m/s (laikago)",
        ),
        # A mixed line takes the slowest kind's: the TurtleBot3's 0.22 m/s (V_cmd 0.18).
        (
            "mixed_conga.toml",
            ("tb0", "dog0", "tb1", "dog1"),
            2,
            [0.22, 0.22],
            "speed 0.22/0.22 m/s (turtlebot3)",
        ),
    ],
)
def test_each_line_is_allowed_its_slowest_kinds_speed(
    run_teleop: Callable[..., Teleop],
    scenario: str,
    order: tuple[str, ...],
    presses: int,
    speeds: list[float],
    limit: str,
) -> None:
    t = run_teleop(scenario, order, "--speed-step-mps", "0.25", stderr_to_terminal=True)
    t.shows("running", f"line {'>'.join(order)}")
    for n in range(1, presses + 1):
        t.term.press("w")
        t.sent(n)
    assert values(t.fake.commands()) == [(TeleopKind.SPEED, v) for v in speeds]
    t.shows(limit)
    # Run standalone (stderr the same terminal), a log line first clears the status line.
    t.until(
        lambda: re.search(r"\r\x1b\[K\d{4}-\d\d-\d\d [^\r\n]* teleop INFO [^\r\n]*: sent speed",
                          t.term.text) is not None,
        "a log line that clears the status line first",
    )  # fmt: skip
    t.term.press("q")
    assert t.proc.wait(timeout=20) == 0, t.term.text
    assert termios.tcgetattr(t.term.slave) == t.before
