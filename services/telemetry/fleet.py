"""What the fleet's cores produce, into the recording (shared by the coordinator service and the
in-process fleet runner, so both recordings read the same)."""

from __future__ import annotations

from conga import entities
from conga.coordinator import FrameOutput
from services.telemetry.writer import Telemetry


def log_frame_output(tm: Telemetry, out: FrameOutput) -> None:
    """A frame's references, measured s, gaps, speeds and events (the time set by the caller)."""
    for ref in out.references.refs:
        tm.log_reference(ref.robot_id, ref.x_m, ref.y_m, ref.theta_rad, ref.s_m)
    for rid, s_m in out.s_measured_m.items():
        tm.log_scalar(entities.s_measured(rid), s_m)
    for rid, gap_m in out.gaps_m.items():
        tm.log_gap(rid, gap_m)
    tm.log_scalar(entities.V_CMD, out.v_cmd_mps)
    tm.log_scalar(entities.V_LINE, out.v_line_mps)
    for event in out.events:
        tm.log_event(event.category, event.text)
