"""The rerun CLI: a live viewer server bound to loopback, merging recordings, and the viewer on a
finished run (`conga replay`), bound to loopback too."""

from __future__ import annotations

import importlib.util
import os
import pathlib
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from typing import IO, Final

from conga import entities
from services.telemetry.errors import TelemetryError

LOOPBACK_IP: Final = "127.0.0.1"
_ENV_OFF: Final = {"RERUN_ANALYTICS": "0", "RERUN_TELEMETRY_ENABLED": "false"}


def _cli_env() -> dict[str, str]:
    return {**os.environ, **_ENV_OFF}


def rerun_cli_command() -> list[str]:
    """The rerun CLI: its real binary when found, so a Popen's pid is the server's own pid."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = pathlib.Path(spec.origin).with_name("rerun")
        if os.access(binary, os.X_OK):
            return [str(binary)]
    script = pathlib.Path(sys.executable).with_name("rerun")
    if os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", "rerun"]


def viewer_url(port: int) -> str:
    return f"rerun+http://{LOOPBACK_IP}:{port}/proxy"


def start_viewer_server(
    port: int,
    *,
    log_file: IO[bytes] | None = None,
    memory_limit: str = "1GiB",
    startup_timeout_s: float = 10.0,
) -> subprocess.Popen[bytes]:
    """Start a `rerun --serve-grpc` proxy bound to 127.0.0.1:port and wait until it listens.

    The caller owns the process: stop it by pid (terminate, wait, kill). Connect processes with
    `Telemetry(viewer_url=viewer_url(port))` and a person with `rerun --bind 127.0.0.1 --connect
    rerun+http://127.0.0.1:PORT/proxy`.
    """
    if not 0 < port < 65536:
        raise TelemetryError(f"viewer port must be in 1..65535, got {port}")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((LOOPBACK_IP, port))
        except OSError as err:
            raise TelemetryError(f"viewer port {port} on {LOOPBACK_IP} is taken: {err}") from err
    cmd = [*rerun_cli_command(), "--serve-grpc", "--bind", LOOPBACK_IP, "--port", str(port)]
    cmd += ["--server-memory-limit", memory_limit]
    out = log_file if log_file is not None else subprocess.DEVNULL
    proc = subprocess.Popen(cmd, stdout=out, stderr=out, stdin=subprocess.DEVNULL, env=_cli_env())
    deadline = time.monotonic() + startup_timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            socket.create_connection((LOOPBACK_IP, port), timeout=0.2).close()
            return proc
        except OSError:
            time.sleep(0.05)
    code = proc.poll()
    if code is None:
        proc.kill()
        proc.wait()
    raise TelemetryError(
        f"rerun viewer server did not listen on {LOOPBACK_IP}:{port} (exit {code})"
    )


def merge_recordings(
    inputs: Sequence[pathlib.Path], output: pathlib.Path, *, timeout_s: float = 300.0
) -> None:
    """`rerun rrd optimize inputs -o output`: the parts merged into one recording, their small
    live chunks compacted into large ones (a third of the bytes; nothing dropped). Raises
    TelemetryError with the CLI's stderr."""
    if not inputs:
        raise TelemetryError("merge_recordings needs at least one input .rrd")
    missing = [str(p) for p in inputs if not p.is_file()]
    if missing:
        raise TelemetryError(f"cannot merge, missing .rrd files: {', '.join(missing)}")
    if any(p.resolve() == output.resolve() for p in inputs):
        raise TelemetryError(f"merge output {output} is also an input")
    cmd = [*rerun_cli_command(), "rrd", "optimize", *map(str, inputs), "-o", str(output)]
    try:
        done = subprocess.run(
            cmd, capture_output=True, text=True, env=_cli_env(), timeout=timeout_s, check=False
        )
    except subprocess.TimeoutExpired as err:
        raise TelemetryError(f"rerun rrd optimize took longer than {timeout_s} s") from err
    if done.returncode != 0 or not output.is_file():
        raise TelemetryError(
            f"rerun rrd optimize failed (exit {done.returncode}): {done.stderr.strip()[-2000:]}"
        )


def replay_command(
    rrd: pathlib.Path,
    blueprint_rbl: pathlib.Path | None = None,
    *,
    port: int | None = None,
    extra: Sequence[str] = (),
) -> list[str]:
    """The native viewer on a recording (and a blueprint file), its own gRPC server bound to
    127.0.0.1 (rerun binds 0.0.0.0 unless told), on ``port`` or a free one."""
    if port is not None and not 0 < port < 65536:
        raise TelemetryError(f"viewer port must be in 1..65535, got {port}")
    cmd = [*rerun_cli_command(), "--bind", LOOPBACK_IP, "--port", str(port or 0)]
    cmd += [*extra, str(rrd)]
    if blueprint_rbl is not None:
        cmd.append(str(blueprint_rbl))
    return cmd


def write_replay_blueprint(
    rrd: pathlib.Path, out: pathlib.Path, robot_ids: Sequence[str] | None = None
) -> pathlib.Path:
    """``out``: the default blueprint framed on the recording's robots (where they stood first,
    the extent of their motion), for the recording's application id. ``robot_ids`` in line
    order (the scenario's: the map's colours follow it); default: the recording's, sorted."""
    from services.telemetry.blueprint import default_blueprint, frame_from_recording
    from services.telemetry.recordings import read_recording

    rec = read_recording(rrd)
    ids = list(robot_ids) if robot_ids is not None else robot_ids_of(rec.entities)
    default_blueprint(ids, frame_from_recording(rec, ids)).save(rec.application_id, out)
    return out


def robot_ids_of(entity_paths: Iterable[str]) -> list[str]:
    """The robots on a recording's map (``world/robots/<id>/...``), sorted."""
    prefix = f"{entities.WORLD}/robots/"
    return sorted(
        {p[len(prefix) :].split("/", 1)[0] for p in entity_paths if p.startswith(prefix)} - {""}
    )


def open_replay(
    rrd: pathlib.Path, *, robot_ids: Sequence[str] | None = None, port: int | None = None
) -> int:
    """Run the viewer on ``rrd`` in the foreground (the user's: it ends when its window closes)
    with the default blueprint framed on the run; its exit code."""
    with tempfile.TemporaryDirectory(prefix="conga-replay-") as tmp:
        rbl = write_replay_blueprint(rrd, pathlib.Path(tmp) / "replay.rbl", robot_ids)
        cmd = replay_command(rrd, rbl, port=port)
        proc = subprocess.Popen(cmd, env=_cli_env())
        try:
            return proc.wait()
        except KeyboardInterrupt:  # Ctrl-C reached the viewer too (same process group)
            return proc.wait()
