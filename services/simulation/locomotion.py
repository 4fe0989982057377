"""The Laikago's locomotion controller: a trotting gait, Raibert swing legs, convex-MPC stance forces.

The controller is Google's motion_imitation ``mpc_controller`` (the MPC the paper's own code used),
installed by the optional ``laikago`` extra. Its robot wrapper was written for a world of one robot:
its constructor settles the world (500 ``stepSimulation`` calls) and its ``Step()`` steps the world
``ACTION_REPEAT`` times. In a shared world that would advance time once per robot, so here the
wrapper is subclassed to do neither, and :class:`MpcLocomotion` splits a control cycle into the
world's two phases: ``apply()`` (before the world's one physics step: every ``control_period_s`` run
the gait, swing and stance controllers; every step turn the held hybrid command into joint torques
with the current joint state, as the wrapper's inner loop does, and write them with
``setJointMotorControlArray(TORQUE_CONTROL)``) and ``read()`` (after it: refresh the joint state,
advance the controller's clock by one physics step).

Only this module imports motion_imitation, and only when a Laikago is built, so a TurtleBot3-only
fleet runs without it; :func:`check_available` lets mocap_sim fail fast at start-up instead.
"""

from __future__ import annotations

import functools
import importlib
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pybullet as p

INSTALL_HINT = (
    "the laikago kind needs motion_imitation's MPC controller: "
    "run `make laikago` (or `pip install -e '.[laikago]'` with pybind11 installed first, see Makefile)"
)


class LocomotionError(RuntimeError):
    """motion_imitation is missing, or the locomotion controller cannot run at this physics rate."""


@dataclass(frozen=True, kw_only=True)
class LocomotionConfig:
    """Gait and controller settings; defaults are motion_imitation's Laikago trot example."""

    control_period_s: float = 0.01
    """Gait, swing and MPC update period (100 Hz; the issue measured a fall at 50 Hz)."""
    stance_duration_s: float = 0.3
    duty_factor: float = 0.6
    body_height_m: float = 0.42
    foot_clearance_m: float = 0.01
    velocity_window: int = 20
    """Control cycles in the moving average of the body velocity the MPC is fed."""
    qp_solver: str = "QPOASES"
    """The MPC's QP solver: "QPOASES" (motion_imitation's default) or "OSQP"."""

    def __post_init__(self) -> None:
        for name in ("control_period_s", "stance_duration_s", "body_height_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise LocomotionError(f"LocomotionConfig.{name} must be > 0, got {value!r}")
        if not 0.0 < self.duty_factor < 1.0:
            raise LocomotionError(
                f"LocomotionConfig.duty_factor must be in (0, 1), got {self.duty_factor}"
            )
        if self.velocity_window < 1:
            raise LocomotionError(
                f"LocomotionConfig.velocity_window must be >= 1, got {self.velocity_window}"
            )
        if self.qp_solver not in ("QPOASES", "OSQP"):
            raise LocomotionError(
                f"LocomotionConfig.qp_solver must be QPOASES or OSQP, got {self.qp_solver!r}"
            )


def check_available() -> None:
    """Raise LocomotionError with the install hint if motion_imitation cannot be imported."""
    _modules()


@functools.cache
def _modules() -> dict[str, Any]:
    names = (
        "mpc_osqp",
        "mpc_controller.laikago_sim",
        "mpc_controller.gait_generator",
        "mpc_controller.openloop_gait_generator",
        "mpc_controller.com_velocity_estimator",
        "mpc_controller.raibert_swing_leg_controller",
        "mpc_controller.torque_stance_leg_controller",
        "mpc_controller.locomotion_controller",
    )
    try:
        # mpc_osqp first: the stance controller calls an undefined sys.exit() when it is missing.
        mods: dict[str, Any] = {n.rsplit(".", 1)[-1]: importlib.import_module(n) for n in names}
    except ImportError as exc:
        raise LocomotionError(f"{INSTALL_HINT} ({exc})") from None
    # The stance controller brackets each MPC solve with pybullet's profiler on the default client
    # (id 0), which raises once that client is gone (several worlds in one process): not needed.
    mods["torque_stance_leg_controller"].p = _NoProfiler()
    return mods


class _NoProfiler:
    @staticmethod
    def submitProfileTiming(*_args: object, **_kwargs: object) -> None:
        return None


class _ClientBound:
    """``pybullet`` with ``physicsClientId`` bound, for code that calls ``client.fn(...)``.

    pybullet_utils' BulletClient opens a new connection; this one wraps the world's existing one.
    """

    def __init__(self, client_id: int) -> None:
        self._client_id = client_id

    def __getattr__(self, name: str) -> Any:
        attr = getattr(p, name)
        if callable(attr):
            attr = functools.partial(attr, physicsClientId=self._client_id)
        setattr(self, name, attr)  # cache: the wrapper calls the same few functions every step
        return attr


def _shared_world_robot(client_id: int, body_id: int, dt_s: float) -> Any:
    """motion_imitation's Laikago wrapper, minus the two places where it steps the world."""
    base: Any = _modules()["laikago_sim"].SimpleRobot

    class SharedWorldLaikago(base):  # type: ignore[misc]  # untyped third-party base
        def _SettleDownForReset(self, reset_time: float) -> None:
            del reset_time
            self.ReceiveObservation()  # the world's own settle period stands the robot up

        def Step(self, action: Any) -> None:
            raise LocomotionError("in a shared world only World.step() advances physics")

    return SharedWorldLaikago(_ClientBound(client_id), body_id, simulation_time_step=dt_s)


class MpcLocomotion:
    """Drives one Laikago body in a shared world: twist in, joint torques out, per physics step.

    Before :meth:`start` it holds the standing pose with the joints' PD servo (what the wrapper's
    settle did); after it, it trots under the MPC at the commanded body twist (trotting in place at
    zero). :meth:`stop_motors` cuts every joint torque (a fallen robot).
    """

    def __init__(
        self, client_id: int, body_id: int, *, dt_s: float, config: LocomotionConfig | None = None
    ) -> None:
        cfg = config or LocomotionConfig()
        steps = cfg.control_period_s / dt_s
        if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
            raise LocomotionError(
                f"the laikago's {1.0 / cfg.control_period_s:.0f} Hz controller needs a physics "
                f"rate that is a multiple of it; got {1.0 / dt_s:.1f} Hz (use [run] physics_hz = "
                "1000, or 500, 400)"
            )
        mods = _modules()
        self._mods = mods
        self._cfg = cfg
        self._dt_s = dt_s
        self._steps_per_control = round(steps)
        self._robot = _shared_world_robot(client_id, body_id, dt_s)
        self._controller = self._build(mods, cfg)
        self._walking = False
        self._motors_on = True
        self._twist = (0.0, 0.0)
        self._action: np.ndarray | None = None
        self._steps_since_control = 0

    @property
    def walking(self) -> bool:
        return self._walking

    @property
    def time_s(self) -> float:
        """The controller's clock: physics steps seen by :meth:`read` times dt."""
        return float(self._robot.GetTimeSinceReset())

    def set_twist(self, u_mps: float, omega_radps: float) -> None:
        """Desired body twist: forward speed and yaw rate (taken at the next control cycle)."""
        self._twist = (u_mps, omega_radps)

    def start(self) -> None:
        """Start the trot from the standing pose; the gait's phase starts now."""
        if not self._walking:
            self._walking = True
            self._controller.reset()
            self._steps_since_control = 0

    def stop_motors(self) -> None:
        self._motors_on = False

    def apply(self) -> None:
        """Write this physics step's joint torques (call before the world steps)."""
        laikago_sim = self._mods["laikago_sim"]
        robot = self._robot
        if not self._motors_on:
            robot.ApplyAction(np.zeros(robot.num_motors), laikago_sim.MOTOR_CONTROL_TORQUE)
            return
        if not self._walking:
            robot.ApplyAction(laikago_sim.INIT_MOTOR_ANGLES, laikago_sim.MOTOR_CONTROL_POSITION)
            return
        if self._action is None or self._steps_since_control >= self._steps_per_control:
            self._steps_since_control = 0
            self._action = self._control()
        # The hybrid command (q, kp, qdot, kd, tau) is re-evaluated against the current joint
        # state every physics step, exactly as the wrapper's Step() inner loop does.
        robot.ApplyAction(self._action, laikago_sim.MOTOR_CONTROL_HYBRID)

    def read(self) -> None:
        """Refresh the joint state and advance the controller clock (call after the step)."""
        self._robot.ReceiveObservation()
        self._robot._step_counter += 1
        self._steps_since_control += 1

    def _control(self) -> np.ndarray:
        u, omega = self._twist
        c = self._controller
        for leg_controller in (c.swing_leg_controller, c.stance_leg_controller):
            leg_controller.desired_speed = np.array((u, 0.0, 0.0))
            leg_controller.desired_twisting_speed = omega
        c.update()
        action, _ = c.get_action()
        return np.asarray(action, dtype=float)

    def _build(self, mods: dict[str, Any], cfg: LocomotionConfig) -> Any:
        robot = self._robot
        laikago_sim = mods["laikago_sim"]
        leg = mods["gait_generator"].LegState
        gait = mods["openloop_gait_generator"].OpenloopGaitGenerator(
            robot,
            stance_duration=[cfg.stance_duration_s] * 4,
            duty_factor=[cfg.duty_factor] * 4,
            # A trot: diagonal pairs (FR+RL, FL+RR) in phase, as in motion_imitation's example.
            initial_leg_phase=[0.9, 0.0, 0.0, 0.9],
            initial_leg_state=(leg.SWING, leg.STANCE, leg.STANCE, leg.SWING),
        )
        estimator = mods["com_velocity_estimator"].COMVelocityEstimator(
            robot, window_size=cfg.velocity_window
        )
        swing = mods["raibert_swing_leg_controller"].RaibertSwingLegController(
            robot,
            gait,
            estimator,
            desired_speed=(0.0, 0.0),
            desired_twisting_speed=0.0,
            desired_height=cfg.body_height_m,
            foot_clearance=cfg.foot_clearance_m,
        )
        stance = mods["torque_stance_leg_controller"].TorqueStanceLegController(
            robot,
            gait,
            estimator,
            desired_speed=(0.0, 0.0),
            desired_twisting_speed=0.0,
            desired_body_height=cfg.body_height_m,
            body_mass=laikago_sim.MPC_BODY_MASS,
            body_inertia=laikago_sim.MPC_BODY_INERTIA,
            qp_solver=getattr(mods["mpc_osqp"], cfg.qp_solver),
        )
        return mods["locomotion_controller"].LocomotionController(
            robot=robot,
            gait_generator=gait,
            state_estimator=estimator,
            swing_leg_controller=swing,
            stance_leg_controller=stance,
            clock=robot.GetTimeSinceReset,
        )


def urdf_name() -> str:
    """The Laikago model motion_imitation's controller is tuned for (in pybullet_data)."""
    return str(_modules()["laikago_sim"].URDF_NAME)


def start_height_m() -> float:
    return float(_modules()["laikago_sim"].START_POS[2])
