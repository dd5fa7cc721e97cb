"""The `meca` command: one argparse entry point whose subcommands live in each package's `commands` module.

Each `commands` module only builds parsers at import time (stdlib only) and imports its heavy dependencies
inside the handler, so `meca --help` and `meca onboard` work with only the `onboard` extra installed. A
command that needs another extra fails with a ModuleNotFoundError while it runs; `main` turns one for a module
of an extra (onboard.extras) into one line naming the extra and its pip command, and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from onboard.errors import MecaError
from onboard.extras import extra_for, missing_extra_message, missing_for_children

# Modules that contribute subcommands, in the order they appear in `meca --help`.
COMMAND_MODULES = (
    "onboard.commands",
    "onboard.base.commands",
    "onboard.init_lab",
    "onboard.fleet_keys",
    "sim.commands",
    "sim.study_commands",
    "training.commands",
    "ground.commands",
    "ground.model_commands",
    "ground.log_commands",
)


class _Formatter(argparse.RawDescriptionHelpFormatter):
    pass


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="meca",
        formatter_class=_Formatter,
        description="Train, deploy, fly and review MECA-DRL-RG multi-robot encirclement policies.",
        epilog="Run `meca <command> --help` for what each command does, with an example.",
    )
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    modules = []
    for name in COMMAND_MODULES:
        try:
            modules.append(importlib.import_module(name))
        except ModuleNotFoundError as exc:
            if exc.name == name:  # the package has no commands yet
                continue
            raise
    for module in modules:
        if hasattr(module, "register"):
            module.register(sub, _Formatter)
    # `meca study <study>` and `meca bench <what>` gather the studies and benchmarks of several packages.
    _gather(
        sub,
        modules,
        "study",
        summary="studies that regenerate the documented comparisons (targets' calibration, Tables I/II, Fig. 3)",
        description="Studies behind docs/results.md; each writes JSON (and a plot) and resumes when rerun.",
        metavar="<study>",
    )
    _gather(
        sub,
        modules,
        "bench",
        summary="measure throughput and latency on this machine",
        description="Benchmarks: each prints a table, or one JSON object with --json.",
        metavar="<what>",
    )
    return parser


def _gather(sub, modules: list, name: str, *, summary: str, description: str, metavar: str) -> None:
    """`meca NAME <...>`: the subcommands that modules add through their `register_NAME(subparsers, fmt)`."""
    contributors = [m for m in modules if hasattr(m, f"register_{name}")]
    if not contributors:
        return
    parser = sub.add_parser(name, help=summary, description=description, formatter_class=_Formatter)
    subs = parser.add_subparsers(dest=name, metavar=metavar, required=True)
    for module in contributors:
        getattr(module, f"register_{name}")(subs, _Formatter)


def command_prog(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str:
    """The full name of the command that args selects, e.g. 'meca log review'."""
    while True:
        subs = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
        name = None if subs is None else getattr(args, subs.dest, None)
        if subs is None or name not in subs.choices:
            return parser.prog
        parser = subs.choices[name]


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    command = command_prog(parser, args)
    missing = missing_for_children(command)
    if missing:
        print(missing_extra_message(command, missing), file=sys.stderr)
        return 2
    try:
        rc = args.func(args)
    except MecaError as exc:
        print(f"meca: error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        found = extra_for(exc)
        if found is None:  # one of our modules, or one no extra provides: a bug, keep the traceback
            raise
        print(missing_extra_message(command, [found]), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("meca: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
