"""Shared by every test: Rerun's analytics stay off (the machine is loopback-only)."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _rerun_analytics_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RERUN_ANALYTICS", "0")
    monkeypatch.setenv("RERUN_TELEMETRY_ENABLED", "false")
