"""The DAgger warm start of the MAPPO trainer (paper III-D, before PPO in each curriculum stage): the
centralized NoDRL expert of a stage, the per-team envs when the config trains on several team sizes, the
collection of expert-labelled states under a beta-mixed policy and the imitation update on the aggregated data
set. `DaggerMixin` holds these steps as methods of `training.mappo.Trainer`, which provides the state they read
and write (cfg, actor, env, env_obs, expert, teams, dagger_data, pads, gen, rng, state, timers, `_act`,
`stage_speeds`, `stage_lags`, `movement_targets` and `_movement_update`), so the imitation phase reads apart
from the PPO one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from onboard import spec
from sim.baseline import NodrlConfig, NodrlPolicy
from sim.vecenv import VecEnv
from training.ppo import _Snap, to_torch


@dataclass
class _TeamEnv:
    """One team size's env slots in a DAgger stage: the env, its expert (per-episode memory) and its obs."""

    env: VecEnv
    expert: NodrlPolicy
    obs: dict


class DaggerMixin:
    """DAgger steps of `training.mappo.Trainer` (its state: see above)."""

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
            if "block" in bufs:  # team rows: each env-step's rows form one block (see _dagger_order)
                bufs["block"].append(np.repeat(np.arange(env.n_envs) + self._next_block, env.n_robots))
                self._next_block += env.n_envs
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
        team_rows = self.actor.config.is_comm
        if team_rows:
            bufs["block"] = []
            old = self.dagger_data
            self._next_block = int(old["block"].max()) + 1 if old is not None and "block" in old else 0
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
        t_collect = time.perf_counter()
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
            old = self.dagger_data
            if team_rows and "block" not in old:  # data of a run before blocks were kept: one row each
                old = {**old, "block": -1 - np.arange(old["label"].shape[0], dtype=np.int64)}
            self.dagger_data = {k: np.concatenate([old[k], new[k]])[-d.buffer_samples :] for k in new}
        t_fit = time.perf_counter()
        self.timers["dagger_collect"] += t_fit - t_collect
        data = {k: torch.from_numpy(v) for k, v in self.dagger_data.items()}
        n = data["label"].shape[0]
        opt = torch.optim.Adam(self.actor.policy_parameters(), lr=d.lr)
        losses = []
        for _ in range(d.epochs):
            perm = self._dagger_order(data.get("block"), n)
            for start in range(0, n, d.minibatch):
                idx = perm[start : start + d.minibatch]
                logits = self.actor({k: data[k][idx] for k in spec.OBS_KEYS})
                loss = F.cross_entropy(logits, data["label"][idx].long())
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(self.actor.policy_parameters(), c.max_grad_norm)
                opt.step()
                losses.append(loss.item())
        self.timers["dagger_fit"] += time.perf_counter() - t_fit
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

    def _dagger_order(self, block: torch.Tensor | None, n: int) -> torch.Tensor:
        """The order of one epoch over the aggregated rows: a random permutation, or for team rows (the comm
        archs) the blocks of one env-step each in random order, a block's rows together. A minibatch then
        holds whole teams, whose repeated member observations the actor encodes once
        (`training.comm_actor.CommActor._encode_members`); a minibatch of 4096 rows still mixes ~700 teams
        from every iteration kept."""
        if block is None:
            return torch.randperm(n, generator=self.gen)
        ids, inverse = torch.unique(block, return_inverse=True)
        rank = torch.randperm(ids.shape[0], generator=self.gen)[inverse]
        return torch.sort(rank, stable=True).indices

    def _dagger_ahead(self) -> bool:
        """Whether a DAgger iteration is still to come (otherwise the aggregated data set can go)."""
        s, st = self.state, self.cfg.stages
        if s.stage < len(st) and s.stage_dagger < st[s.stage].dagger_iters:
            return True
        return any(x.dagger_iters > 0 for x in st[s.stage + 1 :])


__all__ = ["DaggerMixin"]
