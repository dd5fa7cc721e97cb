"""`meca study attention`: the attention aggregation's type weights of a trained actor, as a process on run
folders, with a softmax set to spread its weight and one set to saturate on the targets."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from tests.conftest import REPO_ROOT
from tests.training.test_mappo import _tiny
from training.mappo import Trainer
from training.ppo import to_torch


def _run_dir(tmp_path, name: str, arch: str, set_f1=None):
    """A run folder as `meca train` leaves it (train_config.json, final.pt), its actor's F1 set by set_f1."""
    run = tmp_path / name
    tr = Trainer(_tiny(arch=arch, eval_episodes=0), run)
    if set_f1 is not None:
        with torch.no_grad():
            set_f1(tr.actor)
    (run / "train_config.json").write_text(json.dumps(tr.cfg.to_dict()))
    tr.save_final(run / "final.pt")
    return run


def _spread(actor) -> None:  # every score 0: equal weights over the visible types
    actor.F1.fc2.weight.zero_()


def _saturate(actor) -> None:  # robots' and obstacles' graphs output 0, the targets' a large score
    H = actor.config.hidden
    actor.gat_r.W.weight.zero_()
    actor.gat_b.W.weight.zero_()
    actor.F1.fc1.weight.zero_()
    actor.F1.fc1.weight[:, H:] = 1000.0 * torch.eye(H)
    actor.F1.fc1.bias.zero_()
    actor.F1.fc2.weight.fill_(1.0)


def _attention(*args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "onboard.cli", "study", "attention", "--episodes", "8", "--steps", "10", *args]
    return subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=300)


def test_type_weights_are_a_softmax_over_the_visible_types_only(tmp_path):
    from sim.vecenv import VecEnv

    tr = Trainer(_tiny(arch="hrg", n_obstacles=1, eval_episodes=0), tmp_path / "hrg")
    env = VecEnv(n_envs=16, n_robots=3, n_targets=1, n_obstacles=1, target_speed=0.4, seed=3, pads=tr.pads)
    obs = to_torch(env.reset())
    alpha, visible = tr.actor.type_weights(obs)
    assert alpha.shape == visible.shape == (16, 3, 3)
    some = visible.any(-1)
    assert torch.allclose(alpha.sum(-1)[some], torch.ones(int(some.sum())), atol=1e-6)
    assert torch.all(alpha[~visible] == 0)
    with pytest.raises(ValueError, match="no attention aggregation"):
        Trainer(_tiny(arch="gat", eval_episodes=0), tmp_path / "gat").actor.type_weights(obs)


@pytest.mark.slow
def test_meca_study_attention_tells_a_spread_softmax_from_a_saturated_one(tmp_path):
    spread = _run_dir(tmp_path, "spread", "hrg", _spread)
    saturated = _run_dir(tmp_path, "saturated", "rg", _saturate)
    gat = _run_dir(tmp_path, "gat", "gat")
    done = _attention(str(spread), str(saturated), str(gat), "--json")
    assert done.returncode == 0, done.stderr
    a, b, c = (json.loads(line) for line in done.stdout.splitlines())
    # the tiny task has no obstacle: two types seen, each half the weight, never one above 0.99
    assert a["robot_steps"] > 0 and a["saturated"] == 0.0
    assert a["mean"]["targets"] == pytest.approx(0.5, abs=1e-6) and a["mean"]["obstacles"] == 0.0
    assert b["robot_steps"] > 0 and b["saturated"] > 0.95 and b["mean"]["targets"] > 0.95
    assert c["arch"] == "gat" and c["mean"] is None

    text = _attention(str(spread))
    assert text.returncode == 0 and "mean weight targets 0.500, robots 0.500" in text.stdout, text.stdout


def test_a_folder_that_is_not_a_run_is_one_line_and_exit_2(tmp_path):
    done = _attention(str(tmp_path))
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [f"meca: error: {tmp_path}: no train_config.json (not a run folder)"]
