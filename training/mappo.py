"""MAPPO trainer for MECA-DRL-RG (paper III-D), in the CleanRL spirit: one loop that reads like the algorithm.

Phases per curriculum stage (paper IV-C: target max speed 0.0 -> 0.4 -> 0.8 -> 1.2 by model reload):
  1. optional DAgger warm start from the centralized expert (imitation beats PPO from scratch on this task),
  2. PPO updates: rollout -> GAE -> clipped policy loss + value loss, the centralized critic reading the
     environmental embeddings of all robots plus the robot's one-hot id,
  3. the target-movement model trained by supervised MSE on stored (o_i(t), p_k(t+1)) with its own optimizer.
Everything needed to continue exactly (networks, optimizers, env state, RNG states, counters) is checkpointed.
Phase 1 is in training.dagger (DaggerMixin), phases 2 and 3 in training.ppo (PPOMixin); this module holds the
trainer's state, acting, evaluation, checkpoints and the curriculum loop.
"""

from __future__ import annotations

import csv
import io
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from onboard.errors import ConfigError
from sim.baseline import NodrlPolicy
from sim.comm_policy import ARCH_VIEWS
from sim.vecenv import VecEnv
from training.checkpoint import load_checkpoint, save_checkpoint
from training.config import TrainConfig, config_from_dict
from training.dagger import DaggerMixin, _TeamEnv  # checkpoints' pickles may name it training.mappo._TeamEnv
from training.networks import Actor, ActorConfig, Critic, CriticConfig
from training.ppo import PPOMixin, RunningMeanStd, flat, to_torch

LOG_FIELDS = (
    "phase",
    "stage",
    "target_speed",
    "update",
    "global_update",
    "agent_samples",
    "wall_s",
    "samples_per_s",
    "success_rate",
    "success_rate_strict",
    "episode_reward",
    "collision_rate",
    "greedy_success",
    "greedy_collision",
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "clipfrac",
    "movement_loss",
    "imitation_loss",
)


@dataclass
class TrainerState:
    """Counters that a resumed run continues from."""

    stage: int = 0
    stage_update: int = 0
    stage_dagger: int = 0
    global_update: int = 0
    agent_samples: int = 0
    wall_s: float = 0.0
    dagger_beta: float = 1.0
    history: list = field(default_factory=list)  # (global_update, stage, greedy success) for the curve
    best_success: float = -1e9  # best selection score (greedy success - w * collision) of the stage


class Trainer(PPOMixin, DaggerMixin):
    def __init__(self, cfg: TrainConfig, run_dir: Path) -> None:
        self.cfg = cfg
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)  # network initialisation
        self.gen = torch.Generator().manual_seed(cfg.seed)  # the trainer's own stream: sampling, minibatches
        self.rng = np.random.default_rng(cfg.seed)
        self.actor_cfg = ActorConfig(
            hidden=cfg.hidden, arch=cfg.arch, use_entity_velocity=cfg.use_entity_velocity
        )
        self.actor = Actor(self.actor_cfg)
        # the communication baselines read team rows of local or global observations (sim.comm_policy)
        self.comm_view = ARCH_VIEWS.get(cfg.arch, "")
        if cfg.init_actor:
            init = Path(cfg.init_actor)
            if not init.is_file():
                raise ConfigError(f"init_actor: {init}: file not found")
            self.actor.load_state_dict(load_checkpoint(init)["actor"])
        self.critic = Critic(CriticConfig(n_agents=cfg.n_robots, hidden=cfg.hidden, embed_dim=cfg.hidden))
        self.opt_actor = torch.optim.Adam(self.actor.policy_parameters(), lr=cfg.lr, eps=1e-5)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, eps=1e-5)
        move = list(self.actor.movement_parameters())
        self.opt_move = torch.optim.Adam(move, lr=cfg.movement_lr) if move else None
        self.value_rms = RunningMeanStd()
        self.state = TrainerState(dagger_beta=cfg.dagger.beta0)
        self.env: VecEnv | None = None
        self.last_eval_collision = 0.0
        self.best_actor: dict | None = None  # state dict of the stage's best greedy actor so far
        self.expert: NodrlPolicy | None = None  # DAgger expert; its per-episode memory lives with the env
        self.dagger_data: dict[str, np.ndarray] | None = None
        # the networks need at least one (possibly masked) slot per entity type
        # Observation pads: the largest team's (every team's observations share one DAgger data set).
        sizes = cfg.team_sizes if cfg.teams else ((cfg.n_robots, cfg.n_targets, cfg.n_obstacles),)
        sizes = (*sizes, (cfg.n_robots, cfg.n_targets, cfg.n_obstacles))
        self.pads = tuple(max(1, max(t[i] - (i == 0) for t in sizes)) for i in range(3))
        self.teams: list[_TeamEnv] | None = None  # DAgger team envs of the stage (config `teams`)
        self.log_path = self.run_dir / "log.csv"
        self._success_key = "success_strict" if cfg.success_criterion == "strict" else "success_paper"
        self.timers: dict[str, float] = {
            "env": 0.0,
            "rollout": 0.0,
            "ppo": 0.0,
            "movement": 0.0,
            "dagger_collect": 0.0,  # a DAgger iteration's env steps, expert labels and actor inference
            "dagger_fit": 0.0,  # its imitation epochs over the aggregated set
        }

    # --- environment per stage ---------------------------------------------------------------------------
    def stage_speeds(self, stage: int, n: int) -> list[float]:
        """Target max speed of each of `n` env slots: the stage's speed, and a `mix_previous` share that
        cycles through the earlier stages' speeds."""
        st = self.cfg.stages[stage]
        earlier = [self.cfg.stages[i].target_speed for i in range(stage)]
        n_old = int(round(st.mix_previous * n)) if earlier else 0
        return [earlier[i % len(earlier)] for i in range(n_old)] + [st.target_speed] * (n - n_old)

    def _make_env(self, stage: int, seed_offset: int = 0) -> VecEnv:
        c = self.cfg
        return VecEnv(
            n_envs=c.n_envs,
            n_robots=c.n_robots,
            n_targets=c.n_targets,
            n_obstacles=c.n_obstacles,
            target_speed=self.stage_speeds(stage, c.n_envs),
            seed=c.seed * 1000 + stage * 17 + seed_offset,
            pads=self.pads,
            targets=c.targets,
            paper_pairs=c.paper_pairs,
            success_criterion=c.success_criterion,
            robot_lag_s=self.stage_lags(stage, c.n_envs, c.seed * 1000 + stage * 17 + seed_offset),
            comm_view=self.comm_view,
        )

    def stage_lags(self, stage: int, n: int, seed: int) -> np.ndarray:
        """Base lag [s] of each of `n` env slots: uniform in [0, robot_lag_max_s] (all 0 without one)."""
        hi = self.cfg.stages[stage].robot_lag_max_s
        if hi <= 0.0:
            return np.zeros(n)
        return np.random.default_rng([seed, 7]).uniform(0.0, hi, size=n)

    def _team_envs(self, stage: int) -> list[_TeamEnv]:
        """DAgger's team envs (training.dagger), observed as the actor reads them."""
        teams = super()._team_envs(stage)
        if self.comm_view:
            for team in teams:
                team.env.comm_view = self.comm_view
                team.obs = team.env.observations()
        return teams

    @staticmethod
    def movement_targets(obs: dict, world_t, world_t1_target: np.ndarray, valid_next: np.ndarray):
        """PPOMixin.movement_targets; of team rows (B, N, T, ...) it reads member 0, the robot's own view."""
        if obs["targets"].ndim == 5:
            obs = {k: v[:, :, 0] for k, v in obs.items()}
        return PPOMixin.movement_targets(obs, world_t, world_t1_target, valid_next)

    # --- acting ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def _act(self, obs_t: dict[str, torch.Tensor], greedy: bool = False):
        b, n = obs_t["ego"].shape[:2]
        out = self.actor.outputs(flat(obs_t, 2))
        logits, h = out.logits, out.embedding
        if greedy:
            action = logits.argmax(-1)
        else:
            action = torch.multinomial(torch.softmax(logits, -1), 1, generator=self.gen).squeeze(-1)
        logp = torch.distributions.Categorical(logits=logits).log_prob(action)
        if n == self.critic.config.n_agents:
            value = self.critic(h.reshape(b, n, -1))
        else:  # a DAgger team of another size: no value is needed (the critic reads a fixed team)
            value = torch.zeros(b, n)
        return action.reshape(b, n), logp.reshape(b, n), value.reshape(b, n)

    # --- evaluation --------------------------------------------------------------------------------------
    def stage_greedy_success(self, stage: int) -> tuple[float, float]:
        """The stage's greedy success (paper, strict; contact rate in last_eval_collision): on the config's
        team, or averaged over its DAgger teams with eval_episodes split among them."""
        c = self.cfg
        teams = c.team_sizes if c.teams else (None,)
        n = max(1, c.eval_episodes // len(teams))
        rates, colls = [], []
        for team in teams:
            rates.append(
                self.greedy_success(
                    self.stage_speeds(stage, n), n, robot_lag_s=self.stage_lags(stage, n, 12345), team=team
                )
            )
            colls.append(self.last_eval_collision)
        self.last_eval_collision = float(np.mean(colls))
        return float(np.mean([r[0] for r in rates])), float(np.mean([r[1] for r in rates]))

    def eval_env(self, target_speed, episodes: int, seed: int, robot_lag_s=0.0, team=None) -> VecEnv:
        """An env of `episodes` slots on the run's task (its targets, success test, observation pads and view);
        team: (N, K, L), default the config's."""
        n_r, n_t, n_o = team or (self.cfg.n_robots, self.cfg.n_targets, self.cfg.n_obstacles)
        return VecEnv(
            robot_lag_s=robot_lag_s,
            n_envs=episodes,
            n_robots=n_r,
            n_targets=n_t,
            n_obstacles=n_o,
            target_speed=target_speed,
            seed=seed,
            pads=self.pads,
            targets=self.cfg.targets,
            paper_pairs=self.cfg.paper_pairs,
            success_criterion=self.cfg.success_criterion,
            comm_view=self.comm_view,
        )

    @torch.no_grad()
    def greedy_success(
        self, target_speed, episodes: int, seed: int = 12345, robot_lag_s=0.0, team=None
    ) -> tuple[float, float]:
        """Greedy success rates (paper, strict) over `episodes` episodes; target_speed and robot_lag_s: a float
        or one per slot; team: (N, K, L), default the config's."""
        env = self.eval_env(target_speed, episodes, seed, robot_lag_s, team)
        obs = env.reset()
        done_eps, succ, succ_s, coll = 0, 0, 0, 0
        finished = np.zeros(env.n_envs, bool)
        while done_eps < episodes and not finished.all():
            a, _, _ = self._act(to_torch(obs), greedy=True)
            obs, _, done, info = env.step(a.numpy())
            ep = info["episode"]
            first = ~finished[ep["env"]]  # one episode per slot: no bias toward short episodes
            succ += int(ep["success_paper"][first].sum())
            succ_s += int(ep["success_strict"][first].sum())
            coll += int(ep["collision"][first].sum())
            done_eps += int(first.sum())
            finished[ep["env"][first]] = True
        self.last_eval_collision = coll / max(done_eps, 1)
        return succ / max(done_eps, 1), succ_s / max(done_eps, 1)

    # --- checkpointing -----------------------------------------------------------------------------------
    def save(self, path: Path) -> None:
        save_checkpoint(
            path,
            actor=self.actor.state_dict(),
            actor_config=self.actor_cfg.to_dict(),
            critic=self.critic.state_dict(),
            opt_actor=self.opt_actor.state_dict(),
            opt_critic=self.opt_critic.state_dict(),
            opt_move=self.opt_move.state_dict() if self.opt_move else None,
            train_config=self.cfg.to_dict(),
            trainer_state=self.state.__dict__,
            pads=list(self.pads),
            value_rms=(self.value_rms.mean, self.value_rms.var, self.value_rms.count),
            torch_rng=self.gen.get_state(),
            np_rng=self.rng.bit_generator.state,
            env=pickle.dumps((self.env, self.env_obs, self.expert)) if self.env is not None else None,
            teams=pickle.dumps(self.teams) if self.teams is not None else None,
            dagger_data=_data_tensors(self.dagger_data) if self.dagger_data is not None else None,
            best_actor=self.best_actor,
        )

    def save_final(self, path: Path) -> None:
        """A small checkpoint for shipping and export: networks, configs and counters, no optimizer or data."""
        save_checkpoint(
            path,
            actor=self.actor.state_dict(),
            actor_config=self.actor_cfg.to_dict(),
            critic=self.critic.state_dict(),
            train_config=self.cfg.to_dict(),
            trainer_state=self.state.__dict__,
            pads=list(self.pads),
        )

    def load(self, path: Path) -> None:
        ck = load_checkpoint(path)
        self.actor.load_state_dict(ck["actor"])
        self.critic.load_state_dict(ck["critic"])
        self.opt_actor.load_state_dict(ck["opt_actor"])
        self.opt_critic.load_state_dict(ck["opt_critic"])
        if self.opt_move and ck.get("opt_move"):
            self.opt_move.load_state_dict(ck["opt_move"])
        self.state = TrainerState(**ck["trainer_state"])
        self.value_rms.mean, self.value_rms.var, self.value_rms.count = ck["value_rms"]
        self.gen.set_state(ck["torch_rng"])
        self.rng.bit_generator.state = ck["np_rng"]
        if ck.get("env") is not None:
            self.env, self.env_obs, self.expert = pickle.loads(ck["env"])
        if ck.get("teams") is not None:
            self.teams = pickle.loads(ck["teams"])
        self.best_actor = ck.get("best_actor")
        if ck.get("dagger_data") is not None:
            self.dagger_data = _data_arrays(ck["dagger_data"])

    # --- the loop ----------------------------------------------------------------------------------------
    def _log(self, row: dict) -> None:
        new = not self.log_path.exists()
        with self.log_path.open("a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=LOG_FIELDS, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: (f"{v:.5g}" if isinstance(v, float) else v) for k, v in row.items()})

    def run(
        self,
        max_updates: int | None = None,
        progress=None,
        time_budget_s: float | None = None,
        scalars=None,
        stop=None,
    ) -> None:
        """Run (or continue) the curriculum. `max_updates` and `time_budget_s` stop early (tests, runs in parts);
        so does `stop`, a callable asked after each update (the CLI's SIGTERM/SIGINT flag). Every way out of the
        loop writes the checkpoint.

        `progress` (a training.progress.StageProgress) hears of stage starts, each update's row and stage ends;
        `scalars` (a training.progress.ScalarLog) gets each row and is flushed at every checkpoint.
        """
        c, s = self.cfg, self.state
        t_start = time.perf_counter()
        wall0 = s.wall_s
        last_ckpt = time.perf_counter()
        done_updates = 0
        told_stage = -1  # the stage `progress` was last told had started
        while s.stage < len(c.stages):
            stage = c.stages[s.stage]
            if progress is not None and told_stage != s.stage:
                total, done = stage.dagger_iters + stage.updates, s.stage_dagger + s.stage_update
                progress.stage_start(s.stage, total, done, label=f"v={stage.target_speed:.1f}")
                told_stage = s.stage
            if self.env is None:
                self.env = self._make_env(s.stage)
                self.env_obs = self.env.reset()
            phase = "dagger" if s.stage_dagger < stage.dagger_iters else "ppo"
            if phase == "ppo" and s.stage_update >= stage.updates:
                if progress is not None:
                    progress.stage_end()
                self._end_stage()
                continue
            t0 = time.perf_counter()
            if phase == "dagger":
                out = self._dagger_iteration(s.stage)
                s.stage_dagger += 1
                if not self._dagger_ahead():
                    self.dagger_data = None  # keeps checkpoints small once imitation is over
                n_samples = out.pop("agent_samples")
                row_stats = {"success_rate": out.pop("rollout_success")}
            else:
                t1 = time.perf_counter()
                ro = self._rollout()
                t2 = time.perf_counter()
                out = self._ppo_update(ro, train_actor=s.stage_update >= stage.critic_warmup)
                self.timers["rollout"] += t2 - t1
                self.timers["ppo"] += time.perf_counter() - t2
                s.stage_update += 1
                n_samples = c.n_steps * c.n_envs * c.n_robots
                s.agent_samples += n_samples
                st = ro["stats"]
                row_stats = {
                    "success_rate": float(np.mean(st["success"])) if st["success"] else 0.0,
                    "success_rate_strict": float(np.mean(st["success_strict"])) if st["success"] else 0.0,
                    "episode_reward": float(np.mean(st["return"])) if st["return"] else float("nan"),
                    "collision_rate": float(np.mean(st["collision"])) if st["collision"] else 0.0,
                }
            s.global_update += 1
            dt = time.perf_counter() - t0
            s.wall_s = wall0 + (time.perf_counter() - t_start)
            row = dict(
                phase=phase,
                stage=s.stage,
                target_speed=stage.target_speed,
                update=s.stage_update,
                global_update=s.global_update,
                agent_samples=s.agent_samples,
                wall_s=s.wall_s,
                samples_per_s=n_samples / dt,
                **row_stats,
                **out,
            )
            every = 10 if phase == "ppo" else 1
            last_dagger = phase == "dagger" and s.stage_dagger == stage.dagger_iters
            if c.eval_episodes > 0 and (s.global_update % every == 0 or last_dagger):
                g_paper, g_strict = self.stage_greedy_success(s.stage)
                g = g_strict if c.success_criterion == "strict" else g_paper  # the criterion trained for
                row["greedy_success"] = g
                row["greedy_collision"] = self.last_eval_collision
                s.history.append((s.global_update, s.stage, g))
                score = g - c.select_collision_weight * self.last_eval_collision
                if score > s.best_success:  # keep the best actor of the stage: the curriculum reloads it
                    s.best_success = score
                    self.best_actor = {k: v.clone() for k, v in self.actor.state_dict().items()}
                if g >= stage.stop_success and phase == "ppo":
                    s.stage_update = stage.updates  # leave the stage early
            self._log(row)
            if scalars is not None:
                scalars.log(row)
            if progress is not None:
                progress.advance(row, s.stage_dagger + s.stage_update)
            done_updates += 1
            if time.perf_counter() - last_ckpt > c.checkpoint_every_s:
                self.save(self.run_dir / "checkpoint.pt")
                if scalars is not None:  # the events up to the checkpoint are on disk with it
                    scalars.flush()
                last_ckpt = time.perf_counter()
            if max_updates is not None and done_updates >= max_updates:
                break
            if time_budget_s is not None and time.perf_counter() - t_start > time_budget_s:
                break
            if stop is not None and stop():
                break
        self.save(self.run_dir / "checkpoint.pt")
        if scalars is not None:
            scalars.flush()
        if s.stage >= len(c.stages):
            self.save_final(self.run_dir / "final.pt")

    def _end_stage(self) -> None:
        s = self.state
        if self.best_actor is not None:  # model reload: the next stage starts from this stage's best actor
            self.actor.load_state_dict(self.best_actor)
            self.best_actor = None
        s.best_success = -1e9
        self.save(self.run_dir / f"stage{s.stage}.pt")  # model reload point of the curriculum
        s.stage += 1
        s.stage_update = 0
        s.stage_dagger = 0
        s.dagger_beta = self.cfg.dagger.beta0
        self.env = None
        self.expert = None
        self.teams = None


def _data_tensors(data: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The imitation data set as tensors sharing its arrays' memory. torch.save writes a tensor's storage as it
    is; the same arrays as one npz `bytes` part went through pickle protocol 2 as a latin-1 string, larger on
    disk and several times slower to save and to load (docs/results.md, `meca bench dagger`)."""
    return {name: torch.from_numpy(np.ascontiguousarray(array)) for name, array in data.items()}


def _data_arrays(part: dict[str, torch.Tensor] | bytes) -> dict[str, np.ndarray]:
    """The imitation data set of a checkpoint: tensors, or the npz bytes of checkpoints written before."""
    if isinstance(part, bytes):
        return dict(np.load(io.BytesIO(part)))
    return {name: tensor.numpy() for name, tensor in part.items()}


def trainer_from_checkpoint(path: Path, run_dir: Path) -> Trainer:
    ck = load_checkpoint(path)
    tr = Trainer(config_from_dict(ck["train_config"]), run_dir)
    tr.load(path)
    return tr


__all__ = ["Trainer", "trainer_from_checkpoint"]
