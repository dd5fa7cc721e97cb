"""Draw one simulated episode (paths, obstacles, rho circles, groups) to a PNG, for eyeballing a controller.

The colours are those of the review's trajectory figure (`onboard.colours`): robots in their group's colour,
targets black, obstacles grey, each target's rho circle dashed in its group's colour.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from onboard import colours, spec
from sim.evaluate import make_policy

DEFAULT_OUTPUT = "episode.png"
TITLE_WIDTH = 60  # characters per title line before it wraps


def run_episode(policy_spec: str, n_robots: int, n_targets: int, n_obstacles: int, speed: float, seed: int):
    """Run one episode; return the trajectory arrays and the final outcome."""
    from sim.vecenv import VecEnv

    policy, _ = make_policy(policy_spec, n_robots, n_targets, seed)
    env = VecEnv(
        n_envs=1,
        n_robots=n_robots,
        n_targets=n_targets,
        n_obstacles=n_obstacles,
        target_speed=speed,
        seed=seed,
    )
    obs = env.reset()
    w = env.world
    robots, targets, groups = [w.robot_pos[0].copy()], [w.target_pos[0].copy()], [env.groups[0].copy()]
    obstacles = w.obstacle_pos[0].copy()
    outcome = {}
    for _ in range(spec.T_MAX_STEPS + 1):
        obs, _, done, info = env.step(policy(obs, env.world))
        if done[0]:
            ep = info["episode"]
            outcome = {k: v[0].item() for k, v in ep.items()}
            outcome["success"] = outcome["success_paper"]
            # the env has auto-reset: the terminal positions are in the final world
            robots.append(info["final_world"].robot_pos[0].copy())
            targets.append(info["final_world"].target_pos[0].copy())
            break
        robots.append(env.world.robot_pos[0].copy())
        targets.append(env.world.target_pos[0].copy())
        groups.append(env.groups[0].copy())
    return np.array(robots), np.array(targets), obstacles, groups[-1], outcome


def policy_label(policy_spec: str) -> str:
    """The policy as a title names it: a file's name without its folders, else the spec as given."""
    return Path(policy_spec).name if policy_spec.endswith(".onnx") or "/" in policy_spec else policy_spec


def render_episode(
    policy_spec: str,
    n_robots: int,
    n_targets: int,
    n_obstacles: int,
    speed: float,
    seed: int,
    output: str | Path = DEFAULT_OUTPUT,
) -> dict:
    """Run one episode and write its figure to `output`; returns the episode's outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    robots, targets, obstacles, groups, outcome = run_episode(
        policy_spec, n_robots, n_targets, n_obstacles, speed, seed
    )
    fig = episode_figure(plt, robots, targets, obstacles, groups, outcome, policy_spec, speed, seed)
    fig.savefig(output)
    plt.close(fig)
    return outcome


def episode_figure(plt, robots, targets, obstacles, groups, outcome, policy_spec, speed, seed):
    """The figure of one episode: robots (T, N, 2), targets (T, K, 2), obstacles (L, 2), the final groups
    (N,) and the outcome dict of `run_episode`."""
    import textwrap

    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Rectangle

    fig, ax = plt.subplots(figsize=(6, 6.4), dpi=120)
    half = spec.TARGET_BOX_SIDE_M / 2
    ax.add_patch(Rectangle((-half, -half), 2 * half, 2 * half, fill=False, ls="--", ec=colours.ARENA))
    for o in obstacles:
        ax.add_patch(
            Circle(o, spec.OBSTACLE_RADIUS_M, fc=colours.OBSTACLE_FACE, ec=colours.OBSTACLE_EDGE, zorder=2)
        )
    for k in range(targets.shape[1]):
        ax.plot(targets[:, k, 0], targets[:, k, 1], color=colours.TARGET, lw=1.2, ls=":", zorder=3)
        ax.add_patch(Circle(targets[-1, k], spec.TARGET_RADIUS_M, color=colours.TARGET, zorder=6))
        ax.add_patch(
            Circle(targets[-1, k], spec.RHO_M, fill=False, ec=colours.group_colour(k), ls="--", zorder=5)
        )
    for i in range(robots.shape[1]):
        c = colours.group_colour(int(groups[i]))
        ax.plot(robots[:, i, 0], robots[:, i, 1], color=c, lw=1, alpha=0.8, zorder=3)
        ax.plot(*robots[0, i], "o", ms=4, mfc="white", mec=c, zorder=4)
        ax.add_patch(Circle(robots[-1, i], spec.ROBOT_RADIUS_M, fc=c, ec="k", lw=0.6, zorder=6))
    handles = [
        Line2D([], [], color=colours.group_colour(k), lw=1.5, label=f"group of target {k}")
        for k in range(targets.shape[1])
    ]
    handles += [
        Line2D([], [], color=colours.TARGET, ls=":", lw=1.2, label="target paths (disc: end)"),
        Line2D([], [], color="0.4", ls="--", lw=1.0, label=f"rho = {spec.RHO_M:g} m at the end"),
        Line2D([], [], marker="o", ls="", mfc="white", mec="0.3", label="robot start (disc: end)"),
        Line2D([], [], marker="o", ls="", ms=9, mfc=colours.OBSTACLE_FACE, mec=colours.OBSTACLE_EDGE,
               label="obstacle"),
    ]  # fmt: skip
    ax.legend(handles=handles, loc="upper right", fontsize=7, framealpha=0.85)
    ax.set_aspect("equal")
    lim = half + 0.1
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    verdict = "success" if outcome.get("success") else "no success"
    title = f"{policy_label(policy_spec)}  speed {speed:.2f} m/s  seed {seed}: {verdict} in {len(robots) - 1} steps"
    ax.set_title("\n".join(textwrap.wrap(title, TITLE_WIDTH, break_long_words=True)), fontsize=9)
    fig.tight_layout()
    return fig
