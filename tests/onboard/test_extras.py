"""A command that needs an extra the installation lacks says so in one line (onboard.cli, onboard.extras).

The commands run as real processes in which the modules of the sim, ground and train extras cannot be
imported: a sitecustomize.py first on PYTHONPATH puts a finder at the front of sys.meta_path that raises
ModuleNotFoundError for them, as an installation with only the onboard extra does.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from onboard import cli
from onboard.extras import EXTRA_OF_MODULE, extra_for, install_command, missing_extra_message

ROOT = Path(__file__).resolve().parents[2]
# What `pip install '.[onboard]'` leaves out (mcap brings zstandard and lz4).
BLOCKED = (
    "scipy",
    "pymunk",
    "mcap",
    "zstandard",
    "lz4",
    "matplotlib",
    "rich",
    "torch",
    "onnx",
    "pettingzoo",
    "gymnasium",
)

SITECUSTOMIZE = textwrap.dedent(
    f"""\
    import sys

    BLOCKED = frozenset({BLOCKED!r})


    class _OnboardOnly:
        def find_spec(self, name, path=None, target=None):
            top = name.partition(".")[0]
            if top in BLOCKED:
                raise ModuleNotFoundError(f"No module named {{top!r}}", name=top)
            return None


    sys.meta_path.insert(0, _OnboardOnly())
    """
)

# Every command that needs another extra: (its words, arguments that get it past its own checks, the extras).
NEEDS_EXTRA = [
    (("log", "record"), ("-o", "{tmp}/rec.mcap"), "ground"),
    (("log", "recover"), ("broken.mcap", "-o", "{tmp}/fixed.mcap"), "ground"),
    (("log", "review"), ("flight.mcap",), "ground"),
    (("log", "replay"), ("flight.mcap",), "ground"),
    (("log", "export"), ("flight.mcap", "--csv", "{tmp}/csv"), "ground"),
    (("sim", "plant"), (), "sim"),
    (("sim", "render"), ("-o", "{tmp}/episode.png"), "ground"),
    (("sim", "lockstep"), (), "sim"),
    (("hil",), ("--out", "{tmp}/hil"), "sim,ground"),
    (("demo",), ("--out", "{tmp}/demo"), "sim,ground"),
    (("ground",), ("--record", "{tmp}/flights", "--once", "--no-view"), "ground"),
    (("train",), ("--run-dir", "{tmp}/run"), "train"),
    (("export",), ("{tmp}/checkpoint.pt", "-o", "{tmp}/m.onnx"), "train"),
    (("bench", "plant"), ("--robots", "10", "--seconds", "0.1"), "sim"),
    (("bench", "train"), (), "train"),
    (("study", "attention"), ("{tmp}/run",), "train"),
    (("bench", "actor"), (), "train"),
    (("bench", "dagger"), ("--config", "training/study/commc-dagger.yaml"), "train"),
    (("bench", "recorder"), (), "ground"),
    (("bench", "review"), (), "ground"),
    (("bench", "pettingzoo"), ("--episodes", "1"), "marl"),
]
CALIBRATE_ONE_PRESET = ("--out", "{tmp}/calibrate", "--rules", "vertex", "--forces", "2", "--limits", "axis")
CALIBRATE_ONE_PRESET += ("--sensing", "0", "--episodes", "1", "--seeds", "1")
# Commands of the sim package that run on numpy alone, with these arguments (calibrate skips its plot).
RUN_WITHOUT_EXTRAS = [
    (("eval",), ("--policy", "nodrl", "--episodes", "1", "--seeds", "1", "--speeds", "0")),
    (("bench", "env"), ("--batches", "1", "--seconds", "0.1")),
    (("study", "calibrate"), CALIBRATE_ONE_PRESET),
    (("study", "table1"), ("--episodes", "1", "--seeds", "1", "--out", "{tmp}/t", "--cache", "{tmp}/c")),
    (("study", "table2"), ("--episodes", "1", "--seeds", "1", "--out", "{tmp}/t", "--cache", "{tmp}/c")),
    (("study", "fig3"), ("--runs", "{tmp}/runs", "--out", "{tmp}/fig3")),
]
# Commands that need the onboard extra only (every command of the parser is in one of these three lists).
ONBOARD_ONLY = {
    ("config", "check"),
    ("init",),
    ("keys", "new"),
    ("keys", "acl"),
    ("keys", "robots"),
    ("router",),
    ("onboard",),
    ("bench", "onboard"),
    ("mission", "start"),
    ("mission", "stop"),
    ("mission", "estop"),
    ("mission", "status"),
    ("models", "sign"),
    ("models", "serve"),
    ("models", "switch"),
    ("base",),
}
LINE = re.compile(
    r"meca (?P<command>[a-z ]+): needs the (?:'[a-z]+' extra|.+ extras) \((?P<modules>[a-z0-9_, ]+) (?:is|are) "
    r"not installed\): pip install -c constraints\.txt '\.\[(?P<extras>[a-z,]+)\]'"
)


@pytest.fixture(scope="module")
def onboard_only(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder holding the sitecustomize.py that hides the other extras' modules."""
    folder = tmp_path_factory.mktemp("onboard-only")
    (folder / "sitecustomize.py").write_text(SITECUSTOMIZE, encoding="utf-8")
    return folder


def _run(
    blocker: Path, *args: str, cwd: Path = ROOT, timeout: float = 60
) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(blocker), str(ROOT), env.get("PYTHONPATH")) if p)
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout
    )


def _meca(blocker: Path, *args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return _run(blocker, "-m", "onboard", *args, cwd=cwd)


def _leaf_commands(parser: argparse.ArgumentParser, words: tuple[str, ...] = ()) -> set[tuple[str, ...]]:
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return {words}
    return set().union(*(_leaf_commands(p, (*words, name)) for name, p in subs[0].choices.items()))


@pytest.mark.slow  # real meca processes
def test_the_blocker_hides_the_other_extras_and_nothing_of_the_onboard_extra(onboard_only):
    probe = "import importlib, sys\n" + "".join(
        f"try:\n    importlib.import_module({m!r}); print({m!r}, 'imported')\n"
        f"except ModuleNotFoundError as e:\n    print(e.name, 'missing')\n"
        for m in (*BLOCKED, "numpy", "onnxruntime", "zenoh", "yaml", "msgspec")
    )
    result = _run(onboard_only, "-c", probe)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split("\n")[: len(BLOCKED)] == [f"{m} missing" for m in BLOCKED]
    assert result.stdout.split("\n")[len(BLOCKED) : -1] == [
        f"{m} imported" for m in ("numpy", "onnxruntime", "zenoh", "yaml", "msgspec")
    ]


def test_every_command_is_listed_here():
    needs, runs = {words for words, _, _ in NEEDS_EXTRA}, {words for words, _ in RUN_WITHOUT_EXTRAS}
    assert len(needs) + len(runs) + len(ONBOARD_ONLY) == len(needs | runs | ONBOARD_ONLY)
    assert _leaf_commands(cli.build_parser()) == needs | runs | ONBOARD_ONLY


@pytest.mark.slow  # real meca processes
@pytest.mark.parametrize(
    ("words", "args", "extras"), NEEDS_EXTRA, ids=[" ".join(w) for w, _, _ in NEEDS_EXTRA]
)
def test_a_command_without_its_extra_prints_one_line_naming_it(onboard_only, tmp_path, words, args, extras):
    (tmp_path / "checkpoint.pt").write_bytes(b"")  # `meca export` checks that the file exists before torch
    result = _meca(onboard_only, *words, *(a.format(tmp=tmp_path) for a in args))
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode == 2, (result.stdout, result.stderr)
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    match = LINE.fullmatch(lines[0])
    assert match, lines[0]
    assert match["command"] == " ".join(words)
    assert match["extras"] == extras
    for module in re.split(r", | and ", match["modules"]):
        assert module in BLOCKED and EXTRA_OF_MODULE[module] in extras.split(","), lines[0]


@pytest.mark.slow  # real meca processes
def test_onboard_commands_work_without_the_other_extras(onboard_only, tmp_path):
    assert _meca(onboard_only, "--help").returncode == 0
    for words in sorted(ONBOARD_ONLY):
        result = _meca(onboard_only, *words, "--help")
        assert result.returncode == 0, (words, result.stderr)
        assert f"usage: meca {' '.join(words)}" in result.stdout
    result = _meca(onboard_only, "config", "check")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("# valid: deploy/fleet.yaml and deploy/mission.yaml")
    result = _meca(onboard_only, "mission", "status", "--gather", "0.2", "--timeout", "0.3")
    assert result.returncode in (0, 1) and "Traceback" not in result.stderr, result.stderr  # 1: nobody heard
    lab = tmp_path / "lab"
    result = _meca(onboard_only, "init", str(lab), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert (lab / "fleet.yaml").is_file()


@pytest.mark.slow  # real meca processes
@pytest.mark.parametrize(
    ("words", "args"), RUN_WITHOUT_EXTRAS, ids=[" ".join(w) for w, _ in RUN_WITHOUT_EXTRAS]
)
def test_a_sim_command_that_needs_numpy_only_runs_without_the_other_extras(
    onboard_only, tmp_path, words, args
):
    result = _meca(onboard_only, *words, *(a.format(tmp=tmp_path) for a in args))
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr and "needs the" not in result.stderr


def test_the_install_command_names_the_checkout(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)
    assert install_command(["ground"]) == "pip install -c constraints.txt '.[ground]'"
    monkeypatch.chdir(tmp_path)
    assert install_command(["sim", "ground"]) == f"pip install -c {ROOT}/constraints.txt '{ROOT}[sim,ground]'"


def test_the_message_names_every_missing_extra_and_module(monkeypatch):
    monkeypatch.chdir(ROOT)
    assert missing_extra_message("meca log review", [("ground", "mcap")]) == (
        "meca log review: needs the 'ground' extra (mcap is not installed): pip install -c constraints.txt '.[ground]'"
    )
    assert missing_extra_message("meca hil", [("sim", "pymunk"), ("sim", "scipy"), ("ground", "mcap")]) == (
        "meca hil: needs the 'sim' and 'ground' extras (pymunk, scipy and mcap are not installed): "
        "pip install -c constraints.txt '.[sim,ground]'"
    )


def test_extra_for_names_only_modules_of_an_extra():
    assert extra_for(ModuleNotFoundError("x", name="mcap")) == ("ground", "mcap")
    assert extra_for(ModuleNotFoundError("x", name="matplotlib.pyplot")) == ("ground", "matplotlib")
    assert extra_for(ModuleNotFoundError("x", name="torch")) == ("train", "torch")
    for name in ("onboard.nope", "sim.nope", "ground", "training.nope", "no_such_module", None):
        assert extra_for(ModuleNotFoundError("x", name=name)) is None


def test_every_requirement_of_an_extra_is_mapped_to_it():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"][
        "optional-dependencies"
    ]
    import_name = {
        "eclipse-zenoh": "zenoh",
        "pyyaml": "yaml",
        "pytest-timeout": "pytest_timeout",
        "pytest-xdist": "xdist",
        "foxglove-sdk": "foxglove",
    }
    tools = {"ruff"}  # run as a program, never imported
    for extra, requirements in extras.items():
        for requirement in requirements:
            dist = re.match(r"[A-Za-z0-9_.-]+", requirement)[0].lower()
            if dist == "meca-hil" or dist in tools:
                continue
            module = import_name.get(dist, dist.replace("-", "_"))
            assert EXTRA_OF_MODULE.get(module) == extra, (extra, requirement)


def _parser_with(func) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="meca")
    sub = parser.add_subparsers(dest="command")
    group = sub.add_parser("log").add_subparsers(dest="log_command")
    group.add_parser("review").set_defaults(func=func)
    return parser


def test_main_turns_a_missing_extra_into_one_line(monkeypatch, capsys):
    def handler(args):
        raise ModuleNotFoundError("No module named 'mcap'", name="mcap")

    monkeypatch.setattr(cli, "build_parser", lambda: _parser_with(handler))
    monkeypatch.chdir(ROOT)
    assert cli.main(["log", "review"]) == 2
    assert capsys.readouterr().err == missing_extra_message("meca log review", [("ground", "mcap")]) + "\n"


@pytest.mark.parametrize("name", ["onboard.no_such_module", "ground.flightlog.nope", "no_such_module"])
def test_main_lets_other_missing_modules_through_as_bugs(monkeypatch, name):
    def handler(args):
        raise ModuleNotFoundError(f"No module named {name!r}", name=name)

    monkeypatch.setattr(cli, "build_parser", lambda: _parser_with(handler))
    with pytest.raises(ModuleNotFoundError) as info:
        cli.main(["log", "review"])
    assert info.value.name == name
