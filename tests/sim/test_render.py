"""`meca sim render`'s figure: a legend, the review plot's colours, a title that fits, the path it wrote."""

from __future__ import annotations

import contextlib
import io

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402

from onboard import colours, spec  # noqa: E402
from sim.render import episode_figure  # noqa: E402

LONG_ONNX = (
    "/home/lab/experiments/2026-12-17/very/deep/folder/of/checkpoints/meca_rg_stage4_final_export.onnx"
)


def _episode(n_robots: int = 6, n_targets: int = 2, steps: int = 20):
    rng = np.random.default_rng(0)
    robots = np.cumsum(rng.normal(0, 0.02, (steps, n_robots, 2)), axis=0)
    targets = np.cumsum(rng.normal(0, 0.02, (steps, n_targets, 2)), axis=0)
    obstacles = np.array([[0.5, 0.5], [-0.5, -0.5]])
    groups = np.arange(n_robots) % n_targets
    return robots, targets, obstacles, groups, {"success": True}


@pytest.fixture
def figure():
    fig = episode_figure(plt, *_episode(), LONG_ONNX, 0.4, 3)
    yield fig
    plt.close(fig)


def test_the_figure_has_a_legend_naming_groups_targets_rho_and_obstacles(figure):
    legend = figure.axes[0].get_legend()
    assert legend is not None
    labels = [t.get_text() for t in legend.get_texts()]
    assert "group of target 0" in labels and "group of target 1" in labels
    assert any(lb.startswith("rho = ") for lb in labels) and "obstacle" in labels
    assert any("target paths" in lb for lb in labels)


def test_the_title_names_the_model_file_and_fits_inside_the_figure(figure):
    title = figure.axes[0].title
    text = title.get_text()
    assert "meca_rg_stage4_final_export.onnx" in text and "/home/lab" not in text
    figure.canvas.draw()
    box = title.get_window_extent(figure.canvas.get_renderer())
    fig_box = figure.bbox
    assert box.x0 >= fig_box.x0 and box.x1 <= fig_box.x1 and box.y1 <= fig_box.y1, (box, fig_box)


def test_robots_are_drawn_in_the_shared_group_colours(figure):
    robots, targets, _, groups, _ = _episode()
    faces = {}
    for p in figure.axes[0].patches:
        if getattr(p, "radius", None) == spec.ROBOT_RADIUS_M and p.get_fill():
            faces[tuple(np.round(p.center, 6))] = to_rgba(p.get_facecolor())
    for i, end in enumerate(robots[-1]):
        assert faces[tuple(np.round(end, 6))] == to_rgba(colours.group_colour(int(groups[i]))), i
    for end in targets[-1]:
        assert faces[tuple(np.round(end, 6))] == to_rgba(colours.TARGET)


def test_render_and_review_share_one_colour_table():
    from ground.flightlog import plots

    assert [plots._colour(k) for k in range(-1, 9)] == [colours.group_colour(k) for k in range(-1, 9)]


def test_meca_sim_render_writes_where_it_says(tmp_path, monkeypatch):
    import sim.render
    from onboard.cli import main

    monkeypatch.setattr(sim.render, "run_episode", lambda *a: _episode())
    out = io.StringIO()
    target = tmp_path / "renders" / "ep.png"
    with contextlib.redirect_stdout(out):
        assert main(["sim", "render", "--speed", "0.4", "-o", str(target)]) == 0
    assert target.is_file() and target.stat().st_size > 10_000
    assert out.getvalue().startswith(f"wrote {target.resolve()} (nodrl, speed 0.4 m/s, seed 0: success)")
