"""The packages run on Python 3.10, the oldest that pyproject.toml's requires-python allows (JetPack 6's Python).

ruff (pyproject.toml's target-version py310, in `make test`) refuses syntax newer than 3.10 (`except*`, `type`
statements, quotes reused inside f-strings), but not names that later versions added to the standard library.
This test walks every module of onboard/, ground/, sim/ and training/ and fails on an import, an attribute of
an imported module or a builtin that Python 3.10 does not have (NEWER_THAN_310), unless the use sits under an
`if` that tests `sys.version_info` or in a `try` that catches ImportError or AttributeError (a fallback).
"""

from __future__ import annotations

import ast
import re
from collections.abc import Iterator
from pathlib import Path

from tests.conftest import REPO_ROOT

PACKAGES = ("onboard", "ground", "sim", "training")

# Modules Python 3.10's standard library does not have.
NEW_MODULES = frozenset({"tomllib", "wsgiref.types"})

# Names added to standard-library modules after 3.10: module -> names.
NEW_NAMES: dict[str, frozenset[str]] = {
    "asyncio": frozenset(
        {"Barrier", "BrokenBarrierError", "Runner", "TaskGroup", "Timeout", "timeout", "timeout_at"}
    ),
    "collections.abc": frozenset({"Buffer"}),
    "contextlib": frozenset({"chdir"}),
    "copy": frozenset({"replace"}),
    "datetime": frozenset({"UTC"}),
    "enum": frozenset(
        {"EnumCheck", "FlagBoundary", "ReprEnum", "StrEnum", "global_enum", "member", "nonmember", "verify"}
    ),
    "hashlib": frozenset({"file_digest"}),
    "inspect": frozenset({"markcoroutinefunction"}),
    "itertools": frozenset({"batched"}),
    "logging": frozenset({"getHandlerByName", "getHandlerNames", "getLevelNamesMapping"}),
    "math": frozenset({"cbrt", "exp2", "fma", "sumprod"}),
    "operator": frozenset({"call"}),
    "os": frozenset({"process_cpu_count"}),
    "re": frozenset({"NOFLAG"}),
    "sys": frozenset({"exception", "monitoring"}),
    "types": frozenset({"get_original_bases"}),
    "typing": frozenset(
        {
            "LiteralString",
            "Never",
            "NotRequired",
            "ReadOnly",
            "Required",
            "Self",
            "TypeAliasType",
            "TypeIs",
            "TypeVarTuple",
            "Unpack",
            "assert_never",
            "assert_type",
            "clear_overloads",
            "dataclass_transform",
            "get_overloads",
            "override",
            "reveal_type",
        }
    ),
    "warnings": frozenset({"deprecated"}),
}

# Builtins added after 3.10, and a method every exception has only since 3.11.
NEW_BUILTINS = frozenset({"BaseExceptionGroup", "ExceptionGroup", "PythonFinalizationError"})
NEW_METHODS = frozenset({"add_note"})

FALLBACK_ERRORS = frozenset({"ImportError", "ModuleNotFoundError", "AttributeError", "Exception"})


def _is_version_test(test: ast.expr) -> bool:
    return any(isinstance(n, ast.Attribute) and n.attr == "version_info" for n in ast.walk(test))


def _catches_fallback(handlers: list[ast.ExceptHandler]) -> bool:
    for h in handlers:
        kinds = h.type.elts if isinstance(h.type, ast.Tuple) else [h.type]
        if h.type is None or any(isinstance(k, ast.Name) and k.id in FALLBACK_ERRORS for k in kinds):
            return True
    return False


def _checked_nodes(tree: ast.AST) -> Iterator[ast.AST]:
    """Every node of `tree` except those under a version test or in a try body with a fallback handler."""
    stack = [tree]
    while stack:
        node = stack.pop()
        yield node
        if isinstance(node, ast.If) and _is_version_test(node.test):
            continue
        if isinstance(node, ast.Try) and _catches_fallback(node.handlers):
            stack.extend([*node.handlers, *node.orelse, *node.finalbody])
            continue
        stack.extend(ast.iter_child_nodes(node))


def newer_than_310(source: str, name: str = "<source>") -> list[str]:
    """'name:line: what' for each use of a standard-library name that Python 3.10 lacks."""
    tree = ast.parse(source, name)
    aliases: dict[str, str] = {}  # local name -> module, from `import M [as A]`
    found = []
    nodes = list(_checked_nodes(tree))
    for node in nodes:
        if isinstance(node, ast.Import):
            for a in node.names:
                aliases[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
                if a.name in NEW_MODULES:
                    found.append(f"{name}:{node.lineno}: import {a.name}")
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            if node.module in NEW_MODULES:
                found.append(f"{name}:{node.lineno}: from {node.module} import ...")
            for a in node.names:
                if a.name in NEW_NAMES.get(node.module, ()):
                    found.append(f"{name}:{node.lineno}: from {node.module} import {a.name}")
                if f"{node.module}.{a.name}" in NEW_MODULES:
                    found.append(f"{name}:{node.lineno}: from {node.module} import {a.name}")
    for node in nodes:
        if isinstance(node, ast.Attribute):
            if node.attr in NEW_METHODS:
                found.append(f"{name}:{node.lineno}: .{node.attr}()")
            if isinstance(node.value, ast.Name) and node.value.id in aliases:
                module = aliases[node.value.id]
                if node.attr in NEW_NAMES.get(module, ()):
                    found.append(f"{name}:{node.lineno}: {module}.{node.attr}")
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load) and node.id in NEW_BUILTINS:
            found.append(f"{name}:{node.lineno}: {node.id}")
    return sorted(found)


def package_modules() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (REPO_ROOT / pkg).rglob("*.py"))


def test_the_check_finds_each_kind_of_newer_name_and_spares_fallbacks():
    source = """
import datetime as dt
import tomllib
from typing import Self
from enum import StrEnum
import asyncio

when = dt.UTC
group = ExceptionGroup("x", [ValueError()])
err = ValueError()
err.add_note("more")

async def main():
    async with asyncio.TaskGroup() as tg:
        pass

try:
    import tomllib as toml
except ModuleNotFoundError:
    toml = None
import sys
if sys.version_info >= (3, 11):
    from typing import Self as S
"""
    got = newer_than_310(source, "m.py")
    assert got == sorted(
        [
            "m.py:3: import tomllib",
            "m.py:4: from typing import Self",
            "m.py:5: from enum import StrEnum",
            "m.py:8: datetime.UTC",
            "m.py:9: ExceptionGroup",
            "m.py:11: .add_note()",
            "m.py:14: asyncio.TaskGroup",
        ]
    ), got


def test_names_python_3_10_has_are_not_reported():
    source = """
import datetime
import itertools
from typing import ParamSpec, TypeAlias, TypeGuard
from dataclasses import dataclass

when = datetime.timezone.utc
pairs = itertools.pairwise([1, 2, 3])

@dataclass(slots=True, kw_only=True)
class A:
    x: int | None = None
"""
    assert newer_than_310(source) == []


def test_no_module_of_the_packages_uses_a_name_python_3_10_lacks():
    modules = package_modules()
    assert len(modules) > 100, len(modules)
    found = [
        hit
        for p in modules
        for hit in newer_than_310(p.read_text(encoding="utf-8"), str(p.relative_to(REPO_ROOT)))
    ]
    assert found == [], "\n".join(found)


def test_ruff_checks_syntax_for_the_oldest_python_the_package_allows():
    text = (REPO_ROOT / "pyproject.toml").read_text(encoding="utf-8")
    requires = re.search(r'^requires-python = ">=3\.(\d+)"', text, re.MULTILINE)
    target = re.search(r'^target-version = "py3(\d+)"', text, re.MULTILINE)
    assert requires and target, "requires-python or ruff's target-version is missing from pyproject.toml"
    assert requires.group(1) == target.group(1) == "10", (requires.group(0), target.group(0))
