"""`meca study table1 | table2`: every method of the paper's comparison on Table I's / Table II's tasks.

Methods: MECA-NODRL (scripted, sim.baseline), MECA-DRL-CommC and -CommD (three-file comm exports, run step by
step by sim.comm_policy.CommModel), -HRG and -GAT (training/study/ configs), and MECA-DRL-RG, the fleet model
(deploy/models/meca_rg.onnx). The four study methods' exports are looked up as MODELS/study_<arch>/model.onnx;
a method whose file is missing gets a "not trained" row.

Every method runs on the fleet model's task (deploy/train/meca_rg.yaml): the calibrated targets, the paper's
success test with neighbour pairs, episodes ending on that test, greedy actions. Seed k is the start
positions `meca eval` uses for its seed k (VecEnv seed 10000 + k), so every method sees the same episodes and
a cell matches `meca eval --seeds 1` of the same method and task.

Cells (method x task x seed) are cached as JSON files in a cache folder as they finish; a rerun reads a cell
whose settings (episodes, task, model sha256) match and runs only the others. The per-seed results are
pooled into each method x task row exactly: S% and contact rate as means over seeds (same episode count), MER
as the mean episode reward, MEL weighted by each seed's successful episodes.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

TARGETS = "calibrated"
PAPER_PAIRS = "neighbour"
CRITERION = "paper"


@dataclass(frozen=True)
class Task:
    n_robots: int
    n_targets: int
    n_obstacles: int
    target_speed: float

    @property
    def key(self) -> str:  # the key sim.study.CalibrationTask uses
        return f"N{self.n_robots}K{self.n_targets}L{self.n_obstacles}@{self.target_speed:g}"


TABLES: dict[str, tuple[Task, ...]] = {
    "table1": tuple(Task(6, 2, 2, v) for v in (0.0, 0.4, 0.8, 1.2)),
    "table2": (Task(6, 2, 4, 0.4), Task(6, 2, 6, 0.4), Task(8, 2, 2, 0.4), Task(9, 3, 2, 0.4)),
}

# (label, arch): the rows in the paper's order, the two ablations (paper Fig. 3 only) before RG.
METHODS: tuple[tuple[str, str], ...] = (
    ("MECA-NODRL", "nodrl"),
    ("MECA-DRL-CommC", "commc"),
    ("MECA-DRL-CommD", "commd"),
    ("MECA-DRL-HRG", "hrg"),
    ("MECA-DRL-GAT", "gat"),
    ("MECA-DRL-RG", "rg"),
)


def _cells(text: str) -> list[tuple[float, float, float | None]]:
    out = []
    for cell in text.split():
        s, mer, mel = cell.split("/")
        out.append((float(s), float(mer), None if mel == "-" else float(mel)))
    return out


# Paper Tables I and II as printed: S% / MER / MEL per task ("-": no successful episode). HRG and GAT appear
# in the paper's Fig. 3 only. The NODRL S% and MEL are those sim.study.PAPER_NODRL calibrates to.
_T1 = tuple(t.key for t in TABLES["table1"])
_T2 = tuple(t.key for t in TABLES["table2"])
PAPER: dict[str, dict[str, tuple[float, float, float | None]]] = {
    "nodrl": dict(
        zip(
            _T1 + _T2,
            _cells(
                "87.5/-9.76/20.42 30.4/-20.77/37.20 16.0/-29.06/40.28 14.2/-31.21/40.27 "
                "29.6/-21.70/37.84 27.1/-22.75/37.00 36.3/-20.96/38.31 24.6/-24.60/37.95"
            ),
            strict=True,
        )
    ),
    "commc": dict(
        zip(
            _T1 + _T2,
            _cells(
                "99.3/-8.22/16.85 96.8/-11.31/23.18 19.1/-24.26/38.25 0.4/-31.78/40.62 "
                "93.4/-12.24/25.07 89.0/-13.14/26.38 32.0/-16.93/27.64 1.5/-38.91/34.28"
            ),
            strict=True,
        )
    ),
    "commd": dict(
        zip(
            _T1 + _T2,
            _cells(
                "89.2/-11.62/24.06 72.7/-17.53/31.23 0.1/-36.08/37.00 0.0/-46.37/- "
                "61.6/-19.38/32.46 54.8/-20.52/32.45 17.3/-20.58/35.37 0.4/-30.45/39.93"
            ),
            strict=True,
        )
    ),
    "rg": dict(
        zip(
            _T1 + _T2,
            _cells(
                "99.8/-7.60/16.09 99.1/-10.37/21.22 71.3/-19.10/33.98 63.2/-21.57/35.02 "
                "97.0/-10.92/22.28 93.9/-11.44/22.89 84.1/-11.56/26.47 74.4/-15.01/27.46"
            ),
            strict=True,
        )
    ),
}

DEFAULT_MODELS = "training/models"
DEFAULT_RG = "deploy/models/meca_rg.onnx"


def model_path(arch: str, models_dir: str | os.PathLike, rg_model: str | os.PathLike) -> Path | None:
    """The ONNX file a method is evaluated from; None for the scripted NODRL."""
    if arch == "nodrl":
        return None
    if arch == "rg":
        return Path(rg_model)
    return Path(models_dir) / f"study_{arch}" / "model.onnx"


def evaluate_seed(policy_spec: str, task: Task, episodes: int, seed: int) -> dict:
    """Seed `seed` of `sim.evaluate.evaluate` on `task` (env seed 10000 + seed, the first episode of each env
    slot), as a dict of sums so that seeds pool exactly."""
    from sim.evaluate import evaluate

    r = evaluate(
        policy_spec,
        task.n_robots,
        task.n_targets,
        task.n_obstacles,
        task.target_speed,
        episodes,
        seeds=1,
        targets=TARGETS,
        paper_pairs=PAPER_PAIRS,
        criterion=CRITERION,
        first_seed=seed,
    )
    successes = round(r.success_rate * r.episodes)
    return {
        "episodes": r.episodes,
        "successes": successes,
        "successes_strict": round(r.success_rate_strict * r.episodes),
        "contacts": round(r.collision_rate * r.episodes),
        "return_sum": r.mer * r.episodes,
        "success_length_sum": r.mel * successes if successes else 0.0,
    }


def pool(cells: list[dict]) -> dict:
    """One method x task row from its seeds' cells: S% paper / strict, MER, MEL (None: no success), contact%."""
    n = sum(c["episodes"] for c in cells)
    succ = sum(c["successes"] for c in cells)
    return {
        "episodes": n,
        "seeds": len(cells),
        "success_pct": 100.0 * succ / n,
        "success_strict_pct": 100.0 * sum(c["successes_strict"] for c in cells) / n,
        "mer": sum(c["return_sum"] for c in cells) / n,
        "mel": sum(c["success_length_sum"] for c in cells) / succ if succ else None,
        "contact_pct": 100.0 * sum(c["contacts"] for c in cells) / n,
    }


def _cell_header(arch: str, sha: str | None, task: Task, episodes: int, seed: int) -> dict:
    return {
        "method": arch,
        "model_sha256": sha,
        "task": task.key,
        "episodes": episodes,
        "seed": seed,
        "targets": TARGETS,
        "paper_pairs": PAPER_PAIRS,
        "criterion": CRITERION,
    }


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
    os.replace(tmp, path)  # atomic: an interrupted run leaves no half-written cell


def run_table(
    table: str,
    cache_dir: str | os.PathLike,
    episodes: int = 500,
    seeds: int = 5,
    models_dir: str | os.PathLike = DEFAULT_MODELS,
    rg_model: str | os.PathLike = DEFAULT_RG,
    force: bool = False,
    on_progress: Callable[[int, int, str], None] | None = None,
) -> dict:
    """Evaluate (or read from the cache) every method on every task of `table`; returns the table's data.

    on_progress(done, total, label) is called once at the start and after each cell.
    """
    from onboard.model import file_sha256
    from sim.evaluate import model_preset_warning

    tasks = TABLES[table]
    cache = Path(cache_dir)
    methods = []
    for label, arch in METHODS:
        path = model_path(arch, models_dir, rg_model)
        entry = {"method": label, "arch": arch, "model": None if path is None else str(path)}
        if path is not None and not path.is_file():
            entry["status"] = "not trained"
        else:
            entry["status"] = "evaluated"
            entry["sha256"] = None if path is None else file_sha256(path)
            try:  # loads the model: a file the runner refuses stops here, named
                warning = None if path is None else model_preset_warning(str(path), TARGETS)
            except Exception as exc:
                where = "" if str(path) in str(exc) else f"{path}: "
                raise ValueError(f"{label}: {where}{exc}") from exc
            if warning:
                entry["warning"] = warning
        methods.append(entry)
    jobs = [(m, t, s) for m in methods if m["status"] == "evaluated" for t in tasks for s in range(seeds)]

    def cell_path(m: dict, task: Task, seed: int) -> Path:
        return cache / m["arch"] / f"{task.key}-e{episodes}-seed{seed}.json"

    def cached(m: dict, task: Task, seed: int) -> dict | None:
        p = cell_path(m, task, seed)
        if force or not p.is_file():
            return None
        data = json.loads(p.read_text())
        if data.get("header") != _cell_header(m["arch"], m["sha256"], task, episodes, seed):
            return None  # another model file or settings: run it again
        return data["result"]

    cells: dict[tuple[str, str, int], dict] = {}
    for m, t, s in jobs:
        hit = cached(m, t, s)
        if hit is not None:
            cells[(m["arch"], t.key, s)] = hit
    done = len(cells)
    reused = done
    if on_progress:
        on_progress(done, len(jobs), "resumed" if done else "start")
    for m, t, s in jobs:
        if (m["arch"], t.key, s) in cells:
            continue
        spec = m["arch"] if m["model"] is None else m["model"]
        try:
            result = evaluate_seed(spec, t, episodes, s)
        except Exception as exc:  # a model file the runner refuses: one line naming it
            raise ValueError(f"{m['method']} ({spec}) on {t.key}: {exc}") from exc
        _write_json(
            cell_path(m, t, s),
            {"header": _cell_header(m["arch"], m["sha256"], t, episodes, s), "result": result},
        )
        cells[(m["arch"], t.key, s)] = result
        done += 1
        if on_progress:
            on_progress(done, len(jobs), f"{m['method']} {t.key} seed {s}")
    rows = []
    for m in methods:
        for t in tasks:
            paper = PAPER.get(m["arch"], {}).get(t.key)
            row = {"method": m["method"], "arch": m["arch"], "task": t.key, "status": m["status"]}
            row["paper"] = (
                None if paper is None else dict(zip(("success_pct", "mer", "mel"), paper, strict=True))
            )
            if m["status"] == "evaluated":
                row["ours"] = pool([cells[(m["arch"], t.key, s)] for s in range(seeds)])
                row["diff"] = _diff(row["ours"], row["paper"])
            rows.append(row)
    return {
        "table": table,
        "episodes": episodes,
        "seeds": seeds,
        "targets": TARGETS,
        "paper_pairs": PAPER_PAIRS,
        "criterion": CRITERION,
        "cells_reused": reused,
        "cells_run": len(jobs) - reused,
        "methods": methods,
        "rows": rows,
    }


def _diff(ours: dict, paper: dict | None) -> dict | None:
    if paper is None:
        return None
    out = {}
    for k in ("success_pct", "mer", "mel"):
        a, b = ours[k], paper[k]
        out[k] = None if a is None or b is None else a - b
    return out


def _f(x: float | None, fmt: str, signed: bool = False) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return format(x, ("+" if signed else "") + fmt)


def format_markdown(data: dict) -> str:
    """The table as Markdown: per method and task ours, the paper's, and ours - paper."""
    title = {
        "table1": "Table I (N6K2L2 at the paper's target speeds)",
        "table2": "Table II (teams at 0.4 m/s)",
    }
    lines = [
        f"# Study: paper {title[data['table']]}",
        "",
        f"`meca study {data['table']}`: {data['episodes']} episodes x {data['seeds']} "
        f"seed{'s' if data['seeds'] > 1 else ''} per method and task "
        f"(the same start positions for every method), targets `{data['targets']}`, paper success test with "
        f"{data['paper_pairs']} pairs, greedy actions. S% paper / strict, MER (mean episode reward), MEL "
        "(mean length of successful episodes, steps); paper: the paper's Table "
        f"{'I' if data['table'] == 'table1' else 'II'} (S% / MER / MEL); diff: ours - paper.",
        "",
        "| method | task | S% paper | S% strict | MER | MEL | contact% | paper S% / MER / MEL | diff S% / MER / MEL |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in data["rows"]:
        p = r["paper"]
        paper = (
            "not in the paper"
            if p is None
            else (f"{p['success_pct']:.1f} / {p['mer']:.2f} / {_f(p['mel'], '.2f')}")
        )
        if r["status"] != "evaluated":
            lines.append(f"| {r['method']} | {r['task']} | not trained | | | | | {paper} | |")
            continue
        o, d = r["ours"], r["diff"]
        diff = (
            ""
            if d is None
            else (
                f"{_f(d['success_pct'], '.1f', True)} / {_f(d['mer'], '.2f', True)} / {_f(d['mel'], '.2f', True)}"
            )
        )
        lines.append(
            f"| {r['method']} | {r['task']} | {o['success_pct']:.1f} | {o['success_strict_pct']:.1f} | "
            f"{o['mer']:.2f} | {_f(o['mel'], '.2f')} | {o['contact_pct']:.1f} | {paper} | {diff} |"
        )
    notes = [m for m in data["methods"] if m["status"] != "evaluated" or m.get("warning")]
    if notes:
        lines.append("")
    for m in notes:
        if m["status"] != "evaluated":
            lines.append(f"- {m['method']}: not trained (no `{m['model']}`).")
        else:
            lines.append(f"- {m['method']}: {m['warning']}.")
    return "\n".join(lines)


def write_outputs(data: dict, out_dir: str | os.PathLike) -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / f"{data['table']}.md", out / f"{data['table']}.json"
    md.write_text(format_markdown(data) + "\n")
    _write_json(js, data)
    return md, js
