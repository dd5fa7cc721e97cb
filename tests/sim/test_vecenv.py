"""The vectorized MECA env: reset, step, episode ends, auto-reset, determinism, bench."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from onboard.observation import build_observations, observation_shapes
from onboard.spec import OBS_KEYS, OBSTACLE_RADIUS_M, RHO_M, ROBOT_RADIUS_M, TARGET_RADIUS_M
from sim.bench import run_env_bench
from sim.task import reward_terms
from sim.vecenv import VecEnv, spawn_positions


def _rollout(env, steps, seed):
    rng = np.random.default_rng(seed)
    obs = env.reset()
    trace = [obs["robots"].copy()]
    for _ in range(steps):
        obs, reward, done, _ = env.step(rng.integers(0, 5, size=(env.n_envs, env.n_robots)))
        trace += [env.world.robot_pos.copy(), env.world.target_pos.copy(), reward.copy(), done.copy()]
    return trace


def test_same_seed_and_actions_give_identical_trajectories():
    a = _rollout(VecEnv(8, 6, 2, 2, target_speed=(0.0, 0.6), seed=42, t_max=10), 25, seed=1)
    b = _rollout(VecEnv(8, 6, 2, 2, target_speed=(0.0, 0.6), seed=42, t_max=10), 25, seed=1)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    c = _rollout(VecEnv(8, 6, 2, 2, target_speed=(0.0, 0.6), seed=43, t_max=10), 25, seed=1)
    assert not np.array_equal(a[1], c[1])


def test_a_pickled_env_continues_exactly_like_the_original():
    env = VecEnv(4, 6, 2, 2, target_speed=(0.0, 0.6), seed=3, t_max=8)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(5):
        env.step(rng.integers(0, 5, size=(4, 6)))
    copy = pickle.loads(pickle.dumps(env))
    for _ in range(10):  # across an auto-reset
        a = rng.integers(0, 5, size=(4, 6))
        obs_a, r_a, _, _ = env.step(a)
        obs_b, r_b, _, _ = copy.step(a)
        np.testing.assert_array_equal(r_a, r_b)
        np.testing.assert_array_equal(obs_a["robots"], obs_b["robots"])
        np.testing.assert_array_equal(env.world.robot_pos, copy.world.robot_pos)
        np.testing.assert_array_equal(env.world.t, copy.world.t)


def test_spawn_is_inside_the_square_without_overlap():
    radii = np.array([ROBOT_RADIUS_M] * 6 + [TARGET_RADIUS_M] * 2 + [OBSTACLE_RADIUS_M] * 2)
    pos = spawn_positions(np.random.default_rng(0), 500, radii, 2.0)
    assert np.abs(pos).max() <= 1.0
    d = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=-1)
    sep = d - (radii[:, None] + radii[None, :])
    sep[:, np.arange(10), np.arange(10)] = np.inf
    assert sep.min() >= 0.0
    # Uniform: each quadrant holds about a quarter of the bodies.
    quad = (pos[..., 0] > 0).astype(int) * 2 + (pos[..., 1] > 0)
    assert np.all(np.abs(np.bincount(quad.ravel(), minlength=4) / quad.size - 0.25) < 0.02)


def test_reset_gives_float32_observations_with_default_pads():
    env = VecEnv(3, 6, 2, 2, seed=0)
    obs = env.reset()
    assert env.pads == (5, 2, 2)
    assert tuple(obs) == OBS_KEYS
    for key, shape in observation_shapes(env.pads).items():
        assert obs[key].shape == (3, 6, *shape) and obs[key].dtype == np.float32
    assert env.groups.shape == (3, 6)
    assert np.all(np.bincount(env.groups[0], minlength=2) >= 3)


def test_reward_is_the_paper_reward_of_the_new_state():
    env = VecEnv(6, 6, 2, 2, target_speed=0.3, seed=5)
    env.reset()
    rng = np.random.default_rng(2)
    for _ in range(5):
        _, reward, done, info = env.step(rng.integers(0, 5, size=(6, 6)))
        w = env.world
        live = ~done
        terms = reward_terms(w.robot_pos, w.target_pos, w.obstacle_pos, info["groups"])
        assert reward.dtype == np.float32
        np.testing.assert_allclose(reward[live], terms.total[live], rtol=1e-6)
        np.testing.assert_array_equal(info["groups"][live], env.groups[live])
        for name in ("radius", "spacing", "collision", "total", "d_min"):
            assert hasattr(info["reward_terms"], name)


def test_time_limit_truncates_and_resets_with_the_terminal_observation_in_info():
    short = VecEnv(4, 6, 2, 2, target_speed=0.2, seed=9, t_max=5)
    longer = VecEnv(4, 6, 2, 2, target_speed=0.2, seed=9, t_max=6)
    short.reset(), longer.reset()
    noop = np.zeros((4, 6), dtype=np.int64)
    for t in range(1, 6):
        obs_s, _, done, info = short.step(noop)
        obs_l, *_ = longer.step(noop)
        if t < 5:
            assert not done.any()
    assert done.all() and info["truncated"].all() and not info["terminated"].any()
    np.testing.assert_array_equal(info["episode"]["env"], np.arange(4))
    np.testing.assert_array_equal(info["episode"]["length"], 5)
    for key in OBS_KEYS:  # terminal observation == what the env without the limit saw at that step
        np.testing.assert_array_equal(info["final_obs"][key], obs_l[key])
    np.testing.assert_array_equal(info["final_state"][:, :-2], longer.state()[:, :-2])  # all but t / t_max
    np.testing.assert_array_equal(info["final_world"].robot_pos, longer.world.robot_pos)
    np.testing.assert_array_equal(info["final_world"].t, 5)
    # The returned observation is the first one of the fresh episodes.
    w = short.world
    fresh = build_observations(
        w.robot_pos, w.robot_vel, w.target_pos, w.target_vel, w.obstacle_pos, short.pads
    )
    for key in OBS_KEYS:
        np.testing.assert_array_equal(obs_s[key], fresh[key])
    assert np.all(w.t == 0) and np.all(w.robot_vel == 0.0)


def _ring_world(env, radius, spread=2 * np.pi / 3):
    """Three robots on a circle of `radius` around each of two static, far-apart targets, `spread` [rad]
    apart (the default spaces them evenly; a small spread bunches them on one side)."""
    w = env.world
    angles = np.array([0.0, spread, 2 * spread])
    ring = radius * np.stack([np.cos(angles), np.sin(angles)], -1)
    w.target_pos[:] = [[-0.6, 0.0], [0.6, 0.0]]
    w.robot_pos[:, :3] = w.target_pos[:, :1] + ring
    w.robot_pos[:, 3:] = w.target_pos[:, 1:] + ring
    w.obstacle_pos[:] = [[0.0, 0.9], [0.0, -0.9]]
    w.robot_vel[:] = 0.0
    w.target_vel[:] = 0.0


def test_encircling_both_targets_terminates_with_success():
    env = VecEnv(2, 6, 2, 2, target_speed=0.0, seed=0)
    env.reset()
    _ring_world(env, RHO_M)
    _, _, done, info = env.step(np.zeros((2, 6), dtype=np.int64))
    assert done.all() and info["terminated"].all() and not info["truncated"].any()
    assert info["success_paper"].all() and info["success_strict"].all()
    ep = info["episode"]
    assert ep["success_paper"].all() and np.array_equal(ep["length"], [1, 1]) and not ep["collision"].any()


def test_episode_return_is_the_sum_over_steps_of_the_mean_robot_reward():
    env = VecEnv(3, 6, 2, 2, target_speed=0.4, seed=4, t_max=7)
    env.reset()
    rng = np.random.default_rng(8)
    ret = np.zeros(3)
    for _ in range(7):
        _, reward, done, info = env.step(rng.integers(0, 5, size=(3, 6)))
        ret += info["reward_terms"].total.mean(axis=1)
    assert done.all()
    np.testing.assert_allclose(info["episode"]["return"], ret, rtol=1e-12)


def test_collision_is_recorded_in_the_episode_stats():
    env = VecEnv(1, 6, 2, 2, target_speed=0.0, seed=0, t_max=1)
    env.reset()
    _ring_world(env, RHO_M)
    # Robots 0 and 1 rush at each other at 1 m/s from 0.12 m apart: the soft contact cannot stop them in
    # one step, so they end the step overlapping.
    w = env.world
    w.robot_pos[0, 1] = w.robot_pos[0, 0] + [0.12, 0.0]
    w.robot_vel[0, 0], w.robot_vel[0, 1] = [1.0, 0.0], [-1.0, 0.0]
    actions = np.zeros((1, 6), dtype=np.int64)
    actions[0, :2] = [1, 2]
    _, _, done, info = env.step(actions)
    assert done[0] and info["episode"]["collision"][0] and info["contacts"].robot_robot[0, 0]


def test_state_layout_and_scale():
    env = VecEnv(2, 6, 2, 2, target_speed=0.5, seed=0)
    env.reset()
    s = env.state()
    assert s.shape == (2, env.state_dim) == (2, 4 * 6 + 4 * 2 + 2 * 2 + 2) and s.dtype == np.float32
    np.testing.assert_allclose(s[:, :2], env.world.robot_pos[:, 0] / 1.5, rtol=1e-6)
    np.testing.assert_allclose(s[:, -1], 0.5, rtol=1e-6)
    assert np.abs(s).max() <= 1.0


def test_target_speed_forms():
    env = VecEnv(3, 6, 2, 0, target_speed=[0.0, 0.2, 0.4])
    env.reset()
    np.testing.assert_array_equal(env.world.target_max_speed, [0.0, 0.2, 0.4])
    env = VecEnv(200, 6, 2, 0, target_speed=(0.1, 0.3), seed=0)
    env.reset()
    speeds = env.world.target_max_speed
    assert speeds.min() >= 0.1 and speeds.max() <= 0.3 and speeds.std() > 0.03
    for bad in ([0.1, 0.2], (0.5, 0.1), -0.1):
        with pytest.raises(ValueError):
            VecEnv(3, 6, 2, 0, target_speed=bad)


def test_bad_actions_and_step_before_reset_are_rejected():
    env = VecEnv(2, 6, 2, 2)
    with pytest.raises(RuntimeError):
        env.step(np.zeros((2, 6), dtype=np.int64))
    env.reset()
    for bad in (np.zeros((2, 5), dtype=np.int64), np.full((2, 6), 5), np.zeros((2, 6))):
        with pytest.raises(ValueError):
            env.step(bad)


def test_the_configured_criterion_decides_the_end_and_both_are_reported():
    # Robots bunched on one side of each target (0.5 rad apart): the paper's test passes, the strict one
    # (target inside the group's hull) does not.
    for criterion, ends in (("paper", True), ("strict", False)):
        env = VecEnv(1, 6, 2, 2, target_speed=0.0, seed=0, success_criterion=criterion)
        env.reset()
        _ring_world(env, RHO_M, spread=0.5)
        _, _, done, info = env.step(np.zeros((1, 6), dtype=np.int64))
        assert info["success_paper"][0] and not info["success_strict"][0]
        assert done[0] == info["terminated"][0] == ends
    with pytest.raises(ValueError):
        VecEnv(1, 6, 2, 2, success_criterion="loose")


def test_bench_reports_throughput_per_batch():
    rows = run_env_bench(batches=(1, 4), seconds=0.05)
    assert [r["batch"] for r in rows] == [1, 4]
    assert all(r["agent_steps_per_s"] > 0 and r["steps"] > 0 for r in rows)


def test_robot_lag_zero_is_mpe_and_a_lag_follows_the_plants_first_order_motor():
    a = _rollout(VecEnv(4, 6, 2, 2, target_speed=0.4, seed=5, t_max=10), 15, seed=2)
    b = _rollout(VecEnv(4, 6, 2, 2, target_speed=0.4, seed=5, t_max=10, robot_lag_s=[0.0] * 4), 15, seed=2)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    # From rest, action 1 (+x) asks MPE for v = a dt = 0.5 m/s over the step; a base with time constant tau
    # reaches 0.5 (1 - e^(-dt/tau)) and covers 0.5 dt - 0.5 tau (1 - e^(-dt/tau)), as sim.plant's motor model.
    tau = np.array([0.0, 0.02, 0.05])
    env = VecEnv(3, 6, 2, 2, target_speed=0.0, seed=1, robot_lag_s=tau)
    env.reset()
    p0 = env.world.robot_pos.copy()
    actions = np.zeros((3, 6), dtype=np.int64)
    actions[:, 0] = 1
    env.step(actions)
    decay = np.where(tau > 0, np.exp(-0.1 / np.maximum(tau, 1e-9)), 0.0)
    np.testing.assert_allclose(env.world.robot_vel[:, 0, 0], 0.5 * (1 - decay), atol=1e-9)
    moved = env.world.robot_pos[:, 0, 0] - p0[:, 0, 0]
    np.testing.assert_allclose(moved, 0.5 * 0.1 - 0.5 * tau * (1 - decay), atol=1e-9)
    with pytest.raises(ValueError, match="robot_lag_s"):
        VecEnv(2, 6, 2, 2, robot_lag_s=-0.01)


def test_an_env_pickled_before_robot_lag_existed_resumes_with_the_mpe_dynamics():
    env = VecEnv(2, 6, 2, 2, target_speed=0.4, seed=3)
    env.reset()
    state = pickle.loads(pickle.dumps(env.__getstate__()))  # own copies of the buffers
    for key in ("robot_lag_s", "_lag_decay", "_lag_shortfall", "_lagged"):
        del state[key]  # what an older checkpoint holds
    old = VecEnv.__new__(VecEnv)
    old.__setstate__(state)
    a = np.random.default_rng(0).integers(0, 5, size=(2, 6))
    obs_old, r_old, _, _ = old.step(a)
    obs_new, r_new, _, _ = env.step(a)
    np.testing.assert_array_equal(r_old, r_new)
    np.testing.assert_array_equal(old.world.robot_pos, env.world.robot_pos)


def test_an_env_pickled_before_the_target_presets_resumes_with_mpe_f5_and_all_pairs():
    env = VecEnv(2, 6, 2, 2, target_speed=0.4, seed=3, targets="mpe-f5", paper_pairs="all")
    env.reset()
    state = pickle.loads(pickle.dumps(env.__getstate__()))
    for key in (
        "targets",
        "_escape_force",
        "_sensing_m",
        "_axis_limit",
        "_max_axis_speed",
        "paper_pairs",
        "_paper",
    ):
        del state[key]
    old = VecEnv.__new__(VecEnv)
    old.__setstate__(state)
    a = np.random.default_rng(0).integers(0, 5, size=(2, 6))
    _, r_old, _, _ = old.step(a)
    _, r_new, _, _ = env.step(a)
    np.testing.assert_array_equal(r_old, r_new)
    np.testing.assert_array_equal(old.world.target_pos, env.world.target_pos)
    assert old.targets.name == "vertex-f5-norm" and old.paper_pairs == "all"


def _flee(preset: str, speed: float = 0.4, steps: int = 20) -> VecEnv:
    """One target at the origin, the robots gathered on its -x side far enough not to touch it."""
    env = VecEnv(1, 6, 1, 0, target_speed=speed, seed=0, targets=preset, t_max=200)
    env.reset()
    w = env.world
    w.robot_pos[0] = [[-0.6, -0.1], [-0.6, 0.0], [-0.6, 0.1], [-0.7, -0.1], [-0.7, 0.0], [-0.7, 0.1]]
    w.robot_vel[0] = 0.0
    w.target_pos[0] = [[0.0, 0.0]]
    w.target_vel[0] = 0.0
    for _ in range(steps):
        env.step(np.zeros((1, 6), dtype=np.int64))
    return env


def test_the_axis_limit_caps_each_component_and_the_norm_limit_the_speed():
    axis = _flee("vertex-f5-axis")
    assert np.abs(axis.world.target_vel).max() <= 0.4 + 1e-12
    norm = _flee("vertex-f5-norm")
    assert np.linalg.norm(norm.world.target_vel[0, 0]) <= 0.4 + 1e-12
    # A diagonal escape (towards a box corner) is faster with the axis limit.
    assert np.linalg.norm(axis.world.target_vel[0, 0]) > 0.45


def test_a_weak_force_sets_the_targets_own_top_speed_below_the_cap():
    env = _flee("vertex-f1-norm", speed=1.2, steps=30)  # 0.4 F = 0.4 m/s under MPE damping
    assert np.linalg.norm(env.world.target_vel[0, 0]) == pytest.approx(0.4, abs=0.01)


def test_a_target_outside_its_sensing_radius_does_not_flee():
    still = _flee("vertex-f5-norm-s0.5", steps=5)  # nearest robot 0.6 m away
    np.testing.assert_allclose(still.world.target_pos[0, 0], [0.0, 0.0], atol=1e-9)
    fled = _flee("vertex-f5-norm-s0.7", steps=5)
    assert np.linalg.norm(fled.world.target_pos[0, 0]) > 0.05


def test_an_unknown_preset_or_pair_reading_is_refused():
    with pytest.raises(ValueError, match="teleport"):
        VecEnv(1, 6, 2, 2, targets="teleport")
    with pytest.raises(ValueError, match="paper_pairs"):
        VecEnv(1, 6, 2, 2, paper_pairs="some")


def test_the_paper_pairs_switch_decides_whether_a_square_ring_ends_the_episode():
    ends = {}
    for pairs in ("neighbour", "all"):
        env = VecEnv(1, 8, 2, 0, target_speed=0.0, seed=0, paper_pairs=pairs)
        env.reset()
        w = env.world
        w.target_pos[0] = [[-0.6, 0.0], [0.6, 0.0]]
        angles = np.pi / 2 * np.arange(4) + 0.3
        ring = RHO_M * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
        w.robot_pos[0] = np.concatenate([w.target_pos[0, 0] + ring, w.target_pos[0, 1] + ring])
        w.robot_vel[0] = 0.0
        _, _, done, info = env.step(np.zeros((1, 8), dtype=np.int64))
        ends[pairs] = bool(done[0])
        assert info["success_strict"][0]
    assert ends == {"neighbour": True, "all": False}
