"""mocap_sim's localisation model: noise statistics, seeding, dropouts, outliers, latency, faults;
and the Frame messages its measurements make (services/simulation/frames.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conga.messages import BodyPose, Frame, checked
from conga.scenario import parse
from services.simulation.frames import SOURCE, FrameMaker
from services.simulation.noise import (
    Measurement,
    MocapModel,
    NoiseConfig,
    NoiseError,
    latency_ticks,
    robot_rng,
)

DT_NS = 20_000_000  # 50 Hz
TRUTH = (1.0, -2.0, 3.0)  # close to +pi, so heading noise must wrap
N = 20_000


def run(model: MocapModel, ticks: int, ids: tuple[str, ...] = ("r0",)) -> list[Measurement]:
    out = []
    for k in range(ticks):
        out += model.step(k, dict.fromkeys(ids, TRUTH))
    return out


def errors(frames: list[Measurement]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    dx = np.array([f.x_m - TRUTH[0] for f in frames])
    dy = np.array([f.y_m - TRUTH[1] for f in frames])
    dth = np.array([math.remainder(f.theta_rad - TRUTH[2], 2 * math.pi) for f in frames])
    return dx, dy, dth


def test_gaussian_noise_has_the_configured_mean_and_std() -> None:
    model = MocapModel(
        NoiseConfig(noise_std_m=0.01, noise_std_rad=0.05, seed=1), ["r0"], dt_ns=DT_NS
    )
    frames = run(model, N)
    assert len(frames) == N
    dx, dy, dth = errors(frames)
    # std of a std estimate is std / sqrt(2N) = 0.5 %; the mean's is std / sqrt(N) = 0.7 %.
    for err, std in ((dx, 0.01), (dy, 0.01), (dth, 0.05)):
        assert np.std(err) == pytest.approx(std, rel=0.03)
        assert abs(np.mean(err)) < 4 * std / math.sqrt(N)
    assert np.corrcoef(dx, dy)[0, 1] == pytest.approx(0.0, abs=0.04)
    assert all(-math.pi < f.theta_rad <= math.pi for f in frames)
    # pi - 3 is 2.8 sigma: about 0.23 % of the headings wrap past +pi to near -pi.
    assert np.mean([f.theta_rad < 0 for f in frames]) > 0.001


def test_a_seed_gives_the_same_stream_and_another_seed_does_not() -> None:
    def xs(seed: int) -> list[float]:
        model = MocapModel(NoiseConfig(noise_std_m=0.01, seed=seed), ["r0"], dt_ns=DT_NS)
        return [f.x_m for f in run(model, 50)]

    assert xs(3) == xs(3)
    assert xs(3) != xs(4)


def test_adding_or_reordering_robots_leaves_a_robots_noise_unchanged() -> None:
    cfg = NoiseConfig(noise_std_m=0.01, noise_std_rad=0.01, dropout_prob=0.1, seed=5)
    alone = run(MocapModel(cfg, ["r0"], dt_ns=DT_NS), 200)
    crowd = run(MocapModel(cfg, ["a", "r0", "z"], dt_ns=DT_NS), 200, ("z", "r0", "a"))
    assert [f for f in crowd if f.robot_id == "r0"] == alone
    # ...and robots get independent streams.
    assert [f.x_m for f in crowd if f.robot_id == "a"] != [f.x_m for f in alone]


def test_changing_the_dropout_rate_keeps_the_noise_of_kept_frames() -> None:
    clean = {
        f.tick: f for f in run(MocapModel(NoiseConfig(noise_std_m=0.01), ["r0"], dt_ns=DT_NS), 500)
    }
    lossy = run(
        MocapModel(NoiseConfig(noise_std_m=0.01, dropout_prob=0.3), ["r0"], dt_ns=DT_NS), 500
    )
    assert 0 < len(lossy) < 500
    assert all(f == clean[f.tick] for f in lossy)


def test_dropout_rate_matches_the_probability() -> None:
    model = MocapModel(NoiseConfig(dropout_prob=0.2, seed=2), ["r0"], dt_ns=DT_NS)
    kept = len(run(model, N))
    # Binomial std of the rate: sqrt(0.2 * 0.8 / N) = 0.28 %.
    assert 1 - kept / N == pytest.approx(0.2, abs=0.012)


def test_uwb_outliers_jump_half_to_two_metres_at_the_configured_rate() -> None:
    cfg = NoiseConfig(noise_std_m=0.01, outlier_prob=0.05, seed=9)
    frames = run(MocapModel(cfg, ["r0"], dt_ns=DT_NS), N)
    dist = np.hypot(*errors(frames)[:2])
    flagged = np.array([f.outlier for f in frames])
    assert flagged.mean() == pytest.approx(0.05, abs=0.006)
    assert np.all(dist[~flagged] < 6 * 0.01 * math.sqrt(2))
    jumps = dist[flagged]
    assert jumps.min() > 0.5 - 0.06 and jumps.max() < 2.0 + 0.06
    assert np.median(jumps) == pytest.approx(1.25, abs=0.1)  # uniform radius in [0.5, 2]


def test_profiles_map_to_the_models_numbers() -> None:
    def cfg(profile: str) -> NoiseConfig:
        spec = parse(
            {
                "fleet": {"spacing_m": 1.0, "speed_mps": 0.1},
                "robots": [{"id": "r0"}],
                "mocap": {"profile": profile},
            }
        )
        return NoiseConfig.from_spec(spec.mocap)

    assert (cfg("optical").noise_std_m, cfg("optical").outlier_prob) == (0.001, 0.0)
    assert (cfg("uwb").noise_std_m, cfg("uwb").outlier_prob, cfg("uwb").latency_ms) == (
        0.1,
        0.005,
        10.0,
    )


@pytest.mark.parametrize(
    ("latency_ms", "dt_ns", "ticks"),
    [
        (3.0, 8_333_333, 0),
        (10.0, 20_000_000, 1),
        (60.0, 20_000_000, 3),
        (29.0, 20_000_000, 1),
        (0.0, DT_NS, 0),
    ],
)
def test_latency_rounds_half_up_to_whole_ticks(latency_ms: float, dt_ns: int, ticks: int) -> None:
    assert latency_ticks(latency_ms, dt_ns) == ticks


def test_frame_j_is_published_at_j_plus_latency_and_frame_0_at_once() -> None:
    model = MocapModel(NoiseConfig(latency_ms=60.0), ["r0"], dt_ns=DT_NS)
    published: dict[int, int] = {}
    for k in range(20):
        for f in model.step(k, {"r0": TRUTH}):
            assert f.due_tick == k
            published[f.tick] = k
    assert published == {0: 0, **{j: j + 3 for j in range(1, 17)}}
    assert model.pending("r0") == 3


def test_a_forced_dropout_window_silences_one_robot_only() -> None:
    model = MocapModel(NoiseConfig(), ["r0", "r1"], dt_ns=DT_NS)
    model.set_dropout("r0", until_s=0.5)  # ticks 0..24
    frames = run(model, 50, ("r0", "r1"))
    assert sorted(f.tick for f in frames if f.robot_id == "r0") == list(range(25, 50))
    assert sorted(f.tick for f in frames if f.robot_id == "r1") == list(range(50))
    with pytest.raises(NoiseError, match="r7"):
        model.set_dropout("r7", until_s=1.0)


def test_an_extra_delay_holds_frames_back_then_releases_them_in_order() -> None:
    model = MocapModel(NoiseConfig(latency_ms=20.0), ["r0"], dt_ns=DT_NS)  # 1 tick
    model.set_extra_delay(100.0, until_s=0.2)  # frames of ticks < 10 take 6 ticks
    released: list[tuple[int, int]] = []
    for k in range(30):
        released += [(f.tick, k) for f in model.step(k, {"r0": TRUTH})]
    ticks = [t for t, _ in released]
    assert ticks == list(range(29))  # every frame, oldest first, none twice
    at = dict(released)
    assert at[0] == 0 and all(at[j] == j + 6 for j in range(1, 10))
    # Frames after the window would be due at j + 1 but cannot overtake frame 9 (due at 15).
    assert all(at[j] == 15 for j in range(10, 15))
    assert all(at[j] == j + 1 for j in range(15, 29))


def test_robot_streams_are_pinned_to_seed_and_id() -> None:
    # From a sha256 of the id (never Python's per-process hash()), so every process and every
    # run draws the same numbers: these values are a regression pin.
    assert robot_rng(7, "tb0").random() == pytest.approx(0.3236162678469793, abs=1e-15)
    assert robot_rng(7, "tb1").random() == pytest.approx(0.09738960473584846, abs=1e-15)


@pytest.mark.parametrize(
    "bad",
    [
        {"noise_std_m": -0.1},
        {"noise_std_rad": math.nan},
        {"dropout_prob": 1.5},
        {"outlier_prob": -0.01},
        {"outlier_min_m": 1.0, "outlier_max_m": 0.5},
        {"seed": -1},
        {"latency_ms": math.inf},
    ],
)
def test_bad_parameters_are_rejected_naming_the_field(bad: dict[str, float]) -> None:
    with pytest.raises(NoiseError, match=next(iter(bad))):
        NoiseConfig(**bad)  # type: ignore[arg-type]


def test_measurements_due_at_a_tick_make_its_frames_oldest_first() -> None:
    """Each frame is one measured tick (number and stamp), sent at the tick it comes out; a robot
    without a measurement in it is in it, valid False; ``seq`` counts frames of the epoch."""
    ids = ("r0", "r1", "r2")
    maker = FrameMaker(ids, dt_ns=DT_NS, epoch=42)

    def measured(rid: str, tick: int, due: int) -> Measurement:
        return Measurement(
            robot_id=rid, tick=tick, due_tick=due, x_m=0.1 * tick, y_m=-1.0, theta_rad=0.5,
            outlier=False,
        )  # fmt: skip

    (first,) = maker.frames(0, [measured(rid, 0, 0) for rid in ids])
    assert checked(first) == first
    assert (first.seq, first.frame, first.stamp_ns, first.sent_ns) == (0, 0, 0, 0)
    assert (first.source, first.epoch) == (SOURCE, 42) and first.wall_ns > 0
    assert first.bodies == tuple(BodyPose(rid, 0.0, -1.0, 0.5, True) for rid in ids)
    # r1 dropped out of frame 1 (measured at tick 1, out at tick 4: 3 ticks of latency)
    (second,) = maker.frames(4, [measured("r2", 1, 4), measured("r0", 1, 4)])
    assert (second.seq, second.frame, second.stamp_ns, second.sent_ns) == (
        1, 1, DT_NS, 4 * DT_NS,
    )  # fmt: skip
    assert second.bodies == (
        BodyPose("r0", 0.1, -1.0, 0.5, True),
        BodyPose("r1", 0.0, 0.0, 0.0, False),
        BodyPose("r2", 0.1, -1.0, 0.5, True),
    )
    assert second.body("r1") == BodyPose("r1", 0.0, 0.0, 0.0, False)
    # A delay window ends: the frames it held back come out together, oldest first.
    held = [measured(rid, j, 9) for j in (7, 5, 6) for rid in ids]
    out = maker.frames(9, held)
    assert [(f.seq, f.frame, f.stamp_ns, f.sent_ns) for f in out] == [
        (2 + i, j, j * DT_NS, 9 * DT_NS) for i, j in enumerate((5, 6, 7))
    ]
    assert all(isinstance(f, Frame) and checked(f) == f for f in out)
    assert all([b.valid for b in f.bodies] == [True] * 3 for f in out)
