"""`meca study table1 | table2 | fig3`: the tables as a real process (a comm model run through CommModel, missing
models as "not trained", the cache), the per-seed cells against `meca eval`, and Fig. 3 from synthetic logs."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sim.study import PAPER_NODRL
from sim.study_tables import METHODS, PAPER, TABLES, Task, evaluate_seed, pool

REPO = Path(__file__).resolve().parents[2]
MECA = [sys.executable, "-m", "onboard.cli"]


def meca(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*MECA, *args], cwd=REPO, capture_output=True, text=True, timeout=300)


def export_tiny_commc(models: Path) -> Path:
    """An untrained CommC actor (width 16) exported as models/study_commc/model.onnx (+ .round / .head)."""
    import torch

    from training.checkpoint import save_checkpoint
    from training.export import export_checkpoint
    from training.networks import Actor, ActorConfig

    torch.manual_seed(0)
    actor = Actor(ActorConfig(hidden=16, arch="commc")).eval()
    work = models / "work"
    ckpt = save_checkpoint(
        work / "ckpt.pt",
        actor=actor.state_dict(),
        actor_config=actor.config.to_dict(),
        train_config={"n_robots": 6, "targets": "calibrated"},
        pads={"robots": 5, "targets": 2, "obstacles": 2},
    )
    out = models / "study_commc" / "model.onnx"
    out.parent.mkdir(parents=True)
    export_checkpoint(ckpt, out, manifest=work / "manifest.yaml", name="study_commc")
    return out


def test_the_paper_numbers_are_the_tables_and_nodrl_matches_the_calibration():
    keys = [t.key for t in TABLES["table1"] + TABLES["table2"]]
    assert keys == [t.key for t in PAPER_NODRL]
    for t in PAPER_NODRL:
        s, _mer, mel = PAPER["nodrl"][t.key]
        assert (s, mel) == (t.paper_success_pct, t.paper_mel)
    assert PAPER["rg"]["N6K2L2@0.8"] == (71.3, -19.10, 33.98)
    assert PAPER["commd"]["N6K2L2@1.2"] == (0.0, -46.37, None)
    assert PAPER["commc"]["N9K3L2@0.4"] == (1.5, -38.91, 34.28)
    assert {a for _, a in METHODS} == {"nodrl", "commc", "commd", "hrg", "gat", "rg"}


def test_pooled_seed_cells_are_what_meca_eval_reports():
    from sim.evaluate import evaluate

    task = Task(6, 2, 2, 0.4)
    cells = [evaluate_seed("nodrl", task, 12, s) for s in range(2)]
    got = pool(cells)
    want = evaluate("nodrl", 6, 2, 2, 0.4, 12, 2, targets="calibrated", paper_pairs="neighbour")
    assert got["episodes"] == want.episodes == 24
    assert got["success_pct"] == pytest.approx(100 * want.success_rate)
    assert got["success_strict_pct"] == pytest.approx(100 * want.success_rate_strict)
    assert got["mer"] == pytest.approx(want.mer)
    assert got["contact_pct"] == pytest.approx(100 * want.collision_rate)
    if want.success_rate > 0:
        assert got["mel"] == pytest.approx(want.mel)
    assert cells[0] != cells[1]  # the seeds are different start positions


def test_table1_as_a_process_evaluates_what_exists_marks_the_rest_and_resumes(tmp_path):
    models, out, cache = tmp_path / "models", tmp_path / "out", tmp_path / "cache"
    export_tiny_commc(models)
    args = ("study", "table1", "--quick", "--episodes", "4", "--seeds", "1")
    args += ("--models", str(models), "--out", str(out), "--cache", str(cache))
    first = meca(*args)
    assert first.returncode == 0, first.stderr
    rows = [line for line in first.stdout.splitlines() if line.startswith("| MECA-")]
    assert len(rows) == 6 * 4  # six methods x four speeds
    for label, arch in METHODS:
        mine = [r.split("|")[3].strip() for r in rows if r.startswith(f"| {label} |")]
        assert len(mine) == 4, label
        if arch in ("commd", "hrg", "gat"):
            assert mine == ["not trained"] * 4, label
        else:  # NODRL, RG and the exported CommC get numbers
            assert all(0.0 <= float(s) <= 100.0 for s in mine), label
    assert "8 cells run" not in first.stdout and "12 cells run, 0 read" in first.stdout
    assert len(list((cache / "commc").glob("*.json"))) == 4

    md = (out / "table1.md").read_text()
    assert "99.1 / -10.37 / 21.22" in md and "30.4 / -20.77 / 37.20" in md  # the paper's RG and NODRL
    assert "not in the paper" in md and "not trained (no `" in md
    data = json.loads((out / "table1.json").read_text())
    commc = [r for r in data["rows"] if r["arch"] == "commc"]
    assert all(r["status"] == "evaluated" and r["ours"]["episodes"] == 4 for r in commc)

    again = meca(*args)
    assert again.returncode == 0, again.stderr
    assert "0 cells run, 12 read" in again.stdout
    assert [line for line in again.stdout.splitlines() if line.startswith("| MECA-")] == rows

    forced = meca(*args, "--force")
    assert forced.returncode == 0 and "12 cells run, 0 read" in forced.stdout


def test_a_model_the_runner_refuses_is_one_line_and_a_failed_exit(tmp_path):
    bad = tmp_path / "models" / "study_hrg" / "model.onnx"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not an onnx file")
    res = meca(
        "study", "table2", "--episodes", "2", "--seeds", "1", "--models", str(tmp_path / "models"),
        "--rg", str(tmp_path / "none.onnx"), "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "c"),
    )  # fmt: skip
    assert res.returncode != 0
    assert "MECA-DRL-HRG" in res.stderr and "Traceback" not in res.stderr
    bad_args = meca("study", "table1", "--episodes", "0", "--out", str(tmp_path / "o"))
    assert bad_args.returncode != 0 and "--episodes and --seeds must be >= 1" in bad_args.stderr


def write_run(root: Path, name: str, success: list[float], finished: bool, stages: int | None = None) -> None:
    d = root / name
    d.mkdir(parents=True)
    cols = [
        "phase",
        "stage",
        "target_speed",
        "update",
        "global_update",
        "agent_samples",
        "wall_s",
        "greedy_success",
    ]
    with (d / "log.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i, s in enumerate(success, start=1):
            w.writerow(["dagger", 0, 0.6, 0, i, 6400 * i, 10.0 * i, s])
    if stages is not None:
        arch, speed = name.split("-")[0], float("0." + name.split("-")[1][2])  # rg-s06 -> rg, 0.6
        cfg = {"arch": arch, "stages": [{"target_speed": speed, "dagger_iters": stages, "updates": 0}]}
        (d / "train_config.json").write_text(json.dumps(cfg))
    if finished:
        (d / "final.pt").write_bytes(b"")


def ramp(reach_at: int, n: int) -> list[float]:
    """A curve that first reaches 0.8 at update reach_at (1-based)."""
    return [min(0.95, 0.8 * i / reach_at) if i != reach_at else 0.8 for i in range(1, n + 1)]


def test_fig3_draws_the_runs_that_exist_and_checks_the_order(tmp_path):
    runs, out = tmp_path / "runs", tmp_path / "out"
    write_run(runs, "rg-s06", ramp(4, 10), finished=True)
    write_run(runs, "rg-s06-seed2", ramp(6, 10), finished=True)
    write_run(runs, "hrg-s06", ramp(8, 10), finished=False, stages=10)  # every update logged: finished
    write_run(runs, "gat-s06", [0.1] * 12, finished=False, stages=20)  # unfinished, 0.8 not reached yet
    write_run(runs, "rg-s04", ramp(3, 5), finished=False, stages=20)
    res = meca("study", "fig3", "--runs", str(runs), "--out", str(out))
    assert res.returncode == 0, res.stderr
    assert (out / "fig3.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = res.stdout.splitlines()
    rg06 = next(line for line in lines if line.startswith("MECA-DRL-RG") and " 0.6 " in line)
    assert " 2 " in rg06 and "finished" in rg06
    gat06 = next(line for line in lines if line.startswith("MECA-DRL-GAT") and " 0.6 " in line)
    assert "not reached" in gat06 and "unfinished: gat-s06 12/20" in gat06
    hrg06 = next(line for line in lines if line.startswith("MECA-DRL-HRG") and " 0.6 " in line)
    assert hrg06.split()[5] == "8"
    assert "missing runs: hrg-s04, gat-s04" in res.stdout
    # RG's mean curve reaches 0.8 at update 5 (4 and 6 averaged), HRG at 8, GAT needs more than 12
    assert "order RG <= HRG <= GAT in updates to 80% at S_max 0.6: holds" in res.stdout

    with (out / "fig3.csv").open() as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == (
            "method", "s_max", "update", "greedy_success_mean", "greedy_success_min", "greedy_success_max", "runs"
        )  # fmt: skip
        table = list(reader)
    rg = [r for r in table if r["method"] == "MECA-DRL-RG" and r["s_max"] == "0.6"]
    assert len(rg) == 10 and rg[0]["runs"] == "rg-s06;rg-s06-seed2"
    assert float(rg[3]["greedy_success_min"]) < float(rg[3]["greedy_success_max"])  # the seeds' spread
    assert {r["method"] for r in table if r["s_max"] == "0.4"} == {"MECA-DRL-RG"}


def test_fig3_order_verdicts():
    from sim.study_fig3 import Curve, Run, order_verdict

    def curve(arch, reach_at, n, finished=True):
        s = ramp(reach_at, n) if reach_at else [0.1] * n
        run = Run(arch, arch, 0.6, list(range(1, n + 1)), s, n, finished)
        c = Curve(arch, 0.6, [run], run.updates, s, s, s, [1] * n)
        return c

    def verdict(rg, hrg, gat):
        return order_verdict({("rg", 0.6): rg, ("hrg", 0.6): hrg, ("gat", 0.6): gat}).rsplit(": ", 1)[1]

    assert verdict(curve("rg", 3, 10), curve("hrg", 5, 10), curve("gat", 0, 10)) == "holds"
    assert verdict(curve("rg", 6, 10), curve("hrg", 5, 10), curve("gat", 0, 10)) == "does not hold"
    assert verdict(curve("rg", 0, 4, False), curve("hrg", 5, 10), curve("gat", 0, 10)).startswith("undecided")
    assert verdict(curve("rg", 0, 6, False), curve("hrg", 5, 10), curve("gat", 0, 10)) == "does not hold"
    empty = Curve("gat", 0.6)
    curves = {("rg", 0.6): curve("rg", 3, 10), ("hrg", 0.6): curve("hrg", 5, 10), ("gat", 0.6): empty}
    assert order_verdict(curves).endswith("cannot be checked (missing: gat)")
