"""`meca study calibrate`: the score, the ranking, resuming, and refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim.study import PAPER_NODRL, CalibrationTask, Grid, calibrate, format_markdown, parse_grid, rank

REPO = Path(__file__).resolve().parents[2]
# Two cheap tasks: static targets (one run for every preset) and one moving task.
TASKS = (
    CalibrationTask("I", 6, 2, 2, 0.0, 87.5, 20.42),
    CalibrationTask("I", 6, 2, 2, 0.8, 16.0, 40.28),
)


def test_the_paper_numbers_are_tables_one_and_two():
    assert [t.paper_success_pct for t in PAPER_NODRL] == [87.5, 30.4, 16.0, 14.2, 29.6, 27.1, 36.3, 24.6]
    assert {t.key for t in PAPER_NODRL if t.table == "II"} == {
        "N6K2L4@0.4",
        "N6K2L6@0.4",
        "N8K2L2@0.4",
        "N9K3L2@0.4",
    }


@pytest.mark.slow
def test_a_sweep_ranks_presets_by_rms_and_resumes_without_rerunning(tmp_path):
    grid = Grid(("vertex",), (1.5, 5.0), ("norm",), (0.0,))
    calls = []
    data = calibrate(
        tmp_path, grid, episodes=40, tasks=TASKS, on_progress=lambda d, t, s: calls.append((d, t))
    )
    assert calls[-1] == (3, 3)  # the static task once, the moving one per preset
    ranking = data["ranking"]
    assert [r["preset"] for r in ranking] and len(ranking) == 2
    for row in ranking:
        diffs = [row["success_pct"][t.key] - t.paper_success_pct for t in TASKS]
        assert row["rms_pct"] == pytest.approx((sum(d * d for d in diffs) / 2) ** 0.5)
    assert ranking[0]["rms_pct"] <= ranking[1]["rms_pct"] + 1.0  # best first (within the MEL tie band)
    saved = json.loads((tmp_path / "calibrate.json").read_text())
    assert saved["results"]["N6K2L2@0"] and len(saved["results"]["N6K2L2@0.8"]) == 2
    again = []
    calibrate(tmp_path, grid, episodes=40, tasks=TASKS, on_progress=lambda d, t, s: again.append((d, t)))
    assert again == [(3, 3)]  # everything was there: no evaluation ran
    assert "| `" in format_markdown(data, tasks=TASKS)


def test_a_sweep_with_other_settings_is_not_mixed_into_an_existing_file(tmp_path):
    grid = Grid(("vertex",), (2.0,), ("axis",), (0.0,))
    calibrate(tmp_path, grid, episodes=20, tasks=TASKS[:1])
    with pytest.raises(ValueError, match="other settings"):
        calibrate(tmp_path, grid, episodes=30, tasks=TASKS[:1])


def test_presets_within_the_tie_band_are_ordered_by_mel():
    def entry(s, mel):
        return {"success_pct": s, "success_strict_pct": 0.0, "mel": mel}

    data = {
        "results": {
            "N6K2L2@0": {"a": entry(87.5, 20.0)},
            "N6K2L2@0.8": {"a": entry(16.0, 10.0), "b": entry(16.5, 40.0), "c": entry(40.0, 40.0)},
        }
    }
    ranked = [r["preset"] for r in rank(data, ["a", "b", "c"], TASKS, tie_points=1.0)]
    assert ranked == ["b", "a", "c"]


@pytest.mark.parametrize(
    ("args", "names"),
    [
        (("--rules", "warp"), "warp"),
        (("--forces", "2,99"), "escape force"),
        (("--limits", "box"), "box"),
        (("--sensing", "x"), "numbers"),
    ],
)
@pytest.mark.slow
def test_the_cli_refuses_a_bad_grid_in_one_line_with_exit_2(tmp_path, args, names):
    out = subprocess.run(
        [sys.executable, "-m", "onboard", "study", "calibrate", "--out", str(tmp_path), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert len(out.stderr.strip().splitlines()) == 1 and names in out.stderr


def test_parse_grid_builds_every_combination():
    grid = parse_grid("vertex,centroid", "2,3", "axis", "0,0.5")
    assert len(grid.presets()) == 8


@pytest.mark.slow
def test_the_choice_is_the_feasible_tied_preset_with_the_lowest_mel(tmp_path):
    from sim.study import PAPER_RG_FAST, choose

    # Slow targets (top speed 0.4 m/s) can be caught at any cap, fast ones (2 m/s) hardly at 1.2.
    grid = Grid(("vertex",), (1.0, 5.0), ("norm",), (0.0,))
    data = calibrate(tmp_path, grid, episodes=30, tasks=TASKS)
    choice = choose(tmp_path, data, episodes=40, tie_points=100.0)  # everything tied
    assert set(choice["tie_set"]) == {"vertex-f1-norm", "vertex-f5-norm"}
    expert = json.loads((tmp_path / "calibrate.json").read_text())["expert"]
    for preset, ok in choice["feasible"].items():
        assert ok == all(expert[preset][f"{v:g}"] >= need for v, need in PAPER_RG_FAST.items())
    assert expert["vertex-f1-norm"]["1.2"] > expert["vertex-f5-norm"]["1.2"]
    feasible = [p for p in choice["tie_set"] if choice["feasible"][p]]
    assert choice["chosen"] == (feasible[0] if feasible else data["ranking"][0]["preset"])
    assert "feasible" in format_markdown(data, tasks=TASKS)
