"""The review's figures explain themselves: robot ids on the final discs, a legend, a key to the success line
and the shaded bands; on a recorded `meca demo` flight (tests/data)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pytest  # noqa: E402

from ground.flightlog import plots  # noqa: E402
from ground.flightlog.review import review  # noqa: E402

LOG = Path(__file__).resolve().parents[1] / "data" / "flight-demo-v1.mcap"


@pytest.fixture(scope="module")
def reviewed():
    return review(LOG)


def test_the_final_robot_discs_carry_their_ids(reviewed):
    fig = plots._trajectory_figure(plt, reviewed)
    try:
        ax = fig.axes[0]
        ids = reviewed.setup.robot_ids
        bold = [t.get_text() for t in ax.texts if t.get_fontweight() == "bold"]
        assert sorted(bold) == sorted(ids)
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert any(lb.startswith("robot at ") for lb in labels) and "robot start" in labels
    finally:
        plt.close(fig)


def test_the_time_series_key_explains_the_success_line_and_the_shaded_bands(reviewed):
    fig = plots._timeseries_figure(plt, reviewed)
    try:
        assert fig.legends, "no key"
        labels = [t.get_text() for t in fig.legends[0].get_texts()]
        assert "mission start" in labels and "mission end" in labels
        assert any(lb.startswith("success: ") for lb in labels), labels
        assert any(lb.startswith("shaded: ") for lb in labels), labels
        # the key lies inside the figure, below the last panel
        fig.canvas.draw()
        key = fig.legends[0].get_window_extent(fig.canvas.get_renderer())
        last = fig.axes[-1].get_window_extent(fig.canvas.get_renderer())
        assert key.y0 >= fig.bbox.y0 and key.y1 <= last.y0, (key, last)
    finally:
        plt.close(fig)
