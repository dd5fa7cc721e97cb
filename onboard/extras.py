"""Which extra of the meca-hil distribution provides a third-party module, and the one line that says so.

The command modules import their heavy dependencies inside the handlers (see onboard.cli), so a missing extra
shows up as a ModuleNotFoundError while a command runs. onboard.cli turns one whose module is named here into
`missing_extra_message`'s line and exit code 2. A module not named here, our own packages included, is a bug
and keeps its traceback. Commands whose work runs in child processes are checked before they start
(`CHILD_PROCESS_NEEDS`), since a child's error would only reach its log. Standard library only.
"""

from __future__ import annotations

import importlib.util
import shlex
from pathlib import Path

DISTRIBUTION = "meca-hil"

# Top-level import name -> the extra in pyproject.toml that installs it (directly or as a dependency of a
# direct requirement: mcap brings zstandard and lz4). tests/onboard/test_extras.py checks that every direct
# requirement of these extras is listed.
EXTRA_OF_MODULE: dict[str, str] = {
    "numpy": "onboard",
    "onnxruntime": "onboard",
    "zenoh": "onboard",
    "yaml": "onboard",
    "msgspec": "onboard",
    "scipy": "sim",
    "pymunk": "sim",
    "mcap": "ground",
    "zstandard": "ground",
    "lz4": "ground",
    "matplotlib": "ground",
    "rich": "ground",
    "motioncapture": "mocap",
    "foxglove": "ground",
    "torch": "train",
    "onnx": "train",
    "tensorboard": "train",
    "pettingzoo": "marl",
    "gymnasium": "marl",
    "pytest": "dev",
    "pytest_timeout": "dev",
    "xdist": "dev",
    "hypothesis": "dev",
    "jsonschema": "dev",
    "websockets": "dev",
}


# Modules the child processes of a command import: sim.hil runs `meca sim plant` (pymunk, scipy) and
# `meca ground --record` (mcap); `meca demo` also runs `meca log review` (mcap).
CHILD_PROCESS_NEEDS: dict[str, tuple[str, ...]] = {
    "meca hil": ("pymunk", "scipy", "mcap"),
    "meca demo": ("pymunk", "scipy", "mcap"),
}


def extra_for(exc: ModuleNotFoundError) -> tuple[str, str] | None:
    """(extra, top-level module) when exc is about a module of an extra, else None."""
    if not exc.name:
        return None
    module = exc.name.partition(".")[0]
    extra = EXTRA_OF_MODULE.get(module)
    return None if extra is None else (extra, module)


def _importable(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def missing_for_children(command: str) -> list[tuple[str, str]]:
    """[(extra, module)] of the modules `command`'s child processes need that cannot be imported here."""
    return [(EXTRA_OF_MODULE[m], m) for m in CHILD_PROCESS_NEEDS.get(command, ()) if not _importable(m)]


def _source_root() -> Path | None:
    """The checkout this package is imported from (an editable install), or None for an installed wheel."""
    root = Path(__file__).resolve().parent.parent
    if (root / "pyproject.toml").is_file() and (root / "constraints.txt").is_file():
        return root
    return None


def install_command(extras: list[str]) -> str:
    """The pip command that adds extras: from the checkout when this package runs from one."""
    names = ",".join(extras)
    root = _source_root()
    if root is None:
        return f"pip install {shlex.quote(f'{DISTRIBUTION}[{names}]')}"
    if root == Path.cwd().resolve():
        return f"pip install -c constraints.txt {shlex.quote(f'.[{names}]')}"
    constraints = shlex.quote(str(root / "constraints.txt"))
    return f"pip install -c {constraints} {shlex.quote(f'{root}[{names}]')}"


def _and(words: list[str]) -> str:
    return words[0] if len(words) == 1 else f"{', '.join(words[:-1])} and {words[-1]}"


def missing_extra_message(command: str, missing: list[tuple[str, str]]) -> str:
    """One line: which extras `command` needs, the modules that are missing, and how to install them.

    missing: [(extra, module)], e.g. [("ground", "mcap")].
    """
    extras = list(dict.fromkeys(extra for extra, _ in missing))
    modules = list(dict.fromkeys(module for _, module in missing))
    what = f"the '{extras[0]}' extra" if len(extras) == 1 else f"the {_and([repr(e) for e in extras])} extras"
    verb = "is" if len(modules) == 1 else "are"
    return f"{command}: needs {what} ({_and(modules)} {verb} not installed): {install_command(extras)}"
