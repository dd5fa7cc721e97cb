"""`meca bench train`: the default setup and a training config's arch, team and rollout size."""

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
    assert main(["bench", "train", "--config", str(config), "--updates", "1", "--threads", "1", "--json"]) == 0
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
