"""The report's PNG plots: tracking error per robot vs time (the paper's figure) and the XY map."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from conga.scenario import Scenario
from services.report.extract import robot_series, steering_events
from services.telemetry import RecordingData


def plot(rec: RecordingData, scenario: Scenario, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = {rid: robot_series(rec, rid) for rid in scenario.robot_ids}
    events = steering_events(rec)
    written = []
    fig, (ax_p, ax_h) = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for rid, s in series.items():
        if s is None:
            continue
        ax_p.plot(s.t_s, s.pos_err * 100, label=rid, lw=0.8)
        ax_h.plot(s.t_s, np.degrees(s.head_err), label=rid, lw=0.8)
    for t, kind, _ in events:
        for ax in (ax_p, ax_h):
            ax.axvline(t, color="k" if kind == "turn" else "tab:gray", ls="--", lw=0.6)
    ax_p.set_ylabel("position error [cm]")
    ax_h.set_ylabel("heading error [deg]")
    ax_h.set_xlabel("simulation time [s] (dashed: steering commands)")
    ax_p.legend(loc="upper right", ncol=4)
    ax_p.set_title(f"{scenario.name}: tracking error per robot (ground truth vs reference)")
    fig.tight_layout()
    p = out_dir / "errors.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)

    fig, ax = plt.subplots(figsize=(8, 8))
    for rid, s in series.items():
        if s is None:
            continue
        ax.plot(s.ref[:, 0], s.ref[:, 1], "k-", lw=0.5, alpha=0.4)
        ax.plot(s.truth[:, 0], s.truth[:, 1], lw=1.0, label=rid)
        ax.plot(s.truth[-1, 0], s.truth[-1, 1], "o")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend()
    ax.set_title(f"{scenario.name}: XY (thin black: references)")
    fig.tight_layout()
    p = out_dir / "xy.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    written.append(p)
    return written
