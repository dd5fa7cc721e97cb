"""The vectorized MECA training env: B episodes of MPE physics, fleeing targets, paper reward, auto-reset.

One `step` (paper IV-A), for every episode at once:
 1. forces: each robot's discrete action (MPE, sensitivity 5.0); each target's escape direction times its
    preset's force (onboard.targets), the direction computed from the state before the step (as MPE's
    scripted agents), zero while no robot is within the preset's sensing radius;
 2. MPE physics for robots, targets and obstacles (sim/physics.py); robots capped at 1 m/s, targets at their
    episode's max speed by the preset's limit (norm or per axis; 0: they never move), obstacles immovable;
    then targets are clamped to their box;
 3. dynamic assignment on the new state (recomputed every step), the paper's reward eq. (4)-(6), both success
    criteria and contacts (sim/task.py);
 4. an episode ends on success of the configured criterion (`terminated`) or at t_max steps (`truncated`);
    ended episodes are reset at once and the returned observation is the first of the new episode, while
    `info["final_obs"]` / `info["final_state"]` hold the terminal ones for bootstrapping.

Physics runs in float64; observations and rewards are float32.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from onboard.observation import build_observations
from onboard.spec import (
    B_MIN,
    DT_S,
    N_ACTIONS,
    OBSTACLE_RADIUS_M,
    ROBOT_MAX_SPEED_MPS,
    ROBOT_RADIUS_M,
    SPAWN_SIDE_M,
    T_MAX_STEPS,
    TARGET_BOX_SIDE_M,
    TARGET_RADIUS_M,
)
from onboard.targets import DEFAULT_TARGETS, TargetDynamics, parse_targets
from sim.escape import confine_to_box, make_escape
from sim.physics import MpePhysics, action_force
from sim.task import Assigner, contacts, reward_terms, success
from sim.world import WorldState

__all__ = ["TARGET_CENTRE_HALF_M", "VecEnv", "spawn_positions"]

# Targets' centres stay within +-1.45 m, so the whole disc stays inside the 3 x 3 m box of the paper.
TARGET_CENTRE_HALF_M = TARGET_BOX_SIDE_M / 2.0 - TARGET_RADIUS_M
# Scales of the critic's global state (state()): positions by the target box half side, speeds by the robots'
# speed limit, so every entry is about in [-1, 1].
STATE_POS_SCALE_M = TARGET_BOX_SIDE_M / 2.0
STATE_VEL_SCALE_MPS = ROBOT_MAX_SPEED_MPS
_MAX_SPAWN_ROUNDS = 10_000


def spawn_positions(rng: np.random.Generator, n_envs: int, radii_m: np.ndarray, side_m: float) -> np.ndarray:
    """Centres (n_envs, E, 2) [m], uniform in the side_m square centred at the origin, no two discs overlap.

    Rejection sampling of whole layouts, vectorized over episodes: every pending episode draws all E centres
    uniformly at once and is accepted when no pair overlaps (centre distance >= sum of radii); rejected ones
    draw again. This is exactly the uniform distribution conditioned on no overlap (per-body resampling would
    bias it). About 60 % of layouts are accepted for 6 robots, 2 targets and 2 obstacles in 2 x 2 m.
    """
    radii = np.asarray(radii_m, dtype=np.float64)
    e = radii.shape[0]
    ia, ib = np.triu_indices(e, k=1)
    min_dist = radii[ia] + radii[ib]
    pos = np.empty((n_envs, e, 2))
    pending = np.arange(n_envs)
    half = side_m / 2.0
    for _ in range(_MAX_SPAWN_ROUNDS):
        if pending.size == 0:
            return pos
        draw = rng.uniform(-half, half, size=(pending.size, e, 2))
        d = draw[:, ia, :] - draw[:, ib, :]
        ok = np.all(np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2) >= min_dist, axis=1)
        pos[pending[ok]] = draw[ok]
        pending = pending[~ok]
    raise ValueError(f"could not place {e} bodies without overlap in a {side_m} m square")


class _SpeedSampler:
    """Per-episode target max speed [m/s]: a constant, one value per env slot, or uniform in (lo, hi)."""

    def __init__(self, spec: float | Sequence[float] | tuple[float, float] | np.ndarray, n_envs: int) -> None:
        self.per_env: np.ndarray | None = None
        self.range: tuple[float, float] | None = None
        if isinstance(spec, tuple):
            if len(spec) != 2 or not spec[0] <= spec[1]:
                raise ValueError(f"target_speed range must be (lo, hi) with lo <= hi, got {spec!r}")
            self.range = (float(spec[0]), float(spec[1]))
            lo = self.range[0]
        elif np.ndim(spec) == 0:
            self.per_env = np.full(n_envs, float(spec))
            lo = float(spec)
        else:
            arr = np.asarray(spec, dtype=np.float64)
            if arr.shape != (n_envs,):
                raise ValueError(f"target_speed per env needs {n_envs} values, got shape {arr.shape}")
            self.per_env = arr.copy()
            lo = float(arr.min())
        if lo < 0.0:
            raise ValueError(f"target_speed must be >= 0 m/s, got {spec!r}")

    def sample(self, rng: np.random.Generator, idx: np.ndarray) -> np.ndarray:
        if self.range is not None:
            return rng.uniform(self.range[0], self.range[1], size=idx.size)
        return self.per_env[idx]


class VecEnv:
    """B independent MECA episodes stepped together.

    target_speed: the targets' max speed S^a_max [m/s]: a float for all episodes; a list or array with one
    value per env slot (kept across that slot's episodes); or a tuple (lo, hi), drawn uniformly for every new
    episode. pads: observation slot counts (R, K, L), default (N - 1, K, L). targets: the escape preset
    (onboard.targets: an alias such as "calibrated" or a name such as "vertex-f2-axis", or a TargetDynamics).
    success_criterion: "paper" or "strict", the one that ends an episode (both are always reported);
    paper_pairs: which member pairs the paper criterion tests, "neighbour" (cyclic neighbours around the
    target, the default) or "all" (sim.task.success_per_target). The env draws from one numpy Generator
    seeded with `seed`: the same seed and the same actions give the same episodes.

    robot_lag_s (not in the paper; 0, the default, is MPE exactly): a float, or one per env slot, the time
    constant [s] of a first-order lag between each step's MPE velocity and the robot's motion, like the
    pymunk plant's bases (`sim.plant`, `motor_tau_s`). The position then moves by the exact integral of the
    lagged velocity, and the observed velocity, from which the next MPE update starts, is the lagged one (as
    the onboard agent's `spec.velocity_setpoint` starts from the mocap velocity).

    comm_view (for the communication baselines; "", the default, is the plain per-robot observation):
    "local" or "global" makes `observations()` return team rows (B, N, pads[0] + 1, ...) of the local
    (within D^o) or global (no visual radius) observations, `sim.comm_policy.comm_observations`.
    """

    comm_view = ""  # also what an env pickled before the option existed reads

    def __init__(
        self,
        n_envs: int,
        n_robots: int,
        n_targets: int,
        n_obstacles: int,
        target_speed: float | Sequence[float] | tuple[float, float] | np.ndarray = 0.0,
        seed: int | None = 0,
        pads: tuple[int, int, int] | None = None,
        targets: str | TargetDynamics = DEFAULT_TARGETS,
        success_criterion: str = "paper",
        paper_pairs: str = "neighbour",
        t_max: int = T_MAX_STEPS,
        robot_lag_s: float | Sequence[float] | np.ndarray = 0.0,
        comm_view: str = "",
    ) -> None:
        if n_envs < 1 or n_robots < 1 or n_targets < 1 or n_obstacles < 0:
            raise ValueError("need n_envs, n_robots, n_targets >= 1 and n_obstacles >= 0")
        if success_criterion not in ("paper", "strict"):
            raise ValueError(
                f"unknown success criterion {success_criterion!r} (expected 'paper' or 'strict')"
            )
        if paper_pairs not in ("neighbour", "all"):
            raise ValueError(f"unknown paper_pairs {paper_pairs!r} (expected 'neighbour' or 'all')")
        if t_max < 1:
            raise ValueError(f"t_max must be >= 1 step, got {t_max}")
        if comm_view not in ("", "local", "global"):
            raise ValueError(f"unknown comm_view {comm_view!r} (expected '', 'local' or 'global')")
        self.comm_view = comm_view
        lag = np.broadcast_to(np.asarray(robot_lag_s, dtype=np.float64), (n_envs,)).copy()
        if not np.all(np.isfinite(lag)) or lag.min() < 0.0:
            raise ValueError(f"robot_lag_s must be finite and >= 0, got {robot_lag_s}")
        self.robot_lag_s = lag  # (n_envs,) [s]
        # Per env: fraction of a velocity step the base has not made at the end of a step, and the position
        # it has not covered per m/s of that step (0, 0 without a lag: the MPE update exactly).
        with np.errstate(divide="ignore"):
            self._lag_decay = np.where(lag > 0.0, np.exp(-DT_S / np.where(lag > 0.0, lag, 1.0)), 0.0)
        self._lag_shortfall = lag * (1.0 - self._lag_decay)
        self._lagged = bool(lag.max() > 0.0)
        self.n_envs, self.n_robots, self.n_targets, self.n_obstacles = (
            n_envs,
            n_robots,
            n_targets,
            n_obstacles,
        )
        self.pads = tuple(pads) if pads is not None else (n_robots - 1, n_targets, n_obstacles)
        self.success_criterion = success_criterion
        self.t_max = int(t_max)
        self.paper_pairs = paper_pairs
        self._paper = "paper" if paper_pairs == "neighbour" else "paper_all_pairs"
        self.targets = parse_targets(targets)
        self._escape = make_escape(self.targets.escape_rule)
        self._escape_force = self.targets.force_mps2
        self._sensing_m = self.targets.sensing_radius_m
        self._axis_limit = self.targets.limit == "axis"
        self._assigner = Assigner(n_robots, n_targets, B_MIN)
        self._speeds = _SpeedSampler(target_speed, n_envs)
        self._rng = np.random.default_rng(seed)

        n, k, l = n_robots, n_targets, n_obstacles
        e = n + k + l
        self._radii = np.concatenate(
            [np.full(n, ROBOT_RADIUS_M), np.full(k, TARGET_RADIUS_M), np.full(l, OBSTACLE_RADIUS_M)]
        )
        self._physics = MpePhysics(self._radii, movable=np.arange(e) < n + k)
        self._rs, self._ts, self._os = slice(0, n), slice(n, n + k), slice(n + k, e)
        # Entity buffers in MPE order (robots, targets: agents; obstacles: landmarks); world arrays are views.
        self._pos = np.zeros((n_envs, e, 2))
        self._vel = np.zeros((n_envs, e, 2))
        self._force = np.zeros((n_envs, e, 2))
        self._max_speed = np.full((n_envs, e), np.inf)
        self._max_speed[:, self._rs] = ROBOT_MAX_SPEED_MPS
        # Per-axis cap of the `axis` limit (targets only); None with the norm limit.
        self._max_axis_speed = np.full((n_envs, e), np.inf) if self._axis_limit else None
        self._target_max_speed = np.zeros(n_envs)
        self._t = np.zeros(n_envs, dtype=np.int64)
        self._ep_return = np.zeros(n_envs)
        self._ep_collision = np.zeros(n_envs, dtype=bool)
        self._groups = np.zeros((n_envs, n), dtype=np.int64)
        self._world = self._views()
        self._needs_reset = True

    def _views(self) -> WorldState:
        return WorldState(
            robot_pos=self._pos[:, self._rs],
            robot_vel=self._vel[:, self._rs],
            target_pos=self._pos[:, self._ts],
            target_vel=self._vel[:, self._ts],
            obstacle_pos=self._pos[:, self._os],
            target_max_speed=self._target_max_speed,
            t=self._t,
        )

    # Pickling (trainer checkpoints) would turn the world's views into independent copies: rebuild them.
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_world"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        if "_lagged" not in state:  # pickled before robot_lag_s existed: the MPE dynamics it had
            self.robot_lag_s = np.zeros(self.n_envs)
            self._lag_decay = np.zeros(self.n_envs)
            self._lag_shortfall = np.zeros(self.n_envs)
            self._lagged = False
        if "targets" not in state:  # pickled before the target presets: the dynamics and success test it had
            self.targets = parse_targets("mpe-f5")
            self._escape_force = self.targets.force_mps2
            self._sensing_m = 0.0
            self._axis_limit = False
            self._max_axis_speed = None
            self.paper_pairs, self._paper = "all", "paper_all_pairs"
        self._world = self._views()

    # --- views ---------------------------------------------------------------------------------------------

    @property
    def world(self) -> WorldState:
        """The current state (views of the env's buffers: copy to keep)."""
        return self._world

    @property
    def groups(self) -> np.ndarray:
        """(B, N) int64 current assignment (robot -> target index), recomputed every step and at reset."""
        return self._groups

    @property
    def state_dim(self) -> int:
        return 4 * self.n_robots + 4 * self.n_targets + 2 * self.n_obstacles + 2

    def state(self) -> np.ndarray:
        """(B, S) float32 global state for a centralized critic, S = 4 N + 4 K + 2 L + 2.

        Layout: robots [p_x, p_y, v_x, v_y] x N, targets [p, v] x K, obstacles [p] x L, then t / t_max and
        the targets' max speed; positions divided by STATE_POS_SCALE_M (1.5 m), speeds by
        STATE_VEL_SCALE_MPS (1 m/s). t / t_max lets the critic see the time limit.
        """
        b = self.n_envs
        w = self._world
        parts = [
            np.concatenate([w.robot_pos / STATE_POS_SCALE_M, w.robot_vel / STATE_VEL_SCALE_MPS], -1).reshape(
                b, -1
            ),
            np.concatenate(
                [w.target_pos / STATE_POS_SCALE_M, w.target_vel / STATE_VEL_SCALE_MPS], -1
            ).reshape(b, -1),
            (w.obstacle_pos / STATE_POS_SCALE_M).reshape(b, -1),
            (self._t / self.t_max)[:, None],
            (self._target_max_speed / STATE_VEL_SCALE_MPS)[:, None],
        ]
        return np.concatenate(parts, axis=1).astype(np.float32)

    def observations(self, idx: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Every robot's observation (B, N, ...) float32 (team rows with `comm_view`), or only of the
        episodes `idx`."""
        w = self._world
        sel = slice(None) if idx is None else idx
        # The builders' positional world arrays: robot and target positions and velocities, obstacles.
        world = (
            w.robot_pos[sel],
            w.robot_vel[sel],
            w.target_pos[sel],
            w.target_vel[sel],
            w.obstacle_pos[sel],
        )
        if self.comm_view:
            from sim.comm_policy import comm_observations

            return comm_observations(*world, self.pads, self.comm_view)
        return build_observations(*world, self.pads)

    # --- episodes ------------------------------------------------------------------------------------------

    def _reset_envs(self, idx: np.ndarray) -> None:
        self._pos[idx] = spawn_positions(self._rng, idx.size, self._radii, SPAWN_SIDE_M)
        self._vel[idx] = 0.0
        speed = self._speeds.sample(self._rng, idx)
        self._target_max_speed[idx] = speed
        if self._axis_limit:
            self._max_axis_speed[idx, self._ts] = speed[:, None]
        else:
            self._max_speed[idx, self._ts] = speed[:, None]
        self._t[idx] = 0
        self._ep_return[idx] = 0.0
        self._ep_collision[idx] = False
        self._groups[idx] = self._assigner(self._pos[idx, self._rs], self._pos[idx, self._ts])

    def _snapshot(self) -> WorldState:
        w = self._world
        return WorldState(
            robot_pos=w.robot_pos.copy(),
            robot_vel=w.robot_vel.copy(),
            target_pos=w.target_pos.copy(),
            target_vel=w.target_vel.copy(),
            obstacle_pos=w.obstacle_pos.copy(),
            target_max_speed=w.target_max_speed.copy(),
            t=w.t.copy(),
        )

    def reset(self) -> dict[str, np.ndarray]:
        """Start a new episode in every env slot; returns the first observations."""
        self._reset_envs(np.arange(self.n_envs))
        self._needs_reset = False
        return self.observations()

    def step(self, actions: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, dict]:
        """Advance every episode one step of DT_S with discrete actions (B, N) int in [0, N_ACTIONS).

        Returns (obs, reward, done, info): obs as `observations()` (the first one of a new episode where done);
        reward (B, N) float32, the paper's R_i of the state after the step; done (B,) bool; info with
          "reward_terms": sim.task.RewardTerms of this step (each term of eq. (4)-(6), float64);
          "groups": (B, N) the assignment the reward used;
          "success_paper", "success_strict": (B,) bool, both criteria on the state after the step;
          "contacts": sim.task.Contacts of that state;
          "terminated": (B,) success of the configured criterion; "truncated": (B,) t_max reached without it
            (bootstrap from the terminal state there);
          "final_obs": terminal observations of all B envs (the same object as obs when none ended; where an
            env did not end its rows equal obs); "final_state": (B, S) state() before the auto-reset;
          "final_world": the WorldState (float64) before the auto-reset (the env's own `world` when none
            ended, a copy otherwise);
          "episode": stats of the D episodes that ended, arrays of length D: "env" (index), "return" (sum over
            steps of the mean over robots of the paper reward: the paper's MER convention), "length" [steps],
            "success_paper", "success_strict", "collision" (a robot overlapped something at some step).
        """
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions)
        if a.shape != (self.n_envs, self.n_robots) or not np.issubdtype(a.dtype, np.integer):
            raise ValueError(
                f"actions must be ints shaped {(self.n_envs, self.n_robots)}, got {a.dtype} {a.shape}"
            )
        if a.min() < 0 or a.max() >= N_ACTIONS:
            raise ValueError(f"actions must lie in [0, {N_ACTIONS})")
        w = self._world

        # 1. Forces from the state before the step.
        self._force[:, self._rs] = action_force(a)
        direction = self._escape(
            w.target_pos, w.target_vel, w.robot_pos, w.obstacle_pos, TARGET_CENTRE_HALF_M
        )
        if self._sensing_m > 0.0:  # a target flees only while a robot is within its sensing radius
            d = w.target_pos[:, :, None, :] - w.robot_pos[:, None, :, :]
            near = (d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]).min(axis=-1) <= self._sensing_m**2
            direction = direction * near[..., None]
        self._force[:, self._ts] = direction * self._escape_force

        # 2. Physics, then the targets' box.
        pos, vel = self._physics.step(
            self._pos, self._vel, self._force, self._max_speed, self._max_axis_speed
        )
        if self._lagged:
            # The base tracks the step's MPE velocity (its setpoint) through a first-order lag (sim.plant's
            # motor model): exact integration over the step from the velocity it had.
            v0, v_set = self._vel[:, self._rs], vel[:, self._rs]
            pos[:, self._rs] = (
                self._pos[:, self._rs] + v_set * DT_S - (v_set - v0) * self._lag_shortfall[:, None, None]
            )
            vel[:, self._rs] = v_set + (v0 - v_set) * self._lag_decay[:, None, None]
        self._pos[...] = pos
        self._vel[...] = vel
        tp, tv = confine_to_box(self._pos[:, self._ts], self._vel[:, self._ts], TARGET_CENTRE_HALF_M)
        self._pos[:, self._ts] = tp
        self._vel[:, self._ts] = tv
        self._t += 1

        # 3. Task: assignment, reward, success, contacts.
        rp, tp, op = w.robot_pos, w.target_pos, w.obstacle_pos
        groups = self._assigner(rp, tp)
        self._groups[...] = groups
        terms = reward_terms(rp, tp, op, groups)
        ok_paper = success(rp, tp, groups, self._paper)
        ok_strict = success(rp, tp, groups, "strict")
        touch = contacts(rp, tp, op)

        # 4. Episode ends, stats, auto-reset.
        terminated = ok_paper if self.success_criterion == "paper" else ok_strict
        truncated = ~terminated & (self._t >= self.t_max)
        done = terminated | truncated
        self._ep_return += terms.total.mean(axis=1)
        self._ep_collision |= touch.any.any(axis=1)

        obs = self.observations()
        final_state = self.state()
        ended = np.flatnonzero(done)
        episode = {
            "env": ended,
            "return": self._ep_return[ended].copy(),
            "length": self._t[ended].copy(),
            "success_paper": ok_paper[ended],
            "success_strict": ok_strict[ended],
            "collision": self._ep_collision[ended].copy(),
        }
        final_obs, final_world = obs, self._world
        if ended.size:
            final_world = self._snapshot()
            obs = {key: val.copy() for key, val in obs.items()}
            self._reset_envs(ended)
            fresh = self.observations(ended)
            for key, val in fresh.items():
                obs[key][ended] = val
        info = {
            "reward_terms": terms,
            "groups": groups,
            "success_paper": ok_paper,
            "success_strict": ok_strict,
            "contacts": touch,
            "terminated": terminated,
            "truncated": truncated,
            "final_obs": final_obs,
            "final_state": final_state,
            "final_world": final_world,
            "episode": episode,
        }
        return obs, terms.total.astype(np.float32), done, info
