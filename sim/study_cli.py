"""`meca study table1 | table2 | fig3`: parsers and handlers; the work is in sim/study_tables.py and
sim/study_fig3.py."""

from __future__ import annotations

import sys
import time

_TABLE_TEXT = {
    "table1": (
        "paper Table I: every method on N6K2L2 at target max speeds 0.0 / 0.4 / 0.8 / 1.2 m/s",
        "N6K2L2 at 0.0, 0.4, 0.8 and 1.2 m/s",
    ),
    "table2": (
        "paper Table II: every method on the teams N6K2L4, N6K2L6, N8K2L2, N9K3L2 at 0.4 m/s",
        "N6K2L4, N6K2L6, N8K2L2 and N9K3L2 at 0.4 m/s",
    ),
}


def register(st_sub, fmt) -> None:
    for name, (help_text, tasks) in _TABLE_TEXT.items():
        t = st_sub.add_parser(
            name,
            help=help_text,
            formatter_class=fmt,
            description=(
                f"Evaluate MECA-NODRL, -CommC, -CommD, -HRG, -GAT and -RG on {tasks}, on the fleet\n"
                "model's task (calibrated targets, paper success test with neighbour pairs, greedy actions; the\n"
                "same start positions for every method), and print S% (paper and strict), MER and MEL beside the\n"
                "paper's numbers and the difference. RG is the fleet model (--rg); the others are read from\n"
                "MODELS/study_<arch>/model.onnx (training/study/README.md); a method without its file gets a\n"
                "'not trained' row. Each method x task x seed result is cached in --cache as it finishes: rerun\n"
                f"to resume, --force to redo. Writes OUT/{name}.md and OUT/{name}.json."
            ),
            epilog=f"examples:\n  meca study {name}\n  meca study {name} --quick --out /tmp/study\n"
            f"  meca study {name} --models /path/to/models --episodes 200 --seeds 2",
        )
        t.add_argument(
            "--out",
            default="docs/study",
            metavar="DIR",
            help="Markdown and JSON folder (default: %(default)s)",
        )
        t.add_argument(
            "--cache",
            default="runs/study/tables",
            metavar="DIR",
            help="per-cell results folder (default: %(default)s)",
        )
        t.add_argument(
            "--models",
            default="training/models",
            metavar="DIR",
            help="folder holding study_<arch>/model.onnx (default: %(default)s)",
        )
        t.add_argument(
            "--rg",
            default="deploy/models/meca_rg.onnx",
            metavar="PATH",
            help="the MECA-DRL-RG model (default: %(default)s)",
        )
        t.add_argument(
            "--episodes", type=int, default=None, help="episodes per seed (default 500; --quick 50)"
        )
        t.add_argument(
            "--seeds", type=int, default=None, help="seeds per method and task (default 5; --quick 1)"
        )
        t.add_argument("--quick", action="store_true", help="a smoke test: 50 episodes x 1 seed")
        t.add_argument("--force", action="store_true", help="rerun every cell instead of reading the cache")
        t.add_argument("--json", action="store_true", help="print the table as one JSON object")
        t.set_defaults(func=_table, study_table=name)

    f = st_sub.add_parser(
        "fig3",
        help="paper Fig. 3: greedy success vs updates of RG, HRG and GAT at S_max 0.4 and 0.6",
        formatter_class=fmt,
        description=(
            "Read the run logs of training/study/fig3/ (RUNS/<arch>-s<04|06>[-suffix]/log.csv; several dirs of\n"
            "one arch and speed are seeds, drawn as their mean with the min..max as a band) and draw the paper's\n"
            "Fig. 3: two panels (S_max 0.4 and 0.6), greedy success vs updates, one line per method. Unfinished\n"
            "runs are drawn as far as they go (dashed, marked); missing ones are listed. Prints per method and\n"
            "speed the final greedy success and the updates to reach 80%, and whether RG <= HRG <= GAT in\n"
            "updates to 80% holds at 0.6. Writes OUT/fig3.png and OUT/fig3.csv."
        ),
        epilog="example:\n  meca study fig3 --runs runs/study/fig3 --out docs/study",
    )
    f.add_argument(
        "--runs", default="runs/study/fig3", metavar="DIR", help="the runs' folder (default: %(default)s)"
    )
    f.add_argument(
        "--out", default="docs/study", metavar="DIR", help="PNG and CSV folder (default: %(default)s)"
    )
    f.set_defaults(func=_fig3)


def _table(args) -> int:
    import json

    from onboard.errors import MecaError
    from sim.study_commands import cell_progress
    from sim.study_tables import format_markdown, run_table, write_outputs

    episodes = args.episodes if args.episodes is not None else (50 if args.quick else 500)
    seeds = args.seeds if args.seeds is not None else (1 if args.quick else 5)
    if episodes < 1 or seeds < 1:
        raise MecaError("--episodes and --seeds must be >= 1")
    t0 = time.perf_counter()
    with cell_progress(args.study_table, "cells") as progress:
        try:
            data = run_table(
                args.study_table, args.cache, episodes, seeds, args.models, args.rg, args.force, progress
            )
        except ValueError as exc:
            raise MecaError(str(exc)) from None
    md, js = write_outputs(data, args.out)
    if args.json:
        print(json.dumps(data))
        return 0
    print(format_markdown(data))
    print(
        f"\n{data['cells_run']} cells run, {data['cells_reused']} read from {args.cache}; "
        f"{time.perf_counter() - t0:.0f} s; wrote {md} and {js}"
    )
    return 0


def _fig3(args) -> int:
    from pathlib import Path

    from sim.study_fig3 import collect, plot, summary_lines, write_csv

    if not Path(args.runs).is_dir():
        print(f"meca: note: no folder {args.runs}: every run is missing", file=sys.stderr)
    curves, _missing = collect(args.runs)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(curves, out / "fig3.csv")
    wrote = [str(out / "fig3.csv")]
    try:
        plot(curves, out / "fig3.png")
        wrote.insert(0, str(out / "fig3.png"))
    except ModuleNotFoundError:
        print("meca: note: no plot (matplotlib comes with the ground extra)", file=sys.stderr)
    print("\n".join(summary_lines(curves, _missing)))
    print(f"wrote {' and '.join(wrote)}")
    return 0
