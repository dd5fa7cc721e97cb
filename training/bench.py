"""`meca bench train`: end-to-end MAPPO throughput (env + rollout inference + PPO update) and where time goes."""

from __future__ import annotations

import dataclasses
import tempfile
import time

import torch

from training.config import StageConfig, TrainConfig
from training.mappo import Trainer


def bench_config(
    hidden: int | None = None, updates: int = 3, threads: int = 2, n_envs: int | None = None, config=None
) -> TrainConfig:
    """The config `bench_train` runs: one PPO stage of `updates` + 1 updates (the first is the warm-up), each
    training the actor and the critic, from fresh weights, without evaluation or checkpoints."""
    base = config if config is not None else TrainConfig(hidden=128, n_envs=128)
    return dataclasses.replace(
        base,
        hidden=hidden or base.hidden,
        torch_threads=threads,
        n_envs=n_envs or base.n_envs,
        eval_episodes=0,
        init_actor="",
        stages=(
            StageConfig(
                target_speed=base.stages[-1].target_speed if config is not None else 0.4,
                updates=updates + 1,
                dagger_iters=0,
                critic_warmup=0,  # every timed update trains the actor too (the stage default warms the critic)
            ),
        ),
        checkpoint_every_s=1e9,
    )


def bench_train(
    hidden: int | None = None, updates: int = 3, threads: int = 2, n_envs: int | None = None, config=None
) -> dict:
    """Time `updates` PPO updates (after one warm-up update) of the default N=6, K=2, L=2 setup, or of a
    training config (`config`, a TrainConfig: its arch, team, observation pads and rollout size, at its last
    stage's target speed). hidden / n_envs: 128 / 128 by default, or the config's."""
    cfg = bench_config(hidden, updates, threads, n_envs, config)
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(cfg, tmp)
        tr.run(max_updates=1)  # warm-up: allocations, first env reset
        for k in tr.timers:
            tr.timers[k] = 0.0
        t0 = time.perf_counter()
        tr.run(max_updates=updates)
        wall = time.perf_counter() - t0
    samples = updates * cfg.n_steps * cfg.n_envs * cfg.n_robots
    tm = tr.timers
    parts = {
        "env_step": tm["env"],
        "rollout_inference": tm["rollout"] - tm["env"],
        "ppo_update": tm["ppo"] - tm["movement"],
        "movement_model": tm["movement"],
    }
    parts["other"] = max(0.0, wall - sum(parts.values()))
    return {
        "agent_samples_per_s": samples / wall,
        "arch": cfg.arch,
        "hidden": cfg.hidden,
        "n_envs": cfg.n_envs,
        "update_s": wall / updates,
        "threads": threads,
        "torch": torch.__version__,
        "samples": samples,
        "wall_s": wall,
        "time_fraction": {k: v / wall for k, v in parts.items()},
    }
