"""MAPPO trainer for MECA-DRL-RG (paper III-D), in the CleanRL spirit: one loop that reads like the algorithm.

Phases per curriculum stage (paper IV-C: target max speed 0.0 -> 0.4 -> 0.8 -> 1.2 by model reload):
  1. optional DAgger warm start from the centralized expert (issue 4 lever: imitation beats PPO from scratch here),
  2. PPO updates: rollout -> GAE -> clipped policy loss + value loss, the centralized critic reading the
     environmental embeddings of all robots plus the robot's one-hot id,
  3. the target-movement model trained by supervised MSE on stored (o_i(t), p_k(t+1)) with its own optimizer.
Everything needed to continue exactly (networks, optimizers, env state, RNG states, counters) is checkpointed.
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
import torch.nn.functional as F

from onboard import spec
from onboard.errors import ConfigError
from sim.baseline import NodrlConfig, NodrlPolicy
from sim.vecenv import VecEnv
from training.checkpoint import load_checkpoint, save_checkpoint
from training.config import TrainConfig, config_from_dict
from training.networks import Actor, ActorConfig, Critic, CriticConfig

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


# --- helpers -----------------------------------------------------------------------------------------------
def to_torch(obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)) for k, v in obs.items()}


def flat(obs: dict[str, torch.Tensor], lead: int) -> dict[str, torch.Tensor]:
    """Merge the first `lead` axes of every observation array into one."""
    return {k: v.reshape((int(np.prod(v.shape[:lead])), *v.shape[lead:])) for k, v in obs.items()}


class RunningMeanStd:
    """Running mean and variance of the value targets (MAPPO's value normalization)."""

    def __init__(self) -> None:
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def update(self, x: np.ndarray) -> None:
        b_mean, b_var, b_count = float(x.mean()), float(x.var()), x.size
        delta, tot = b_mean - self.mean, self.count + b_count
        self.mean += delta * b_count / tot
        self.var = (self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / tot) / tot
        self.count = tot

    @property
    def std(self) -> float:
        return float(np.sqrt(self.var) + 1e-8)


def aligned_reward(
    world, groups: np.ndarray, success: np.ndarray, cfg: TrainConfig, touching=None
) -> np.ndarray:
    """Per-robot terms of RewardConfig.mode == 'aligned' (added to the paper's R_i), from the pre-reset world.

    radius: -w_r |d(i, own target) - radius_goal|, clipped at 1 m; spacing: -w_s max(0, d - nearest group
    neighbour distance) (a robot too close to a group mate) ; bonus: +success_bonus on the step of success.
    """
    r = cfg.reward
    b_idx = np.arange(groups.shape[0])[:, None]
    own_target = world.target_pos[b_idx, groups]  # (B,N,2)
    dist = np.linalg.norm(world.robot_pos - own_target, axis=-1)
    radius_term = -r.radius_weight * np.minimum(np.abs(dist - r.radius_goal), 1.0)
    diff = world.robot_pos[:, :, None, :] - world.robot_pos[:, None, :, :]
    pair = np.linalg.norm(diff, axis=-1)
    same = groups[:, :, None] == groups[:, None, :]
    n = groups.shape[1]
    eye = np.eye(n, dtype=bool)[None]
    pair = np.where(same & ~eye, pair, np.inf)
    nearest = pair.min(axis=-1)
    size = same.sum(-1)  # group size of robot i (incl. itself)
    d_des = 2 * spec.RHO_M * np.sin(np.pi / np.maximum(size, 2))
    spacing_term = -r.spacing_weight * np.clip(d_des - nearest, 0.0, 1.0)
    bonus = r.success_bonus * success[:, None].astype(np.float64)
    out = radius_term + spacing_term + bonus
    if touching is not None:
        out = out - r.contact_penalty * touching
    return out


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


class Trainer:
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
        self.timers: dict[str, float] = {"env": 0.0, "rollout": 0.0, "ppo": 0.0, "movement": 0.0}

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
        )

    def stage_lags(self, stage: int, n: int, seed: int) -> np.ndarray:
        """Base lag [s] of each of `n` env slots: uniform in [0, robot_lag_max_s] (all 0 without one)."""
        hi = self.cfg.stages[stage].robot_lag_max_s
        if hi <= 0.0:
            return np.zeros(n)
        return np.random.default_rng([seed, 7]).uniform(0.0, hi, size=n)

    def _env_step(self, actions: np.ndarray):
        """Step the env; return (obs, reward used for training, paper reward, done, info)."""
        t0 = time.perf_counter()
        obs, reward, done, info = self.env.step(actions)
        self.timers["env"] += time.perf_counter() - t0
        train_reward = reward
        if self.cfg.reward.mode == "aligned":
            # the pre-reset world of this step: finished episodes have already been reset in env.world
            world = info["final_world"]
            touching = info["contacts"].any.astype(np.float64)  # (B,N) robot overlaps anything now
            train_reward = reward + aligned_reward(
                world, info["groups"], info["terminated"], self.cfg, touching
            )
        return obs, train_reward.astype(np.float32), reward, done, info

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

    # --- target movement model (paper III-B-2, trained by supervised MSE) --------------------------------
    @staticmethod
    def movement_targets(obs: dict, world_t, world_t1_target: np.ndarray, valid_next: np.ndarray):
        """Label each target slot of each robot with p_k(t+1) - p_i(t); mask slots without a label.

        Slots are matched to targets by their relative position (the builder sorts by distance).
        """
        rel = obs["targets"][..., :2].astype(np.float64)  # (B,N,K,2)
        p_i = world_t.robot_pos[:, :, None, :]  # (B,N,1,2)
        cand = world_t.target_pos[:, None, :, :] - p_i  # (B,N,K_true,2)
        err = np.linalg.norm(rel[:, :, :, None, :] - cand[:, :, None, :, :], axis=-1)  # (B,N,slot,K_true)
        k_idx = err.argmin(-1)
        b_idx = np.arange(rel.shape[0])[:, None, None]
        nxt = world_t1_target[b_idx, k_idx]  # (B,N,slot,2)
        label = nxt - world_t.robot_pos[:, :, None, :]
        mask = obs["targets_mask"] * valid_next[:, None, None]
        return label.astype(np.float32), mask.astype(np.float32)

    def _movement_update(self, m_obs, m_label, m_mask) -> float:
        if self.opt_move is None:
            return float("nan")
        n = m_label.shape[0]
        perm = torch.randperm(n, generator=self.gen)
        losses = []
        mb = max(1, n // max(1, self.cfg.minibatches))
        for start in range(0, n, mb):
            idx = perm[start : start + mb]
            pred = self.actor.predict_targets({k: v[idx] for k, v in m_obs.items()})
            se = ((pred - m_label[idx]) ** 2).sum(-1) * m_mask[idx]
            loss = se.sum() / m_mask[idx].sum().clamp(min=1.0)
            self.opt_move.zero_grad()
            loss.backward()
            self.opt_move.step()
            losses.append(loss.item())
        return float(np.mean(losses))

    # --- DAgger warm start -------------------------------------------------------------------------------
    def _stage_expert(self, stage: int) -> NodrlPolicy:
        """The stage's centralized expert (DAgger labels, and PPO's imitation term); made once per stage."""
        if self.expert is None:
            self.expert = self._make_expert(stage, self.cfg.n_robots, self.cfg.n_targets)
        return self.expert

    def _make_expert(self, stage: int, n_robots: int, n_targets: int) -> NodrlPolicy:
        """The DAgger expert of the config and stage for a team of n_robots and n_targets."""
        d = self.cfg.dagger
        horizon = self.cfg.stages[stage].expert_robot_horizon_s
        return NodrlPolicy(
            n_robots,
            n_targets,
            slot_radius=d.expert_slot_radius,
            dither=d.expert_dither,
            safety_margin_m=d.expert_safety_margin,
            **(
                dict(time_horizon_s=horizon, time_horizon_target_s=NodrlConfig().time_horizon_s)
                if horizon > 0
                else {}
            ),
        )

    def _team_envs(self, stage: int) -> list[_TeamEnv]:
        """One env and expert per DAgger team of the config, the stage's env slots split evenly among them."""
        c = self.cfg
        teams = c.team_sizes
        slots = [c.n_envs // len(teams) + (i < c.n_envs % len(teams)) for i in range(len(teams))]
        out = []
        for i, ((n, k, l), b) in enumerate(zip(teams, slots, strict=True)):
            seed = c.seed * 1000 + stage * 17 + 101 * (i + 1)
            env = VecEnv(
                n_envs=b,
                n_robots=n,
                n_targets=k,
                n_obstacles=l,
                target_speed=self.stage_speeds(stage, b),
                seed=seed,
                pads=self.pads,
                robot_lag_s=self.stage_lags(stage, b, seed),
                targets=c.targets,
                paper_pairs=c.paper_pairs,
                success_criterion=c.success_criterion,
            )
            out.append(_TeamEnv(env, self._make_expert(stage, n, k), env.reset()))
        return out

    def _dagger_collect(self, team: _TeamEnv, bufs: dict, labels: list, m_labels: list, m_masks: list):
        """Run one DAgger iteration's steps on one team's env; append its samples. Returns (successes,
        episodes, agent-samples)."""
        d = self.cfg.dagger
        env, expert, obs = team.env, team.expert, team.obs
        succ, eps = 0, 0
        for _ in range(d.steps_per_iter):
            a_exp = expert(env.world)
            a_learn, _, _ = self._act(to_torch(obs), greedy=False)
            use_exp = self.rng.random((env.n_envs, 1)) < self.state.dagger_beta
            actions = np.where(use_exp, a_exp, a_learn.numpy())
            for k in spec.OBS_KEYS:
                bufs[k].append(obs[k].reshape((-1, *obs[k].shape[2:])).copy())
            labels.append(a_exp.reshape(-1))
            snap = _Snap(env.world.robot_pos.copy(), env.world.target_pos.copy())
            seen = {"targets": obs["targets"].copy(), "targets_mask": obs["targets_mask"].copy()}
            t0 = time.perf_counter()
            obs, _, done, info = env.step(actions)
            self.timers["env"] += time.perf_counter() - t0
            if d.train_movement:  # labels as in _rollout: finished episodes' next positions are masked
                lab, msk = self.movement_targets(seen, snap, env.world.target_pos, (~done).astype(np.float32))
                m_labels.append(lab.reshape(-1, lab.shape[-2], 2))
                m_masks.append(msk.reshape(-1, msk.shape[-1]))
            if done.any():
                expert.reset(done)
                succ += int(np.sum(info["episode"][self._success_key]))
                eps += int(done.sum())
        team.obs = obs
        return succ, eps, d.steps_per_iter * env.n_envs * env.n_robots

    def _dagger_iteration(self, stage: int) -> dict:
        c, d = self.cfg, self.cfg.dagger
        bufs = {k: [] for k in spec.OBS_KEYS}
        labels: list = []
        m_labels: list = []
        m_masks: list = []
        if c.teams:
            if self.teams is None:
                self.teams = self._team_envs(stage)
            teams = self.teams
        else:
            teams = [_TeamEnv(self.env, self._stage_expert(stage), self.env_obs)]
        succ, eps, samples = 0, 0, 0
        for team in teams:
            s_, e_, n_ = self._dagger_collect(team, bufs, labels, m_labels, m_masks)
            succ, eps, samples = succ + s_, eps + e_, samples + n_
        if not c.teams:
            self.env_obs = teams[0].obs
        new = {k: np.concatenate(v) for k, v in bufs.items()}
        new["label"] = np.concatenate(labels)
        if self.dagger_data is None:
            self.dagger_data = new
        else:
            self.dagger_data = {
                k: np.concatenate([self.dagger_data[k], new[k]])[-d.buffer_samples :] for k in new
            }
        data = {k: torch.from_numpy(v) for k, v in self.dagger_data.items()}
        n = data["label"].shape[0]
        opt = torch.optim.Adam(self.actor.policy_parameters(), lr=d.lr)
        losses = []
        for _ in range(d.epochs):
            perm = torch.randperm(n, generator=self.gen)
            for start in range(0, n, d.minibatch):
                idx = perm[start : start + d.minibatch]
                logits = self.actor({k: data[k][idx] for k in spec.OBS_KEYS})
                loss = F.cross_entropy(logits, data["label"][idx].long())
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.actor.policy_parameters(), c.max_grad_norm)
                opt.step()
                losses.append(loss.item())
        out = {"imitation_loss": float(np.mean(losses)), "rollout_success": succ / max(eps, 1)}
        if d.train_movement:
            n_new = new["label"].shape[0]
            m_obs = {k: torch.from_numpy(new[k][-n_new:]) for k in spec.OBS_KEYS}
            m_label = torch.from_numpy(np.concatenate(m_labels))
            m_mask = torch.from_numpy(np.concatenate(m_masks))
            out["movement_loss"] = self._movement_update(m_obs, m_label, m_mask)
        self.state.dagger_beta *= d.beta_decay
        self.state.agent_samples += samples
        out["agent_samples"] = samples
        return out

    # --- PPO ---------------------------------------------------------------------------------------------
    def _rollout(self):
        c = self.cfg
        T, B, N = c.n_steps, c.n_envs, c.n_robots
        obs = self.env_obs
        store = {k: np.zeros((T, *v.shape), np.float32) for k, v in obs.items()}
        actions = np.zeros((T, B, N), np.int64)
        logps = np.zeros((T, B, N), np.float32)
        values = np.zeros((T, B, N), np.float32)
        rewards = np.zeros((T, B, N), np.float32)
        dones = np.zeros((T, B), np.float32)
        boot = np.zeros((T, B, N), np.float32)  # gamma * V(final obs) added to reward on time-outs
        k_pad = self.pads[1]
        m_label = np.zeros((T, B, N, k_pad, 2), np.float32)
        m_mask = np.zeros((T, B, N, k_pad), np.float32)
        stats = {"success": [], "success_strict": [], "return": [], "collision": []}
        expert = self._stage_expert(self.state.stage) if c.stages[self.state.stage].bc_coef > 0 else None
        expert_actions = np.zeros((T, B, N), np.int64) if expert is not None else None
        for t in range(T):
            for k in obs:
                store[k][t] = obs[k]
            world_t = self.env.world
            if expert is not None:  # what the expert would do here (labels of the imitation term)
                expert_actions[t] = expert(world_t)
            snap_pos = (world_t.robot_pos.copy(), world_t.target_pos.copy())
            a, lp, v = self._act(to_torch(obs))
            actions[t], logps[t], values[t] = a.numpy(), lp.numpy(), v.numpy()
            obs, r, _, done, info = self._env_step(actions[t])
            rewards[t], dones[t] = r, done
            # next target positions: the pre-reset ones for finished episodes are not labels (masked)
            snap = _Snap(*snap_pos)
            m_label[t], m_mask[t] = self.movement_targets(
                {"targets": store["targets"][t], "targets_mask": store["targets_mask"][t]},
                snap,
                self.env.world.target_pos,
                (~done).astype(np.float32),
            )
            trunc = info["truncated"] & done
            if trunc.any():
                fo = {k: v[trunc] for k, v in info["final_obs"].items()}
                _, _, fv = self._act(to_torch(fo))
                boot[t, trunc] = c.gamma * self._denorm(fv.numpy())
            if done.any():
                if expert is not None:
                    expert.reset(done)
                ep = info["episode"]
                stats["success"].extend(ep["success_paper"].tolist())
                stats["success_strict"].extend(ep["success_strict"].tolist())
                stats["return"].extend(ep["return"].tolist())
                stats["collision"].extend(ep["collision"].tolist())
        self.env_obs = obs
        _, _, last_v = self._act(to_torch(obs))
        return dict(
            obs=store,
            actions=actions,
            logps=logps,
            values=self._denorm(values),
            rewards=rewards + boot,
            dones=dones,
            last_value=self._denorm(last_v.numpy()),
            m_label=m_label,
            m_mask=m_mask,
            expert_actions=expert_actions,
            stats=stats,
        )

    def _denorm(self, v: np.ndarray) -> np.ndarray:
        return v * self.value_rms.std + self.value_rms.mean if self.cfg.value_norm else v

    def _ppo_update(self, ro: dict, train_actor: bool = True) -> dict:
        c = self.cfg
        T, B, N = ro["actions"].shape
        # GAE (Schulman et al. 2016), per robot; an episode end cuts the trace (time-outs were bootstrapped)
        adv = np.zeros((T, B, N), np.float32)
        lastgaelam = np.zeros((B, N), np.float32)
        for t in reversed(range(T)):
            nonterminal = 1.0 - ro["dones"][t][:, None]
            next_value = ro["last_value"] if t == T - 1 else ro["values"][t + 1]
            delta = ro["rewards"][t] + c.gamma * next_value * nonterminal - ro["values"][t]
            lastgaelam = delta + c.gamma * c.gae_lambda * nonterminal * lastgaelam
            adv[t] = lastgaelam
        returns = adv + ro["values"]
        if c.value_norm:
            self.value_rms.update(returns)
            ret_n = (returns - self.value_rms.mean) / self.value_rms.std
        else:
            ret_n = returns
        # flatten (T, B) into env-steps; the N robots of one env-step stay together for the critic
        b_obs = {k: torch.from_numpy(v.reshape((T * B, *v.shape[2:]))) for k, v in ro["obs"].items()}
        b_act = torch.from_numpy(ro["actions"].reshape(T * B, N))
        b_logp = torch.from_numpy(ro["logps"].reshape(T * B, N))
        b_adv = torch.from_numpy(adv.reshape(T * B, N))
        b_ret = torch.from_numpy(ret_n.reshape(T * B, N).astype(np.float32))
        bc_coef = c.stages[min(self.state.stage, len(c.stages) - 1)].bc_coef
        b_exp = None
        if bc_coef > 0 and ro.get("expert_actions") is not None:
            b_exp = torch.from_numpy(ro["expert_actions"].reshape(T * B, N))
        n_units = T * B
        mb = n_units // c.minibatches
        pl, vl, ent, kl, cf, bcl = [], [], [], [], [], []
        for _ in range(c.epochs):
            perm = torch.randperm(n_units, generator=self.gen)
            for start in range(0, n_units, mb):
                idx = perm[start : start + mb]
                o = flat({k: v[idx] for k, v in b_obs.items()}, 2)
                out = self.actor.outputs(o)
                logits, h = out.logits, out.embedding
                dist = torch.distributions.Categorical(logits=logits)
                newlogp = dist.log_prob(b_act[idx].reshape(-1))
                logratio = newlogp - b_logp[idx].reshape(-1)
                ratio = logratio.exp()
                a = b_adv[idx].reshape(-1)
                a = (a - a.mean()) / (a.std() + 1e-8)
                pg_loss = torch.max(-a * ratio, -a * ratio.clamp(1 - c.clip, 1 + c.clip)).mean()
                entropy = dist.entropy().mean()
                value = self.critic(h.reshape(len(idx), N, -1))
                v_loss = 0.5 * ((value - b_ret[idx]) ** 2).mean()
                self.opt_actor.zero_grad()
                self.opt_critic.zero_grad()
                loss = pg_loss - c.ent_coef * entropy + v_loss
                if b_exp is not None:  # stay near the expert: cross-entropy to its action here
                    bc_loss = F.cross_entropy(logits, b_exp[idx].reshape(-1))
                    loss = loss + bc_coef * bc_loss
                    bcl.append(bc_loss.item())
                if train_actor:
                    loss.backward()
                    torch.nn.utils.clip_grad_norm_(self.actor.policy_parameters(), c.max_grad_norm)
                else:
                    v_loss.backward()
                torch.nn.utils.clip_grad_norm_(self.critic.parameters(), c.max_grad_norm)
                if train_actor:
                    self.opt_actor.step()
                self.opt_critic.step()
                with torch.no_grad():
                    kl.append(((ratio - 1) - logratio).mean().item())
                    cf.append(((ratio - 1.0).abs() > c.clip).float().mean().item())
                pl.append(pg_loss.item())
                vl.append(v_loss.item())
                ent.append(entropy.item())
        # target movement model: its own optimizer on this rollout's (o_i(t), p_k(t+1)) pairs
        m_obs = {k: torch.from_numpy(v.reshape((T * B * N, *v.shape[3:]))) for k, v in ro["obs"].items()}
        m_label = torch.from_numpy(ro["m_label"].reshape(T * B * N, self.pads[1], 2))
        m_mask = torch.from_numpy(ro["m_mask"].reshape(T * B * N, self.pads[1]))
        t0 = time.perf_counter()
        m_loss = self._movement_update(m_obs, m_label, m_mask)
        self.timers["movement"] += time.perf_counter() - t0
        return dict(
            policy_loss=np.mean(pl),
            value_loss=np.mean(vl),
            entropy=np.mean(ent),
            approx_kl=np.mean(kl),
            clipfrac=np.mean(cf),
            movement_loss=m_loss,
            **({"imitation_loss": float(np.mean(bcl))} if bcl else {}),
        )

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

    @torch.no_grad()
    def greedy_success(
        self, target_speed, episodes: int, seed: int = 12345, robot_lag_s=0.0, team=None
    ) -> tuple[float, float]:
        """Greedy success rates (paper, strict) over `episodes` episodes; target_speed and robot_lag_s: a float
        or one per slot; team: (N, K, L), default the config's."""
        n_r, n_t, n_o = team or (self.cfg.n_robots, self.cfg.n_targets, self.cfg.n_obstacles)
        env = VecEnv(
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
        )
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
            dagger_data=_npz_bytes(self.dagger_data) if self.dagger_data is not None else None,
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

    def _dagger_ahead(self) -> bool:
        """Whether a DAgger iteration is still to come (otherwise the aggregated data set can go)."""
        s, st = self.state, self.cfg.stages
        if s.stage < len(st) and s.stage_dagger < st[s.stage].dagger_iters:
            return True
        return any(x.dagger_iters > 0 for x in st[s.stage + 1 :])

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
            self.dagger_data = dict(np.load(io.BytesIO(ck["dagger_data"])))

    # --- the loop ----------------------------------------------------------------------------------------
    def _log(self, row: dict) -> None:
        new = not self.log_path.exists()
        with self.log_path.open("a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=LOG_FIELDS, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: (f"{v:.5g}" if isinstance(v, float) else v) for k, v in row.items()})

    def run(self, max_updates: int | None = None, progress=None, time_budget_s: float | None = None) -> None:
        """Run (or continue) the curriculum. `max_updates` and `time_budget_s` stop early (tests, sessions)."""
        c, s = self.cfg, self.state
        t_start = time.perf_counter()
        wall0 = s.wall_s
        last_ckpt = time.perf_counter()
        done_updates = 0
        while s.stage < len(c.stages):
            stage = c.stages[s.stage]
            if self.env is None:
                self.env = self._make_env(s.stage)
                self.env_obs = self.env.reset()
            phase = "dagger" if s.stage_dagger < stage.dagger_iters else "ppo"
            if phase == "ppo" and s.stage_update >= stage.updates:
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
            if progress is not None:
                progress(row)
            done_updates += 1
            if time.perf_counter() - last_ckpt > c.checkpoint_every_s:
                self.save(self.run_dir / "checkpoint.pt")
                last_ckpt = time.perf_counter()
            if max_updates is not None and done_updates >= max_updates:
                break
            if time_budget_s is not None and time.perf_counter() - t_start > time_budget_s:
                break
        self.save(self.run_dir / "checkpoint.pt")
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


@dataclass
class _TeamEnv:
    """One team size's env slots in a DAgger stage: the env, its expert (per-episode memory) and its obs."""

    env: VecEnv
    expert: NodrlPolicy
    obs: dict


@dataclass
class _Snap:
    robot_pos: np.ndarray
    target_pos: np.ndarray


def _npz_bytes(data: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **data)
    return buf.getvalue()


def trainer_from_checkpoint(path: Path, run_dir: Path) -> Trainer:
    ck = load_checkpoint(path)
    tr = Trainer(config_from_dict(ck["train_config"]), run_dir)
    tr.load(path)
    return tr


__all__ = ["Trainer", "trainer_from_checkpoint", "aligned_reward"]
