"""Lockstep plant evaluation: the onboard pipeline on the pymunk plant, in one process, without zenoh.

`meca sim lockstep` answers "how much of the HIL-vs-eval gap is the plant?" in seconds instead of minutes.
Episode i starts the plant from seed `seed * 10000 + i`, the start positions of `meca hil --seed SEED`'s
mission i, then every policy period (0.1 s of plant time):

  true plant state -> MocapFrame (positions and true velocities, no noise, no latency) -> the agent's own
  FrameReader and VelocityEstimator -> the agent's own control step, `onboard.controller.Controller.step`
  (observation, ONNX actor, `spec.velocity_setpoint` from the measured velocity, the robot's safety layer
  from mission.yaml, the shield switchable) -> plant command

and the plant advances 0.1 s. The mission's success test runs every `check_period_s` (0.01 s, every frame of
a 100 Hz mocap; the ground station judges the newest frame at the policy rate, which over 300 episodes scored
0.6 points lower), with the dynamic assignment of sim.task; an episode ends on success or at the mission's time
limit. What this leaves out of HIL, on purpose: transport and
scheduling delays, the bridge's velocity estimate and the agents' unsynchronized ticks, so a gap that
remains between this and `meca hil` comes from those.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from onboard import protocol, spec
from onboard.config import FleetConfig, MissionConfig, RobotConfig
from onboard.controller import Controller, Step
from onboard.frame_reader import FrameReader, VelocityEstimator
from onboard.model import PolicyModel
from sim.plant import Plant
from sim.scene import PlantParams, Scene
from sim.task import Assigner, success

__all__ = [
    "HIL_SEED_STRIDE",
    "LockstepAgents",
    "LockstepResult",
    "lockstep_eval",
    "plant_frame",
    "result_json",
]

HIL_SEED_STRIDE = 10_000  # sim.hil: mission m of `--seed S` resets the plant with seed S * 10000 + m


@dataclass(frozen=True)
class LockstepResult:
    episodes: int
    success_rate: float
    mel_s: float | None  # mean time to success of the successful episodes [s]
    contacts: dict[str, int]
    per_episode: list[dict]


def plant_frame(plant: Plant, seq: int, names: list[str], kinds: list[str]) -> protocol.MocapFrame:
    """The plant's true state now as a mocap frame: positions and velocities of the bodies `names` (robots,
    then targets, in the plant's order) of `kinds`, captured at the plant time, no noise."""
    pos, vel = plant.state()
    return protocol.MocapFrame(
        seq=seq,
        t_ns=round(plant.time_s * 1e9),
        bodies=tuple(
            protocol.MocapBody(nm, kd, (float(p[0]), float(p[1])), (float(v[0]), float(v[1])), True)
            for nm, kd, p, v in zip(names, kinds, pos, vel, strict=True)
        ),
        source="plant",
    )


class LockstepAgents:
    """The agents' side of every robot on one plant, in one process: each robot's FrameReader, velocities
    and Controller, as its `meca onboard` builds them, stepped on the same frame.

    clock: the clock time [ns] the controllers read: lockstep's plant time. Frame age and acceleration
    interval are the agent's own formulas on that clock. A HIL agent ticks once a policy period (not on
    frames), so its acceleration limit runs over one period, which is also lockstep's step. Its frame is the
    newest one, captured a fraction of a mocap period plus the transport time before the tick; lockstep
    leaves both out (its frame is captured at the plant time the command takes effect), so the agent's
    formula on the plant clock gives an age of 0: the shield then looks ahead by its reaction time only,
    which covers the motor's lag that the plant has, and not a delay that the plant does not have.
    """

    def __init__(
        self,
        robots: list[RobotConfig],
        fleet: FleetConfig,
        mission: MissionConfig,
        model: PolicyModel,
        clock: Callable[[], int],
    ) -> None:
        self.robots, self.mission, self.model, self.clock = robots, mission, model, clock
        self.readers = [FrameReader(r, fleet, mission) for r in robots]
        self.reset()

    def reset(self) -> None:
        """Fresh agents for a new episode: no velocity history, every safety layer at rest."""
        self.velocities = VelocityEstimator()
        self.controllers = [
            Controller.from_config(self.model, self.mission, r, self.clock, tick_on_frame=False)
            for r in self.robots
        ]

    def step(self, frame: protocol.MocapFrame) -> list[Step]:
        """Each robot's command for `frame` (in the order of `robots`); RuntimeError when a robot cannot act
        on it (its body missing or invalid)."""
        velocities = self.velocities.update(frame)
        steps = []
        for reader, controller in zip(self.readers, self.controllers, strict=True):
            view, why = reader.read(frame, velocities)
            if view is None:
                raise RuntimeError(why)
            steps.append(controller.step(view, frame.t_ns))
        return steps


def lockstep_eval(
    fleet: FleetConfig,
    mission: MissionConfig,
    model_path: Path,
    episodes: int,
    seed: int,
    params: PlantParams | None = None,
    shield: bool | None = None,
    check_period_s: float = 0.01,
) -> LockstepResult:
    """Run `episodes` lockstep episodes from the start positions of `meca hil --seed SEED` (module doc).

    shield: None keeps the mission's `safety.collision_shield`, True / False overrides it.
    """
    seed0 = seed * HIL_SEED_STRIDE
    if shield is not None:
        mission = dataclasses.replace(
            mission, safety=dataclasses.replace(mission.safety, collision_shield=shield)
        )
    robots = [r for r in fleet.robots if r.enabled]
    scene = Scene.from_configs(fleet, mission)
    plant = Plant(scene, params, seed=seed0)
    model = PolicyModel(model_path)
    agents = LockstepAgents(robots, fleet, mission, model, clock=lambda: round(plant.time_s * 1e9))
    n, k = len(robots), len(scene.targets)
    assigner = Assigner(n, k, spec.B_MIN)
    period = mission.policy_period_s
    steps = mission.time_limit_steps
    sub = max(1, round(period / check_period_s))
    names = [*(r.id for r in robots), *(t.id for t in mission.targets)]
    kinds = ["robot"] * n + ["target"] * k
    per = []
    for ep in range(episodes):
        plant.reset(seed=seed0 + ep)
        plant.set_targets_active(True)
        agents.reset()
        t0 = plant.time_s
        done_at = None
        for step in range(steps):
            frame = plant_frame(plant, step, names, kinds)
            for r, cmd in zip(robots, agents.step(frame), strict=True):
                plant.set_command(r.id, cmd.velocity_mps, "run")
            for j in range(sub):
                plant.advance_to(t0 + (step * sub + j + 1) * period / sub)
                p, _ = plant.state()
                rp, tp = p[None, :n], p[None, n:]
                if success(rp, tp, assigner(rp, tp), mission.success)[0]:
                    done_at = plant.time_s - t0
                    break
            if done_at is not None:
                break
        per.append(
            {
                "seed": seed0 + ep,
                "success": done_at is not None,
                "time_s": done_at,
                "contacts": dict(plant.contact_counts),
            }
        )
    ok = [e for e in per if e["success"]]
    contacts: dict[str, int] = {}
    for e in per:
        for key, c in e["contacts"].items():
            contacts[key] = contacts.get(key, 0) + c
    return LockstepResult(
        episodes=episodes,
        success_rate=len(ok) / episodes,
        mel_s=(sum(e["time_s"] for e in ok) / len(ok)) if ok else None,
        contacts=contacts,
        per_episode=per,
    )


def result_json(res: LockstepResult, **extra) -> dict:
    return {
        **extra,
        "episodes": res.episodes,
        "success_rate": res.success_rate,
        "mel_s": res.mel_s,
        "contacts": res.contacts,
        "failed_seeds": [e["seed"] for e in res.per_episode if not e["success"]],
    }
