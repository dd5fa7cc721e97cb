"""`meca bench train`: the default setup and a training config's arch, team and rollout size; `meca bench dagger`:
a config's imitation iterations."""

from __future__ import annotations

import json

import pytest
import yaml

from onboard.cli import main
from tests.training.test_mappo import _tiny


@pytest.mark.slow
def test_bench_train_times_the_ppo_updates_of_a_config(tmp_path, capsys):
    config = tmp_path / "commc.yaml"
    config.write_text(yaml.safe_dump(_tiny(arch="commc", n_envs=8, init_actor="missing.pt").to_dict()))
    assert (
        main(["bench", "train", "--config", str(config), "--updates", "1", "--threads", "1", "--json"]) == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert (out["arch"], out["hidden"], out["n_envs"], out["threads"]) == ("commc", 32, 8, 1)
    assert out["samples"] == 20 * 8 * 3  # one update: n_steps x n_envs x robots
    assert out["update_s"] > 0 and out["agent_samples_per_s"] == pytest.approx(out["samples"] / out["wall_s"])
    assert sum(out["time_fraction"].values()) == pytest.approx(1.0, abs=0.02)

    assert main(["bench", "train", "--config", str(config), "--updates", "1", "--threads", "1"]) == 0
    assert "s per update (arch commc, hidden 32, 8 envs, 1 threads)" in capsys.readouterr().out


def test_every_timed_update_trains_the_actor():
    from training.bench import bench_config

    for config in (None, _tiny(arch="commc")):
        (stage,) = bench_config(updates=3, config=config).stages
        assert (stage.updates, stage.dagger_iters, stage.critic_warmup) == (4, 0, 0)


@pytest.mark.slow
def test_bench_dagger_times_collection_and_fit_of_a_configs_first_imitation_stage(tmp_path, capsys):
    from training.config import StageConfig

    stages = (
        StageConfig(target_speed=0.0, updates=2),
        StageConfig(target_speed=0.4, dagger_iters=3, updates=0),
    )
    config = tmp_path / "commc-dagger.yaml"
    config.write_text(yaml.safe_dump(_tiny(arch="commc", n_envs=6, stages=stages).to_dict()))
    argv = ["bench", "dagger", "--config", str(config), "--iterations", "2", "--threads", "1"]
    assert main([*argv, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["arch"], out["target_speed"], out["minibatch"]) == ("commc", 0.4, 512)
    per_iteration = 25 * 6 * 3  # steps_per_iter x n_envs x robots
    first, second = out["iterations"]
    assert (first["agent_samples"], second["agent_samples"]) == (per_iteration, per_iteration)
    # after the warm-up iteration the set holds two iterations' samples, then three
    assert (first["set_samples"], second["set_samples"]) == (2 * per_iteration, 3 * per_iteration)
    assert (first["fit_minibatches"], second["fit_minibatches"]) == (6 * 2, 6 * 3)  # epochs x ceil(set / 512)
    for r in (first, second):
        assert r["collect_s"] > 0 and r["fit_s"] > 0 and r["collect_s"] + r["fit_s"] <= r["wall_s"]
    assert out["fit_ms_per_minibatch"] == pytest.approx(1000 * (first["fit_s"] + second["fit_s"]) / (12 + 18))

    ck = out["checkpoint"]
    assert ck["set_samples"] == 3 * per_iteration and ck["save_s"] > 0 and ck["load_s"] > 0
    # the file holds the set's arrays as they are, and the networks and optimizers of the tiny config
    assert ck["set_bytes"] <= ck["bytes"] <= ck["set_bytes"] + 2_000_000

    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "ms per 512-sample imitation minibatch" in text and "iteration 2:" in text
    assert f"checkpoint with the {3 * per_iteration:,}-sample set:" in text


def test_bench_dagger_refuses_a_config_without_an_imitation_stage(tmp_path, capsys):
    config = tmp_path / "ppo.yaml"
    config.write_text(yaml.safe_dump(_tiny().to_dict()))
    assert main(["bench", "dagger", "--config", str(config), "--iterations", "1"]) != 0
    assert "ppo.yaml: the config has no DAgger stage" in capsys.readouterr().err
