"""The keyboard's status line and its behind-real-time watch (pure), the per-kind limit the
launched teleop gets, and the line drawn on a terminal."""

from __future__ import annotations

import os
import pty
import select
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from conga.kinds import LAIKAGO, TURTLEBOT3, line_speed_limit_mps, slowest_kind
from conga.messages import CoordinatorStatus, RobotState, Roster, TeleopKind
from conga.scenario import load
from services import launch_plan
from services.common.runner import parse_common
from services.teleop.app import build_parser, main, make_dashboard, make_source
from services.teleop.dashboard import CLEAR_LINE, TerminalDisplay
from services.teleop.keyboard import KeyboardSource
from services.teleop.status import (
    BehindWatch,
    Change,
    LineView,
    Sent,
    StatusState,
    Thresholds,
    after,
    behind_reason,
    line_view,
    roster_verdict,
    status_line,
)

REPO = Path(__file__).resolve().parents[2]
SCENARIOS = REPO / "deploy" / "scenarios"
MS = 1_000_000
S = 1_000_000_000
DT_NS = round(S / 120)


def fleet_status(
    k: int = 120,
    *,
    late: int = 0,
    p99_ms: float = 1.2,
    lag_ms: float = 4.0,
    estop: bool = False,
    stopped: bool = False,
    epoch: int = 7,
) -> CoordinatorStatus:
    """The coordinator's status at frame ``k`` of a 120 Hz line."""
    return CoordinatorStatus(
        seq=k,
        stamp_ns=k * DT_NS,
        epoch=epoch,
        frame_source="mocap_sim",
        frame_epoch=1,
        frame=k,
        origin_ns=0,
        frames=k + 1,
        late_frames=late,
        compute_p50_ms=0.4,
        compute_p99_ms=p99_ms,
        clock_lag_ms=lag_ms,
        order=("tb0", "tb1", "tb2"),
        v_cmd_mps=0.2,
        v_line_mps=0.18,
        estop=estop,
        stopped=stopped,
    )


def roster(seq: int = 1, *, epoch: int = 7) -> Roster:
    states = {
        "tb0": RobotState.LEADER,
        "tb1": RobotState.FOLLOWER,
        "tb2": RobotState.FOLLOWER,
        "tb3": RobotState.LOST,
    }
    return Roster(
        seq=seq,
        stamp_ns=0,
        epoch=epoch,
        order=("tb0", "tb1", "tb2"),
        leader="tb0",
        states=states,
        spacing_m=1.0,
        speed_mps=0.2,
    )


# --- the limit per kind ----------------------------------------------------------------------


def test_the_slowest_kind_sets_the_line_limit() -> None:
    assert slowest_kind(["laikago"]) is LAIKAGO
    assert slowest_kind(["laikago", "turtlebot3", "laikago"]) is TURTLEBOT3
    assert line_speed_limit_mps(["laikago"]) == 1.0
    with pytest.raises(ValueError, match="at least one robot"):
        slowest_kind([])


@pytest.mark.parametrize(
    ("scenario", "cap_mps", "kind"),
    [
        ("laikago_conga.toml", 1.0, "laikago"),
        ("mixed_conga.toml", 0.22, "turtlebot3"),
        ("tb3_conga.toml", 0.22, "turtlebot3"),
    ],
)
def test_the_launched_keyboard_gets_its_lines_limit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, scenario: str, cap_mps: float, kind: str
) -> None:
    """The argv `conga launch --keyboard` gives teleop, parsed as teleop parses it."""
    copy = tmp_path / "scenario.toml"
    shutil.copyfile(SCENARIOS / scenario, copy)
    sc = load(copy)
    planned = launch_plan.plan(
        sc, scenario_copy=copy, run_dir=tmp_path, run_id="r", clock="realtime",
        duration_s=10.0, hub="tcp/127.0.0.1:1", connect=None, viewer_url=None, gui=False,
        keyboard=True,
    )  # fmt: skip
    (teleop,) = [p for p in planned if p.name == "teleop"]
    assert teleop.argv[1:3] == ["-m", "services.teleop"]
    args = parse_common("teleop", build_parser().parse_args(teleop.argv[3:]))
    master, slave = pty.openpty()
    try:
        with open(slave, closefd=False) as tty:
            monkeypatch.setattr(sys, "stdin", tty)  # the keys come from stdin
            source = make_source(args)
            dashboard = make_dashboard(args, source)
    finally:
        os.close(master)
        os.close(slave)
    assert isinstance(source, KeyboardSource)
    assert source.bindings.max_speed_mps == pytest.approx(cap_mps)
    assert source.speed_mps == pytest.approx(min(sc.fleet.speed_mps, cap_mps))
    assert dashboard is not None
    assert (dashboard.max_speed_mps, dashboard.limited_by) == (pytest.approx(cap_mps), kind)
    assert dashboard.watch.realtime  # --clock realtime: lagging the wall clock counts


# --- the status line -------------------------------------------------------------------------


def test_sent_follows_the_commands() -> None:
    sent = Sent(speed_mps=0.18)
    sent = after(sent, TeleopKind.SPEED, 0.2)
    sent = after(sent, TeleopKind.TURN, -0.2)
    sent = after(sent, TeleopKind.STOP, 0.0)
    sent = after(sent, TeleopKind.ESTOP, 0.0)
    assert sent == Sent(speed_mps=0.2, last_turn_rad=-0.2, stop=True, estop=True)
    sent = after(after(sent, TeleopKind.RESUME, 0.0), TeleopKind.RELEASE, 0.0)
    assert (sent.stop, sent.estop) == (False, False)


def test_line_view_groups_robots_by_state() -> None:
    assert line_view(roster()) == LineView(order=("tb0", "tb1", "tb2"), lost=("tb3",))


def test_status_line_shows_what_was_sent_and_what_the_fleet_says() -> None:
    state = StatusState(
        sent=Sent(speed_mps=0.2, last_turn_rad=0.2),
        max_speed_mps=0.22,
        limited_by="turtlebot3",
        fleet=fleet_status(late=3),
        line=line_view(roster()),
        status_age_s=0.05,
    )
    assert status_line(state) == (
        "running | speed 0.20/0.22 m/s (turtlebot3) line 0.18 | turn +0.20 rad"
        " | line tb0>tb1>tb2 lost tb3 | compute p50/p99 0.4/1.2 ms late 3/121 lag +4 ms"
    )


def test_status_line_before_the_coordinator_and_when_it_falls_silent() -> None:
    state = StatusState(sent=Sent(speed_mps=0.3), max_speed_mps=1.0, limited_by="laikago")
    assert status_line(state) == (
        "waiting for the coordinator | - | speed 0.30/1.00 m/s (laikago) | turn - | line ?"
    )
    silent = StatusState(
        sent=Sent(speed_mps=0.3), max_speed_mps=1.0, limited_by="laikago",
        fleet=fleet_status(), status_age_s=3.4,
    )  # fmt: skip
    assert status_line(silent).startswith("!! COORDINATOR SILENT 3 s !! | running | ")
    held = StatusState(
        sent=Sent(speed_mps=0.3), max_speed_mps=1.0, limited_by="laikago",
        fleet=fleet_status(), held=2,
    )  # fmt: skip
    assert status_line(held).startswith("!! 2 NOT SENT: nobody subscribes to teleop !! | running")


def test_status_line_says_when_the_whole_line_holds() -> None:
    line = LineView(order=("tb0", "tb1"), hold=("tb0", "tb1"))
    state = StatusState(
        sent=Sent(speed_mps=0.2), max_speed_mps=0.22, limited_by="turtlebot3", line=line
    )
    assert "| line tb0>tb1 hold all" in status_line(state)
    part = LineView(order=("tb0", "tb1"), hold=("tb1",), joining=("tb2",))
    assert "| line tb0>tb1 joining tb2 hold tb1" in status_line(replace(state, line=part))


@pytest.mark.parametrize(
    ("sent", "estop", "stopped", "mode"),
    [
        (Sent(speed_mps=0.1), False, False, "running"),
        (Sent(speed_mps=0.1, estop=True), False, False, "ESTOP sent"),  # not applied yet
        (Sent(speed_mps=0.1, estop=True), True, False, "ESTOP"),
        (Sent(speed_mps=0.1), True, False, "ESTOP"),  # another operator's, or before a restart
        (Sent(speed_mps=0.1, estop=False), True, False, "ESTOP (release sent)"),
        (Sent(speed_mps=0.1, estop=True, stop=True), True, True, "ESTOP"),
        (Sent(speed_mps=0.1, stop=True), False, False, "stop sent"),
        (Sent(speed_mps=0.1, stop=True), False, True, "STOPPED"),
        (Sent(speed_mps=0.1, stop=False), False, True, "STOPPED (resume sent)"),
    ],
)
def test_status_line_estop_and_stop(sent: Sent, estop: bool, stopped: bool, mode: str) -> None:
    state = StatusState(
        sent=sent, max_speed_mps=0.22, limited_by="turtlebot3",
        fleet=fleet_status(estop=estop, stopped=stopped),
    )  # fmt: skip
    assert status_line(state).split(" | ")[0] == mode


def test_status_line_leads_with_the_warning_and_never_wraps() -> None:
    state = StatusState(
        sent=Sent(speed_mps=0.2), max_speed_mps=0.22, limited_by="turtlebot3",
        fleet=fleet_status(), line=line_view(roster()), behind="40 of 241 frames late",
    )  # fmt: skip
    full = status_line(state)
    assert full.startswith("!! BEHIND REAL TIME: 40 of 241 frames late !! | running | ")
    cut = status_line(state, width=60)
    assert len(cut) == 59 and cut.endswith("...") and cut.startswith("!! BEHIND REAL TIME")


# --- behind real time ------------------------------------------------------------------------

T = Thresholds()


def test_behind_reason_late_frames_compute_and_lag() -> None:
    first = fleet_status(120, late=2)
    assert behind_reason(first, fleet_status(360, late=4), realtime=True, t=T) is None  # 2 of 240
    assert behind_reason(first, fleet_status(360, late=14), realtime=True, t=T) == (
        "12 of 240 frames late"
    )
    assert behind_reason(first, fleet_status(360, late=2, p99_ms=9.0), realtime=True, t=T) == (
        "compute p99 9.0 ms > frame period 8.3 ms"
    )
    lagging = fleet_status(360, late=2, lag_ms=491.0)
    assert behind_reason(first, lagging, realtime=True, t=T) == (
        "frames 491 ms behind the wall clock"
    )
    # A lockstep simulation may run slower than the wall clock: that alone is not "behind".
    assert behind_reason(first, lagging, realtime=False, t=T) is None
    with pytest.raises(ValueError, match="window_s"):
        Thresholds(window_s=0.0)


def test_behind_watch_one_episode_per_stretch_behind() -> None:
    watch = BehindWatch(realtime=True)
    changes = []
    late = 0
    # 10 Hz statuses: healthy 0-3 s, 2 late frames a status 3-5 s, healthy again 5-10 s.
    for k in range(0, 1200, 12):
        if 360 <= k < 600:
            late += 2
        changes.append((k, watch.offer(fleet_status(k, late=late))))
        if k == 480:
            assert watch.behind and watch.reason == "22 of 252 frames late"
    started = [k for k, c in changes if c is Change.STARTED]
    cleared = [k for k, c in changes if c is Change.CLEARED]
    # The window reaches back to the newest status at least 2 s old: 252 frames here (240
    # frames of 8333333 ns are a hair under 2 s). 5 % of 252 is 12.6: the seventh late status.
    assert started == [360 + 6 * 12]
    # Late frames stay 5 % of the window until frame 756 (window from 504: 40 - 26 = 14), then
    # 3 s of no reason end the episode (360 frames are a hair short of it, as above).
    assert cleared == [756 + 372]
    assert watch.episodes == 1 and not watch.behind
    assert watch.episode_s == pytest.approx((756 - 432) / 120)


def test_behind_watch_restarts_its_window_with_a_new_coordinator() -> None:
    watch = BehindWatch(realtime=False)
    assert watch.offer(fleet_status(1200, late=100)) is None  # one status: no window yet
    # A restarted coordinator counts its frames from 0 again: no negative "late" arithmetic.
    assert watch.offer(fleet_status(12, late=0, epoch=8)) is None
    assert watch.offer(fleet_status(24, late=0, epoch=8)) is None
    assert watch.offer(fleet_status(36, late=6, epoch=8)) is Change.STARTED
    assert watch.offer(fleet_status(36, late=6, epoch=8)) is None  # the same status again


def test_roster_verdict() -> None:
    held = roster(5)
    assert roster_verdict(None, roster(1), None) is None
    assert roster_verdict(held, roster(6), 7) is None
    assert roster_verdict(held, roster(5), 7) == "roster_old"
    assert roster_verdict(held, roster(5 + 1001), 7) == "roster_ahead"
    assert roster_verdict(held, roster(1, epoch=9), 7) == "roster_other_epoch"
    assert roster_verdict(held, roster(1, epoch=9), 9) is None  # the coordinator restarted


# --- the terminal ----------------------------------------------------------------------------


def read_all(fd: int) -> str:
    """Everything written to the pty so far (until it has been quiet a moment)."""
    out = b""
    while select.select([fd], [], [], 0.5)[0]:
        out += os.read(fd, 4096)
    return out.decode()


def test_display_redraws_in_place_at_its_own_pace() -> None:
    master, slave = pty.openpty()
    try:
        display = TerminalDisplay(slave, period_s=0.2)
        display.open()
        display.print_text("help\nmore")
        assert display.draw("one", 10.0)
        assert not display.draw("two", 10.1)  # within the period: skipped
        assert display.draw("three", 10.1, force=True)
        assert display.draw("four", 10.35)
        display.close()
        display.close()  # twice is fine
        out = read_all(master).replace("\r\r\n", "\r\n")  # the tty's ONLCR
    finally:
        os.close(master)
        os.close(slave)
    assert out == (
        f"{CLEAR_LINE}help\r\nmore\r\n{CLEAR_LINE}one{CLEAR_LINE}three{CLEAR_LINE}four\r\n"
    )


def test_teleop_refuses_a_turn_step_no_command_can_carry() -> None:
    """A turn is within ±π on the wire: a bigger step fails at start-up, not at the key."""
    assert main([str(SCENARIOS / "tb3_conga.toml"), "--keyboard", "--turn-step-rad", "4"]) == 2
