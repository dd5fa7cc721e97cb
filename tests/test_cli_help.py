"""`--help` renders for every command and subcommand of `meca`, and the help texts say what the code does.

The walk covers the whole argparse tree `onboard.cli.build_parser` builds, in this process; a few commands
are also run as real `meca <cmd> --help` processes.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from onboard.cli import build_parser
from onboard.commands import TIME_SCALE_HELP
from tests.conftest import REPO_ROOT


def walk(
    parser: argparse.ArgumentParser, path: tuple[str, ...] = ()
) -> Iterator[tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """Every parser of the tree below `parser` (itself first), with its command path."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from walk(sub, (*path, name))


def help_failures(root: argparse.ArgumentParser) -> dict[str, str]:
    """{command path: the exception} for every parser whose format_help() raises."""
    failures = {}
    for path, parser in walk(root):
        try:
            text = parser.format_help()
        except Exception as exc:  # noqa: BLE001 - any exception is the failure being looked for
            failures[" ".join(path) or "meca"] = f"{type(exc).__name__}: {exc}"
        else:
            assert text.startswith("usage: meca"), (path, text[:80])
    return failures


def flat(text: str) -> str:
    """Help text with argparse's line wrapping undone."""
    return " ".join(text.split())


def help_of(*path: str) -> str:
    for p, parser in walk(build_parser()):
        if p == path:
            return flat(parser.format_help())
    raise AssertionError(f"no command {' '.join(path)!r}")


def test_every_command_and_subcommand_renders_its_help():
    parsers = dict(walk(build_parser()))
    names = {" ".join(p) for p in parsers}
    # the walk reaches the nested subcommands, not only the top level
    assert {"sim", "sim lockstep", "sim render", "mission status", "log review", "bench plant"} <= names
    assert len(parsers) > 25, sorted(names)
    assert help_failures(build_parser()) == {}


def test_the_walk_reports_a_bare_percent_in_a_help_string():
    # The check itself: a subcommand help with a bare % (as "S% without zenoh") must be reported.
    root = argparse.ArgumentParser(prog="meca")
    sub = root.add_subparsers()
    tool = sub.add_parser("tool", help="tools")
    tool_sub = tool.add_subparsers()
    tool_sub.add_parser("fine", help="S%% escaped")
    tool_sub.add_parser("bad", help="S% without zenoh")
    failures = help_failures(root)
    assert list(failures) == ["tool"], failures
    assert "ValueError" in failures["tool"]


def _meca() -> list[str]:
    script = Path(sys.executable).with_name("meca")
    if script.is_file():
        return [str(script)]
    found = shutil.which("meca")
    return [found] if found else [sys.executable, "-m", "onboard"]


@pytest.mark.parametrize(
    "argv",
    [("--help",), ("sim", "--help"), ("sim", "lockstep", "--help"), ("mission", "status", "--help")],
    ids=lambda a: " ".join(a),
)
def test_meca_help_as_a_process(argv):
    out = subprocess.run(
        [*_meca(), *argv], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60, check=False
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("usage: meca") and out.stderr == ""


def test_time_scale_has_one_wording_in_every_command_that_takes_it():
    commands = [("onboard",), ("hil",), ("demo",), ("ground",), ("sim", "plant")]
    for path in commands:
        text = help_of(*path)
        assert "--time-scale" in text, path
        assert flat(TIME_SCALE_HELP) in text, path
        assert "speed-up" not in text and "times faster" not in text, path


def test_sim_render_help_shows_its_defaults():
    text = help_of("sim", "render")
    assert "(default: episode.png)" in text
    assert "(default: nodrl)" in text
    assert "(default: 0.0)" in text
    assert "legend" in text


def test_mission_status_help_states_its_exit_codes():
    text = help_of("mission", "status")
    assert "Exit code 0 when every enabled robot answered" in text
    assert "1 when any is lost" in text
