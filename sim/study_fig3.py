"""`meca study fig3`: the paper's Fig. 3 (greedy success vs updates of RG, HRG and GAT at S_max 0.4 and 0.6)
from the run logs of training/study/fig3/.

A run dir is named <arch>-s<speed>[-<anything>] (rg-s06, rg-s06-seed2, ...): its arch and S_max come from its
train_config.json where present, else from the name. Several dirs of one arch and speed are seeds: the curve
is their mean at each update (over the runs that reached it), the shaded band their min..max. A run is
finished when its final.pt exists or its log has as many updates as its stages ask for; an unfinished run is
drawn as far as its log goes and marked. Updates to 80%: the first update at which the curve reaches 0.8.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

ARCHS = ("rg", "hrg", "gat")
LABELS = {"rg": "MECA-DRL-RG", "hrg": "MECA-DRL-HRG", "gat": "MECA-DRL-GAT"}
SPEEDS = (0.4, 0.6)
THRESHOLD = 0.8
_NAME = re.compile(r"^(rg|hrg|gat)-s(\d)(\d)(?:-.+)?$")
CSV_COLUMNS = (
    "method",
    "s_max",
    "update",
    "greedy_success_mean",
    "greedy_success_min",
    "greedy_success_max",
    "runs",
)


@dataclass
class Run:
    name: str
    arch: str
    speed: float
    updates: list[int]
    success: list[float]
    expected: int | None  # updates its stages ask for (None: unknown)
    finished: bool


@dataclass
class Curve:
    arch: str
    speed: float
    runs: list[Run] = field(default_factory=list)
    updates: list[int] = field(default_factory=list)
    mean: list[float] = field(default_factory=list)
    lo: list[float] = field(default_factory=list)
    hi: list[float] = field(default_factory=list)
    count: list[int] = field(default_factory=list)

    @property
    def finished(self) -> bool:
        return all(r.finished for r in self.runs)

    @property
    def final(self) -> float | None:
        return self.mean[-1] if self.mean else None

    @property
    def updates_to_threshold(self) -> int | None:
        return next((u for u, m in zip(self.updates, self.mean, strict=True) if m >= THRESHOLD), None)


def read_run(run_dir: Path) -> Run | None:
    """A run from its dir; None when the name is not a Fig. 3 run's or the log is missing."""
    m = _NAME.match(run_dir.name)
    log = run_dir / "log.csv"
    if m is None or not log.is_file():
        return None
    arch, speed = m.group(1), float(f"{m.group(2)}.{m.group(3)}")
    expected = None
    cfg_path = run_dir / "train_config.json"
    if cfg_path.is_file():
        cfg = json.loads(cfg_path.read_text())
        arch = cfg.get("arch", arch)
        stages = cfg.get("stages") or []
        if stages:
            speed = float(stages[0].get("target_speed", speed))
            expected = sum(int(s.get("dagger_iters", 0)) + int(s.get("updates", 0)) for s in stages)
    updates, success = [], []
    with log.open(newline="") as f:
        for row in csv.DictReader(f):
            g = (row.get("greedy_success") or "").strip()
            u = (row.get("global_update") or "").strip()
            if not g or not u or math.isnan(float(g)):
                continue
            updates.append(int(float(u)))
            success.append(float(g))
    finished = (run_dir / "final.pt").is_file() or (
        expected is not None and bool(updates) and updates[-1] >= expected
    )
    return Run(run_dir.name, arch, speed, updates, success, expected, finished)


def collect(runs_dir: str | os.PathLike) -> tuple[dict[tuple[str, float], Curve], list[str]]:
    """Curves per (arch, S_max) from every run dir below runs_dir, and the names of the missing ones."""
    root = Path(runs_dir)
    curves = {(a, v): Curve(a, v) for v in SPEEDS for a in ARCHS}
    if root.is_dir():
        for d in sorted(p for p in root.iterdir() if p.is_dir()):
            run = read_run(d)
            if run is not None and (run.arch, run.speed) in curves and run.updates:
                curves[(run.arch, run.speed)].runs.append(run)
    missing = [f"{a}-s{v:.1f}".replace(".", "") for (a, v), c in curves.items() if not c.runs]
    for c in curves.values():
        by_update: dict[int, list[float]] = {}
        for r in c.runs:
            for u, s in zip(r.updates, r.success, strict=True):
                by_update.setdefault(u, []).append(s)
        for u in sorted(by_update):
            vals = by_update[u]
            c.updates.append(u)
            c.mean.append(sum(vals) / len(vals))
            c.lo.append(min(vals))
            c.hi.append(max(vals))
            c.count.append(len(vals))
    return curves, missing


def _reach(c: Curve) -> tuple[float, bool]:
    """(updates to 80% or inf, known): unknown when not reached yet by an unfinished run."""
    u = c.updates_to_threshold
    if u is not None:
        return float(u), True
    return math.inf, bool(c.runs) and c.finished


def _le(a: Curve, b: Curve) -> bool | None:
    """a reaches 80% in no more updates than b: True / False, None while unfinished runs leave it open."""
    (ua, ka), (ub, kb) = _reach(a), _reach(b)
    if ka and kb:
        return ua <= ub
    if ka:  # b has not reached it yet: it will need more than it has run
        return True if ua <= (b.updates[-1] if b.updates else 0) else None
    if kb:  # a has not reached it yet
        return False if ub <= (a.updates[-1] if a.updates else 0) else None
    return None


def order_verdict(curves: dict[tuple[str, float], Curve], speed: float = 0.6) -> str:
    """Whether RG <= HRG <= GAT in updates to 80% at `speed`, in one line."""
    rg, hrg, gat = (curves[(a, speed)] for a in ARCHS)
    absent = [a for a, c in zip(ARCHS, (rg, hrg, gat), strict=True) if not c.runs]
    head = f"order RG <= HRG <= GAT in updates to {THRESHOLD:.0%} at S_max {speed:g}:"
    if absent:
        return f"{head} cannot be checked (missing: {', '.join(absent)})"
    pairs = (_le(rg, hrg), _le(hrg, gat))
    if False in pairs:
        return f"{head} does not hold"
    if None in pairs:
        return f"{head} undecided (unfinished runs have not reached {THRESHOLD:.0%})"
    return f"{head} holds"


def summary_lines(curves: dict[tuple[str, float], Curve], missing: list[str]) -> list[str]:
    lines = [f"{'method':<14} {'S_max':>5} {'runs':>4} {'updates':>7} {'final':>6} {'to 80%':>12}  state"]
    for (arch, speed), c in curves.items():
        if not c.runs:
            lines.append(f"{LABELS[arch]:<14} {speed:5.1f} {0:4d} {'':>7} {'':>6} {'':>12}  missing")
            continue
        to = c.updates_to_threshold
        state = (
            "finished"
            if c.finished
            else "unfinished: "
            + ", ".join(
                f"{r.name} {r.updates[-1]}/{r.expected if r.expected is not None else '?'}"
                for r in c.runs
                if not r.finished
            )
        )
        lines.append(
            f"{LABELS[arch]:<14} {speed:5.1f} {len(c.runs):4d} {c.updates[-1]:7d} {c.final:6.3f} "
            f"{'not reached' if to is None else str(to):>12}  {state}"
        )
    if missing:
        lines.append(f"missing runs: {', '.join(missing)}")
    lines.append(order_verdict(curves, 0.6))
    return lines


def write_csv(curves: dict[tuple[str, float], Curve], path: str | os.PathLike) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for (arch, speed), c in curves.items():
            runs = ";".join(r.name for r in c.runs)
            for i, u in enumerate(c.updates):
                w.writerow(
                    [
                        LABELS[arch],
                        f"{speed:g}",
                        u,
                        f"{c.mean[i]:.5f}",
                        f"{c.lo[i]:.5f}",
                        f"{c.hi[i]:.5f}",
                        runs,
                    ]
                )


def plot(curves: dict[tuple[str, float], Curve], path: str | os.PathLike) -> None:
    """Two panels (S_max 0.4, 0.6): greedy success vs updates, one line per method, seeds as a band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    colours = {"rg": "tab:red", "hrg": "tab:blue", "gat": "tab:green"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    for ax, speed in zip(axes, SPEEDS, strict=True):
        for arch in ARCHS:
            c = curves[(arch, speed)]
            if not c.runs:
                continue
            label = f"{LABELS[arch]} ({len(c.runs)} run{'s' if len(c.runs) > 1 else ''})"
            if not c.finished:
                label += ", unfinished"
            ax.plot(c.updates, c.mean, color=colours[arch], label=label, ls="-" if c.finished else "--")
            if len(c.runs) > 1:
                ax.fill_between(c.updates, c.lo, c.hi, color=colours[arch], alpha=0.2, lw=0)
            if not c.finished:
                ax.plot(c.updates[-1:], c.mean[-1:], marker=">", color=colours[arch])
        absent = [LABELS[a] for a in ARCHS if not curves[(a, speed)].runs]
        if absent:
            ax.text(0.02, 0.97, "missing: " + ", ".join(absent), transform=ax.transAxes, va="top", fontsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.axhline(THRESHOLD, color="gray", lw=0.8, ls=":")
        ax.set_title(f"N6K2L2, S_max = {speed:g} m/s")
        ax.set_xlabel("update (DAgger iteration)")
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
        if len(absent) < len(ARCHS):
            ax.legend(fontsize=8, loc="best")
    axes[0].set_ylabel("greedy success rate")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
