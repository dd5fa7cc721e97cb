"""Training-curve PNG (greedy success vs. updates, like the paper's Fig. 3) from a run's log.csv."""

from __future__ import annotations

import csv
from pathlib import Path

LABEL_ROWS = 3  # rows of speed labels above the plot; a label that would touch its left neighbour goes up
LABEL_PAD_PX = 4  # the least horizontal room between two labels of one row [pixels]


def stage_spans(rows: list[dict]) -> list[tuple[int, int, float]]:
    """(first update, last update, target speed) of each curriculum stage, in stage order."""
    spans: dict[int, list] = {}
    for r in rows:
        u = int(r["global_update"])
        s = spans.setdefault(int(r["stage"]), [u, u, float(r["target_speed"])])
        s[0], s[1] = min(s[0], u), max(s[1], u)
    return [tuple(spans[k]) for k in sorted(spans)]


def speed_labels(spans: list[tuple[int, int, float]]) -> list[tuple[int, str]]:
    """(update, "v=0.4") where the target speed changes: a stage that keeps the previous stage's speed gets
    its band but no second label."""
    out: list[tuple[int, str]] = []
    previous = None
    for first, _, speed in spans:
        if speed != previous:
            out.append((first, f"v={speed:.1f}"))
        previous = speed
    return out


def curve_figure(rows: list[dict]):
    """The figure of a log.csv's rows (csv.DictReader dicts): greedy and rollout success per update, one
    grey band per curriculum stage, the target speed labelled above the plot where it changes; labels too
    close to fit side by side go to a higher row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    upd = [int(r["global_update"]) for r in rows]
    roll = [float(r["success_rate"] or 0) * 100 for r in rows]
    g = [(int(r["global_update"]), float(r["greedy_success"]) * 100) for r in rows if r.get("greedy_success")]
    fig, ax = plt.subplots(figsize=(8, 4.4), dpi=110)
    ax.plot(upd, roll, lw=0.8, alpha=0.6, label="rollout success (sampled actions)")
    if g:
        ax.plot(*zip(*g, strict=True), "o-", ms=3, label="greedy success (on the stage's speed mix)")
    spans = stage_spans(rows)
    for i, (first, last, _) in enumerate(spans):
        ax.axvspan(first, last + 1, color="grey", alpha=0.08 * (1 + i % 2), lw=0)
    ax.set_xlabel("update (DAgger iterations and PPO updates)")
    ax.set_ylabel("success rate [%] (paper criterion)")
    ax.set_ylim(0, 105)
    ax.set_xlim(min(upd), max(upd) + 1)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - 0.04 * LABEL_ROWS))  # room for the label rows
    renderer = fig.canvas.get_renderer()
    right_px = [-float("inf")] * LABEL_ROWS  # right edge of the last label of each row
    rows_used = 1
    for first, text in speed_labels(spans):
        for row in range(LABEL_ROWS):
            label = ax.annotate(
                text,
                (first, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(1, 2 + 11 * row),
                textcoords="offset points",
                fontsize=8,
                va="bottom",
            )
            box = label.get_window_extent(renderer)
            if box.x0 >= right_px[row] + LABEL_PAD_PX or row == LABEL_ROWS - 1:
                right_px[row] = box.x1
                rows_used = max(rows_used, row + 1)
                break
            label.remove()
    # only the rows in use keep their room (the horizontal layout, hence the labels' spacing, stays)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - 0.04 * rows_used))
    return fig


def plot_curve(log_csv: Path, out_png: Path) -> bool:
    """Write `curve_figure` of a log.csv to out_png; False (nothing written) if there is no data."""
    if not Path(log_csv).exists():
        return False
    with Path(log_csv).open() as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        return False
    fig = curve_figure(rows)
    import matplotlib.pyplot as plt

    fig.savefig(out_png)
    plt.close(fig)
    return True
