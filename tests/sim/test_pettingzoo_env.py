"""sim.pettingzoo_env: PettingZoo's own API and seed tests, the spaces, the terminal step, the reward against the
vecenv's, a MECA-NODRL rollout, rendering, and the README's example."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pettingzoo")
pytest.importorskip("gymnasium")

from gymnasium import spaces  # noqa: E402
from pettingzoo.test import parallel_api_test  # noqa: E402

from onboard.spec import N_ACTIONS, OBS_KEYS, T_MAX_STEPS  # noqa: E402
from sim.baseline import NodrlPolicy  # noqa: E402
from sim.pettingzoo_env import MecaParallelEnv  # noqa: E402
from sim.vecenv import VecEnv  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def random_rollout(env: MecaParallelEnv, seed: int):
    """Observations, rewards and ends of one episode of seeded random actions."""
    obs, _ = env.reset(seed=seed)
    for agent in env.possible_agents:
        env.action_space(agent).seed(seed)
    trace = [obs]
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        obs, rewards, terminations, truncations, _ = env.step(actions)
        trace.append((obs, rewards, terminations, truncations))
    return trace


def same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    return np.array_equal(a, b)


def test_parallel_api_test_passes():
    parallel_api_test(MecaParallelEnv(), num_cycles=120)


def test_seeding_repeats_episodes():
    seed_test = getattr(pytest.importorskip("pettingzoo.test"), "parallel_seed_test", None)
    if seed_test is not None:
        seed_test(MecaParallelEnv, num_cycles=60)
    a, b = MecaParallelEnv(), MecaParallelEnv()
    first = random_rollout(a, seed=7)
    assert same(first, random_rollout(b, seed=7))
    assert same(first, random_rollout(a, seed=7))  # reseeding the same env starts the same stream again
    assert not same(first[0], random_rollout(b, seed=8)[0])
    # Unseeded resets continue the seeded stream: the same after the same seed.
    a.reset(seed=3)
    b.reset(seed=3)
    assert same(a.reset()[0], b.reset()[0])


def test_spaces_are_the_actors_inputs_and_contain_every_observation():
    env = MecaParallelEnv(n_robots=7, n_targets=2, n_obstacles=3)
    assert env.possible_agents == [f"r{i}" for i in range(1, 8)]
    space = env.observation_space("r1")
    assert list(space.spaces) == list(OBS_KEYS)  # the actor's key order
    shapes = {k: s.shape for k, s in space.spaces.items()}
    assert shapes == {
        "ego": (4,),
        "robots": (6, 4),
        "robots_mask": (6,),
        "targets": (2, 4),
        "targets_mask": (2,),
        "obstacles": (3, 2),
        "obstacles_mask": (3,),
    }
    for key, box in space.spaces.items():
        assert isinstance(box, spaces.Box) and box.dtype == np.float32
        if key.endswith("_mask"):
            assert np.all(box.low == 0.0) and np.all(box.high == 1.0)
    assert env.action_space("r3") == spaces.Discrete(N_ACTIONS)
    assert MecaParallelEnv(pads=(8, 3, 4)).observation_space("r1")["robots"].shape == (8, 4)

    obs, _ = env.reset(seed=0)
    steps = 0
    while True:
        for agent in env.possible_agents:
            assert env.observation_space(agent).contains(obs[agent]), (steps, agent)
        assert env.state_space.contains(env.state())
        if not env.agents:
            break
        obs, *_ = env.step({agent: env.action_space(agent).sample() for agent in env.agents})
        steps += 1
    assert 1 <= steps <= T_MAX_STEPS


def test_time_limit_truncates_every_agent_and_removes_them():
    env = MecaParallelEnv(max_cycles=5)
    obs, _ = env.reset(seed=1)
    for t in range(5):
        assert env.agents == env.possible_agents
        obs, rewards, terminations, truncations, infos = env.step(dict.fromkeys(env.agents, 0))
        ended = t == 4
        assert set(obs) == set(rewards) == set(terminations) == set(truncations) == set(infos)
        assert all(v is ended for v in truncations.values()) and not any(terminations.values())
    assert env.agents == [] and env.world.t[0] == 5
    with pytest.raises(RuntimeError):
        env.step({})


def nodrl_rollout(seed: int):
    """One MECA-NODRL episode on static targets through the wrapper, beside a VecEnv with the same seed and
    actions. Returns (success, steps, wrapper rewards (T, N), vecenv rewards (T, N))."""
    env = MecaParallelEnv(target_speed=0.0)
    ref = VecEnv(n_envs=1, n_robots=6, n_targets=2, n_obstacles=2, target_speed=0.0, seed=seed)
    policy = NodrlPolicy(6, 2, target_feedforward=False)
    obs, _ = env.reset(seed=seed)
    ref_obs = ref.reset()
    assert all(np.array_equal(obs["r2"][k], ref_obs[k][0, 1]) for k in OBS_KEYS)
    ours, theirs = [], []
    while env.agents:
        actions = policy(env.world)
        obs, rewards, terminations, truncations, infos = env.step(
            dict(zip(env.possible_agents, actions[0], strict=True))
        )
        _, ref_rewards, done, info = ref.step(actions)
        ours.append([rewards[a] for a in env.possible_agents])
        theirs.append(ref_rewards[0])
        assert all(np.array_equal(obs["r1"][k], info["final_obs"][k][0, 0]) for k in OBS_KEYS)
        assert done[0] == (not env.agents)
    assert terminations["r1"] == bool(info["terminated"][0]) and truncations["r1"] == bool(
        info["truncated"][0]
    )
    assert infos["r1"]["success_paper"] == terminations["r1"]
    return terminations["r1"], len(ours), np.array(ours), np.array(theirs)


def test_nodrl_encircles_static_targets_and_rewards_match_the_vecenv():
    results = [nodrl_rollout(seed) for seed in range(4)]
    for _, _, ours, theirs in results:
        assert np.array_equal(ours, theirs)
        # the same float32 rewards, so the same sum (taken in float64 on both sides)
        assert ours.sum() == theirs.astype(np.float64).sum()
    successes = [ok for ok, steps, _, _ in results if ok and steps <= T_MAX_STEPS]
    assert len(successes) >= 3, [(ok, steps) for ok, steps, _, _ in results]


def test_render_gives_an_rgb_array():
    pytest.importorskip("matplotlib")
    env = MecaParallelEnv(render_mode="rgb_array")
    env.reset(seed=2)
    for _ in range(3):
        env.step(dict.fromkeys(env.agents, 1))
    image = env.render()
    assert image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8
    assert image.min() < 100 < 200 < image.max()  # something is drawn on the white figure
    env.close()
    with pytest.warns(UserWarning, match="render_mode"):
        assert MecaParallelEnv().render() is None  # no render_mode: a warning, nothing drawn
    with pytest.raises(ValueError):
        MecaParallelEnv(render_mode="human")


def test_the_readme_example_runs(capsys):
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text.split("## The task as a PettingZoo environment", 1)[1].split("\n## ", 1)[0]
    code = re.search(r"```python\n(.*?)```", section, re.DOTALL).group(1)
    exec(compile(code, "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "random: return" in out and "nodrl: success True" in out
