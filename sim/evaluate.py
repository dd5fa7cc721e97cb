"""Table-I-style evaluation of a policy on the vectorized env: S% (paper and strict), MER, MEL, collisions."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from onboard.targets import DEFAULT_TARGETS, TargetDynamics, parse_targets
from sim.world import WorldState

# A policy maps (observations (B,N,...), world) to discrete actions (B,N).
Policy = Callable[[dict, WorldState], np.ndarray]


@dataclass(frozen=True)
class EvalResult:
    policy: str
    n_robots: int
    n_targets: int
    n_obstacles: int
    target_speed: float
    targets: str  # canonical escape preset name (onboard.targets)
    episodes: int
    success_rate: float  # paper criterion (IV-A), in [0, 1]
    success_rate_strict: float
    mer: float  # mean episode reward, paper reward eqs. (4)-(6), see VecEnv for the per-robot convention
    mel: float  # mean length [steps] of successful episodes (NaN when none succeeded)
    collision_rate: float  # fraction of episodes with any robot contact


def make_policy(
    spec: str,
    n_robots: int,
    n_targets: int,
    seed: int = 0,
    sample: bool = False,
    expert_robot_horizon_s: float = 0.0,
    expert_slot_radius: float = 0.15,
) -> tuple[Policy, Callable | None]:
    """Build a policy from `nodrl`, `expert`, `random` or a path to an ONNX actor. Returns (policy, reset_fn).

    sample: ONNX actors sample their actions from the policy (seeded by `seed`) instead of taking the argmax.
    expert_robot_horizon_s: the expert's ORCA horizon between robots (0: default), as a DAgger stage's
    `expert_robot_horizon_s` sets it (training.mappo). expert_slot_radius: the expert's ring radius [m]
    (training.config.DaggerConfig.expert_slot_radius).
    """
    if spec == "nodrl":
        from sim.baseline import NodrlPolicy

        # MECA-NODRL as the paper describes it: slots on the rho circle, ORCA, nearest action; no target
        # velocity feed-forward and no dithering (the tuned variant is the trainer's DAgger expert).
        pol = NodrlPolicy(n_robots, n_targets, target_feedforward=False)
        return (lambda obs, world: pol(world)), pol.reset
    if spec == "expert":
        # the trainer's DAgger expert (training.config.DaggerConfig defaults): slots at 0.15 m, target
        # velocity feed-forward, error-diffusion rounding of the ORCA velocity to the 5 actions
        from sim.baseline import NodrlConfig, NodrlPolicy

        horizon = (
            dict(time_horizon_s=expert_robot_horizon_s, time_horizon_target_s=NodrlConfig().time_horizon_s)
            if expert_robot_horizon_s > 0
            else {}
        )
        pol = NodrlPolicy(
            n_robots, n_targets, slot_radius=expert_slot_radius, dither=True, safety_margin_m=0.04, **horizon
        )
        return (lambda obs, world: pol(world)), pol.reset
    if spec == "random":
        rng = np.random.default_rng(seed)
        return (lambda obs, world: rng.integers(0, 5, size=(world.batch, world.n_robots))), None
    if spec.endswith(".onnx"):
        from onboard.model import PolicyModel

        model = PolicyModel(Path(spec))
        act_rng = np.random.default_rng(seed) if sample else None

        def onnx_policy(obs: dict, world: WorldState) -> np.ndarray:
            b, n = obs["ego"].shape[:2]
            flat = {k: v.reshape((b * n, *v.shape[2:])) for k, v in obs.items()}
            return model.act_batch(flat, act_rng).reshape(b, n)

        return onnx_policy, None
    raise ValueError(f"unknown policy {spec!r}: expected nodrl, expert, random or a path ending in .onnx")


def model_preset_warning(policy_spec: str, targets: str | TargetDynamics) -> str | None:
    """A one-line warning when an ONNX policy was trained on another escape preset than `targets`."""
    if not policy_spec.endswith(".onnx"):
        return None
    from onboard.model import PolicyModel

    trained = PolicyModel(Path(policy_spec)).target_escape
    want = parse_targets(targets).name
    if trained == want:
        return None
    return (
        f"{Path(policy_spec).name} was trained on targets {trained}, evaluated here on {want}: "
        "its figures are not its own task's"
    )


def evaluate(
    policy_spec: str,
    n_robots: int,
    n_targets: int,
    n_obstacles: int,
    target_speed: float,
    episodes: int,
    seeds: int,
    pads: tuple[int, int, int] | None = None,
    on_progress: Callable[[int], None] | None = None,
    sample: bool = False,
    robot_lag_s: float = 0.0,
    expert_robot_horizon_s: float = 0.0,
    expert_slot_radius: float = 0.15,
    targets: str | TargetDynamics = DEFAULT_TARGETS,
    paper_pairs: str = "neighbour",
    criterion: str = "paper",
) -> EvalResult:
    """Run `episodes` episodes for each of `seeds` seeds; every env slot contributes exactly one episode.

    Counting only the first episode of each slot avoids biasing the rates toward short episodes. targets: the
    escape preset (onboard.targets); paper_pairs: the paper criterion's pairs (sim.vecenv.VecEnv); criterion:
    the test that ends an episode, paper or strict (both rates are reported at that end).
    """
    from sim.vecenv import VecEnv

    succ, succ_s, coll, rets, lens = [], [], [], [], []
    for seed in range(seeds):
        policy, reset = make_policy(
            policy_spec, n_robots, n_targets, seed, sample, expert_robot_horizon_s, expert_slot_radius
        )
        env = VecEnv(
            n_envs=episodes,
            n_robots=n_robots,
            n_targets=n_targets,
            n_obstacles=n_obstacles,
            target_speed=target_speed,
            seed=10_000 + seed,
            pads=pads,
            robot_lag_s=robot_lag_s,
            targets=targets,
            paper_pairs=paper_pairs,
            success_criterion=criterion,
        )
        obs = env.reset()
        finished = np.zeros(episodes, bool)
        while not finished.all():
            actions = policy(obs, env.world)
            obs, _, done, info = env.step(actions)
            ep = info["episode"]
            first = ~finished[ep["env"]]  # ended episodes whose slot has not contributed yet
            if first.any():
                succ.extend(ep["success_paper"][first])
                succ_s.extend(ep["success_strict"][first])
                coll.extend(ep["collision"][first])
                rets.extend(ep["return"][first])
                lens.extend(ep["length"][first])
                finished[ep["env"][first]] = True
                if on_progress:
                    on_progress(int(first.sum()))
            if done.any() and reset is not None:
                reset(done)
    succ_a = np.asarray(succ, bool)
    lens_a = np.asarray(lens, float)
    return EvalResult(
        policy=policy_spec,
        n_robots=n_robots,
        n_targets=n_targets,
        n_obstacles=n_obstacles,
        target_speed=float(target_speed),
        targets=parse_targets(targets).name,
        episodes=int(succ_a.size),
        success_rate=float(succ_a.mean()),
        success_rate_strict=float(np.mean(succ_s)),
        mer=float(np.mean(rets)),
        mel=float(lens_a[succ_a].mean()) if succ_a.any() else math.nan,
        collision_rate=float(np.mean(coll)),
    )


def format_table(results: list[EvalResult]) -> str:
    head = (
        f"{'speed':>6} {'episodes':>8} {'S% paper':>9} {'S% strict':>10} {'MER':>8} {'MEL':>7} {'coll%':>6}"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        lines.append(
            f"{r.target_speed:6.2f} {r.episodes:8d} {100 * r.success_rate:9.1f} {100 * r.success_rate_strict:10.1f}"
            f" {r.mer:8.2f} {r.mel:7.2f} {100 * r.collision_rate:6.1f}"
        )
    return "\n".join(lines)


def results_json(results: list[EvalResult]) -> dict:
    out = []
    for r in results:
        d = asdict(r)
        if isinstance(d["mel"], float) and math.isnan(d["mel"]):
            d["mel"] = None  # JSON has no NaN
        out.append(d)
    return {"results": out}
