"""The error every telemetry call raises."""

from __future__ import annotations


class TelemetryError(Exception):
    """Bad telemetry input, or a rerun CLI/reader failure, described so a person can act on it."""
