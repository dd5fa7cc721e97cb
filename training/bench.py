"""`meca bench train`: end-to-end MAPPO throughput (env + rollout inference + PPO update) and where time goes."""

from __future__ import annotations

import dataclasses
import tempfile
import time
from pathlib import Path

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


def first_dagger_stage(config: TrainConfig) -> StageConfig | None:
    """The config's first stage with DAgger iterations, the one `bench_dagger` runs (None: there is none)."""
    return next((st for st in config.stages if st.dagger_iters > 0), None)


def bench_dagger(config: TrainConfig, iterations: int = 2, threads: int = 1) -> dict:
    """Time `iterations` DAgger iterations (after one warm-up) of a training config's first imitation stage:
    its arch, teams, observation pads and env slots, at that stage's target speed, from fresh weights. Each
    iteration collects its env-steps (the beta-mixed policy, the expert's labels) and fits the actor on the
    aggregated set; the fit grows with that set (up to `dagger.buffer_samples`), so the figure to compare
    between actors is the time per imitation minibatch."""
    first = first_dagger_stage(config)
    if first is None:
        raise ValueError("the config has no DAgger stage (no stage with dagger_iters > 0)")
    cfg = dataclasses.replace(
        config,
        torch_threads=threads,
        eval_episodes=0,
        init_actor="",
        # one more iteration than is run, so the aggregated set is kept through the timed ones
        stages=(dataclasses.replace(first, dagger_iters=iterations + 2, updates=0),),
        checkpoint_every_s=1e9,
    )
    d = cfg.dagger
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(cfg, tmp)
        for i in range(iterations + 1):
            for k in tr.timers:
                tr.timers[k] = 0.0
            t0, before = time.perf_counter(), tr.state.agent_samples
            tr.run(max_updates=1)
            wall = time.perf_counter() - t0
            n = tr.dagger_data["label"].shape[0]
            minibatches = d.epochs * -(-n // d.minibatch)
            if i == 0:  # warm-up: allocations, first env reset
                continue
            rows.append(
                {
                    "wall_s": wall,
                    "agent_samples": tr.state.agent_samples - before,
                    "collect_s": tr.timers["dagger_collect"],
                    "fit_s": tr.timers["dagger_fit"],
                    "set_samples": n,
                    "fit_minibatches": minibatches,
                    "fit_ms_per_minibatch": 1000 * tr.timers["dagger_fit"] / minibatches,
                }
            )
        # the run's resumable checkpoint with the aggregated set, written and read back as a training run does
        path = Path(tmp) / "checkpoint.pt"
        t0 = time.perf_counter()
        tr.save(path)
        save_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        tr.load(path)
        checkpoint = {
            "set_samples": tr.dagger_data["label"].shape[0],
            "set_bytes": sum(a.nbytes for a in tr.dagger_data.values()),
            "bytes": path.stat().st_size,
            "save_s": save_s,
            "load_s": time.perf_counter() - t0,
        }
    collect = sum(r["collect_s"] for r in rows)
    fit_ms = 1000 * sum(r["fit_s"] for r in rows)
    return {
        "arch": cfg.arch,
        "hidden": cfg.hidden,
        "n_envs": cfg.n_envs,
        "teams": list(cfg.teams),
        "target_speed": first.target_speed,
        "threads": threads,
        "torch": torch.__version__,
        "minibatch": d.minibatch,
        "iterations": rows,
        "fit_ms_per_minibatch": fit_ms / sum(r["fit_minibatches"] for r in rows),
        "collect_s_per_iteration": collect / len(rows),
        "collect_agent_samples_per_s": sum(r["agent_samples"] for r in rows) / collect,
        "checkpoint": checkpoint,
    }
