"""A secured fleet across Linux network namespaces tracks as on one host, and keeps its line
through faults on one robot's link: 30 ms delay + 5 % loss, a router restart, a 3 s partition;
attacks on it are refused or reach no one (the run, shared by every test here:
:mod:`multihost_run`).

The attacks, during the clean phase: clients without a site certificate are refused by the
router's TLS listener; a client with tb1's valid certificate forges what only others may say, and
none of it reaches anyone (counted on the subscribers' side: an observer that hears every key
hears none of it, no service logs a dropped message); every process keeps running."""

from __future__ import annotations

import re

import pytest
from multihost import first_after, log_times
from multihost_run import (
    DELAY_MS,
    PARTITION_S,
    REFUSALS,
    ROBOTS,
    SERVICES,
    VICTIM,
    Run,
    run,
    service_drops,
)

pytestmark = pytest.mark.integration
__all__ = ["run"]  # the fixture


def test_secured_fleet_tracks_across_hosts_as_on_one(run: Run) -> None:
    assert run.tracking is not None
    for rid, w in run.tracking.window(2.0, run.sim("delay")).items():
        assert w["n"] > 200 and w["rms_m"] <= 0.01, (rid, w)  # the one-host bar
    codes = {k: v for k, v in run.exit_codes.items() if k != "router"}
    assert set(codes.values()) == {0}, run.exit_codes
    counts = run.observed["counts"]
    for kind in ("frames", "references", "command", "odom", "agent_status", "roster", "teleop"):
        assert counts.get(kind, 0) > 0, (kind, counts)


def test_delay_and_loss_on_one_link_keep_the_line_within_5_cm(run: Run) -> None:
    assert run.tracking is not None
    for rid, w in run.tracking.window(run.sim("delay"), run.sim("delay_end")).items():
        assert w["n"] > 200 and w["max_m"] <= 0.05, (rid, w)
    assert run.metrics["robots"][VICTIM]["final_role"] != "lost"
    held = re.search(r"delayed (\d+) chunks, held ([\d.]+) ms", run.log("relay").read_text())
    assert held and int(held[1]) > 500 and float(held[2]) >= DELAY_MS, held  # it was delayed
    assert run.dropped["loss"] > 20  # and lossy


def test_router_restart_stops_every_robot_then_the_line_resumes(run: Run) -> None:
    kill = run.t["router_kill"]
    for rid in ROBOTS:
        stop = first_after(log_times(run.log(f"agent-{rid}"), "watchdog stop"), kill)
        assert stop is not None and stop <= 0.5, (rid, stop)
    assert run.t["line_back"] - run.t["router_back"] <= 5.0
    # the coordinator lost the router, not the agents: nobody dropped out of the line
    assert first_after(log_times(run.log("coordinator"), " lost ("), kill) > (
        run.t["partition"] - kill
    )
    restart = next(f for f in run.metrics["faults"] if f["kind"] == "router_restart")
    assert restart["recovered_s"] is not None, restart


def test_partition_stops_the_robot_the_line_goes_around_it_rejoins_at_the_tail(run: Run) -> None:
    part = run.t["partition"]
    stop = first_after(log_times(run.log(f"agent-{VICTIM}"), "watchdog stop"), part)
    assert stop is not None and stop <= 0.5, stop
    lost = first_after(log_times(run.log("coordinator"), f"robot {VICTIM} lost"), part)
    assert lost is not None and lost <= PARTITION_S, lost
    assert run.metrics["final_order"] == ["tb1", "tb3", VICTIM]
    assert run.metrics["min_distance_to_lost_m"] >= 0.3
    assert run.metrics["min_separation_m"] >= 0.5


# --- attacks: the access control ---------------------------------------------------------------


@pytest.mark.parametrize("attack", sorted(REFUSALS))
def test_a_client_without_a_site_certificate_is_refused(run: Run, attack: str) -> None:
    result = run.attacks[attack]
    assert result["opened"] is False and "Unable to connect" in result["error"], result
    assert REFUSALS[attack] in run.log("router").read_text(errors="replace")


def test_forgeries_with_a_valid_agent_certificate_reach_no_one(run: Run) -> None:
    result = run.attacks["agent_tb1_certificate"]
    assert result["opened"] is True
    sent = result["sent"]
    for what in ("references", "cmd_vel", "roster", "teleop", "frames"):
        assert sent[what] >= 20, sent
    assert sent["heard_real_references"] == 1  # it may hear the line, as tb1's agent does
    assert sent["heard_forbidden"] == 0  # but not tb2's commands or odometry
    assert run.observed["marks"] == []  # nobody heard a forgery (the observer hears everything)
    assert run.observed["last_frame_wall_s"] > run.t["attack_end"] + 1.0  # it did listen that long
    drops = service_drops(run)
    assert set(drops) == set(SERVICES) and not any(drops.values()), drops  # no service got one
    assert all(run.attack_running.values()), run.attack_running
