"""Rerun, services side: the one package that imports rerun (writer, blueprint, viewer server,
merging and reading recordings). Entity paths are :mod:`conga.entities`'."""

from services.telemetry.errors import TelemetryError
from services.telemetry.recordings import UNTIMED_NS, RecordingData, read_recording
from services.telemetry.viewer import (
    LOOPBACK_IP,
    merge_recordings,
    rerun_cli_command,
    start_viewer_server,
    viewer_url,
)
from services.telemetry.writer import (
    APP_ID,
    SIM_TIMELINE,
    Telemetry,
    default_blueprint,
    shape_for_kind,
)

__all__ = [
    "APP_ID",
    "LOOPBACK_IP",
    "SIM_TIMELINE",
    "UNTIMED_NS",
    "RecordingData",
    "Telemetry",
    "TelemetryError",
    "default_blueprint",
    "merge_recordings",
    "read_recording",
    "rerun_cli_command",
    "shape_for_kind",
    "start_viewer_server",
    "viewer_url",
]
