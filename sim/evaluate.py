"""Table-I-style evaluation of a policy on the vectorized env: S% (paper and strict), MER, MEL, collisions."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from onboard.spec import B_MIN, VISUAL_RADIUS_M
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
    # failed episodes by their last state (`failure_kind`); counts over `episodes`
    failures: dict[str, int] = field(default_factory=dict)


# What a failed episode's last state shows (`failure_kind`), in the order the table lists them.
FAILURE_KINDS = {
    "short_unseen": "a target with fewer than B robots nearest it, out of sight of every robot of the "
    "fuller groups",
    "short_seen": "a target with fewer than B robots nearest it, in sight of a robot of a fuller group",
    "groups_formed": "every target with B or more robots nearest it: a ring not yet within the success test",
}


def failure_kind(robot_pos: np.ndarray, target_pos: np.ndarray, b_min: int = B_MIN) -> str:
    """Why an episode that timed out failed, read from its last state: robot_pos (N, 2), target_pos (K, 2) [m].

    Robots are grouped by their nearest target. A target with fewer than b_min of them is short; the robots
    of the groups above b_min could fill it, but a robot sees only what lies within D^o (VISUAL_RADIUS_M), so
    when no robot of those groups sees the short target, no partial-view policy can tell it is missing."""
    d = np.linalg.norm(robot_pos[:, None, :] - target_pos[None, :, :], axis=-1)  # (N, K)
    nearest = d.argmin(axis=1)
    size = np.bincount(nearest, minlength=target_pos.shape[0])
    short = np.flatnonzero(size < b_min)
    if short.size == 0:
        return "groups_formed"
    surplus = np.isin(nearest, np.flatnonzero(size > b_min))
    seen = (d[np.ix_(surplus, short)] <= VISUAL_RADIUS_M).any()
    return "short_seen" if seen else "short_unseen"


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
    `expert_robot_horizon_s` sets it (training.dagger). expert_slot_radius: the expert's ring radius [m]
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
        from sim.comm_policy import CommModel, is_comm_model

        if is_comm_model(spec):  # MECA-DRL-CommC / CommD: the team exchanges messages step by step
            return CommModel(spec).policy(seed if sample else None), None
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
    from sim.comm_policy import CommModel, is_comm_model

    model = CommModel if is_comm_model(policy_spec) else PolicyModel
    trained = model(Path(policy_spec)).target_escape
    want = parse_targets(targets).name
    if trained == want:
        return None
    return (
        f"{Path(policy_spec).name} was trained on targets {trained}, evaluated here on {want}: "
        "its figures are not its own task's"
    )


def seed_env(
    n_robots: int, n_targets: int, n_obstacles: int, target_speed: float, episodes: int, seed: int, **options
):
    """The batched env of seed `seed` of `evaluate`: one slot per episode, env seed 10000 + seed (so every
    policy evaluated with a seed starts from the same positions); options: further VecEnv arguments."""
    from sim.vecenv import VecEnv

    return VecEnv(
        n_envs=episodes,
        n_robots=n_robots,
        n_targets=n_targets,
        n_obstacles=n_obstacles,
        target_speed=target_speed,
        seed=10_000 + seed,
        **options,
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
    first_seed: int = 0,
) -> EvalResult:
    """Run `episodes` episodes for each of `seeds` seeds (first_seed, first_seed + 1, ...); every env slot
    contributes exactly one episode.

    Counting only the first episode of each slot avoids biasing the rates toward short episodes. targets: the
    escape preset (onboard.targets); paper_pairs: the paper criterion's pairs (sim.vecenv.VecEnv); criterion:
    the test that ends an episode, paper or strict (both rates are reported at that end).
    """
    succ, succ_s, coll, rets, lens = [], [], [], [], []
    failures: dict[str, int] = {}
    for seed in range(first_seed, first_seed + seeds):
        policy, reset = make_policy(
            policy_spec, n_robots, n_targets, seed, sample, expert_robot_horizon_s, expert_slot_radius
        )
        env = seed_env(
            n_robots,
            n_targets,
            n_obstacles,
            target_speed,
            episodes,
            seed,
            pads=pads,
            robot_lag_s=robot_lag_s,
            targets=targets,
            paper_pairs=paper_pairs,
            success_criterion=criterion,
        )
        obs = env.reset()
        finished = np.zeros(episodes, bool)
        while not finished.all():
            world = env.world
            # the state before the step that times an episode out: what `failure_kind` reads if it fails
            last = np.flatnonzero((world.t == env.t_max - 1) & ~finished)
            last_state = {int(e): (world.robot_pos[e].copy(), world.target_pos[e].copy()) for e in last}
            actions = policy(obs, world)
            obs, _, done, info = env.step(actions)
            ep = info["episode"]
            first = ~finished[ep["env"]]  # ended episodes whose slot has not contributed yet
            for e, ok in zip(ep["env"][first], ep["success_paper"][first], strict=True):
                if not ok and int(e) in last_state:
                    kind = failure_kind(*last_state[int(e)])
                    failures[kind] = failures.get(kind, 0) + 1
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
        failures={k: failures[k] for k in FAILURE_KINDS if k in failures},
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
    if any(r.failures for r in results):
        lines += ["", "failed episodes by their last state (sim.evaluate.failure_kind):"]
        lines.append(f"{'speed':>6} {'short, unseen':>14} {'short, seen':>12} {'groups formed':>14}")
        for r in results:
            n = [r.failures.get(k, 0) for k in FAILURE_KINDS]
            lines.append(f"{r.target_speed:6.2f} {n[0]:14d} {n[1]:12d} {n[2]:14d}")
        lines.append(
            f"short: a target with fewer than {B_MIN} robots nearest it; unseen: no robot of the fuller"
        )
        lines.append(
            f"groups within {VISUAL_RADIUS_M} m of it; groups formed: a ring not yet within the success test"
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
