"""The PPO half of the MAPPO trainer (paper III-D): rollout, GAE and the clipped policy and value update, with
the target-movement model's supervised update (paper III-B-2) that each rollout labels, and the helpers they
share with the rest of the trainer (observation conversion, value normalization, the 'aligned' reward terms).
`PPOMixin` holds these steps as methods of `training.mappo.Trainer`, which provides the state they read and
write (cfg, actor, critic, optimizers, env, env_obs, pads, gen, value_rms, timers, state and `_act`); keeping
them here lets the trainer module read as the curriculum loop.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from onboard import spec
from training.config import TrainConfig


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
class _Snap:
    robot_pos: np.ndarray
    target_pos: np.ndarray


class PPOMixin:
    """Rollout, PPO update and target-movement update of `training.mappo.Trainer` (its state: see above)."""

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


__all__ = ["PPOMixin", "RunningMeanStd", "aligned_reward", "flat", "to_torch"]
