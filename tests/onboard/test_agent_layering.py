"""The agent's modules need only the `onboard` extra: they import with torch, pymunk, scipy and onnx absent,
and their import statements (also inside functions) name only the standard library and numpy, onnxruntime,
zenoh, yaml and onboard itself. (test_agent.py runs the agent process itself with those packages blocked.)"""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO_ROOT
from tests.test_layering import import_with_blocked, imports_in, root

AGENT_MODULES = (
    "onboard.agent",
    "onboard.slots",
    "onboard.controller",
    "onboard.state",
    "onboard.safety",
    "onboard.bench_onboard",
    "onboard.messages",
    "onboard.wire_schemas",
    "onboard.auth",
    "onboard.protocol",
)
ONBOARD_EXTRA = {"numpy", "onnxruntime", "zenoh", "yaml", "msgspec", "onboard"}


def test_agent_modules_import_with_torch_pymunk_scipy_and_onnx_absent():
    result = import_with_blocked(list(AGENT_MODULES), ("torch", "pymunk", "scipy", "onnx"))
    assert result["errors"] == {}
    assert result["leaked"] == []  # and nothing pulled in training


def test_agent_modules_import_only_the_standard_library_and_the_onboard_extra():
    bad = []
    for module in AGENT_MODULES:
        path = REPO_ROOT.joinpath(*module.split(".")).with_suffix(".py")
        for line, name, _top in imports_in(path):
            if root(name) not in ONBOARD_EXTRA and root(name) not in sys.stdlib_module_names:
                bad.append(f"{path.name}:{line} imports {name}")
    assert bad == []


def test_onboard_and_bench_onboard_help_work_without_heavy_packages():
    code = (
        "import importlib.abc, sys\n"
        "class Absent(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in {'torch', 'pymunk', 'scipy', 'onnx'}:\n"
        "            raise ModuleNotFoundError(name, name=name)\n"
        "sys.meta_path.insert(0, Absent())\n"
        "from onboard.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    for args in (["onboard", "--help"], ["bench", "onboard", "--help"]):
        out = subprocess.run(
            [sys.executable, "-c", code, *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 0, out.stderr
        assert "Example" in out.stdout and "--model" in out.stdout
