"""What `meca hil` / `meca demo` print at the end (every contact kind named, each latency labelled by what it
measures, the hint when the plant fell behind real time) and `meca eval`'s progress without rich."""

from __future__ import annotations

import contextlib
import io
import sys

from sim.commands import _print_summary
from sim.hil import MissionResult, format_contacts, summarize

PLANT_CONTACTS = {
    "robot_robot": 0,
    "robot_obstacle": 0,
    "robot_target": 4,
    "robot_wall": 3,
    "target_target": 2,
    "target_obstacle": 0,
    "target_wall": 0,
}


def _mission(skipped: int = 0) -> MissionResult:
    return MissionResult(
        index=0,
        seed=0,
        state="SUCCEEDED",
        success_paper=True,
        success_strict=True,
        elapsed_s=12.0,
        contacts=dict(PLANT_CONTACTS),
        min_separation_m={"robot_robot": 0.01, "robot_obstacle": 0.02},
        latency_ms_p99=402.0,
        plant_mocap={"captured": 1000 - skipped, "skipped": skipped, "published": 1000 - skipped},
    )


def _printed(summary: dict, prog: str = "meca demo") -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        _print_summary(summary, prog=prog)
    return out.getvalue()


def test_the_contact_total_names_every_kind_it_counts():
    text = format_contacts(PLANT_CONTACTS)
    assert text.startswith("5 (")
    for kind in ("robot-robot 0", "robot-obstacle 0", "robot-wall 3", "target-target 2", "target-wall 0"):
        assert kind in text, text
    assert "robot-target 4 not counted" in text
    # the named counted kinds add up to the total
    counted = text.split("(", 1)[1].split(";")[0]
    assert sum(int(part.rsplit(" ", 1)[1]) for part in counted.split(",")) == 5


def test_the_summary_keeps_every_plant_contact_kind_and_its_total():
    s = summarize([_mission(), _mission()])
    assert s["contacts"]["target_target"] == 4 and s["contacts"]["robot_wall"] == 6
    assert s["contacts_total"] == 10
    assert s["collisions"] == 0


def test_the_printed_summary_labels_what_each_figure_measures():
    text = _printed(summarize([_mission()]))
    assert "plant: contacts 5 (robot-robot 0, robot-obstacle 0, robot-wall 3, target-target 2" in text
    assert "plant: command age on arrival (agent stamp -> plant received) p99 402.0 ms" in text
    assert "command latency" not in text  # no figure without saying whose
    assert "--time-scale" not in text  # the plant kept up


def test_the_summary_hints_at_time_scale_when_the_plant_fell_behind_real_time():
    s = summarize([_mission(skipped=5), _mission(skipped=80)])  # counts since the plant started
    assert s["plant_mocap"]["fell_behind"] and s["plant_mocap"]["skipped_fraction"] == 0.08
    text = _printed(s)
    assert "fell behind real time" in text and "80 of 1000 mocap captures (8.0%)" in text
    assert "`meca demo --time-scale 0.5`" in text
    assert "`meca hil --time-scale 0.5`" in _printed(s, prog="meca hil")
    assert not summarize([_mission(skipped=20)])["plant_mocap"]["fell_behind"]  # 2 %: start-up, noise


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_eval_at_a_terminal_without_rich_prints_plain_progress_lines(monkeypatch):
    import sim.evaluate
    from onboard.cli import main

    calls = []

    def fake_evaluate(policy, n_robots, n_targets, n_obstacles, speed, episodes, seeds, **kw):
        kw["on_progress"](episodes * seeds)
        calls.append(speed)
        return {"speed": speed}

    monkeypatch.setattr(sim.evaluate, "evaluate", fake_evaluate)
    monkeypatch.setattr(sim.evaluate, "results_json", lambda results: {"speeds": len(results)})
    for name in ("rich", "rich.progress"):
        monkeypatch.setitem(sys.modules, name, None)  # `import rich.progress` raises ImportError
    err, out = _Terminal(), io.StringIO()
    monkeypatch.setattr(sys, "stderr", err)
    with contextlib.redirect_stdout(out):
        rc = main(
            ["eval", "--policy", "nodrl", "--speeds", "0,0.4", "--episodes", "3", "--seeds", "2", "--json"]
        )
    assert rc == 0 and calls == [0.0, 0.4]
    assert "speed 0.00: 6/12 episodes" in err.getvalue() and "speed 0.40: 12/12 episodes" in err.getvalue()
    assert out.getvalue().strip() == '{"speeds": 2}'
