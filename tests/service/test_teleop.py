"""teleop: script timing, key mapping and the keyboard's cap per line, the terminal reader (pty),
and the loop over Zenoh (its clock: the coordinator's CoordinatorStatus)."""

from __future__ import annotations

import os
import pty
import re
import signal
import subprocess
import sys
import termios
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from conga import keys
from conga.coordinator.teleop import AHEAD, MAX_SEQ_AHEAD, TeleopIntake
from conga.messages import CoordinatorStatus, TeleopCommand, TeleopKind
from conga.scenario import TeleopStep, load
from services.common.zenoh_config import BusConfig, endpoint, free_ports, open_session
from services.telemetry import Telemetry, read_recording
from services.teleop.app import TeleopLoop, bindings_from, build_parser
from services.teleop.keyboard import (
    KeyAction,
    KeyBindings,
    KeyboardError,
    KeyboardReader,
    KeyboardSource,
    key_to_action,
    split_keys,
)
from services.teleop.script import Planned, ScriptPlayer, ScriptSource, schedule

REPO = Path(__file__).resolve().parents[2]
SCENARIOS = REPO / "deploy" / "scenarios"
SCENARIO = SCENARIOS / "tb3_conga.toml"
DT_NS = round(1e9 / 120)
S = 1_000_000_000


# --- script timing -------------------------------------------------------------------------------


def play(player: ScriptPlayer, stamps_ns: list[int]) -> list[tuple[int, Planned]]:
    """(tick stamp it was handed out at, command) for a sequence of tick stamps."""
    return [(now, cmd) for now in stamps_ns for cmd in player.due(now)]


def test_script_commands_come_half_a_second_early_stamped_with_their_due_time() -> None:
    script = load(SCENARIO).teleop
    sent = play(ScriptPlayer(script), [k * DT_NS for k in range(40 * 120)])
    assert [cmd.stamp_ns for _, cmd in sent] == [round(st.t_s * S) for st in script]
    assert [(cmd.kind, cmd.value) for _, cmd in sent] == [(st.kind, st.value) for st in script]
    for now, cmd in sent:
        # the first 120 Hz tick at or after due - 0.5 s
        publish_ns = cmd.stamp_ns - S // 2
        assert publish_ns <= now < publish_ns + DT_NS
    # e.g. the turn due at 6 s goes out at tick 661, the first at or after 5.5 s
    assert sent[0] == (661 * DT_NS, Planned(kind=TeleopKind.TURN, value=0.3, stamp_ns=6 * S))


def test_script_none_lost_in_order_on_a_ragged_clock() -> None:
    """Early steps (due before 0.5 s), ties, and a realtime clock that skips ticks."""
    steps = [
        TeleopStep(t_s=0.2, kind="speed", value=0.1),
        TeleopStep(t_s=1.0, kind="turn", value=0.3),
        TeleopStep(t_s=1.0, kind="turn", value=-0.1),
        TeleopStep(t_s=1.01, kind="estop"),
        TeleopStep(t_s=3.0, kind="release"),
    ]
    rng = np.random.default_rng(1)
    stamps = np.cumsum(rng.integers(1, 40, size=200)) * DT_NS  # 1..39 ticks at a time
    player = ScriptPlayer(steps)
    sent = play(player, [int(t) for t in stamps])
    assert player.done and player.remaining == 0
    assert [(c.kind, c.value, c.stamp_ns) for _, c in sent] == [
        (TeleopKind.SPEED, 0.1, round(0.2 * S)),
        (TeleopKind.TURN, 0.3, S),
        (TeleopKind.TURN, -0.1, S),
        (TeleopKind.ESTOP, 0.0, round(1.01 * S)),
        (TeleopKind.RELEASE, 0.0, 3 * S),
    ]
    for now, cmd in sent:
        assert now >= max(0, cmd.stamp_ns - S // 2)  # never early
    assert [p.publish_ns for p in schedule(steps)] == [
        0,
        S // 2,
        S // 2,
        round(0.51 * S),
        5 * S // 2,
    ]


# --- keys ----------------------------------------------------------------------------------------

B = KeyBindings(max_speed_mps=0.22)


@pytest.mark.parametrize(
    ("key", "speed", "action"),
    [
        ("left", 0.18, KeyAction(kind=TeleopKind.TURN, value=0.2)),
        ("a", 0.18, KeyAction(kind=TeleopKind.TURN, value=0.2)),
        ("right", 0.18, KeyAction(kind=TeleopKind.TURN, value=-0.2)),
        ("D", 0.18, KeyAction(kind=TeleopKind.TURN, value=-0.2)),
        ("up", 0.18, KeyAction(kind=TeleopKind.SPEED, value=0.2)),
        ("w", 0.21, KeyAction(kind=TeleopKind.SPEED, value=0.22)),  # clamped to 0.22
        ("w", 0.22, KeyAction(kind=TeleopKind.SPEED, value=0.22)),
        ("down", 0.18, KeyAction(kind=TeleopKind.SPEED, value=0.16)),
        ("s", 0.01, KeyAction(kind=TeleopKind.SPEED, value=0.0)),  # clamped to 0
        (" ", 0.18, KeyAction(kind=TeleopKind.STOP)),
        ("r", 0.18, KeyAction(kind=TeleopKind.RESUME)),
        ("e", 0.18, KeyAction(kind=TeleopKind.ESTOP)),
        ("E", 0.18, KeyAction(kind=TeleopKind.ESTOP)),
        ("x", 0.18, KeyAction(kind=TeleopKind.RELEASE)),
        ("q", 0.18, None),
        ("\n", 0.18, None),
    ],
)
def test_key_mapping(key: str, speed: float, action: KeyAction | None) -> None:
    assert key_to_action(key, speed, B) == action


def test_key_steps_follow_the_bindings() -> None:
    b = KeyBindings(turn_step_rad=0.5, speed_step_mps=0.05, max_speed_mps=0.22)
    assert key_to_action("a", 0.1, b) == KeyAction(kind=TeleopKind.TURN, value=0.5)
    assert key_to_action("w", 0.1, b) == KeyAction(kind=TeleopKind.SPEED, value=0.15)
    with pytest.raises(KeyboardError, match="turn_step_rad"):
        KeyBindings(turn_step_rad=0.0, max_speed_mps=0.22)
    with pytest.raises(KeyboardError, match="turn_step_rad: must be < pi"):
        KeyBindings(turn_step_rad=3.5, max_speed_mps=0.22)  # a TeleopCommand turn is within ±π
    with pytest.raises(KeyboardError, match="max_speed_mps"):
        KeyBindings(max_speed_mps=float("nan"))


@pytest.mark.parametrize(
    ("scenario", "cap_mps"),
    [("laikago_conga.toml", 1.0), ("mixed_conga.toml", 0.22), ("tb3_conga.toml", 0.22)],
)
def test_the_keyboard_may_ask_up_to_the_lines_slowest_kind(scenario: str, cap_mps: float) -> None:
    ns = build_parser().parse_args([str(SCENARIOS / scenario), "--keyboard"])
    bindings = bindings_from(ns, load(SCENARIOS / scenario))
    assert bindings.max_speed_mps == pytest.approx(cap_mps)
    assert (bindings.turn_step_rad, bindings.speed_step_mps) == (0.2, 0.02)
    up = KeyAction(kind=TeleopKind.SPEED, value=cap_mps)
    assert key_to_action("w", cap_mps - 0.01, bindings) == up  # clamped to the cap
    assert key_to_action("up", cap_mps, bindings) == up
    below = key_to_action("w", 0.5, bindings)
    assert below is not None and below.value == pytest.approx(min(0.52, cap_mps))


def test_split_keys() -> None:
    assert split_keys("\x1b[Aw \x1b[D\x1bOCx") == (["up", "w", " ", "left", "right", "x"], "")
    assert split_keys("a\x1b[") == (["a"], "\x1b[")  # the rest of the arrow is still coming
    assert split_keys("a\x1b") == (["a"], "\x1b")
    assert split_keys("\x1b[5~e\x1b[1;5Cx") == (["e", "x"], "")  # unbound sequences skipped
    assert split_keys("\x1b[1;") == ([], "\x1b[1;")


# --- the terminal --------------------------------------------------------------------------------


@pytest.fixture
def terminal() -> Iterator[tuple[int, int]]:
    master, slave = pty.openpty()
    try:
        yield master, slave
    finally:
        os.close(master)
        os.close(slave)


def lflag(fd: int) -> int:
    return int(termios.tcgetattr(fd)[3])


def test_reader_reads_keys_and_restores_the_terminal(terminal: tuple[int, int]) -> None:
    master, slave = terminal
    before = termios.tcgetattr(slave)
    assert lflag(slave) & termios.ECHO and lflag(slave) & termios.ICANON
    reader = KeyboardReader(slave)
    reader.open()
    assert not lflag(slave) & (termios.ECHO | termios.ICANON)
    os.write(master, b"w\x1b[")
    assert reader.read_keys(2.0) == ["w"]
    os.write(master, b"De")  # the arrow's last byte arrives in a later read
    assert reader.read_keys(2.0) == ["left", "e"]
    assert reader.read_keys(0.01) == []
    reader.close()
    assert termios.tcgetattr(slave) == before
    reader.close()  # twice is fine
    assert termios.tcgetattr(slave) == before


def test_reader_restores_the_terminal_on_an_exception(terminal: tuple[int, int]) -> None:
    _, slave = terminal
    before = termios.tcgetattr(slave)
    with pytest.raises(RuntimeError, match="boom"), KeyboardReader(slave):
        assert termios.tcgetattr(slave) != before
        raise RuntimeError("boom")
    assert termios.tcgetattr(slave) == before


def test_quit_key_ends_the_keyboard_source(terminal: tuple[int, int]) -> None:
    master, slave = terminal
    source = KeyboardSource(KeyboardReader(slave), B, speed_mps=0.18)
    source.start()
    try:
        os.write(master, b"wwqa")
        planned = source.poll(now_ns=7 * DT_NS, timeout_s=2.0)
    finally:
        source.close()
    assert [(p.kind, p.value, p.stamp_ns) for p in planned] == [
        (TeleopKind.SPEED, 0.2, 7 * DT_NS),  # stamped with the latest tick: applies at once
        (TeleopKind.SPEED, 0.22, 7 * DT_NS),
    ]
    assert source.finished and source.speed_mps == 0.22  # "a" after "q" was not sent


def test_reader_needs_a_terminal() -> None:
    read_end, write_end = os.pipe()
    try:
        with pytest.raises(KeyboardError, match="not a tty"):
            KeyboardReader(read_end)
    finally:
        os.close(read_end)
        os.close(write_end)


# --- over Zenoh ----------------------------------------------------------------------------------


def collect(session: zenoh.Session, fleet: str) -> tuple[list[TeleopCommand], Any]:
    got: list[TeleopCommand] = []
    sub = session.declare_subscriber(
        keys.teleop(fleet), lambda s: got.append(TeleopCommand.decode(s.payload.to_bytes()))
    )
    return got, sub


def wait_for(
    cond: Callable[[], bool], timeout_s: float = 10.0, step: Callable[[], object] | None = None
) -> None:
    """Poll ``cond``, running ``step`` (e.g. the loop under test) or sleeping in between."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        if step is None:
            time.sleep(0.01)
        else:
            step()


STATUS_EPOCH = 7


def status(k: int, *, seq: int | None = None, epoch: int = STATUS_EPOCH) -> bytes:
    """The coordinator's status at frame ``k`` (the real one comes at 10 Hz; any pace works)."""
    return CoordinatorStatus(
        seq=k if seq is None else seq,
        stamp_ns=k * DT_NS,
        epoch=epoch,
        frame_source="mocap_sim",
        frame_epoch=1,
        frame=k,
        origin_ns=0,
        frames=k + 1,
        late_frames=0,
        compute_p50_ms=0.1,
        compute_p99_ms=0.2,
        clock_lag_ms=0.0,
        order=("tb3_0",),
        v_cmd_mps=0.18,
        v_line_mps=0.18,
        estop=False,
        stopped=False,
    ).encode()


def test_script_loop_follows_the_coordinator_clock_and_stops_on_close(tmp_path: Path) -> None:
    steps = [
        TeleopStep(t_s=0.2, kind="speed", value=0.1),
        TeleopStep(t_s=1.0, kind="turn", value=0.3),
        TeleopStep(t_s=1.5, kind="stop"),
    ]
    plan = schedule(steps)
    port = free_ports(1)[0]
    fleet = f"t{port}"
    with (
        open_session(BusConfig(listen=(endpoint(port),))) as bus,
        open_session(BusConfig(connect=(endpoint(port),))) as teleop_session,
    ):
        got, sub = collect(bus, fleet)
        telemetry = Telemetry(run_id="test", process="teleop", rrd_path=tmp_path / "t.rrd")
        loop = TeleopLoop(
            session=teleop_session,
            fleet=fleet,
            telemetry=telemetry,
            source=ScriptSource(ScriptPlayer(steps)),
        )
        loop.start()
        try:
            status_pub = bus.declare_publisher(keys.coordinator_status(fleet))
            wait_for(lambda: status_pub.matching_status.matching)
            for k in range(round(1.2 * 120)):
                stamp = k * DT_NS
                status_pub.put(status(k))
                wait_for(lambda s=stamp: loop.now_ns() == s, step=lambda: loop.step(0.01))
                assert loop.status is not None and loop.status.frame == k
                expected = sum(p.publish_ns <= stamp for p in plan)
                # (the first command waits in the loop until its publisher matches our subscriber)
                wait_for(lambda n=expected: len(got) >= n, step=lambda: loop.step(0.01))
                assert len(got) == expected, f"frame {k}: {len(got)} sent, {expected} due"
        finally:
            loop.close()
        wait_for(lambda: len(got) == 4)
        telemetry.close()
        sub.undeclare()
    source = got[0].source
    assert [(c.kind, c.value, c.stamp_ns, c.source) for c in got] == [
        (TeleopKind.SPEED, 0.1, round(0.2 * S), source),
        (TeleopKind.TURN, 0.3, S, source),
        (TeleopKind.STOP, 0.0, round(1.5 * S), source),
        (TeleopKind.STOP, 0.0, 143 * DT_NS, source),  # close(): stop now
    ]
    assert [c.seq for c in got] == [0, 1, 2, 3]
    assert re.fullmatch(r"script-[0-9a-f]{8}", source)  # a source per process: restarts count anew
    events = [text for _, entity, text in read_recording(tmp_path / "t.rrd").text_events()]
    assert sum(text.startswith("sent ") for text in events) == 4


def test_replayed_far_ahead_and_garbage_statuses_do_not_move_the_clock(tmp_path: Path) -> None:
    """Teleop stamps keyboard commands and releases script steps on the coordinator's clock:
    replays must not turn it back, and a forged status far ahead must not release the whole
    script at once (the issue's "teleop sent its whole remaining script")."""
    steps = [TeleopStep(t_s=5.0, kind="speed", value=0.1)]
    port = free_ports(1)[0]
    fleet = f"t{port}"
    with (
        open_session(BusConfig(listen=(endpoint(port),))) as bus,
        open_session(BusConfig(connect=(endpoint(port),))) as teleop_session,
    ):
        got, sub = collect(bus, fleet)
        telemetry = Telemetry(run_id="test", process="teleop", rrd_path=None)
        loop = TeleopLoop(
            session=teleop_session, fleet=fleet, telemetry=telemetry,
            source=ScriptSource(ScriptPlayer(steps)),
        )  # fmt: skip
        loop.start()
        try:
            pub = bus.declare_publisher(keys.coordinator_status(fleet))
            wait_for(lambda: pub.matching_status.matching)
            pub.put(status(50))
            wait_for(lambda: loop.now_ns() == 50 * DT_NS, step=lambda: loop.step(0.01))
            far = 10**7
            for payload in (
                status(12),
                status(50),
                b"\x93junk",
                status(49),
                status(far),  # seq and stamp 10^7 ahead
                status(51, seq=far),  # seq alone
                status(far, seq=51),  # stamp alone
                status(52, epoch=STATUS_EPOCH + 1),  # another coordinator, while this one lives
            ):
                pub.put(payload)
            pub.put(status(51))
            wait_for(lambda: loop.now_ns() == 51 * DT_NS, step=lambda: loop.step(0.01))
            for _ in range(20):
                loop.step(0.01)
            assert loop.now_ns() == 51 * DT_NS
            assert loop.problems.counts == {
                "status_old": 3,
                "status_ahead": 3,
                "status_other_epoch": 1,
                "decode": 1,
            }
            assert got == []  # the step due at 5 s is not released by a forged clock
        finally:
            loop.close()
            telemetry.close()
        wait_for(lambda: len(got) == 1)
        sub.undeclare()
    assert (got[0].kind, got[0].stamp_ns) == (TeleopKind.STOP, 51 * DT_NS)


def test_a_forged_seq_far_ahead_does_not_silence_a_quiet_operator() -> None:
    """The coordinator's side of teleop: per source, seq may rise by at most MAX_SEQ_AHEAD, so one
    forged command with a huge seq "cannot block a source's later commands"."""
    intake = TeleopIntake()
    source = "keyboard-0123abcd"

    def speed(seq: int, value: float) -> TeleopCommand:
        return TeleopCommand(seq=seq, stamp_ns=0, kind=TeleopKind.SPEED, value=value, source=source)

    assert intake.offer(speed(0, 0.1), now_ns=0, now_s=0.0) is None
    assert intake.offer(speed(1, 0.12), now_ns=0, now_s=0.1) is None
    # The operator thinks for five seconds; meanwhile a forgery in its name, far ahead:
    assert intake.offer(speed(1 + 10 * MAX_SEQ_AHEAD, 0.0), now_ns=0, now_s=5.0) == AHEAD
    assert intake.offer(speed(2, 0.14), now_ns=0, now_s=5.1) is None
    assert [c.value for c in intake.due(0)] == [0.1, 0.12, 0.14]


def test_keyboard_process_restores_the_terminal_on_sigterm(tmp_path: Path) -> None:
    """The real conga-teleop --keyboard on a pty: a key goes out; SIGTERM restores and stops."""
    hub, own = free_ports(2)
    fleet = f"t{hub}"
    master, slave = pty.openpty()
    before = termios.tcgetattr(slave)
    with open_session(BusConfig(listen=(endpoint(hub),))) as bus:
        got, sub = collect(bus, fleet)
        cmd = [sys.executable, "-m", "services.teleop", str(SCENARIO), "--keyboard"]
        cmd += ["--fleet", fleet, "--listen", endpoint(own), "--connect", endpoint(hub)]
        cmd += ["--no-rrd", "--run-dir", str(tmp_path), "--turn-step-rad", "0.25"]
        env = {**os.environ, "RERUN_ANALYTICS": "0", "RERUN_TELEMETRY_ENABLED": "false"}
        stderr = (tmp_path / "teleop.err").open("wb")
        proc = subprocess.Popen(cmd, stdin=slave, stdout=stderr, stderr=stderr, cwd=REPO, env=env)
        try:
            # cbreak mode on: the loop runs; then wait for its publisher to reach us
            wait_for(lambda: not lflag(slave) & termios.ECHO or proc.poll() is not None, 20.0)
            assert proc.poll() is None, (tmp_path / "teleop.err").read_text()
            deadline = time.monotonic() + 10.0
            while not got:  # a key pressed before the link is up is lost: press again
                assert time.monotonic() < deadline, (tmp_path / "teleop.err").read_text()
                os.write(master, b"a")
                time.sleep(0.2)
            assert (got[0].kind, got[0].value) == (TeleopKind.TURN, 0.25)
            assert re.fullmatch(r"keyboard-[0-9a-f]{8}", got[0].source)
            os.write(master, b"e")
            wait_for(lambda: got[-1].kind is TeleopKind.ESTOP)
            proc.send_signal(signal.SIGTERM)
            assert proc.wait(timeout=15) == 0, (tmp_path / "teleop.err").read_text()
            assert termios.tcgetattr(slave) == before
            wait_for(lambda: got[-1].kind is TeleopKind.STOP)
        finally:
            if proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            stderr.close()
            sub.undeclare()
            os.close(master)
            os.close(slave)
    assert all(c.stamp_ns == 0 for c in got)  # no ticks: stamped "now" = 0, applied at once
