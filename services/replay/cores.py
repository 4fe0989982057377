"""A run's input logs fed through fresh cores: the coordinator's, then each agent's.

The coordinator core is rebuilt from the run's scenario and fed its log's calls in order (the
same frames, odometry, teleop at the same wall times, liveliness), exactly as
:class:`services.coordinator.loop.CoordinatorLoop` made them, including the path and roster
messages it asked for (they advance the core's counters). Each agent core is rebuilt from the
settings its log's header carries (what the process ran with), changed by the replay's
overrides, and fed its log's calls; at every frame it is given the reference the *replayed*
coordinator computed for the frame the recorded reference came from (so a changed coordinator
shows downstream), the recorded one where the replayed coordinator has none for it.

Open loop: the commands replayed move nothing; the recorded frames stand as they were.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from conga import input_record as ir
from conga.agent import AgentConfig, AgentCore
from conga.control import Command, Gains, Limits, saturate
from conga.coordinator import CoordinatorCore
from conga.coordinator.config import CoordinatorConfig
from conga.geometry import Pose2D
from conga.messages import References, RobotRef
from conga.pose_filter import FilterConfig
from conga.scenario import Scenario
from conga.startup import path_from_poses

FrameId = tuple[str, int, int]


class ReplayError(ValueError):
    """A run that cannot be replayed as asked (a message a person can act on)."""


@dataclass(frozen=True, kw_only=True)
class CoordinatorReplay:
    recorded: dict[FrameId, References]
    replayed: dict[FrameId, References]
    order: list[FrameId]
    """The frames in the order the core computed them."""


@dataclass(frozen=True, kw_only=True)
class AgentRow:
    """One frame an agent computed: as recorded and as replayed."""

    stamp_ns: int
    recorded_u_mps: float
    recorded_omega_radps: float
    recorded_status: str
    recorded_sent: tuple[float, float]
    """What the service sent (after the driver's clipping, or the realtime watchdog's zero)."""
    u_mps: float
    omega_radps: float
    status: str
    sent: tuple[float, float]
    """The replayed command as the drivers clip it (:func:`conga.control.saturate`)."""
    reference: RobotRef | None
    """The reference the replayed core was given."""
    errors: tuple[float, float, float] | None
    from_recorded_reference: bool
    """The replayed coordinator had no reference for this frame: the recorded one was used."""


def replay_coordinator(
    scenario: Scenario, records: Sequence[ir.Record], cfg: CoordinatorConfig | None = None
) -> CoordinatorReplay:
    """The coordinator log's calls through a fresh core (``cfg``: the scenario's by default)."""
    cfg = cfg or CoordinatorConfig.from_scenario(scenario)
    core: CoordinatorCore | None = None
    measured_start = scenario.localisation.source != "sim"
    early: list[ir.CoordinatorTeleop] = []
    out = CoordinatorReplay(recorded={}, replayed={}, order=[])
    for rec in records:
        if isinstance(rec, ir.CoreStart):
            core = _core_start(scenario, cfg, rec, core, early, measured_start)
            measured_start = measured_start and rec.how != "measured"
            continue
        if isinstance(rec, ir.Header):
            continue
        if core is None:
            raise ReplayError(f"the coordinator's log has a {type(rec).__name__} before its core")
        if isinstance(rec, ir.CoordinatorTeleop):
            if measured_start:
                early.append(rec)
            core.on_teleop(rec.cmd, now_s=rec.now_s)
        elif isinstance(rec, ir.CoordinatorOdometry):
            core.on_odometry(rec.odom)
        elif isinstance(rec, ir.CoordinatorAlive):
            core.on_alive(rec.robot_id, rec.alive)
        elif isinstance(rec, ir.CoordinatorFrame):
            f = rec.frame
            fid = (f.source, f.epoch, f.frame)
            out.recorded[fid] = rec.references
            out.replayed[fid] = core.on_frame(f).references
            core.after_frame()  # where the service calls it: right after the frame's output
            out.order.append(fid)
        else:
            raise ReplayError(f"a {type(rec).__name__} record in the coordinator's log")
    return out


def _core_start(
    scenario: Scenario,
    cfg: CoordinatorConfig,
    rec: ir.CoreStart,
    core: CoordinatorCore | None,
    early: list[ir.CoordinatorTeleop],
    measured_start: bool,
) -> CoordinatorCore:
    if rec.how == "restored":
        raise ReplayError(
            "the coordinator took over a running fleet (a restart) in this log: its state came "
            "from the agents, not from the log, so it cannot be replayed"
        )
    if rec.how == "scenario":
        core = CoordinatorCore.from_scenario(scenario, cfg, epoch=rec.epoch)
        if not measured_start:  # the loop's start() publishes both (seq and republish timers)
            core.path_message()
            core.roster_message()
        return core
    if core is None:
        raise ReplayError("the coordinator's log starts a measured line before its core")
    poses = {rid: Pose2D(x, y, th) for rid, (x, y, th) in rec.poses.items()}
    path, s_lead = path_from_poses(scenario, poses)
    core = CoordinatorCore(cfg, path, s_lead, epoch=rec.epoch)
    for rid, alive in rec.alive.items():
        core.on_alive(rid, alive)
    for queued in early:
        core.on_teleop(queued.cmd, now_s=rec.now_s)
    early.clear()
    core.path_message()
    return core


def recorded_agent_config(header: ir.Header) -> AgentConfig:
    """The agent core's settings as the process ran with them (its log's header)."""
    try:
        a = dict(header.settings["agent"])
        return AgentConfig(
            **{
                **a,
                "gains": Gains(**a["gains"]),
                "limits": Limits(**a["limits"]),
                "filter": FilterConfig(**a["filter"]),
            }
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ReplayError(
            f"{header.process}: its log's header holds no usable agent settings ({exc})"
        ) from None


def _sent(cmd: Command, limits: Limits) -> tuple[float, float]:
    """What a driver sends for ``cmd``: it clips again (saturating twice can move the last bit)."""
    sent, _ = saturate(cmd, limits)
    return sent.u_mps, sent.omega_radps


def replay_agent(
    cfg: AgentConfig,
    records: Sequence[ir.Record],
    replayed_refs: Mapping[FrameId, References],
) -> list[AgentRow]:
    """An agent log's calls through a fresh core with ``cfg``; one row per frame computed."""
    core, rows, rid = AgentCore(cfg), [], cfg.robot_id
    for rec in records:
        if isinstance(rec, ir.AgentOdometry):
            core.on_odometry(rec.stamp_ns, (rec.x_m, rec.y_m, rec.theta_rad), epoch=rec.epoch)
        elif isinstance(rec, ir.AgentTeleop):
            core.teleop(rec.cmd)
        elif isinstance(rec, ir.AgentFrame):
            reference, ref_stamp_ns, fallback = rec.reference, rec.reference_stamp_ns, True
            refs = None if rec.reference_frame is None else replayed_refs.get(rec.reference_frame)
            if refs is not None:
                reference, ref_stamp_ns, fallback = refs.of(rid), refs.stamp_ns, False
                if reference is None:
                    ref_stamp_ns = None
            cmd, status, out = core.on_frame(
                stamp_ns=rec.stamp_ns,
                measured=rec.measured,
                reference=reference,
                reference_stamp_ns=ref_stamp_ns,
                coordinator_alive=rec.coordinator_alive,
            )
            rows.append(
                AgentRow(
                    stamp_ns=rec.stamp_ns,
                    recorded_u_mps=rec.u_mps,
                    recorded_omega_radps=rec.omega_radps,
                    recorded_status=rec.status,
                    recorded_sent=(rec.sent_u_mps, rec.sent_omega_radps),
                    u_mps=cmd.u_mps,
                    omega_radps=cmd.omega_radps,
                    status=str(status),
                    sent=_sent(cmd, cfg.limits),
                    reference=reference,
                    errors=None if out is None else (out.e1, out.e2, out.e3),
                    from_recorded_reference=fallback and rec.reference is not None,
                )
            )
        elif not isinstance(rec, ir.Header):
            raise ReplayError(f"a {type(rec).__name__} record in {rid}'s agent log")
    return rows
