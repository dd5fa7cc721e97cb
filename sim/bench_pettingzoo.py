"""`meca bench pettingzoo`: MECA-NODRL through the PettingZoo wrapper (sim.pettingzoo_env.MecaParallelEnv)
against `meca eval --policy nodrl` on the same episodes.

`meca eval` (sim.evaluate.evaluate) runs seed s as one VecEnv of EPISODES slots seeded 10_000 + s and counts
the first episode of each slot. This command runs those same episodes one by one through the wrapper: it
draws the slots' start layouts exactly as evaluate does (the same VecEnv, reset once), starts each wrapper
episode from its slot's layout (`reset(options={"layout": ...})`), and steps it with dict actions from a
NodrlPolicy of its own until every agent is done. The dynamics, the assignment and NODRL are deterministic
given the start, so both paths should give the same episodes; the report says how far they agree: success
rates (paper, strict), collision rate, MEL and MER, and the number of episodes whose outcome differs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass

__all__ = ["PathResult", "compare", "register_bench", "run_wrapper"]


@dataclass(frozen=True)
class PathResult:
    """What one path gave over every episode: rates in [0, 1], MER, MEL [steps] (NaN when none succeeded),
    wall time [s]; outcomes: paper-criterion success per episode (None where the path does not report them)."""

    success_rate: float
    success_rate_strict: float
    collision_rate: float
    mer: float
    mel: float
    episodes: int
    seconds: float
    outcomes: tuple[bool, ...] | None = None


def start_layouts(
    n_robots: int,
    n_targets: int,
    n_obstacles: int,
    target_speed: float,
    episodes: int,
    seed: int,
    targets: str,
):
    """The world (float64, batch `episodes`) in which seed `seed` of sim.evaluate.evaluate starts: the same
    VecEnv, reset once. Its episode e is the start of slot e."""
    from sim.evaluate import seed_env

    env = seed_env(n_robots, n_targets, n_obstacles, target_speed, episodes, seed, targets=targets)
    env.reset()
    return env.world


class _Slot:
    """One episode of a batched world, with the attribute names MecaParallelEnv's layout option reads."""

    def __init__(self, world, e: int) -> None:
        self.robot_pos = world.robot_pos[e].copy()
        self.target_pos = world.target_pos[e].copy()
        self.obstacle_pos = world.obstacle_pos[e].copy()


def run_wrapper(
    n_robots: int,
    n_targets: int,
    n_obstacles: int,
    target_speed: float,
    episodes: int,
    seeds: int,
    targets: str = "calibrated",
) -> PathResult:
    """NODRL (as `meca eval --policy nodrl` builds it) through MecaParallelEnv on evaluate's episodes."""
    from sim.baseline import NodrlPolicy
    from sim.pettingzoo_env import MecaParallelEnv

    t0 = time.perf_counter()
    env = MecaParallelEnv(n_robots, n_targets, n_obstacles, target_speed=target_speed, targets=targets)
    outcomes, strict, collided, returns, lengths = [], [], [], [], []
    for seed in range(seeds):
        world = start_layouts(n_robots, n_targets, n_obstacles, target_speed, episodes, seed, targets)
        nodrl = NodrlPolicy(n_robots, n_targets, target_feedforward=False)  # sim.evaluate.make_policy's
        for e in range(episodes):
            env.reset(seed=10_000 + seed, options={"layout": _Slot(world, e)})
            nodrl.reset()
            total, touched, steps = 0.0, False, 0
            infos: dict = {}
            while env.agents:
                a = nodrl(env.world)[0]
                actions = dict(zip(env.possible_agents, a.tolist(), strict=True))
                _, rewards, _, _, infos = env.step(actions)
                total += float(sum(rewards.values())) / len(rewards)
                touched = touched or any(i["contact"] for i in infos.values())
                steps += 1
            first = infos[env.possible_agents[0]]
            outcomes.append(bool(first["success_paper"]))
            strict.append(bool(first["success_strict"]))
            collided.append(touched)
            returns.append(total)
            lengths.append(steps)
    ok_lengths = [n for n, ok in zip(lengths, outcomes, strict=True) if ok]
    return PathResult(
        success_rate=sum(outcomes) / len(outcomes),
        success_rate_strict=sum(strict) / len(strict),
        collision_rate=sum(collided) / len(collided),
        mer=sum(returns) / len(returns),
        mel=sum(ok_lengths) / len(ok_lengths) if ok_lengths else math.nan,
        episodes=len(outcomes),
        seconds=time.perf_counter() - t0,
        outcomes=tuple(outcomes),
    )


def run_eval(
    n_robots: int,
    n_targets: int,
    n_obstacles: int,
    target_speed: float,
    episodes: int,
    seeds: int,
    targets: str = "calibrated",
) -> PathResult:
    """`meca eval --policy nodrl` for one speed (sim.evaluate.evaluate, the command's own function)."""
    from sim.evaluate import evaluate

    t0 = time.perf_counter()
    r = evaluate("nodrl", n_robots, n_targets, n_obstacles, target_speed, episodes, seeds, targets=targets)
    return PathResult(
        success_rate=r.success_rate,
        success_rate_strict=r.success_rate_strict,
        collision_rate=r.collision_rate,
        mer=r.mer,
        mel=r.mel,
        episodes=r.episodes,
        seconds=time.perf_counter() - t0,
    )


def compare(
    n_robots: int = 6,
    n_targets: int = 2,
    n_obstacles: int = 2,
    target_speed: float = 0.4,
    episodes: int = 200,
    seeds: int = 1,
    targets: str = "calibrated",
) -> dict:
    """Both paths on the same episodes: each one's figures and the difference of the success rates
    [percentage points, wrapper minus eval]."""
    from onboard.targets import parse_targets

    preset = parse_targets(targets).name  # raises ValueError naming the presets
    args = (n_robots, n_targets, n_obstacles, target_speed, episodes, seeds, preset)
    ev = run_eval(*args)
    pz = run_wrapper(*args)
    return {
        "n_robots": n_robots,
        "n_targets": n_targets,
        "n_obstacles": n_obstacles,
        "target_speed": float(target_speed),
        "targets": preset,
        "episodes_per_seed": episodes,
        "seeds": seeds,
        "eval": _json(ev),
        "pettingzoo": _json(pz),
        "difference_points": 100.0 * (pz.success_rate - ev.success_rate),
        "difference_points_strict": 100.0 * (pz.success_rate_strict - ev.success_rate_strict),
    }


def _json(r: PathResult) -> dict:
    d = asdict(r)
    d.pop("outcomes")
    if math.isnan(d["mel"]):
        d["mel"] = None  # JSON has no NaN
    return d


# --- `meca bench pettingzoo` (parser: standard library only) -----------------------------------------------


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return v


def _nonneg(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text}")
    return v


def _speed(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a speed in [0, 5] m/s, got {text!r}") from None
    if not 0.0 <= v <= 5.0:
        raise argparse.ArgumentTypeError(f"expected a speed in [0, 5] m/s, got {text}")
    return v


def register_bench(bench_sub, fmt) -> None:
    p = bench_sub.add_parser(
        "pettingzoo",
        help="MECA-NODRL through the PettingZoo wrapper vs `meca eval --policy nodrl` on the same episodes",
        formatter_class=fmt,
        description=(
            "Run MECA-NODRL on the episodes of `meca eval --policy nodrl --speeds SPEED --episodes N --seeds S`\n"
            "twice: once as `meca eval` does (the batched env), once episode by episode through the PettingZoo\n"
            "wrapper sim.pettingzoo_env.MecaParallelEnv (each episode started from the same layout, actions\n"
            "passed as a dict per agent). Prints both success rates (paper and strict criteria), collision\n"
            "rates, MEL and MER, and the difference of the success rates in percentage points. Needs the\n"
            "`marl` extra (pettingzoo)."
        ),
        epilog=(
            "examples:\n"
            "  meca bench pettingzoo --episodes 200\n"
            "  meca bench pettingzoo --episodes 50 --seeds 2 --speed 0 --json"
        ),
    )
    p.add_argument("--episodes", type=_positive, default=200, help="episodes per seed (default: %(default)s)")
    p.add_argument(
        "--seeds",
        type=_positive,
        default=1,
        help="seeds 0..S-1, as `meca eval --seeds` (default: %(default)s)",
    )
    p.add_argument("--speed", type=_speed, default=0.4, help="target max speed [m/s] (default: %(default)s)")
    p.add_argument("--n-robots", type=_positive, default=6, help="robots (default: %(default)s)")
    p.add_argument("--n-targets", type=_positive, default=2, help="targets (default: %(default)s)")
    p.add_argument("--n-obstacles", type=_nonneg, default=2, help="obstacles (default: %(default)s)")
    p.add_argument(
        "--targets",
        default="calibrated",
        help="targets' escape preset, as `meca eval --targets` (default: %(default)s)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=_bench_pettingzoo)


def _bench_pettingzoo(args: argparse.Namespace) -> int:
    from onboard.errors import MecaError

    try:
        out = compare(
            args.n_robots,
            args.n_targets,
            args.n_obstacles,
            args.speed,
            args.episodes,
            args.seeds,
            args.targets,
        )
    except ValueError as exc:
        raise MecaError(str(exc)) from None
    if args.json:
        print(json.dumps(out))
        return 0
    n = out["eval"]["episodes"]
    print(
        f"MECA-NODRL, N{args.n_robots}K{args.n_targets}L{args.n_obstacles}, speed {args.speed:g} m/s, "
        f"targets {out['targets']}: {args.episodes} episodes x {args.seeds} seed(s) = {n} episodes"
    )
    head = f"  {'path':<28} {'S% paper':>9} {'S% strict':>10} {'coll%':>6} {'MEL':>7} {'MER':>9} {'time':>8}"
    print(head)
    for name, key in (("meca eval (batched env)", "eval"), ("PettingZoo MecaParallelEnv", "pettingzoo")):
        r = out[key]
        mel = "-" if r["mel"] is None else f"{r['mel']:.2f}"
        print(
            f"  {name:<28} {100 * r['success_rate']:9.1f} {100 * r['success_rate_strict']:10.1f} "
            f"{100 * r['collision_rate']:6.1f} {mel:>7} {r['mer']:9.3f} {r['seconds']:7.1f}s"
        )
    print(
        f"  difference (wrapper - eval): {out['difference_points']:+.1f} points paper, "
        f"{out['difference_points_strict']:+.1f} points strict"
    )
    sys.stdout.flush()
    return 0
