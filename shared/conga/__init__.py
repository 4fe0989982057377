"""Robot Conga: the pure library (paths, re-planning, reference propagation, tracking laws,
pose filtering, messages and key expressions). No I/O, no clocks, no Zenoh; telemetry.py is the one
module that talks to Rerun."""

__version__ = "0.1.0"
