"""`meca study calibrate`: parser only; the work is in sim/study.py."""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def cell_progress(name: str, unit: str = "") -> Iterator[Callable[[int, int, str], None]]:
    """A study's progress callback (done, total, label): a rich bar on a terminal (with rich, of the ground
    extra), else one line on stderr per call; the bar goes when the block ends."""
    bar = task = None
    if sys.stderr.isatty():
        try:
            from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

            bar = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                TextColumn("{task.completed}/{task.total}"),
                TimeRemainingColumn(),
                transient=True,
            )
            task = bar.add_task(name, total=None)
            bar.start()
        except ModuleNotFoundError:
            bar = None
    t0 = time.perf_counter()
    what = f" {unit}" if unit else ""

    def progress(done: int, total: int, label: str) -> None:
        if bar is not None:
            bar.update(task, completed=done, total=total, description=label)
        else:
            el = time.perf_counter() - t0
            print(f"{name} {done}/{total}{what} ({el:.0f} s) {label}", file=sys.stderr, flush=True)

    try:
        yield progress
    finally:
        if bar is not None:
            bar.stop()


def register_study(st_sub, fmt) -> None:
    c = st_sub.add_parser(
        "calibrate",
        help="sweep target escape presets and score MECA-NODRL against the paper's Tables I and II",
        formatter_class=fmt,
        description=(
            "Evaluate MECA-NODRL on the paper's eight baseline tasks (Table I: N6K2L2 at 0 / 0.4 / 0.8 / 1.2\n"
            "m/s; Table II: N6K2L4, N6K2L6, N8K2L2, N9K3L2 at 0.4 m/s) under every escape preset of a grid\n"
            "(rule x force x limit x sensing radius, onboard/targets.py) and rank the presets by the RMS of\n"
            "the S% differences to the paper (presets within --tie-points of the best: by the RMS of the MEL\n"
            "differences). Every preset sees the same start positions. The tied presets are then checked for\n"
            "feasibility (the full-state expert reaches the paper's RG rates at 0.8 and 1.2 m/s) and the\n"
            "feasible one with the lowest MEL RMS is chosen (sim/study.py). Results are saved after each task and\n"
            "preset: rerun the same command to resume. Writes OUT/calibrate.json, OUT/calibrate.md and\n"
            "OUT/calibrate.png (with the ground extra's matplotlib).\n"
            "With 1000 episodes a success rate has a standard error of at most 1.6 points."
        ),
        epilog="examples:\n  meca study calibrate --out runs/study/calibrate\n"
        "  meca study calibrate --rules vertex --forces 2,2.5 --limits axis --sensing 0 --episodes 200",
    )
    c.add_argument(
        "--out", default="runs/study/calibrate", metavar="DIR", help="output folder (default: %(default)s)"
    )
    c.add_argument(
        "--episodes", type=int, default=1000, help="episodes per task and preset (default: %(default)s)"
    )
    c.add_argument(
        "--seeds", type=int, default=1, help="seeds (episodes each) per task and preset (default: 1)"
    )
    c.add_argument("--rules", default="vertex,centroid", help="escape rules (default: %(default)s)")
    c.add_argument("--forces", default="1.5,2,2.5,3,4", help="escape forces [m/s^2] (default: %(default)s)")
    c.add_argument("--limits", default="norm,axis", help="speed limits (default: %(default)s)")
    c.add_argument(
        "--sensing", default="0,0.5,1", help="sensing radii [m], 0 = always flee (default: %(default)s)"
    )
    c.add_argument("--tie-points", type=float, default=1.0, help="RMS tie band for the MEL tiebreak [points]")
    c.add_argument("--json", action="store_true", help="print the ranking as one JSON object")
    c.set_defaults(func=_calibrate)

    from sim.study_cli import register as register_tables  # table1, table2, fig3

    register_tables(st_sub, fmt)


def _calibrate(args) -> int:
    import json
    from pathlib import Path

    from onboard.errors import MecaError
    from sim.study import PAPER_NODRL, calibrate, choose, format_markdown, parse_grid, plot, rank

    if args.episodes < 1 or args.seeds < 1:
        raise MecaError("--episodes and --seeds must be >= 1")
    try:
        grid = parse_grid(args.rules, args.forces, args.limits, args.sensing)
    except ValueError as exc:
        raise MecaError(f"grid: {exc}") from None
    presets = grid.presets()
    with cell_progress("calibrate") as progress:
        try:
            data = calibrate(args.out, grid, args.episodes, args.seeds, on_progress=progress)
            data["ranking"] = rank(data, [p.name for p in presets], PAPER_NODRL, args.tie_points)
            choice = choose(args.out, data, args.episodes, args.tie_points, on_progress=progress)
        except ValueError as exc:
            raise MecaError(str(exc)) from None
    out = Path(args.out)
    md = format_markdown(data)
    (out / "calibrate.md").write_text(md + "\n")
    try:
        plot(data, out / "calibrate.png")
    except ModuleNotFoundError:
        print("meca: note: no plot (matplotlib comes with the ground extra)", file=sys.stderr)
    if args.json:
        print(json.dumps({"ranking": data["ranking"], "choice": choice, "wall_s": data.get("wall_s")}))
        return 0
    row = next(r for r in data["ranking"] if r["preset"] == choice["chosen"])
    print(md)
    print(
        f"\nchosen preset: {row['preset']} (RMS {row['rms_pct']:.1f} S% points, MEL RMS "
        f"{row['mel_rms']:.1f} steps, {'feasible' if choice['feasible'].get(row['preset']) else 'none feasible'}); "
        f"sweep time {data.get('wall_s', 0.0) / 60:.1f} min (NODRL) + "
        f"{data.get('expert_wall_s', 0.0) / 60:.1f} min (expert)"
    )
    return 0
