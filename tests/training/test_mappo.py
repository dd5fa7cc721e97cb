"""The MAPPO trainer: a short run improves a trivial task, and a resumed run continues exactly."""

from __future__ import annotations

import dataclasses
import io

import numpy as np
import pytest
import torch

from training.checkpoint import load_checkpoint, save_checkpoint
from training.config import DaggerConfig, StageConfig, TrainConfig
from training.mappo import Trainer, trainer_from_checkpoint


def _tiny(**kw) -> TrainConfig:
    base = TrainConfig(
        n_robots=3,
        n_targets=1,
        n_obstacles=0,
        hidden=32,
        n_envs=16,
        n_steps=20,
        epochs=2,
        minibatches=2,
        torch_threads=1,
        eval_episodes=64,
        checkpoint_every_s=1e9,
        dagger=DaggerConfig(steps_per_iter=25, minibatch=512, epochs=6),
        stages=(StageConfig(target_speed=0.0, dagger_iters=0, updates=3),),
    )
    return dataclasses.replace(base, **kw)


@pytest.mark.slow
def test_short_run_raises_success_on_trivial_task(tmp_path):
    cfg = _tiny(n_envs=48, stages=(StageConfig(target_speed=0.0, dagger_iters=6, updates=1),))
    tr = Trainer(cfg, tmp_path)
    before, _ = tr.greedy_success(0.0, 64)
    tr.run()
    after, _ = tr.greedy_success(0.0, 64)
    assert after >= before + 0.3, (before, after)
    assert (tmp_path / "checkpoint.pt").exists() and (tmp_path / "log.csv").exists()


def test_resume_gives_the_same_next_update(tmp_path):
    cfg = _tiny(stages=(StageConfig(target_speed=0.4, dagger_iters=1, updates=3),), eval_episodes=0)
    a = Trainer(cfg, tmp_path / "a")
    a.run(max_updates=2)  # one DAgger iteration, one PPO update; saves a checkpoint at the stop
    b = trainer_from_checkpoint(tmp_path / "a" / "checkpoint.pt", tmp_path / "b")
    a.run(max_updates=1)
    b.run(max_updates=1)
    for (name, pa), pb in zip(a.actor.state_dict().items(), b.actor.state_dict().values(), strict=True):
        assert torch.equal(pa, pb), name
    for pa, pb in zip(a.critic.state_dict().values(), b.critic.state_dict().values(), strict=True):
        assert torch.equal(pa, pb)
    assert a.state.global_update == b.state.global_update == 3


@pytest.mark.slow
def test_dagger_fits_the_movement_model_only_when_asked(tmp_path):
    """dagger.train_movement: the movement model learns during imitation (its loss falls), else it stays at
    its initialization while the policy imitates."""
    stages = (StageConfig(target_speed=0.4, dagger_iters=4, updates=0),)
    on = _tiny(stages=stages, eval_episodes=0, dagger=DaggerConfig(steps_per_iter=25, train_movement=True))
    off = dataclasses.replace(on, dagger=DaggerConfig(steps_per_iter=25))
    tr_on, tr_off = Trainer(on, tmp_path / "on"), Trainer(off, tmp_path / "off")
    for tr in (tr_on, tr_off):  # what run() does when a stage starts
        tr.env = tr._make_env(0)
        tr.env_obs = tr.env.reset()
    init = {k: v.detach().clone() for k, v in tr_off.actor.named_parameters()}
    losses = [tr_on._dagger_iteration(0)["movement_loss"] for _ in range(4)]
    assert losses[-1] < losses[0], losses
    out = tr_off._dagger_iteration(0)
    assert "movement_loss" not in out
    moved = {id(p) for p in tr_off.actor.movement_parameters()}
    assert moved
    for name, p in tr_off.actor.named_parameters():
        if id(p) in moved:
            assert torch.equal(p.detach(), init[name]), f"{name} changed without train_movement"


def test_a_stage_with_robot_lag_randomizes_the_base_lag_per_env_slot(tmp_path):
    stages = (
        StageConfig(target_speed=0.0, updates=1),
        StageConfig(target_speed=0.4, updates=1, robot_lag_max_s=0.08),
    )
    tr = Trainer(_tiny(stages=stages, eval_episodes=0), tmp_path)
    assert not tr._make_env(0).robot_lag_s.any()  # the paper's dynamics where the stage has no lag
    lags = tr._make_env(1).robot_lag_s
    assert lags.shape == (16,) and lags.min() >= 0.0 and lags.max() <= 0.08 and len(set(lags)) == 16
    assert (tr.stage_lags(1, 16, 5) == tr.stage_lags(1, 16, 5)).all()  # seeded


def test_a_stage_can_give_the_dagger_expert_a_shorter_robot_horizon(tmp_path):
    stages = (
        StageConfig(target_speed=0.0, dagger_iters=1, updates=0),
        StageConfig(target_speed=0.8, dagger_iters=1, updates=0, expert_robot_horizon_s=0.1),
    )
    tr = Trainer(_tiny(stages=stages, eval_episodes=0), tmp_path)
    for stage, robot_h in ((0, 0.2), (1, 0.1)):
        tr.env, tr.expert = tr._make_env(stage), None  # what run() does when a stage starts
        tr.env_obs = tr.env.reset()
        tr._dagger_iteration(stage)
        assert tr.expert.config.time_horizon_s == robot_h
        assert tr.expert.config.time_horizon_target_s in (None, 0.2)  # targets keep the default horizon


def test_a_ppo_stage_with_bc_coef_adds_the_experts_cross_entropy(tmp_path):
    stages = (StageConfig(target_speed=0.4, dagger_iters=0, updates=2, critic_warmup=0, bc_coef=0.5),)
    tr = Trainer(_tiny(stages=stages, eval_episodes=0), tmp_path)
    tr.env = tr._make_env(0)
    tr.env_obs = tr.env.reset()
    ro = tr._rollout()
    assert ro["expert_actions"].shape == ro["actions"].shape
    assert ro["expert_actions"].min() >= 0 and ro["expert_actions"].max() < 5
    out = tr._ppo_update(ro)
    assert 0.0 < out["imitation_loss"] < 10.0
    plain = Trainer(
        _tiny(stages=(dataclasses.replace(stages[0], bc_coef=0.0),), eval_episodes=0), tmp_path / "p"
    )
    plain.env = plain._make_env(0)
    plain.env_obs = plain.env.reset()
    ro = plain._rollout()
    assert ro["expert_actions"] is None and "imitation_loss" not in plain._ppo_update(ro)


@pytest.mark.slow
def test_dagger_teams_split_the_env_slots_and_share_one_data_set(tmp_path):
    cfg = _tiny(
        n_robots=6,
        n_targets=2,
        n_obstacles=2,
        n_envs=9,
        teams=("N6K2L2", "N9K3L2", "N8K2L4"),
        eval_episodes=6,
        stages=(StageConfig(target_speed=0.4, dagger_iters=2, updates=0),),
        dagger=DaggerConfig(steps_per_iter=5, train_movement=True),
    )
    tr = Trainer(cfg, tmp_path)
    assert tr.pads == (8, 3, 4)  # the largest team's observation slots
    tr.run(max_updates=1)
    assert [(t.env.n_robots, t.env.n_targets, t.env.n_obstacles, t.env.n_envs) for t in tr.teams] == [
        (6, 2, 2, 3),
        (9, 3, 2, 3),
        (8, 2, 4, 3),
    ]
    assert tr.state.agent_samples == 5 * 3 * (6 + 9 + 8)
    assert tr.dagger_data["label"].shape[0] == tr.state.agent_samples
    assert tr.dagger_data["robots"].shape[1:] == (8, 4)
    resumed = trainer_from_checkpoint(tmp_path / "checkpoint.pt", tmp_path / "r")
    assert [t.env.n_robots for t in resumed.teams] == [6, 9, 8]
    _assert_same_data(resumed.dagger_data, tr.dagger_data)
    # a checkpoint written before the set was stored as tensors holds it as npz bytes: it still resumes
    ck = load_checkpoint(tmp_path / "checkpoint.pt")
    assert all(isinstance(v, torch.Tensor) for v in ck["dagger_data"].values())
    buf = io.BytesIO()
    np.savez(buf, **{k: v.numpy() for k, v in ck["dagger_data"].items()})
    save_checkpoint(
        tmp_path / "old.pt",
        **{**{k: v for k, v in ck.items() if k != "format"}, "dagger_data": buf.getvalue()},
    )
    _assert_same_data(
        trainer_from_checkpoint(tmp_path / "old.pt", tmp_path / "o").dagger_data, tr.dagger_data
    )
    resumed.run(max_updates=1)
    assert resumed.state.agent_samples == 2 * 5 * 3 * (6 + 9 + 8)


def _assert_same_data(got: dict, want: dict) -> None:
    assert sorted(got) == sorted(want)
    for name, array in want.items():
        assert got[name].dtype == array.dtype and np.array_equal(got[name], array), name


def test_a_bad_team_or_a_missing_init_actor_is_refused(tmp_path):
    import pytest

    from onboard.errors import ConfigError

    with pytest.raises(ValueError, match="N4K2L2"):
        _tiny(teams=("N4K2L2",))
    with pytest.raises(ValueError, match="N6K2"):
        _tiny(teams=("N6K2",))
    with pytest.raises(ConfigError, match="nowhere.pt"):
        Trainer(_tiny(init_actor=str(tmp_path / "nowhere.pt")), tmp_path)


def test_init_actor_starts_from_a_checkpoints_actor(tmp_path):
    a = Trainer(_tiny(eval_episodes=0), tmp_path / "a")
    a.save_final(tmp_path / "a" / "final.pt")
    b = Trainer(_tiny(eval_episodes=0, seed=7, init_actor=str(tmp_path / "a" / "final.pt")), tmp_path / "b")
    for (name, pa), pb in zip(a.actor.state_dict().items(), b.actor.state_dict().values(), strict=True):
        assert torch.equal(pa, pb), name
