"""The dependency direction of the packages: onboard <- sim <- training, ground on onboard and sim.task.

Two kinds of checks: every module imports in a fresh interpreter where the packages it must not need are
absent (a meta-path finder makes them raise ModuleNotFoundError), and a scan of every import statement, also
those inside functions, for imports that cross the layers the wrong way.
"""

from __future__ import annotations

import ast
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("onboard", "sim", "training", "ground")

# python -c BLOCKED_IMPORT "blocked,names" "module1,module2" prints {"errors": {...}, "leaked": [...]}
BLOCKED_IMPORT = """
import importlib, importlib.abc, json, sys, traceback

BLOCKED = set(filter(None, sys.argv[1].split(",")))

class Absent(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by test_layering)", name=name)
        return None

sys.meta_path.insert(0, Absent())
errors = {}
for module in filter(None, sys.argv[2].split(",")):
    try:
        importlib.import_module(module)
    except Exception as exc:
        errors[module] = "".join(traceback.format_exception_only(type(exc), exc)).strip()[-600:]
if sys.argv[3:] == ["--cli"]:
    try:
        from onboard.cli import build_parser
        build_parser().format_help()
    except Exception as exc:
        errors["build_parser()"] = "".join(traceback.format_exception_only(type(exc), exc)).strip()
leaked = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED | {"training"} - set(sys.argv[4:]))
print(json.dumps({"errors": errors, "leaked": leaked}))
"""


def modules_of(package: str) -> list[str]:
    """Every module of a package in the working tree, without importing it (`__main__` left out)."""
    root = REPO_ROOT / package
    if not (root / "__init__.py").is_file():
        return []
    names = [package]
    for info in pkgutil.walk_packages([str(root)], prefix=f"{package}."):
        if not info.name.endswith(".__main__"):
            names.append(info.name)
    return names


def import_with_blocked(modules: list[str], blocked: tuple[str, ...], cli: bool = False) -> dict:
    args = [",".join(blocked), ",".join(modules)]
    if cli:
        args += ["--cli", "training"]  # the CLI imports training.commands (stdlib only) by design
    out = subprocess.run(
        [sys.executable, "-c", BLOCKED_IMPORT, *args],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_every_onboard_module_imports_without_torch_pymunk_or_scipy():
    modules = modules_of("onboard")
    assert "onboard.protocol" in modules and "onboard.__main__" not in modules
    result = import_with_blocked(modules, ("torch", "pymunk", "scipy"))
    assert result["errors"] == {}
    assert result["leaked"] == []


def test_every_ground_module_imports_without_torch_or_pymunk():
    modules = [m for m in modules_of("ground") if m != "ground"]
    if not modules:
        pytest.skip("ground has no modules yet")
    result = import_with_blocked(modules, ("torch", "pymunk"))
    assert result["errors"] == {}
    assert result["leaked"] == []


def test_meca_cli_builds_its_parser_without_torch_pymunk_or_scipy():
    result = import_with_blocked([], ("torch", "pymunk", "scipy"), cli=True)
    assert result["errors"] == {}
    assert result["leaked"] == []


def test_no_module_outside_training_imports_training_at_import_time():
    modules = [m for p in ("onboard", "sim", "ground") for m in modules_of(p)]
    result = import_with_blocked(modules, ())
    assert result["errors"] == {}
    assert result["leaked"] == [], "these modules pulled in training"


# --- Static scan of import statements -----------------------------------------------------------------------


def imports_in(path: Path) -> list[tuple[int, str, bool]]:
    """(line, absolute module name, at module top level?) of every import in a file; imports under
    `if TYPE_CHECKING:` are left out (they never run)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = ".".join(path.relative_to(REPO_ROOT).with_suffix("").parts[:-1])
    found: list[tuple[int, str, bool]] = []

    def visit(node: ast.AST, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                continue
            if isinstance(child, ast.Import):
                found.extend((child.lineno, a.name, top) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:  # relative import
                    parent = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join([*parent, base] if base else parent)
                # `from sim import task` imports sim.task: record the submodule when it is one.
                for a in child.names:
                    sub = REPO_ROOT.joinpath(*base.split("."), a.name)
                    is_module = sub.with_suffix(".py").is_file() or (sub / "__init__.py").is_file()
                    found.append((child.lineno, f"{base}.{a.name}" if is_module else base, top))
            body_top = top and not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))
            visit(child, body_top)

    visit(tree, True)
    return found


def files_of(package: str) -> list[Path]:
    return sorted((REPO_ROOT / package).rglob("*.py"))


def root(module: str) -> str:
    return module.split(".")[0]


def violations(package: str, allowed, skip_commands: bool = False) -> list[str]:
    bad = []
    for path in files_of(package):
        if skip_commands and path.name in ("commands.py", "cli.py", "__main__.py"):
            continue
        for line, module, _ in imports_in(path):
            if not allowed(module):
                bad.append(f"{path.relative_to(REPO_ROOT)}:{line} imports {module}")
    return bad


def test_onboard_never_imports_heavy_or_higher_layers_even_inside_functions():
    # CLI command modules may import other packages inside their handlers; everything else in onboard must run
    # on a robot that has only numpy, onnxruntime, zenoh and pyyaml.
    forbidden = {
        "torch",
        "pymunk",
        "scipy",
        "onnx",
        "sim",
        "training",
        "ground",
        "matplotlib",
        "mcap",
        "rich",
    }
    assert violations("onboard", lambda m: root(m) not in forbidden, skip_commands=True) == []


def test_sim_never_imports_training_or_ground():
    assert violations("sim", lambda m: root(m) not in {"training", "ground", "torch"}) == []


def test_ground_never_imports_pymunk_torch_training_and_only_the_task_from_sim():
    def allowed(m: str) -> bool:
        if root(m) in {"pymunk", "torch", "training"}:
            return False
        return root(m) != "sim" or m == "sim.task" or m.startswith("sim.task.")

    assert violations("ground", allowed) == []


def test_command_modules_import_only_the_standard_library_at_top_level():
    bad = []
    for package in PACKAGES:
        path = REPO_ROOT / package / "commands.py"
        if not path.is_file():
            continue
        for line, module, top in imports_in(path):
            if top and root(module) not in sys.stdlib_module_names and module != "__future__":
                bad.append(f"{path.relative_to(REPO_ROOT)}:{line} imports {module} at top level")
    assert bad == []


def test_the_import_scan_sees_imports_inside_functions_and_skips_type_checking(tmp_path, monkeypatch):
    # The scanner itself, on a file with each case, so a scan that sees nothing cannot pass silently.
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "mod.py").write_text(
        "from typing import TYPE_CHECKING\n"
        "import os\n"
        "if TYPE_CHECKING:\n    import torch\n"
        "def f():\n    import pymunk\n    from . import sibling\n"
    )
    monkeypatch.setattr(sys.modules[__name__], "REPO_ROOT", tmp_path)
    found = imports_in(pkg / "mod.py")
    assert (2, "os", True) in found and (6, "pymunk", False) in found
    assert all(m != "torch" for _, m, _ in found)
    assert (7, "pkg", False) in found  # `from . import sibling`, sibling not a file: the package itself
