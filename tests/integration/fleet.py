"""Helpers for the process-spawning tests: run `conga launch` as a child and always reap it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest


def launch(scenario: Path, run_dir: Path, *extra: str) -> subprocess.Popen[str]:
    env = dict(os.environ, RERUN_ANALYTICS="0")
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli",
            "launch",
            str(scenario),
            "--run-dir",
            str(run_dir),
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )


def finish(proc: subprocess.Popen[str], timeout_s: float = 240.0) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        pytest.fail(f"launcher did not finish in {timeout_s} s:\n{out}")
    return out
