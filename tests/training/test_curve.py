"""The training curve's stage labels: one per speed change, never overlapping."""

from __future__ import annotations

import csv

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from training.curve import curve_figure, plot_curve  # noqa: E402


def _rows(stages: list[tuple[float, int]]) -> list[dict]:
    """log.csv rows: (target speed, updates) per stage."""
    rows, u = [], 0
    for stage, (speed, n) in enumerate(stages):
        for _ in range(n):
            rows.append(
                {
                    "stage": str(stage),
                    "target_speed": str(speed),
                    "global_update": str(u),
                    "success_rate": "0.5",
                    "greedy_success": "0.6" if u % 5 == 0 else "",
                }
            )
            u += 1
    return rows


def _labels(fig) -> list:
    return [t for t in fig.axes[0].texts if t.get_text().startswith("v=")]


def test_consecutive_stages_at_one_speed_get_one_label():
    fig = curve_figure(_rows([(0.0, 10), (0.4, 3), (0.4, 3), (0.4, 20), (0.8, 10)]))
    try:
        assert [t.get_text() for t in _labels(fig)] == ["v=0.0", "v=0.4", "v=0.8"]
    finally:
        plt.close(fig)


def test_labels_of_short_stages_do_not_overlap():
    # stages one update long at changing speeds: the labels would sit on top of each other in one row
    fig = curve_figure(_rows([(0.0, 1), (0.4, 1), (0.8, 1), (1.2, 1), (0.4, 40)]))
    try:
        renderer = fig.canvas.get_renderer()
        boxes = [t.get_window_extent(renderer) for t in _labels(fig)]
        assert len(boxes) == 5
        for i, a in enumerate(boxes):
            for b in boxes[i + 1 :]:
                assert not a.overlaps(b), (a, b)
    finally:
        plt.close(fig)


def test_plot_curve_writes_a_png(tmp_path):
    rows = _rows([(0.0, 5), (0.4, 5)])
    log = tmp_path / "log.csv"
    with log.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    assert plot_curve(log, tmp_path / "curve.png") and (tmp_path / "curve.png").stat().st_size > 5_000
    assert not plot_curve(tmp_path / "missing.csv", tmp_path / "none.png")
