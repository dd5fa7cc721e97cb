"""`meca train` as a process: SIGTERM (or Ctrl-C) stops it after the update in progress with its checkpoint written,
and `--resume` goes on from that update."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading

import pytest
import yaml

from tests.conftest import REPO_ROOT, wait_until
from tests.training.test_mappo import _tiny
from training.checkpoint import load_checkpoint
from training.config import StageConfig

# Far more updates than the test waits for: only a signal ends the run.
STAGES = (StageConfig(target_speed=0.0, dagger_iters=0, updates=10_000),)


def _start(tmp_path, *extra: str) -> tuple[subprocess.Popen, list[str]]:
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(_tiny(stages=STAGES, eval_episodes=0).to_dict()))
    args = ["train", "--config", str(config), "--run-dir", str(tmp_path / "run"), "--tensorboard", "none"]
    proc = subprocess.Popen(
        [sys.executable, "-m", "onboard.cli", *args, *extra],
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True).start()
    return proc, lines


def _rows(lines: list[str]) -> list[str]:
    return [ln for ln in list(lines) if ln.startswith("[ppo")]


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_stops_after_the_update_with_the_checkpoint_and_resume_goes_on(tmp_path, sig):
    proc, lines = _start(tmp_path)
    try:
        assert wait_until(lambda: len(_rows(lines)) >= 2, timeout_s=120.0), lines
        proc.send_signal(sig)
        assert proc.wait(timeout=60.0) == 0, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = "".join(lines)
    assert f"{sig.name}: stopping after the update in progress" in out, out
    assert f"stopped on {sig.name} after" in out, out
    done = load_checkpoint(tmp_path / "run" / "checkpoint.pt")["trainer_state"]["global_update"]
    assert done == len(_rows(lines)), (done, _rows(lines))  # every printed update is in the checkpoint

    again, more = _start(tmp_path, "--resume", "--max-updates", "1")
    assert again.wait(timeout=120.0) == 0, "".join(more)
    assert any(f"stage 0, update {done}" in ln for ln in more), more
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")["trainer_state"]["global_update"] == done + 1
