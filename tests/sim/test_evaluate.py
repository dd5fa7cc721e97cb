"""`meca eval`, `meca sim render` and `meca demo` as a user runs them (real subprocesses)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim.evaluate import evaluate

pytestmark = pytest.mark.slow  # real meca processes, several seconds each

REPO = Path(__file__).resolve().parents[2]


def _meca(*args: str, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "onboard", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )


def test_eval_json_has_the_documented_fields_and_rates_in_range():
    out = _meca(
        "eval", "--policy", "nodrl", "--speeds", "0,0.4", "--episodes", "40", "--seeds", "2", "--json"
    )
    assert out.returncode == 0, out.stderr
    rows = json.loads(out.stdout)["results"]
    assert [r["target_speed"] for r in rows] == [0.0, 0.4]
    keys = {
        "policy",
        "n_robots",
        "n_targets",
        "n_obstacles",
        "target_speed",
        "episodes",
        "success_rate",
        "success_rate_strict",
        "mer",
        "mel",
        "collision_rate",
    }
    for r in rows:
        assert keys <= set(r)
        assert r["episodes"] == 80
        for k in ("success_rate", "success_rate_strict", "collision_rate"):
            assert 0.0 <= r[k] <= 1.0
        assert r["success_rate_strict"] <= r["success_rate"]
        # every failed episode is classified by its last state
        assert sum(r["failures"].values()) == round(r["episodes"] * (1 - r["success_rate"]))


def test_baseline_beats_random_on_static_targets():
    nodrl = evaluate("nodrl", 6, 2, 2, 0.0, episodes=60, seeds=1)
    rand = evaluate("random", 6, 2, 2, 0.0, episodes=60, seeds=1)
    assert nodrl.success_rate > 0.6 > rand.success_rate
    assert nodrl.mer > rand.mer


def test_expert_with_a_shorter_robot_horizon_encircles_more_fleeing_targets():
    # The DAgger stage switch expert_robot_horizon_s, on the mpe-f5 targets (2 m/s top speed) where the
    # horizon matters most (docs/results.md has the figures).
    default = evaluate("expert", 6, 2, 2, 0.8, episodes=200, seeds=1, targets="mpe-f5")
    short = evaluate(
        "expert", 6, 2, 2, 0.8, episodes=200, seeds=1, expert_robot_horizon_s=0.1, targets="mpe-f5"
    )
    assert short.success_rate > default.success_rate + 0.15


def test_eval_rejects_an_unknown_policy_with_one_line():
    out = _meca("eval", "--policy", "nonsense", "--speeds", "0", "--episodes", "2", "--seeds", "1")
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1 and "nonsense" in out.stderr


@pytest.mark.parametrize("policy", ["nodrl", "random"])
def test_render_writes_a_picture_that_shows_something(tmp_path, policy):
    png = tmp_path / "ep.png"
    out = _meca("sim", "render", "--policy", policy, "--speed", "0.4", "--seed", "2", "-o", str(png))
    assert out.returncode == 0, out.stderr
    from matplotlib.image import imread

    img = imread(png)
    assert img.shape[0] >= 400 and img.shape[1] >= 400
    assert img[..., :3].std() > 0.05  # not a blank canvas


def test_eval_refuses_an_unknown_preset_or_a_bad_parameter_in_one_line():
    for preset, names in (("teleport", "teleport"), ("vertex-f80-axis", "escape force")):
        out = _meca(
            "eval",
            "--policy",
            "nodrl",
            "--speeds",
            "0",
            "--episodes",
            "2",
            "--seeds",
            "1",
            "--targets",
            preset,
        )
        assert out.returncode == 2, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1 and names in out.stderr


def test_eval_warns_when_a_model_was_trained_on_another_preset():
    model = (
        "training/models/meca_rg_ppo/model.onnx"  # exported before the presets: trained on mpe-f5's dynamics
    )
    args = ("eval", "--policy", model, "--speeds", "0", "--episodes", "4", "--seeds", "1", "--json")
    other = _meca(*args, "--targets", "calibrated")
    assert other.returncode == 0, other.stderr
    assert "warning" in other.stderr and "vertex-f5-norm" in other.stderr
    same = _meca(*args, "--targets", "mpe-f5")
    assert same.returncode == 0 and "warning" not in same.stderr
    assert json.loads(same.stdout)["results"][0]["targets"] == "vertex-f5-norm"


def test_a_preset_changes_what_the_baseline_scores_and_is_recorded():
    slow = evaluate("nodrl", 6, 2, 2, 0.8, episodes=150, seeds=1, targets="vertex-f1.5-norm")
    fast = evaluate("nodrl", 6, 2, 2, 0.8, episodes=150, seeds=1, targets="mpe-f5")
    assert slow.targets == "vertex-f1.5-norm" and fast.targets == "vertex-f5-norm"
    assert slow.success_rate > fast.success_rate + 0.1  # 0.6 m/s targets are easier to catch than 0.8 m/s
