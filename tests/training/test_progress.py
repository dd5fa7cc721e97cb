"""`meca train` progress lines (i/total and ETA per update) and its TensorBoard scalars (--tensorboard)."""

from __future__ import annotations

import re

import pytest
import yaml

from onboard.cli import main
from tests.training.test_mappo import _tiny
from training.config import StageConfig
from training.progress import SCALAR_TAGS, StageProgress, format_eta

# One DAgger iteration then two PPO updates in one stage, and a second stage of one PPO update: 4 rows.
STAGES = (
    StageConfig(target_speed=0.0, dagger_iters=1, updates=2),
    StageConfig(target_speed=0.4, dagger_iters=0, updates=1),
)


def _train(tmp_path, *extra: str) -> int:
    cfg = _tiny(stages=STAGES, eval_episodes=0)
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(cfg.to_dict()))
    return main(["train", "--config", str(config), "--run-dir", str(tmp_path / "run"), *extra])


def _scalars(log_dir) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(log_dir), size_guidance={"scalars": 0})  # 0: keep every event
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_train_writes_one_scalar_per_update_and_prints_i_of_total_with_an_eta(tmp_path, capsys):
    pytest.importorskip("tensorboard")
    tb = tmp_path / "tb"
    assert _train(tmp_path, "--tensorboard", str(tb)) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("[")]
    assert len(lines) == 4, lines
    # the per-update format as before, then the stage's done/total and its ETA
    counts = [re.search(r"upd +(\d+)\].* (\d+)/(\d+) ETA (\d+:\d\d:\d\d)$", ln) for ln in lines]
    assert all(counts), lines
    assert [(int(m[1]), int(m[2]), int(m[3])) for m in counts] == [(1, 1, 3), (2, 2, 3), (3, 3, 3), (4, 1, 1)]
    assert counts[-1][4] == "0:00:00" and "samples/s" in lines[0] and "success" in lines[0]

    assert list(tb.glob("events.out.tfevents.*")), list(tb.iterdir())
    scalars = _scalars(tb)
    every = ("rollout/success_rate", "perf/samples_per_s", "progress/agent_samples", "progress/stage")
    for tag in every:  # DAgger iterations and PPO updates alike
        assert [s for s, _ in scalars[tag]] == [1, 2, 3, 4], (tag, scalars[tag])
    ppo = (
        "rollout/success_rate_strict",
        "rollout/contact_rate",
        "loss/policy",
        "loss/value",
        "policy/entropy",
    )
    for tag in ppo:
        assert [s for s, _ in scalars[tag]] == [2, 3, 4], (tag, scalars[tag])
    assert [s for s, _ in scalars["loss/imitation"]] == [1]  # the DAgger iteration's cross-entropy
    assert set(scalars) <= set(SCALAR_TAGS.values())
    assert "eval/greedy_success" not in scalars  # eval_episodes=0: no greedy evaluation
    assert [v for _, v in scalars["progress/stage"]] == [0, 0, 0, 1]
    samples = [v for _, v in scalars["progress/agent_samples"]]
    assert samples == sorted(samples) and samples[0] > 0


def test_tensorboard_none_writes_no_events(tmp_path, capsys):
    assert _train(tmp_path, "--tensorboard", "none", "--max-updates", "1") == 0
    assert "1/3 ETA" in capsys.readouterr().out
    assert not list(tmp_path.rglob("events.out.tfevents.*"))
    assert not (tmp_path / "run" / "tensorboard").exists()
    assert (tmp_path / "run" / "log.csv").exists()  # the CSV curve stays


def test_the_default_tensorboard_folder_is_in_the_run_dir(tmp_path, capsys):
    pytest.importorskip("tensorboard")
    assert _train(tmp_path, "--max-updates", "1") == 0
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))


def test_the_eta_is_the_mean_time_per_update_times_what_is_left(monkeypatch):
    clock = iter([100.0, 104.0])  # stage start, first advance
    monkeypatch.setattr("training.progress.time.perf_counter", lambda: next(clock))
    p = StageProgress(stream=None, rich=False)
    p.stage_start(0, 5)
    assert p.eta_s() is None and format_eta(None) == "-:--:--"
    p.done = 2
    assert p.eta_s() == pytest.approx(2.0 * 3)
    assert format_eta(3725) == "1:02:05"
