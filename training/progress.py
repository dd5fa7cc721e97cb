"""Progress and scalar logs of `meca train`: one progress line per curriculum stage, TensorBoard scalars.

`StageProgress` is what `training.mappo.Trainer.run` reports to: `stage_start` with the stage's total of
DAgger iterations plus PPO updates, `advance` after each of them with the log row, `stage_end` when the stage
is left. At a terminal (and with rich, of the ground extra, installed) each stage is one rich progress bar
with its done/total, ETA and the latest metrics; otherwise (tests, nohup logs) every update prints one plain
line, the per-update format of `format_row` followed by `i/total` and the stage's ETA.

`ScalarLog` writes the rows as TensorBoard scalars (`SCALAR_TAGS`) at global step = the row's `global_update`
(DAgger iterations and PPO updates counted together over the curriculum, the x axis of log.csv and
training_curve.png); `progress/agent_samples` holds the sample count for a samples axis. Events are flushed
at every checkpoint the trainer writes and when it closes, so a crash loses at most what came after the last
flush (the writer's own background flush every `flush_secs` also runs).
"""

from __future__ import annotations

import math
import numbers
import sys
import time
from pathlib import Path
from typing import TextIO

# log-row key -> TensorBoard tag; a key missing from a row (or not finite) is not written for that update
SCALAR_TAGS: dict[str, str] = {
    "success_rate": "rollout/success_rate",
    "success_rate_strict": "rollout/success_rate_strict",
    "collision_rate": "rollout/contact_rate",
    "episode_reward": "rollout/episode_return",
    "greedy_success": "eval/greedy_success",
    "greedy_collision": "eval/greedy_contact_rate",
    "policy_loss": "loss/policy",
    "value_loss": "loss/value",
    "imitation_loss": "loss/imitation",
    "movement_loss": "loss/movement",
    "entropy": "policy/entropy",
    "approx_kl": "policy/approx_kl",
    "clipfrac": "policy/clipfrac",
    "samples_per_s": "perf/samples_per_s",
    "agent_samples": "progress/agent_samples",
    "stage": "progress/stage",
    "target_speed": "progress/target_speed",
}


def format_row(row: dict) -> str:
    """The per-update line of `meca train` (phase, stage, speed, update, rollout and greedy rates, reward,
    throughput, wall time)."""
    g = row.get("greedy_success")
    g_txt = (
        f" greedy {100 * g:5.1f}% (contact {100 * row['greedy_collision']:4.1f}%)" if g is not None else ""
    )
    return (
        f"[{row['phase']:6s} stage {row['stage']} v={row['target_speed']:.1f} upd {row['global_update']:5d}]"
        f" success {100 * row.get('success_rate', 0):5.1f}%"
        f" contact {100 * row.get('collision_rate', 0):5.1f}%{g_txt}"
        f" reward {row.get('episode_reward', float('nan')):8.2f}"
        f" {row['samples_per_s']:8.0f} samples/s  t {row['wall_s'] / 60:6.1f} min"
    )


def _short(row: dict) -> str:
    """The fields of `format_row` that follow a bar: phase, rates, greedy success, reward, samples/s."""
    g = row.get("greedy_success")
    g_txt = f" greedy {100 * g:.1f}%" if g is not None else ""
    return (
        f"{row['phase']} success {100 * row.get('success_rate', 0):.1f}%"
        f" contact {100 * row.get('collision_rate', 0):.1f}%{g_txt}"
        f" reward {row.get('episode_reward', float('nan')):.2f} {row['samples_per_s']:.0f} samples/s"
    )


def format_eta(seconds: float | None) -> str:
    """H:MM:SS, or -:--:-- while no rate is known."""
    if seconds is None or not math.isfinite(seconds):
        return "-:--:--"
    s = max(0, round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class StageProgress:
    """Per-stage progress of a training run: rich bars at a terminal, plain lines elsewhere.

    The ETA is the stage's remaining count times the mean time per update since the stage started in this
    process (a resumed stage starts counting at its done count).
    """

    def __init__(self, stream: TextIO | None = None, rich: bool | None = None) -> None:
        self.stream = stream if stream is not None else sys.stdout
        if rich is None:
            rich = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = self._make_bar() if rich else None
        self._task = None
        self.stage = -1
        self.total = 0
        self.done = 0
        self._done0 = 0
        self._t0 = 0.0

    def _make_bar(self):
        """A started rich Progress on the stream, or None (plain lines) without rich."""
        try:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
            from rich.table import Column
        except ImportError:
            return None
        fixed = Column(no_wrap=True)
        bar = Progress(
            TextColumn("{task.description}", table_column=fixed),
            BarColumn(bar_width=20),
            MofNCompleteColumn(table_column=fixed),
            TextColumn("ETA {task.fields[eta]}", table_column=Column(no_wrap=True)),
            # the metrics take what the terminal has left and are cut, not wrapped, on a narrow one
            TextColumn(
                "{task.fields[metrics]}", table_column=Column(ratio=1, no_wrap=True, overflow="ellipsis")
            ),
            console=Console(file=self.stream),
            expand=True,  # the metrics column takes the rest of the line (its ratio)
            auto_refresh=False,  # redrawn on each update only: no refresh thread beside the trainer
        )
        bar.start()
        return bar

    def stage_start(self, stage: int, total: int, done: int = 0, label: str = "") -> None:
        if self._task is not None:
            self.stage_end()
        self.stage, self.total, self.done, self._done0 = stage, total, done, done
        self._t0 = time.perf_counter()
        if self._bar is not None:
            self._task = self._bar.add_task(
                f"stage {stage}{' ' + label if label else ''}",
                total=total,
                completed=done,
                eta="-:--:--",
                metrics="",
            )
            self._bar.refresh()

    def eta_s(self) -> float | None:
        n = self.done - self._done0
        if n <= 0:
            return None
        return (time.perf_counter() - self._t0) / n * max(0, self.total - self.done)

    def advance(self, row: dict, done: int) -> None:
        """One DAgger iteration or PPO update of the current stage is done; `done` counts the stage's."""
        self.done = min(done, self.total)
        eta = format_eta(self.eta_s())
        if self._bar is None:
            print(f"{format_row(row)}  {self.done}/{self.total} ETA {eta}", file=self.stream, flush=True)
        elif self._task is not None:
            self._bar.update(self._task, completed=self.done, eta=eta, metrics=_short(row), refresh=True)

    def stage_end(self) -> None:
        """Leave the stage's bar as one finished line (an early stop shows where it stopped)."""
        if self._bar is not None and self._task is not None:
            self._bar.stop_task(self._task)
            self._bar.refresh()
        self._task = None

    def close(self) -> None:
        if self._bar is not None:
            self.stage_end()
            self._bar.stop()
            self._bar = None


class ScalarLog:
    """TensorBoard scalars of the log rows (see `SCALAR_TAGS`), through torch.utils.tensorboard.

    `purge_step` (the first global update this process writes) makes TensorBoard drop the events an earlier
    process wrote at that step and later, such as those after the checkpoint a resumed run continues from,
    or those of a run started over in the same folder.
    """

    def __init__(self, log_dir: str | Path, purge_step: int | None = None, flush_secs: int = 60) -> None:
        # the package first: without it torch raises a plain ImportError, this names the module (and so the
        # train extra, onboard.extras) before any training starts
        import tensorboard  # noqa: F401
        from torch.utils.tensorboard import SummaryWriter

        self.log_dir = Path(log_dir)
        self.writer = SummaryWriter(str(self.log_dir), purge_step=purge_step, flush_secs=flush_secs)

    def log(self, row: dict) -> None:
        step = int(row["global_update"])
        for key, tag in SCALAR_TAGS.items():
            v = row.get(key)
            if isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v):
                self.writer.add_scalar(tag, float(v), step)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


__all__ = ["SCALAR_TAGS", "ScalarLog", "StageProgress", "format_eta", "format_row"]
