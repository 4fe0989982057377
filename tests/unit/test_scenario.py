from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from conga.kinds import LAIKAGO, MIXED_GAINS, TURTLEBOT3, default_gains
from conga.scenario import ScenarioError, initial_path, load, parse

SCENARIOS = sorted((Path(__file__).parents[2] / "deploy" / "scenarios").glob("*.toml"))


def minimal(**over: object) -> dict[str, object]:
    d: dict[str, object] = {
        "fleet": {"spacing_m": 1.0, "speed_mps": 0.18},
        "robots": [{"id": "a"}, {"id": "b"}],
    }
    d.update(over)
    return d


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_shipped_scenarios_load(path: Path) -> None:
    s = load(path)
    assert s.robots and s.fleet.spacing_m > 0


def test_defaults_and_gains_per_kind() -> None:
    s = parse(minimal())
    assert s.robot_ids == ("a", "b")
    assert s.robots[0].gains == TURTLEBOT3.gains and s.robots[0].law == "paper"
    assert s.robots[0].gains == default_gains("turtlebot3", ["turtlebot3", "turtlebot3"])
    assert s.mocap.profile == "optical" and s.mocap.rate_hz == 120.0
    assert s.run.clock == "lockstep"
    assert s.fleet.close_rate_mps == 0.08 and s.fleet.clearance_m == 0.5
    mixed = parse(minimal(robots=[{"id": "a"}, {"id": "b", "kind": "laikago"}]))
    assert all(r.gains == MIXED_GAINS for r in mixed.robots)
    quadrupeds = parse(
        minimal(robots=[{"id": "a", "kind": "laikago"}, {"id": "b", "kind": "laikago"}])
    )
    assert all(r.gains == LAIKAGO.gains for r in quadrupeds.robots)
    own = parse(minimal(robots=[{"id": "a", "gains": [1.0, 2.0, 3.0]}]))
    assert (own.robots[0].gains.lambda1, own.robots[0].gains.lambda3) == (1.0, 3.0)


def test_site_bounds_default_and_given() -> None:
    assert parse(minimal()).site.bounds_m == (-100.0, -100.0, 100.0, 100.0)
    assert parse(minimal(site={})).site.bounds_m == (-100.0, -100.0, 100.0, 100.0)
    s = parse(minimal(site={"bounds_m": [-5, -2.5, 30, 12.0]}))
    assert s.site.bounds_m == (-5.0, -2.5, 30.0, 12.0)
    assert all(type(v) is float for v in s.site.bounds_m)
    far = parse(minimal(site={"bounds_m": [1000.0, 2000.0, 1000.5, 2000.5]}))
    assert far.site.bounds_m == (1000.0, 2000.0, 1000.5, 2000.5)


def test_uwb_profile_defaults() -> None:
    s = parse(minimal(mocap={"profile": "uwb"}))
    assert s.mocap.rate_hz == 50.0 and s.mocap.noise_std_m == 0.1 and s.mocap.outlier_prob > 0


def test_teleop_script_parsed_and_sorted() -> None:
    s = parse(
        minimal(teleop={"script": [{"t_s": 5, "speed_mps": 0.1}, {"t_s": 2, "turn_rad": 0.3},
                                   {"t_s": 9, "stop": True}]})
    )  # fmt: skip
    assert [(t.t_s, t.kind, t.value) for t in s.teleop] == [
        (2.0, "turn", 0.3), (5.0, "speed", 0.1), (9.0, "stop", 0.0)
    ]  # fmt: skip


SITE_BAD_BOUNDS: list[object] = [
    [0.0, 0.0, 1.0],  # too few
    [0.0, 0.0, 1.0, 1.0, 2.0],  # too many
    "0 0 1 1",  # not a list
    {"x_min": 0},
    [0.0, 0.0, "1", 1.0],  # not a number
    [0.0, True, 1.0, 1.0],  # a bool is not a number
    [0.0, 0.0, float("nan"), 1.0],
    [0.0, 0.0, float("inf"), 1.0],
    [-float("inf"), 0.0, 1.0, 1.0],
    [1.0, 0.0, 1.0, 1.0],  # x_min == x_max
    [2.0, 0.0, 1.0, 1.0],  # x_min > x_max
    [0.0, 1.0, 1.0, 1.0],  # y_min == y_max
    [0.0, 3.0, 1.0, -3.0],  # y_min > y_max
]


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (minimal(fleet={"spacing_m": 1.0, "speed_mps": 0.1, "spacng": 2}), "unknown key 'spacng'"),
        (minimal(fleet={"speed_mps": 0.1}), r"\[fleet\] spacing_m: required"),
        (minimal(fleet={"spacing_m": -1, "speed_mps": 0.1}), r"spacing_m: must be > 0"),
        (minimal(fleet={"spacing_m": 1, "speed_mps": 0.1, "propagation": "x"}), "propagation"),
        (
            minimal(fleet={"spacing_m": 1, "speed_mps": 0.1, "close_rate_mps": -0.1}),
            "close_rate_mps: must be >= 0",
        ),
        (minimal(robots=[]), "at least one robot"),
        (minimal(robots=[{"id": "a"}, {"id": "a"}]), "duplicate robot ids"),
        (minimal(robots=[{"id": "a b"}]), r"#0 id"),
        (minimal(robots=[{"id": "a", "kind": "drone"}]), "kind: must be one of"),
        (minimal(mocap={"rate_hz": 0}), r"\[mocap\] rate_hz: must be > 0"),
        (minimal(mocap={"seed": -1}), "seed"),
        (minimal(mocap={"dropout_prob": 2}), "dropout_prob: must be <= 1"),
        (minimal(teleop={"script": [{"t_s": 1}]}), "exactly one of"),
        (minimal(teleop={"script": [{"t_s": 1, "turn_rad": 4.0}]}), "turn_rad: must be <"),
        (minimal(teleop={"script": [{"t_s": 1, "stop": 1}]}), "stop: must be true"),
        (
            minimal(faults={"events": [{"t_s": 1, "kind": "kill_agent", "robot": "z"}]}),
            "'z' is not",
        ),
        (minimal(faults={"events": [{"t_s": 1, "kind": "nuke"}]}), "kind: must be one of"),
        (
            minimal(faults={"events": [{"t_s": 1, "kind": "hang_agent", "robot": "a", "for": 2}]}),
            "unknown key 'for'; allowed: for_s",
        ),
        (minimal(faults={"events": [{"t_s": 1, "kind": "kill_agent"}]}), "needs robot"),
        (minimal(faults={"events": [{"t_s": 1, "kind": "mocap_delay"}]}), "needs ms"),
        (minimal(run={"clock": "sundial"}), r"\[run\] clock"),
        (minimal(path={"start": [0, "x"]}), r"\[path\] start"),
        (minimal(path={"goal_m": 1.0, "bend_m": 2.0}), "bend_m: must be <= goal_m"),
        (minimal(extra=1), "top level: unknown key 'extra'"),
        (minimal(fleet={"spacing_m": True, "speed_mps": 0.1}), "finite number"),
        (minimal(fleet={"spacing_m": float("nan"), "speed_mps": 0.1}), "finite number"),
        (minimal(site={"bound_m": [0, 0, 1, 1]}), r"\[site\]: unknown key 'bound_m'"),
        (minimal(site=[0, 0, 1, 1]), r"\[site\]: must be a table"),
        *(
            (minimal(site={"bounds_m": bad}), r"\[site\] bounds_m: must be \[x_min, y_min, x_max")
            for bad in SITE_BAD_BOUNDS
        ),
    ],
)
def test_bad_values_rejected_naming_the_key(data: dict[str, object], message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        parse(data)


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="not found"):
        load(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[fleet\nspacing_m = 1")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load(bad)


def test_unknown_robot_lookup_names_known_ids() -> None:
    s = parse(minimal())
    with pytest.raises(ScenarioError, match="known: a, b"):
        s.robot("r9")


def test_initial_path_places_fleet_behind_leader() -> None:
    s = parse(minimal(path={"start": [1.0, 2.0], "heading_rad": 0.5}))
    path, s_leader = initial_path(s)
    assert np.allclose(path.position(s_leader), [1.0, 2.0])
    assert s_leader - (len(s.robots) - 1) * s.fleet.spacing_m >= path.s_start_m
    assert np.isclose(path.heading(s_leader), 0.5)
    with_wps = parse(minimal(path={"start": [0.0, 0.0], "waypoints": [[2.0, 1.0], [4.0, 0.0]]}))
    p2, s2 = initial_path(with_wps)
    assert np.allclose(p2.position(s2), [0.0, 0.0], atol=1e-6)
    assert np.allclose(p2.position(p2.s_end_m), [4.0, 0.0])
