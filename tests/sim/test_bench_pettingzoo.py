"""MECA-NODRL through the PettingZoo wrapper against `meca eval --policy nodrl` on the same episodes
(sim.bench_pettingzoo), the wrapper's start-layout option, and `meca bench pettingzoo` as a user runs it."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

pytest.importorskip("pettingzoo")

from sim.bench_pettingzoo import compare, run_eval, run_wrapper, start_layouts  # noqa: E402
from sim.pettingzoo_env import MecaParallelEnv  # noqa: E402
from sim.vecenv import VecEnv  # noqa: E402
from tests.cli import meca  # noqa: E402


class _Layout:
    def __init__(self, robot_pos, target_pos, obstacle_pos) -> None:
        self.robot_pos, self.target_pos, self.obstacle_pos = robot_pos, target_pos, obstacle_pos


def test_a_wrapper_episode_started_from_a_layout_is_that_slot_of_the_batched_env_step_for_step():
    batch = VecEnv(n_envs=5, n_robots=6, n_targets=2, n_obstacles=2, target_speed=0.4, seed=10_003)
    batch.reset()
    e = 3
    start = batch.world
    env = MecaParallelEnv(target_speed=0.4)
    obs, infos = env.reset(
        seed=1,
        options={
            "layout": _Layout(
                start.robot_pos[e].copy(), start.target_pos[e].copy(), start.obstacle_pos[e].copy()
            )
        },
    )
    assert np.array_equal(env.world.robot_pos[0], start.robot_pos[e])
    assert np.array_equal(env.world.obstacle_pos[0], start.obstacle_pos[e])
    assert np.array_equal(obs["r2"]["ego"], batch.observations()["ego"][e, 1])
    assert [infos[f"r{i + 1}"]["group"] for i in range(6)] == batch.groups[e].tolist()
    rng = np.random.default_rng(0)
    for _ in range(10):  # the same actions: the same states (batched vs batch 1)
        a = rng.integers(0, 5, size=(5, 6))
        _, reward, done, _ = batch.step(a)
        assert not done[e]
        _, rewards, _, _, _ = env.step(dict(zip(env.possible_agents, a[e].tolist(), strict=True)))
        assert np.allclose(env.world.robot_pos[0], batch.world.robot_pos[e], rtol=0, atol=1e-12)
        assert np.allclose(env.world.target_pos[0], batch.world.target_pos[e], rtol=0, atol=1e-12)
        assert np.allclose([rewards[a] for a in env.possible_agents], reward[e], rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    "layout",
    [
        _Layout(np.zeros((5, 2)), np.zeros((2, 2)), np.zeros((2, 2))),
        _Layout(np.zeros((6, 2)), np.full((2, 2), np.nan), np.zeros((2, 2))),
        object(),
    ],
)
def test_a_bad_layout_is_one_clear_error(layout):
    env = MecaParallelEnv()
    with pytest.raises(ValueError, match=r"reset layout: \w+_pos must be"):
        env.reset(seed=0, options={"layout": layout})


def test_nodrl_through_the_wrapper_gives_meca_evals_episodes_exactly():
    # 20 episodes at 0.4 m/s (about half succeed, some collide: the rates are not trivially 0 or 1). Both
    # paths run the same start layouts through deterministic dynamics, assignment and NODRL, so every
    # episode must come out the same: equal success counts (paper and strict), collisions and MEL, exactly.
    # MER is compared to 1e-5: the wrapper's rewards are float32 (PettingZoo's per-agent floats from the
    # vecenv's float32 reward), evaluate's returns sum the float64 terms.
    args = (6, 2, 2, 0.4, 20, 1, "calibrated")
    ev, pz = run_eval(*args), run_wrapper(*args)
    assert ev.episodes == pz.episodes == 20
    assert 0.0 < ev.success_rate < 1.0, "a degenerate case: every episode alike"
    assert pz.success_rate == ev.success_rate
    assert pz.success_rate_strict == ev.success_rate_strict
    assert pz.collision_rate == ev.collision_rate
    assert pz.mel == ev.mel
    assert math.isclose(pz.mer, ev.mer, rel_tol=1e-5)
    # per episode: the wrapper's outcomes count what evaluate counted
    assert pz.outcomes is not None and sum(pz.outcomes) == round(20 * ev.success_rate)


def test_the_layouts_are_evaluates_first_draw():
    world = start_layouts(6, 2, 2, 0.0, 4, 2, "calibrated")
    env = VecEnv(n_envs=4, n_robots=6, n_targets=2, n_obstacles=2, target_speed=0.0, seed=10_002)
    env.reset()
    assert np.array_equal(world.robot_pos, env.world.robot_pos)
    assert np.array_equal(world.target_pos, env.world.target_pos)


def test_compare_reports_the_difference_in_points():
    out = compare(target_speed=0.0, episodes=6, seeds=2)
    assert out["eval"]["episodes"] == out["pettingzoo"]["episodes"] == 12
    diff = 100.0 * (out["pettingzoo"]["success_rate"] - out["eval"]["success_rate"])
    assert out["difference_points"] == pytest.approx(diff)


def test_meca_bench_pettingzoo_prints_both_rates_and_the_difference():
    done = meca("bench", "pettingzoo", "--episodes", "4", "--speed", "0", "--json")
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert {"eval", "pettingzoo", "difference_points"} <= set(out)
    assert out["difference_points"] == 0.0
    text = meca("bench", "pettingzoo", "--episodes", "3", "--speed", "0")
    assert text.returncode == 0, text.stderr
    assert "meca eval" in text.stdout and "PettingZoo" in text.stdout and "difference" in text.stdout
    bad = meca("bench", "pettingzoo", "--targets", "nonsense", "--episodes", "2")
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
