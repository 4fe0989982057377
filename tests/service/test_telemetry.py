"""Telemetry round trip: write .rrd files from several "processes", merge, read the numbers back."""

from __future__ import annotations

import itertools
import os
import pathlib
import signal
import socket
import subprocess
import sys
import textwrap
import time
import zlib
from collections.abc import Iterator

import numpy as np
import pytest

import services.telemetry as tm
from conga import entities
from conga.kinds import KINDS, LAIKAGO, TURTLEBOT3, Shape
from services.telemetry.writer import GENERIC_SHAPE

RUN_ID = "run-20260101-120000"
ROBOTS = ("r0", "r1")


def _stamps(n: int, seed: int) -> np.ndarray:
    """Strictly increasing, irregular stamps around 120 Hz, far from zero."""
    steps = np.random.default_rng(seed).integers(7_000_000, 9_500_000, size=n)
    return 1_700_000_000_000_000_000 + np.cumsum(steps).astype(np.int64)


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM, wait, then SIGKILL, always by pid."""
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)


def _free_ports(count: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_STREAM) for _ in range(count)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


# --- in-process writers: mocap_sim (truth, scene, path) and a robot agent (errors, commands) ----


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, object]]:
    run_dir = tmp_path_factory.mktemp("run")
    rng = np.random.default_rng(3)
    n = 400  # > max_buffered_rows below and > 3 s of stamps, so every flush path is taken
    t_mocap, t_agent = _stamps(n, seed=1), _stamps(n, seed=2)
    truth = rng.normal(size=(len(ROBOTS), n, 3))
    agent = rng.normal(size=(n, 10))  # e1 e2 e3 u omega ref_x ref_y ref_theta ref_s gap

    mocap = tm.Telemetry(
        run_id=RUN_ID, process="mocap_sim", rrd_path=run_dir / "mocap_sim.rrd", max_buffered_rows=64
    )
    mocap.log_event("run", "mocap started")  # before any set_time: untimed
    mocap.log_scene({"r0": "turtlebot3", "r1": "laikago"})
    for k in range(n):
        mocap.set_time(int(t_mocap[k]))
        for j, rid in enumerate(ROBOTS):
            mocap.log_truth(rid, *truth[j, k])
    mocap.log_path(np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.5]]))
    mocap.close()
    mocap.close()  # idempotent
    mocap.log_truth("r0", 0.0, 0.0, 0.0)  # after close: ignored, no error

    robot = tm.Telemetry(run_id=RUN_ID, process="robot_agent_r1", rrd_path=run_dir / "r1.rrd")
    for k in range(n):
        robot.set_time(int(t_agent[k]))
        e1, e2, e3, u, w, rx, ry, rth, rs, gap = agent[k]
        robot.log_errors("r1", e1, e2, e3)
        robot.log_command("r1", u, w)
        robot.log_reference("r1", rx, ry, rth, rs)
        robot.log_measured_pose("r1", rx, ry, rth)
        robot.log_gap("r1", gap)
        robot.log_scalar("robots/r1/loop/latency_s", e1 * 1e-3)
        if k == 123:
            robot.log_event("mode", "r1 promoted to leader")
    robot.close()

    launcher = tm.Telemetry(run_id=RUN_ID, process="launcher", rrd_path=run_dir / "launcher.rrd")
    launcher.send_blueprint(list(ROBOTS))
    launcher.close()

    parts = [run_dir / "mocap_sim.rrd", run_dir / "r1.rrd", run_dir / "launcher.rrd"]
    merged = run_dir / "recording.rrd"
    tm.merge_recordings(parts, merged)
    yield {
        "parts": parts,
        "data": tm.read_recording(merged),
        "t_mocap": t_mocap,
        "t_agent": t_agent,
        "truth": truth,
        "agent": agent,
    }


def test_merged_recording_has_one_id_every_process_and_a_blueprint(
    two_process_run: dict[str, object],
) -> None:
    data = two_process_run["data"]
    assert isinstance(data, tm.RecordingData)
    assert data.recording_id == RUN_ID
    assert data.application_id == tm.APP_ID
    assert data.processes() == ["launcher", "mocap_sim", "robot_agent_r1"]
    assert data.has_blueprint
    parts = two_process_run["parts"]
    assert isinstance(parts, list)
    assert [tm.read_recording(p).processes() for p in parts] == [
        ["mocap_sim"],
        ["robot_agent_r1"],
        ["launcher"],
    ]


def test_series_values_and_stamps_are_exact_after_merge(two_process_run: dict[str, object]) -> None:
    data = two_process_run["data"]
    assert isinstance(data, tm.RecordingData)
    t_mocap, t_agent = two_process_run["t_mocap"], two_process_run["t_agent"]
    truth, agent = two_process_run["truth"], two_process_run["agent"]
    assert isinstance(truth, np.ndarray) and isinstance(agent, np.ndarray)
    for j, rid in enumerate(ROBOTS):
        for i, name in enumerate(("x", "y", "theta")):
            t, v = data.series(entities.robot_series(rid, "truth", name))
            assert t.dtype == np.int64 and v.dtype == np.float64
            np.testing.assert_array_equal(t, t_mocap)
            np.testing.assert_array_equal(v, truth[j, :, i])
    expected = {
        "robots/r1/errors/e1": agent[:, 0],
        "robots/r1/errors/e2": agent[:, 1],
        "robots/r1/errors/e3": agent[:, 2],
        "robots/r1/cmd/u": agent[:, 3],
        "robots/r1/cmd/omega": agent[:, 4],
        "robots/r1/reference/x": agent[:, 5],
        "robots/r1/reference/y": agent[:, 6],
        "robots/r1/reference/theta": agent[:, 7],
        "robots/r1/reference/s": agent[:, 8],
        "spacing/r1": agent[:, 9],
        "robots/r1/loop/latency_s": agent[:, 0] * 1e-3,
    }
    for entity, values in expected.items():
        t, v = data.series(entity)
        np.testing.assert_array_equal(t, t_agent, err_msg=entity)
        np.testing.assert_array_equal(v, values, err_msg=entity)
    assert sorted(data.series_entities()) == sorted([*expected, *_truth_series()])


def _truth_series() -> list[str]:
    return [entities.robot_series(r, "truth", n) for r in ROBOTS for n in ("x", "y", "theta")]


def test_text_events_entity_paths_and_unknown_series(two_process_run: dict[str, object]) -> None:
    data = two_process_run["data"]
    t_agent = two_process_run["t_agent"]
    assert isinstance(data, tm.RecordingData) and isinstance(t_agent, np.ndarray)
    assert data.text_events() == [
        (tm.UNTIMED_NS, "events/run", "mocap started"),
        (int(t_agent[123]), "events/mode", "r1 promoted to leader"),
    ]
    documented = {
        "world",
        "world/ground",
        "world/path",
        *(f"world/robots/{r}/{leaf}" for r in ROBOTS for leaf in ("truth", "trail")),
        "world/robots/r1/measured",
        "world/robots/r1/reference",
        "meta/process/mocap_sim",
        "meta/process/robot_agent_r1",
        "meta/process/launcher",
        "events/run",
        "events/mode",
    }
    assert documented <= set(data.entity_paths())
    built = {entities.WORLD, entities.GROUND, entities.PATH, entities.event("run")}
    built |= {entities.world_robot(r, leaf) for r in ROBOTS for leaf in ("truth", "trail")}
    built |= {entities.world_robot("r1", "measured"), entities.process("launcher")}
    assert built <= documented  # the writer's paths are the library's
    assert not any(e.startswith("/") or e.startswith("__") for e in data.entity_paths())
    with pytest.raises(tm.TelemetryError, match="robots/r9/errors/e1"):
        data.series("robots/r9/errors/e1")


def test_truth_pose_and_bounded_trail_are_logged_as_geometry(
    two_process_run: dict[str, object],
) -> None:
    # Geometry has no accessor in RecordingData, so read the raw chunks (float32 in rerun).
    from rerun.chunk import RrdReader

    parts = two_process_run["parts"]
    truth = two_process_run["truth"]
    assert isinstance(parts, list) and isinstance(truth, np.ndarray)
    translations, quaternions, trail_lengths = [], [], []
    for chunk in RrdReader(parts[0]).stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/world/robots/r0/truth" and not chunk.is_static:
            translations += [row[0] for row in batch.column("Transform3D:translation").to_pylist()]
            quaternions += [row[0] for row in batch.column("Transform3D:quaternion").to_pylist()]
        if chunk.entity_path == "/world/robots/r0/trail" and not chunk.is_static:
            trail_lengths += [
                len(row[0]) for row in batch.column("LineStrips3D:strips").to_pylist()
            ]
    # The map's shapes are decimated: a row whenever 0.1 s of sim_time passed since the last one.
    stamps = two_process_run["t_mocap"]
    assert isinstance(stamps, np.ndarray)
    shown = [0]
    for k in range(1, len(stamps)):
        if stamps[k] - stamps[shown[-1]] >= 100_000_000:
            shown.append(k)
    assert 25 <= len(shown) <= 40  # ~3.3 s of stamps
    xyz = np.array(translations)
    np.testing.assert_allclose(xyz[:, :2], truth[0, shown, :2], atol=1e-6)
    np.testing.assert_array_equal(xyz[:, 2], 0.0)
    theta = 2.0 * np.arctan2(np.array(quaternions)[:, 2], np.array(quaternions)[:, 3])
    np.testing.assert_allclose(np.angle(np.exp(1j * (theta - truth[0, shown, 2]))), 0.0, atol=1e-6)
    # Random-walk truth moves > trail spacing every tick, so the trail fills up to its bound.
    assert max(trail_lengths) == 200
    assert 4 <= len(trail_lengths) <= 16  # about one per 0.5 s flush over ~3.3 s (and 64 rows)


# --- real processes -------------------------------------------------------------------------------

_WRITER = textwrap.dedent(
    """
    import pathlib, sys
    from services.telemetry import Telemetry
    run_id, process, path, offset = sys.argv[1:5]
    offset = int(offset)
    tel = Telemetry(run_id=run_id, process=process, rrd_path=pathlib.Path(path))
    for k in range(300):
        tel.set_time(1_000_000_000 + 8_333_333 * k + offset)
        tel.log_gap(process, 0.5 + k / 1024 + offset)
    tel.log_event("lifecycle", process + " done")
    tel.close()
    """
)


def test_separate_processes_merge_into_one_recording(tmp_path: pathlib.Path) -> None:
    writers = {"p_a": 0, "p_b": 1}
    procs = {
        name: subprocess.Popen(
            [sys.executable, "-c", _WRITER, RUN_ID, name, str(tmp_path / f"{name}.rrd"), str(off)]
        )
        for name, off in writers.items()
    }
    try:
        codes = {name: proc.wait(timeout=60) for name, proc in procs.items()}
    finally:
        for proc in procs.values():
            _stop(proc)
    assert codes == {"p_a": 0, "p_b": 0}
    merged = tmp_path / "recording.rrd"
    tm.merge_recordings([tmp_path / "p_a.rrd", tmp_path / "p_b.rrd"], merged)
    data = tm.read_recording(merged)
    assert data.recording_id == RUN_ID
    assert data.processes() == ["p_a", "p_b"]
    k = np.arange(300)
    for name, off in writers.items():
        t, v = data.series(f"spacing/{name}")
        np.testing.assert_array_equal(t, 1_000_000_000 + 8_333_333 * k + off)
        np.testing.assert_array_equal(v, 0.5 + k / 1024 + off)
    assert [e[1:] for e in data.text_events()] == [
        ("events/lifecycle", "p_a done"),
        ("events/lifecycle", "p_b done"),
    ]


# --- live viewer server ---------------------------------------------------------------------------


def _listening_addresses(pid: int, port: int) -> list[str]:
    """LISTEN sockets on `port` owned by `pid`, as hex local addresses from /proc/net/tcp{,6}."""
    inodes = set()
    for fd in pathlib.Path(f"/proc/{pid}/fd").iterdir():
        target = os.readlink(fd) if fd.is_symlink() else ""
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in pathlib.Path(table).read_text().splitlines()[1:]:
            cols = line.split()
            address, port_hex = cols[1].rsplit(":", 1)
            if cols[3] == "0A" and int(port_hex, 16) == port and cols[9] in inodes:
                found.append(address)
    return found


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the saver is still writing
def test_viewer_server_binds_loopback_only_and_receives_data(tmp_path: pathlib.Path) -> None:
    port, saver_port = _free_ports(2)
    with (tmp_path / "server.log").open("wb") as log:
        server = tm.start_viewer_server(port, log_file=log)
    saver: subprocess.Popen[bytes] | None = None
    try:
        assert _listening_addresses(server.pid, port) == ["0100007F"]  # 127.0.0.1, nothing else
        tel = tm.Telemetry(
            run_id=RUN_ID, process="launcher", rrd_path=None, viewer_url=tm.viewer_url(port)
        )
        for k in range(50):
            tel.set_time(5_000_000 * k)
            tel.log_gap("r1", k / 8)
        tel.close()
        # A headless client: the CLI pulls the server's buffer and writes it to a file.
        out = tmp_path / "live.rrd"
        cmd = [*tm.rerun_cli_command(), tm.viewer_url(port), "--save", str(out)]
        cmd += ["--bind", "127.0.0.1", "--port", str(saver_port)]
        saver = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        values = _wait_for_series(out, "spacing/r1", count=50)
        np.testing.assert_array_equal(values, np.arange(50) / 8)
    finally:
        if saver is not None:
            _stop(saver)
        _stop(server)
    assert server.returncode is not None


def _wait_for_series(path: pathlib.Path, entity: str, *, count: int) -> np.ndarray:
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        time.sleep(0.2)
        try:
            data = tm.read_recording(path)
        except tm.TelemetryError:
            continue  # not written yet, or the last message is still incomplete
        if entity in data.series_entities() and len(data.series(entity)[1]) == count:
            return data.series(entity)[1]
    raise AssertionError(f"{entity} with {count} rows never arrived in {path}")


def test_viewer_server_refuses_a_taken_port() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        with pytest.raises(tm.TelemetryError, match="taken"):
            tm.start_viewer_server(busy.getsockname()[1])


# --- errors ---------------------------------------------------------------------------------------


def test_merge_failure_carries_cli_stderr(tmp_path: pathlib.Path) -> None:
    part = tmp_path / "a.rrd"
    tel = tm.Telemetry(run_id=RUN_ID, process="a", rrd_path=part)
    tel.close()
    with pytest.raises(tm.TelemetryError, match="No such file or directory"):
        tm.merge_recordings([part], tmp_path / "missing_dir" / "recording.rrd")
    with pytest.raises(tm.TelemetryError, match=r"missing \.rrd"):
        tm.merge_recordings([tmp_path / "nope.rrd"], tmp_path / "recording.rrd")


def test_bad_inputs_fail_fast_with_named_error(tmp_path: pathlib.Path) -> None:
    tel = tm.Telemetry(run_id=RUN_ID, process="agent", rrd_path=tmp_path / "x.rrd")
    try:
        with pytest.raises(tm.TelemetryError, match="set_time"):
            tel.log_errors("r0", 0.0, 0.0, 0.0)
        with pytest.raises(tm.TelemetryError, match=">= 0"):
            tel.set_time(-1)
        tel.set_time(0)
        # entity paths are conga.entities': a bad id is its EntityError, naming the id
        with pytest.raises(entities.EntityError, match="robot id 'r 0'"):
            tel.log_command("r 0", 0.0, 0.0)
        with pytest.raises(tm.TelemetryError, match="shape"):
            tel.log_path(np.zeros((5, 3)))
    finally:
        tel.close()
    with pytest.raises(tm.TelemetryError, match="viewer_url"):
        tm.Telemetry(run_id=RUN_ID, process="p", rrd_path=None, viewer_url="http://127.0.0.1:1")
    (tmp_path / "garbage.rrd").write_bytes(b"not an rrd")
    with pytest.raises(tm.TelemetryError, match="cannot read"):
        tm.read_recording(tmp_path / "garbage.rrd")


def test_disabled_telemetry_writes_nothing(tmp_path: pathlib.Path) -> None:
    tel = tm.Telemetry(run_id=RUN_ID, process="quiet", rrd_path=None)
    tel.log_truth("r0", 1.0, 2.0, 0.5)  # no sink: ignored, even before set_time
    tel.close()
    assert list(tmp_path.iterdir()) == []


def test_shapes_and_blueprint() -> None:
    assert tm.shape_for_kind("turtlebot3") == Shape(length_m=0.14, width_m=0.14, height_m=0.19)
    assert tm.shape_for_kind("laikago") == Shape(length_m=0.6, width_m=0.3, height_m=0.4)
    assert tm.shape_for_kind("turtlebot3") is TURTLEBOT3.shape
    assert tm.shape_for_kind("laikago") is LAIKAGO.shape
    assert all(tm.shape_for_kind(name) is kind.shape for name, kind in KINDS.items())
    assert tm.shape_for_kind("hovercraft") is GENERIC_SHAPE
    assert Shape(length_m=0.3, width_m=0.3, height_m=0.3) == GENERIC_SHAPE
    assert tm.viewer_url(9877) == "rerun+http://127.0.0.1:9877/proxy"
    assert tm.default_blueprint(["r0", "r1", "r2"]) is not None
    with pytest.raises(entities.EntityError, match="robot id 'bad/id'"):
        tm.default_blueprint(["bad/id"])


# --- when buffers go out: spread over frames, each process at its own phase ---------------------


def _send_frames_from(
    tel: tm.Telemetry, epoch_ns: int, frames: int, dt_ns: int
) -> list[tuple[int, int]]:
    return _send_frames(tel, robots=1, frames=frames, dt_ns=dt_ns, epoch_ns=epoch_ns)


def _send_frames(
    tel: tm.Telemetry, robots: int, frames: int, dt_ns: int, epoch_ns: int = 0
) -> list[tuple[int, int]]:
    """(frame, rows sent) of every send while ``robots`` robots log a truth and a gap per frame."""
    sent: list[tuple[int, int]] = []
    k_now = [0]
    real = tel._send

    def spy(group: object) -> None:
        sent.append((k_now[0], len(group.rows)))  # type: ignore[attr-defined]
        real(group)  # type: ignore[arg-type]

    tel._send = spy  # type: ignore[method-assign]
    for k in range(frames):
        k_now[0] = k
        tel.set_time(epoch_ns + k * dt_ns)
        tel.set_time(epoch_ns + k * dt_ns)  # a second call in the same frame sends nothing more
        for i in range(robots):
            tel.log_truth(f"r{i}", 0.01 * k, 0.0, 0.0)
            tel.log_gap(f"r{i}", 1.0)
    tel._send = real  # type: ignore[method-assign]  (close() flushes the rest: not counted)
    return sent


def test_a_period_goes_out_spread_over_half_a_period_of_frames(tmp_path: pathlib.Path) -> None:
    dt_ns = 8_333_333  # 120 Hz: 0.5 s is 60 frames, so 30 to send a period's 16 groups in
    tel = tm.Telemetry(run_id=RUN_ID, process="p", rrd_path=tmp_path / "p.rrd", flush_phase_s=0.0)
    sent = _send_frames(tel, robots=8, frames=600, dt_ns=dt_ns)
    tel.close()
    per_frame = np.bincount([k for k, _ in sent], minlength=600)
    assert per_frame.max() == 1  # one group a frame: 16 groups fit in 30 frames
    # Nothing waits longer than a period and a half: every row sent but the last period's.
    assert 8 * 2 * (600 - 90) <= sum(rows for _, rows in sent) < 8 * 2 * 600
    # Every group of a period is out within half a period after it ended.
    starts = np.nonzero(per_frame)[0]
    periods = np.split(starts, np.nonzero(np.diff(starts) > 20)[0] + 1)
    assert len(periods) >= 9
    assert all(p[-1] - p[0] < 30 for p in periods)
    # More groups than frames in half a period: several a frame (here 80 groups: 3 a frame
    # wanted, 2 allowed by max_sends_per_tick = 4 sends: a truth is 3, a gap 1), done in time.
    tel2 = tm.Telemetry(run_id=RUN_ID, process="q", rrd_path=tmp_path / "q.rrd", flush_phase_s=0.0)
    sent2 = _send_frames(tel2, robots=40, frames=300, dt_ns=dt_ns)
    tel2.close()
    per_frame2 = np.bincount([k for k, _ in sent2], minlength=300)
    assert per_frame2.max() == 2
    starts2 = np.nonzero(per_frame2)[0]
    periods2 = np.split(starts2, np.nonzero(np.diff(starts2) > 5)[0] + 1)
    assert len(periods2) >= 4 and all(p[-1] - p[0] < 60 for p in periods2)


def test_each_process_flushes_at_its_own_phase(tmp_path: pathlib.Path) -> None:
    dt_ns = 8_333_333
    first: dict[str, int] = {}
    for name in ("mocap_sim", "coordinator", "robot_agent_tb0", "robot_agent_tb1"):
        tel = tm.Telemetry(run_id=RUN_ID, process=name, rrd_path=tmp_path / f"{name}.rrd")
        sent = _send_frames(tel, robots=1, frames=200, dt_ns=dt_ns)
        tel.close()
        first[name] = sent[0][0]
        # The schedule keeps its phase: later periods start 60 or 61 frames apart.
        starts = [k for i, (k, _) in enumerate(sent) if i == 0 or k - sent[i - 1][0] > 20]
        assert all(59 <= b - a <= 61 for a, b in itertools.pairwise(starts))
    assert len(set(first.values())) == len(first)  # four processes, four different frames
    assert all(0 <= k <= 61 for k in first.values())
    fixed = tm.Telemetry(run_id=RUN_ID, process="x", rrd_path=tmp_path / "x.rrd", flush_phase_s=0.2)
    assert _send_frames(fixed, robots=1, frames=100, dt_ns=dt_ns)[0][0] == 25  # first >= 0.2 s
    fixed.close()
    # Stamps on a mocap system's clock (its epoch, not 0): the phase holds on that clock too.
    for name in ("coordinator", "robot_agent_tb0"):
        epoch = 1_765_632_000_123_456_789
        tel = tm.Telemetry(run_id=RUN_ID, process=name, rrd_path=tmp_path / f"e{name}.rrd")
        sent = _send_frames_from(tel, epoch, frames=200, dt_ns=dt_ns)
        tel.close()
        k0 = sent[0][0]
        phase = zlib.crc32(name.encode()) % 500_000_000
        assert (
            epoch + k0 * dt_ns - phase
        ) % 500_000_000 < dt_ns  # the first frame past a period end
    with pytest.raises(tm.TelemetryError, match="flush_phase_s"):
        tm.Telemetry(run_id=RUN_ID, process="x", rrd_path=None, flush_phase_s=0.5)


def test_a_frames_share_can_wait_until_its_messages_are_out(tmp_path: pathlib.Path) -> None:
    """mocap_sim sets the time before it publishes a frame and sends the recording after."""
    tel = tm.Telemetry(run_id=RUN_ID, process="m", rrd_path=tmp_path / "m.rrd", flush_phase_s=0.0)
    sends: list[int] = []
    real = tel._send

    def spy(group: object) -> None:
        sends.append(k)
        real(group)  # type: ignore[arg-type]

    tel._send = spy  # type: ignore[method-assign]
    dt_ns = 8_333_333
    at_first: list[int] = []
    for k in range(130):
        tel.set_time(k * dt_ns, send=False)
        at_first.append(len(sends))
        tel.log_truth("r0", 0.01 * k, 0.0, 0.0)
        tel.set_time(k * dt_ns)  # the frame's share goes now
        tel.set_time(k * dt_ns)  # ... once
    tel._send = real  # type: ignore[method-assign]
    tel.close()
    # One group (r0's truth) per period: the first frames at or after 0.5 s and 1.0 s.
    assert sends == [61, 121]
    assert at_first[61] == 0 and at_first[62] == 1  # nothing went out at the send=False call
