"""The MECA task as a PettingZoo ParallelEnv: one episode of the vectorized env (sim.vecenv.VecEnv, n_envs=1).

Agents "r1".."rN" are the robots. Each one acts with Discrete(5) (onboard.spec.ACTION_DIRECTIONS: no-op,
+x, -x, +y, -y) and observes exactly what the actor reads (onboard.observation, layout v1): a Dict of float32
Boxes with the keys of onboard.spec.OBS_KEYS, shaped by the env's pads (R, K, L), default (N - 1, K, L). Its
reward is the paper's R_i (eq. (4)-(6)) of the state after the step, as the vecenv computes it.

An episode ends for every robot at once: on success of the configured criterion (`terminations` all True)
or after `max_cycles` steps (`truncations` all True, Gymnasium semantics); the last step returns the
terminal observations and `agents` is empty afterwards. The vecenv resets an ended episode itself; this
wrapper hides that and keeps the terminal state until `reset`.

Centralized code (the MECA-NODRL baseline, a critic) reads `world` (the sim.world.WorldState, batch 1) and
`state()` (VecEnv.state's global vector). render() needs matplotlib (the `ground` extra).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pettingzoo
from gymnasium import logger, spaces

from onboard.observation import observation_shapes
from onboard.spec import B_MIN, DT_S, N_ACTIONS, OBS_KEYS, T_MAX_STEPS
from onboard.targets import DEFAULT_TARGETS, TargetDynamics
from sim.task import Assigner
from sim.vecenv import VecEnv
from sim.world import WorldState

__all__ = ["MecaParallelEnv"]


class _AggPyplot:
    """The one pyplot call sim.render.episode_figure makes (`subplots`), on a figure of its own Agg canvas,
    so rendering neither switches matplotlib's global backend nor leaves figures in pyplot's registry."""

    @staticmethod
    def subplots(**kwargs: Any):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(**kwargs)
        FigureCanvasAgg(fig)
        return fig, fig.add_subplot()


class MecaParallelEnv(pettingzoo.ParallelEnv):
    """N robots encircle K targets among L obstacles (paper II); every robot decides from its own view.

    target_speed: the targets' max speed [m/s] (0: static targets); targets: the escape preset
    (onboard.targets); max_cycles: the time limit [steps], the task's T_MAX_STEPS by default; pads: the
    observation's slot counts (R, K, L), None for VecEnv's default (N - 1, K, L); success_criterion: "paper" or
    "strict", the one that terminates an episode. reset(seed=s) starts a fresh random stream from s; reset()
    without a seed continues the current one (a random one before the first seed). reset(options={"layout":
    L}) starts the episode at rest from the positions [m] of L, any object with `robot_pos` (N, 2),
    `target_pos` (K, 2) and `obstacle_pos` (L, 2) (e.g. one episode of a VecEnv's world, so that an episode of
    `meca eval` can be replayed step for step through this wrapper: sim.bench_pettingzoo).
    """

    metadata = {
        "name": "meca_v0",
        "render_modes": ["rgb_array"],
        "render_fps": round(1.0 / DT_S),
        "is_parallelizable": True,
    }

    def __init__(
        self,
        n_robots: int = 6,
        n_targets: int = 2,
        n_obstacles: int = 2,
        target_speed: float = 0.4,
        targets: str | TargetDynamics = DEFAULT_TARGETS,
        max_cycles: int = T_MAX_STEPS,
        render_mode: str | None = None,
        pads: tuple[int, int, int] | None = None,
        success_criterion: str = "paper",
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.n_robots, self.n_targets, self.n_obstacles = n_robots, n_targets, n_obstacles
        self.target_speed = float(target_speed)
        self.max_cycles = int(max_cycles)
        self.render_mode = render_mode
        self._kwargs = dict(
            n_envs=1,
            n_robots=n_robots,
            n_targets=n_targets,
            n_obstacles=n_obstacles,
            target_speed=self.target_speed,
            pads=pads,
            targets=targets,
            success_criterion=success_criterion,
        )
        self._env = VecEnv(seed=None, t_max=self.max_cycles, **self._kwargs)
        self._assigner = Assigner(n_robots, n_targets, B_MIN)
        self.pads = self._env.pads
        self.possible_agents = [f"r{i + 1}" for i in range(n_robots)]
        self.agents: list[str] = []

        # One space object per agent, returned as is every call (PettingZoo's API test requires the same object).
        shapes = observation_shapes(self.pads)
        boxes = [
            (key, spaces.Box(0.0, 1.0, shapes[key], np.float32))
            if key.endswith("_mask")
            else (key, spaces.Box(-np.inf, np.inf, shapes[key], np.float32))
            for key in OBS_KEYS
        ]
        # A sequence of pairs keeps the actor's key order (a plain dict would be sorted by name).
        self.observation_spaces = {a: spaces.Dict(boxes) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(N_ACTIONS) for a in self.possible_agents}
        self.state_space = spaces.Box(-np.inf, np.inf, (self._env.state_dim,), np.float32)

        self._world: WorldState = self._env.world
        self._state: np.ndarray | None = None
        self._seed: int | None = None
        self._success = False
        self._groups = np.zeros(n_robots, dtype=np.int64)
        self._path: list[tuple[np.ndarray, np.ndarray]] = []  # (robot_pos, target_pos) per step, for render

    # --- spaces --------------------------------------------------------------------------------------------

    def observation_space(self, agent: str) -> spaces.Dict:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    # --- episodes ------------------------------------------------------------------------------------------

    def _split(self, obs: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        """(1, N, ...) batch observations -> one dict per agent (views of the fresh arrays of this step)."""
        return {
            agent: {key: obs[key][0, i] for key in OBS_KEYS} for i, agent in enumerate(self.possible_agents)
        }

    def _record(self, world: WorldState) -> None:
        if self.render_mode is not None:
            self._path.append((world.robot_pos[0].copy(), world.target_pos[0].copy()))

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, dict]]:
        if seed is not None:
            # A new VecEnv (about 2 ms) is the only public way to reseed its generator.
            self._env = VecEnv(seed=seed, t_max=self.max_cycles, **self._kwargs)
            self._seed = int(seed)
        # parallel_api_test (and users) may change max_cycles between episodes.
        self._env.t_max = self.max_cycles
        obs = self._env.reset()
        layout = (options or {}).get("layout")
        if layout is not None:
            obs = self._place(layout)
        self.agents = list(self.possible_agents)
        self._world = self._env.world
        self._state = self._env.state()[0]
        self._success = False
        self._path = []
        self._record(self._world)
        groups = self._groups = self._env.groups[0].copy()
        infos = {agent: {"group": int(groups[i])} for i, agent in enumerate(self.possible_agents)}
        return self._split(obs), infos

    def _place(self, layout: Any) -> dict[str, np.ndarray]:
        """Move the freshly reset episode's bodies to `layout` (velocities stay 0); its first observations."""
        w = self._env.world
        for name, n in (
            ("robot_pos", self.n_robots),
            ("target_pos", self.n_targets),
            ("obstacle_pos", self.n_obstacles),
        ):
            pos = np.asarray(getattr(layout, name, None), dtype=np.float64)
            if pos.shape != (n, 2) or not np.isfinite(pos).all():
                raise ValueError(
                    f"reset layout: {name} must be {n} finite (x, y) positions, got shape {pos.shape}"
                )
            getattr(w, name)[0] = pos  # the world arrays are views of the env's buffers
        # the assignment of the new positions, as the env computes it at reset (sim.task.Assigner is stateless)
        self._env.groups[0] = self._assigner(w.robot_pos[:1], w.target_pos[:1])[0]
        return self._env.observations()

    def step(self, actions: dict[str, int]) -> tuple[dict, dict, dict, dict, dict]:
        """Advance one step of DT_S; actions: one int in [0, 5) for every agent in `agents`.

        infos per agent: "group" (the target index the dynamic assignment gave it), "contact" (it overlaps a
        robot, target or obstacle), "success_paper" and "success_strict" (both criteria, team-wide).
        """
        if not self.agents:
            raise RuntimeError("the episode has ended: call reset() before step()")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for {missing}")
        a = np.array([[int(actions[agent]) for agent in self.possible_agents]], dtype=np.int64)
        _, reward, done, info = self._env.step(a)
        # Where the episode ended the vecenv has already started the next one: report the terminal step.
        obs = info["final_obs"]
        self._world = info["final_world"]
        self._state = info["final_state"][0]
        self._record(self._world)
        terminated, truncated = bool(info["terminated"][0]), bool(info["truncated"][0])
        self._success = terminated
        groups = self._groups = info["groups"][0].copy()  # the assignment of the state after the step
        touch = info["contacts"].any[0]
        ok_paper, ok_strict = bool(info["success_paper"][0]), bool(info["success_strict"][0])
        agents = self.possible_agents
        rewards = {agent: float(reward[0, i]) for i, agent in enumerate(agents)}
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        infos = {
            agent: {
                "group": int(groups[i]),
                "contact": bool(touch[i]),
                "success_paper": ok_paper,
                "success_strict": ok_strict,
            }
            for i, agent in enumerate(agents)
        }
        if done[0]:
            self.agents = []
        return self._split(obs), rewards, terminations, truncations, infos

    # --- centralized views ---------------------------------------------------------------------------------

    @property
    def world(self) -> WorldState:
        """The episode's state (batch 1, the vecenv's own buffers: copy to keep); the terminal state once it ended."""
        return self._world

    def state(self) -> np.ndarray:
        """(S,) float32 global state (VecEnv.state) of the current step, for a centralized critic."""
        if self._state is None:
            raise RuntimeError("call reset() first")
        return self._state

    # --- rendering -----------------------------------------------------------------------------------------

    def render(self) -> np.ndarray | None:
        """(H, W, 3) uint8: the episode so far as sim.render draws it (paths, groups, rho circles)."""
        if self.render_mode is None:
            logger.warn("render() without a render_mode: make the env with render_mode='rgb_array'")
            return None
        if not self._path:
            raise RuntimeError("call reset() before render()")
        from sim.render import episode_figure

        robots = np.stack([r for r, _ in self._path])
        targets = np.stack([t for _, t in self._path])
        fig = episode_figure(
            _AggPyplot,
            robots,
            targets,
            self._world.obstacle_pos[0],
            self._groups,
            {"success": self._success},
            self.metadata["name"],
            self.target_speed,
            self._seed,
        )
        verdict = "success" if self._success else ("running" if self.agents else "time limit")
        fig.axes[0].set_title(
            f"{self.metadata['name']}  speed {self.target_speed:.2f} m/s  step {len(robots) - 1}: {verdict}",
            fontsize=9,
        )
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        self._path = []
