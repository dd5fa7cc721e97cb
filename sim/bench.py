"""Throughput of the vectorized env (`meca bench env`): agent-steps per second of the full VecEnv.step."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from sim.vecenv import VecEnv

__all__ = ["run_env_bench"]

_ACTION_POOL = 64  # distinct random action arrays, drawn before timing so the RNG is not timed


def run_env_bench(
    batches: Sequence[int] = (1, 64, 256, 1024),
    n_robots: int = 6,
    n_targets: int = 2,
    n_obstacles: int = 2,
    seconds: float = 2.0,
    target_speed: float | tuple[float, float] = (0.0, 0.6),
    targets: str = "calibrated",
    seed: int = 0,
) -> list[dict]:
    """Time VecEnv.step (physics, escape, assignment, reward, success, contacts, observations, auto-reset).

    For each batch size B: reset, 5 warm-up steps, then steps with uniform random actions for about `seconds`
    of wall time. Returns one dict per batch: batch, agent_steps_per_s (B N steps / s), env_steps_per_s,
    step_ms (mean wall time of one batched step), steps (how many were timed).
    """
    results = []
    for b in batches:
        env = VecEnv(
            b, n_robots, n_targets, n_obstacles, target_speed=target_speed, seed=seed, targets=targets
        )
        rng = np.random.default_rng(seed)
        pool = rng.integers(0, 5, size=(_ACTION_POOL, b, n_robots))
        env.reset()
        for i in range(5):
            env.step(pool[i])
        steps = 0
        start = time.perf_counter()
        elapsed = 0.0
        while elapsed < seconds:
            env.step(pool[steps % _ACTION_POOL])
            steps += 1
            elapsed = time.perf_counter() - start
        results.append(
            {
                "batch": int(b),
                "agent_steps_per_s": steps * b * n_robots / elapsed,
                "env_steps_per_s": steps * b / elapsed,
                "step_ms": 1e3 * elapsed / steps,
                "steps": steps,
            }
        )
    return results
