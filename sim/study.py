"""`meca study calibrate`: which target escape preset makes our MECA-NODRL score what the paper's scores.

The paper gives no numbers for its targets' escape dynamics (IV-A cites [27] for "a fixed Voronoi escape
strategy"), but it gives its baseline's results on eight tasks: Table I (N=6, K=2, L=2 at target max speeds
0.0, 0.4, 0.8, 1.2 m/s) and Table II (four other team sizes at 0.4 m/s). MECA-NODRL is scripted (assignment,
slots on the rho circle, ORCA), so its success rate depends on the task alone; the preset under which our
NODRL reproduces those eight numbers is the closest stand-in for the paper's targets.

The sweep evaluates `nodrl` (sim.evaluate, the paper criterion with neighbour pairs) on every task for every
preset of a grid, with the same start positions for every preset (common random numbers: differences between
presets are not sampling noise of the starts). Score: the RMS over the eight tasks of (ours - paper) in S%
points; presets whose RMS is within `tie_points` of the best are ranked by the RMS of their MEL differences
(steps), then by RMS. Static targets (speed 0) do not depend on the preset: that task runs once.

The choice. Every preset within `tie_points` of the best RMS is a tie (each S% has a standard error of up to
1.6 points at 1000 episodes, so RMS differences below a point do not separate presets). The paper's own
MECA-DRL-RG row is evidence about its targets too: it encircles 71.3% / 63.2% of them at 0.8 / 1.2 m/s, so
1 m/s robots can catch them. Each tied preset is therefore checked for that: the trainer's full-state expert
(`sim.evaluate` policy `expert`, ORCA horizon 0.1 s between robots, the DAgger stages' setting) is run at 0.8
and 1.2 m/s, and a preset is `feasible` when the expert reaches the paper's RG rate at both. The chosen preset
is the feasible tied preset with the lowest MEL RMS (the tie-break of the ranking); with none feasible, the
ranking's first. RG's numbers are not fitted: the expert only has to be able to reach them.

Results are kept per (task, preset) in the JSON file as they finish, so an interrupted sweep resumes where it
stopped; a file made with other episode counts or seeds is refused rather than mixed.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from onboard.targets import RULES, TargetDynamics
from sim.evaluate import evaluate

__all__ = [
    "PAPER_NODRL",
    "CalibrationTask",
    "Grid",
    "calibrate",
    "choose",
    "format_markdown",
    "rank",
]


@dataclass(frozen=True)
class CalibrationTask:
    """One of the paper's eight NODRL results: team size, target speed, S% and MEL [steps]."""

    table: str
    n_robots: int
    n_targets: int
    n_obstacles: int
    target_speed: float
    paper_success_pct: float
    paper_mel: float

    @property
    def key(self) -> str:
        return f"N{self.n_robots}K{self.n_targets}L{self.n_obstacles}@{self.target_speed:g}"


# Paper Tables I and II, row MECA-NODRL (S% / MEL).
PAPER_NODRL: tuple[CalibrationTask, ...] = (
    CalibrationTask("I", 6, 2, 2, 0.0, 87.5, 20.42),
    CalibrationTask("I", 6, 2, 2, 0.4, 30.4, 37.20),
    CalibrationTask("I", 6, 2, 2, 0.8, 16.0, 40.28),
    CalibrationTask("I", 6, 2, 2, 1.2, 14.2, 40.27),
    CalibrationTask("II", 6, 2, 4, 0.4, 29.6, 37.84),
    CalibrationTask("II", 6, 2, 6, 0.4, 27.1, 37.00),
    CalibrationTask("II", 8, 2, 2, 0.4, 36.3, 38.31),
    CalibrationTask("II", 9, 3, 2, 0.4, 24.6, 37.95),
)


@dataclass(frozen=True)
class Grid:
    """The presets of a sweep: every combination of rule, force, limit and sensing radius."""

    rules: tuple[str, ...] = ("vertex", "centroid")
    forces_mps2: tuple[float, ...] = (1.5, 2.0, 2.5, 3.0, 4.0)
    limits: tuple[str, ...] = ("norm", "axis")
    sensing_radii_m: tuple[float, ...] = (0.0, 0.5, 1.0)

    def presets(self) -> list[TargetDynamics]:
        return [
            TargetDynamics(rule, force, limit, sense)
            for rule, force, limit, sense in itertools.product(
                self.rules, self.forces_mps2, self.limits, self.sensing_radii_m
            )
        ]


def _result_entry(task: CalibrationTask, res) -> dict:
    return {
        "success_pct": 100.0 * res.success_rate,
        "success_strict_pct": 100.0 * res.success_rate_strict,
        "mel": None if math.isnan(res.mel) else res.mel,
        "mer": res.mer,
        "contact_pct": 100.0 * res.collision_rate,
        "episodes": res.episodes,
    }


def _load(path: Path, header: dict) -> dict:
    if not path.exists():
        return {"header": header, "results": {}}
    data = json.loads(path.read_text())
    if data.get("header") != header:
        raise ValueError(
            f"{path} holds a sweep with other settings ({data.get('header')}); "
            "use another --out folder or delete the file"
        )
    return data


def _save(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, path)  # atomic: a crash leaves the previous complete file


def _checkpoint(path: Path, data: dict, clock: str, t0: float, done: int) -> tuple[float, int]:
    """After one evaluation: add its time to data[clock], save the file, count it; returns (new t0, done)."""
    now = time.perf_counter()
    data[clock] = data.get(clock, 0.0) + (now - t0)
    _save(path, data)
    return time.perf_counter(), done + 1


def calibrate(
    out_dir: str | os.PathLike,
    grid: Grid | None = None,
    episodes: int = 1000,
    seeds: int = 1,
    tasks: Sequence[CalibrationTask] = PAPER_NODRL,
    on_progress: Callable[[int, int, str], None] | None = None,
) -> dict:
    """Run (or resume) the sweep; returns the JSON data (also written to out_dir/calibrate.json).

    on_progress(done, total, label) is called after each (task, preset) evaluation.
    """
    grid = grid or Grid()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "calibrate.json"
    presets = grid.presets()
    header = {"episodes": episodes, "seeds": seeds, "policy": "nodrl", "paper_pairs": "neighbour"}
    data = _load(path, header)
    results: dict = data["results"]
    jobs = []
    for task in tasks:
        for preset in presets if task.target_speed > 0 else presets[:1]:
            jobs.append((task, preset))
    done = sum(1 for t, p in jobs if p.name in results.get(t.key, {}))
    t0 = time.perf_counter()
    if on_progress:
        on_progress(done, len(jobs), "resumed" if done else "start")
    for task, preset in jobs:
        if preset.name in results.get(task.key, {}):
            continue
        res = evaluate(
            "nodrl",
            task.n_robots,
            task.n_targets,
            task.n_obstacles,
            task.target_speed,
            episodes,
            seeds,
            targets=preset,
        )
        results.setdefault(task.key, {})[preset.name] = _result_entry(task, res)
        t0, done = _checkpoint(path, data, "wall_s", t0, done)
        if on_progress:
            on_progress(done, len(jobs), f"{task.key} {preset.name}")
    data["ranking"] = rank(data, [p.name for p in presets], tasks)
    _save(path, data)
    return data


# Paper Table I, MECA-DRL-RG at 0.8 and 1.2 m/s (S%): what the feasibility check asks of the expert.
PAPER_RG_FAST = {0.8: 71.3, 1.2: 63.2}
EXPERT_ROBOT_HORIZON_S = 0.1


def choose(
    out_dir: str | os.PathLike,
    data: dict,
    episodes: int = 1000,
    tie_points: float = 1.0,
    on_progress: Callable[[int, int, str], None] | None = None,
) -> dict:
    """Check the tied presets' feasibility (module doc) and pick one; saves into out_dir/calibrate.json.

    Returns {"chosen", "tie_set", "feasible": {preset: bool}, "expert": {preset: {speed: S%}}}.
    """
    path = Path(out_dir) / "calibrate.json"
    ranking = data.get("ranking", [])
    if not ranking:
        raise ValueError("no complete preset to choose from")
    best = min(r["rms_pct"] for r in ranking)
    tie_set = [r["preset"] for r in ranking if r["rms_pct"] <= best + tie_points]  # MEL order
    expert: dict = data.setdefault("expert", {})
    jobs = [(p, v) for p in tie_set for v in PAPER_RG_FAST]
    done = sum(1 for p, v in jobs if f"{v:g}" in expert.get(p, {}))
    t0 = time.perf_counter()
    for preset, speed in jobs:
        if f"{speed:g}" in expert.get(preset, {}):
            continue
        res = evaluate(
            "expert",
            6,
            2,
            2,
            speed,
            episodes,
            1,
            expert_robot_horizon_s=EXPERT_ROBOT_HORIZON_S,
            targets=preset,
        )
        expert.setdefault(preset, {})[f"{speed:g}"] = 100.0 * res.success_rate
        t0, done = _checkpoint(path, data, "expert_wall_s", t0, done)
        if on_progress:
            on_progress(done, len(jobs), f"expert {preset} @{speed:g}")
    feasible = {p: all(expert[p][f"{v:g}"] >= need for v, need in PAPER_RG_FAST.items()) for p in tie_set}
    chosen = next((p for p in tie_set if feasible[p]), ranking[0]["preset"])
    data["choice"] = {"chosen": chosen, "tie_set": tie_set, "feasible": feasible, "tie_points": tie_points}
    _save(path, data)
    return data["choice"]


def _task_result(results: dict, task: CalibrationTask, preset: str) -> dict | None:
    per_task = results.get(task.key, {})
    if task.target_speed <= 0:  # static targets: one run serves every preset
        return next(iter(per_task.values()), None)
    return per_task.get(preset)


def rank(data: dict, presets: Sequence[str], tasks: Sequence[CalibrationTask] = PAPER_NODRL, tie_points=1.0):
    """Score every complete preset; best first. Each row: preset, rms_pct, mel_rms, per-task S% and MEL."""
    rows = []
    for name in presets:
        per = [_task_result(data["results"], t, name) for t in tasks]
        if any(r is None for r in per):
            continue
        diffs = [r["success_pct"] - t.paper_success_pct for r, t in zip(per, tasks, strict=True)]
        # A task with no successful episode has no MEL; it counts as T_max (50 steps), the longest it could be.
        mels = [r["mel"] if r["mel"] is not None else 50.0 for r in per]
        mel_diffs = [m - t.paper_mel for m, t in zip(mels, tasks, strict=True)]
        rows.append(
            {
                "preset": name,
                "rms_pct": math.sqrt(sum(d * d for d in diffs) / len(diffs)),
                "mel_rms": math.sqrt(sum(d * d for d in mel_diffs) / len(mel_diffs)),
                "success_pct": {t.key: r["success_pct"] for t, r in zip(tasks, per, strict=True)},
                "success_strict_pct": {
                    t.key: r["success_strict_pct"] for t, r in zip(tasks, per, strict=True)
                },
                "mel": {t.key: r["mel"] for t, r in zip(tasks, per, strict=True)},
            }
        )
    if not rows:
        return []
    best = min(r["rms_pct"] for r in rows)
    tied = sorted(
        (r for r in rows if r["rms_pct"] <= best + tie_points), key=lambda r: (r["mel_rms"], r["rms_pct"])
    )
    rest = sorted((r for r in rows if r["rms_pct"] > best + tie_points), key=lambda r: r["rms_pct"])
    return tied + rest


def format_markdown(data: dict, top: int = 8, tasks: Sequence[CalibrationTask] = PAPER_NODRL) -> str:
    """The ranking as a Markdown table: the paper's row, then the `top` presets."""
    ranking = data.get("ranking", [])
    head = "| preset | RMS S% | RMS MEL | " + " | ".join(t.key for t in tasks) + " |"
    lines = [head, "|" + "---|" * (3 + len(tasks))]
    lines.append("| paper MECA-NODRL | | | " + " | ".join(f"{t.paper_success_pct:.1f}" for t in tasks) + " |")
    for row in ranking[:top]:
        cells = " | ".join(f"{row['success_pct'][t.key]:.1f}" for t in tasks)
        lines.append(f"| `{row['preset']}` | {row['rms_pct']:.1f} | {row['mel_rms']:.1f} | {cells} |")
    choice = data.get("choice")
    if choice:
        lines += [
            "",
            "Tied presets (RMS within {:g} points of the best), by MEL RMS; the expert's S% at 0.8 / 1.2 m/s "
            "against the paper's MECA-DRL-RG 71.3 / 63.2:".format(choice["tie_points"]),
            "",
            "| preset | expert 0.8 | expert 1.2 | feasible |",
            "|---|---|---|---|",
        ]
        for p in choice["tie_set"]:
            e = data["expert"][p]
            mark = "**chosen**" if p == choice["chosen"] else ("yes" if choice["feasible"][p] else "no")
            lines.append(f"| `{p}` | {e['0.8']:.1f} | {e['1.2']:.1f} | {mark} |")
    return "\n".join(lines)


def plot(data: dict, path: str | os.PathLike, tasks: Sequence[CalibrationTask] = PAPER_NODRL) -> None:
    """Two panels: every preset's RMS (sorted, the chosen one in blue), and the S% per task of the chosen preset,
    the lowest-RMS one and the MEL tie-break's first, against the paper."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ranking = sorted(data.get("ranking", []), key=lambda r: r["rms_pct"])
    chosen = (data.get("choice") or {}).get("chosen")
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(13, 4.8), gridspec_kw={"width_ratios": [1.2, 1]})
    colours = ["tab:blue" if r["preset"] == chosen else "tab:gray" for r in ranking]
    ax0.bar(range(len(ranking)), [r["rms_pct"] for r in ranking], color=colours)
    ax0.set_xticks(range(len(ranking)), [r["preset"] for r in ranking], rotation=90, fontsize=6)
    ax0.set_ylabel("RMS of S% differences to the paper [points]")
    ax0.set_title("MECA-NODRL vs the paper's eight numbers, per escape preset (blue: chosen)")
    x = range(len(tasks))
    ax1.plot(x, [t.paper_success_pct for t in tasks], "k*-", label="paper MECA-NODRL", markersize=10)
    shown = []
    for name in (
        chosen,
        ranking[0]["preset"] if ranking else None,
        (data.get("ranking") or [{}])[0].get("preset"),
    ):
        if name and name not in shown:
            shown.append(name)
    by_name = {r["preset"]: r for r in ranking}
    for name in shown:
        label = name + (" (chosen)" if name == chosen else "")
        ax1.plot(x, [by_name[name]["success_pct"][t.key] for t in tasks], "o--", label=label)
    ax1.set_xticks(list(x), [t.key for t in tasks], rotation=30, fontsize=8)
    ax1.set_ylabel("S% (paper criterion, neighbour pairs)")
    ax1.set_ylim(0, 100)
    ax1.legend(fontsize=8)
    ax1.set_title("S% per task")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def parse_grid(rules: str, forces: str, limits: str, sensing: str) -> Grid:
    """A Grid from comma-separated CLI lists; ValueError in one line naming the bad item."""

    def items(text: str) -> list[str]:
        out = [x.strip() for x in text.split(",") if x.strip()]
        if not out:
            raise ValueError(f"empty list {text!r}")
        return out

    rule_list = items(rules)
    for r in rule_list:
        if r not in RULES:
            raise ValueError(f"unknown rule {r!r}; known: {', '.join(RULES)}")
    try:
        force_list = [float(x) for x in items(forces)]
        sense_list = [float(x) for x in items(sensing)]
    except ValueError:
        raise ValueError(
            f"forces and sensing radii must be numbers, got {forces!r} and {sensing!r}"
        ) from None
    grid = Grid(tuple(rule_list), tuple(force_list), tuple(items(limits)), tuple(sense_list))
    grid.presets()  # TargetDynamics raises on an unknown limit or an out-of-range value, naming it
    return grid
