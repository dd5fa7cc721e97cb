"""One robot's control step: the newest mocap view and the clock time in, a safe velocity command out.

    WorldView -> observation (the model's pads, raised to the view's counts)
    -> ONNX actor (timed on a monotonic wall clock: a compute time, not mission time) -> discrete action
    -> velocity setpoint by the training dynamics (`spec.velocity_setpoint`)
    -> safety layer (acceleration limit over `dt_s`, shield look-ahead over the frame's age) -> Step

Every caller that turns a frame into a command goes through `Controller.step`: the agent on the robot
(`onboard.agent`), the lockstep evaluation on the plant (`sim.lockstep`) and the onboard bench
(`onboard.bench_onboard`), so what lockstep and the bench measure is the code the robots fly. The controller
builds no wire message; the agent turns a Step into its RobotCommand.

State between steps (both reset by a new Controller): the safety layer's last setpoint, and the clock time of
the last command sent, run or zero (`hold`), for the acceleration limit of `tick_on_frame` agents.

Numpy and onnxruntime only (through `onboard.model`): this module runs on the robot.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from onboard import spec
from onboard.model import PolicyModel
from onboard.observation import build_observation
from onboard.safety import Neighbors, SafetyLayer, SafetyLimits

if TYPE_CHECKING:
    from onboard.config import MissionConfig, RobotConfig

__all__ = ["MIN_DT_S", "Controller", "Step", "WorldView"]

MIN_DT_S = 1e-3  # shortest interval [s] the acceleration limit is computed over (two frames close together)


@dataclass(frozen=True)
class WorldView:
    """What one robot sees in one frame, as arrays [m], [m/s] (world frame), ready for the observation."""

    ego_p: np.ndarray
    ego_v: np.ndarray
    robot_pos: np.ndarray
    robot_vel: np.ndarray
    robot_valid: np.ndarray
    target_pos: np.ndarray
    target_vel: np.ndarray
    target_valid: np.ndarray
    obstacle_pos: np.ndarray
    obstacle_valid: np.ndarray
    neighbors: Neighbors  # valid bodies other than the robot, with radii, for the collision shield

    def pads(self, model_pads: dict[str, int]) -> tuple[int, int, int]:
        """The model's pads, raised where the frame has more entities (a model runs with any larger pad)."""
        return (
            max(model_pads["robots"], len(self.robot_pos)),
            max(model_pads["targets"], len(self.target_pos)),
            max(model_pads["obstacles"], len(self.obstacle_pos)),
        )

    def observation(self, pads: tuple[int, int, int]) -> dict[str, np.ndarray]:
        return build_observation(
            self.ego_p,
            self.ego_v,
            self.robot_pos,
            self.robot_vel,
            self.robot_valid,
            self.target_pos,
            self.target_vel,
            self.target_valid,
            self.obstacle_pos,
            self.obstacle_valid,
            pads,
        )


@dataclass(frozen=True)
class Step:
    """The outcome of one control step.

    t_ns: the clock time the command belongs to [ns], read after the actor call (the agent stamps its
    command with it); action: the policy's discrete action; velocity_mps: the safe setpoint [m/s, world
    frame] to send; policy_velocity_mps: the setpoint before the safety layer; limited: which limits changed
    it (`SafetyResult.limited`); inference_us: the actor call alone [us of wall time]; dt_s: the interval the
    acceleration limit used [s]; frame_age_s: the frame's age the shield looked ahead by [s].
    """

    t_ns: int
    action: int
    velocity_mps: tuple[float, float]
    policy_velocity_mps: tuple[float, float]
    limited: frozenset[str]
    inference_us: float
    dt_s: float
    frame_age_s: float


class Controller:
    """The control step of one robot (module doc).

    model: the checked policy; limits: the robot's safety limits; policy_period_s: the policy period [s];
    clock: the clock time [ns] (the agent's run clock, lockstep's plant time), read once per step after the
    actor call; tick_on_frame: the agent ticks on every new frame (`meca onboard --tick-on-frame`, as the
    bench runs it) instead of once a period, so the acceleration limit runs over the time since the last
    command instead of over a period.
    """

    def __init__(
        self,
        model: PolicyModel,
        limits: SafetyLimits,
        policy_period_s: float,
        clock: Callable[[], int],
        tick_on_frame: bool = False,
    ) -> None:
        self.model = model
        self.pads = model.pads
        self.safety = SafetyLayer(limits)
        self.clock = clock
        self.tick_on_frame = tick_on_frame
        self.policy_period_s = policy_period_s
        period_ns = round(policy_period_s * 1e9)
        # The frame age is capped at the age at which the agent's watchdog calls a frame stale.
        self.max_frame_age_s = spec.STALE_FRAME_PERIODS * period_ns * 1e-9
        self.last_command_ns: int | None = None  # clock time of the last command, run or zero

    @classmethod
    def from_config(
        cls,
        model: PolicyModel,
        mission: MissionConfig,
        robot: RobotConfig,
        clock: Callable[[], int],
        tick_on_frame: bool = False,
    ) -> Controller:
        """The controller of one robot on one mission: the robot's safety limits on it, its policy period."""
        limits = SafetyLimits.from_config(mission, robot)
        return cls(model, limits, mission.policy_period_s, clock, tick_on_frame)

    def warm_up(self, calls: int = 5) -> None:
        """A few inferences on an empty observation at the model's pads, so the first real step is not the
        slow one. Touches no state."""
        pads = (self.pads["robots"], self.pads["targets"], self.pads["obstacles"])
        empty = np.zeros((0, 2))
        obs = build_observation(
            np.zeros(2), np.zeros(2), empty, empty, None, empty, empty, None, empty, None, pads
        )
        for _ in range(calls):
            self.model.act(obs)

    def step(self, view: WorldView, frame_t_ns: int) -> Step:
        """The command for `view`, taken from a frame captured at clock time frame_t_ns [ns]; records it as
        the last command sent (the caller sends every step it asks for)."""
        obs = view.observation(view.pads(self.pads))
        t0 = time.perf_counter_ns()  # compute time, not mission time: a monotonic wall clock on purpose
        action, _ = self.model.act(obs)
        inference_us = (time.perf_counter_ns() - t0) * 1e-3
        v_policy = spec.velocity_setpoint(view.ego_v, action)
        now = self.clock()
        dt_s = self.dt_s(now)
        age_s = self.frame_age_s(now, frame_t_ns)
        safe = self.safety.apply(
            v_policy, view.ego_p, view.neighbors, dt_s=dt_s, v_self_mps=view.ego_v, frame_age_s=age_s
        )
        self.last_command_ns = now
        return Step(
            t_ns=now,
            action=action,
            velocity_mps=safe.velocity_mps,
            policy_velocity_mps=(float(v_policy[0]), float(v_policy[1])),
            limited=safe.limited,
            inference_us=inference_us,
            dt_s=self.safety.limits.dt_s if dt_s is None else dt_s,
            frame_age_s=age_s,
        )

    def hold(self, t_ns: int) -> None:
        """Record a zero-velocity command (hold, stop, estop) sent at clock time t_ns [ns]: the next setpoint
        ramps up from rest."""
        self.safety.hold()
        self.last_command_ns = t_ns

    def dt_s(self, now_ns: int) -> float | None:
        """The interval [s] the acceleration limit runs over for a command at now_ns; None: the safety
        layer's own, one policy period. An agent that ticks once a period sends its commands a period apart
        (None); one that ticks on frames sends them as the frames come, so the limit runs over the time since
        the last command, at least MIN_DT_S and at most one period (a longer gap allows no larger change
        than a tick at the policy rate)."""
        if not self.tick_on_frame or self.last_command_ns is None:
            return None
        return min(max((now_ns - self.last_command_ns) * 1e-9, MIN_DT_S), self.policy_period_s)

    def frame_age_s(self, now_ns: int, frame_t_ns: int) -> float:
        """How old [s] the frame is at now_ns, for the shield's look-ahead: capture -> now, never negative (a
        skewed clock) and at most the stale limit (an older frame does not reach the step: the watchdog
        holds)."""
        return min(max((now_ns - frame_t_ns) * 1e-9, 0.0), self.max_frame_age_s)
