"""Shared constants have one definition: other modules import it instead of writing the number again.

A scan of every assignment in the packages (module level, classes and functions) for the guarded names: only
the defining module may give one of them a literal value (a constant expression: no name, attribute or call
in it); a guarded name without a defining module (an older name of a constant) gets none anywhere. Modules
listed in ALLOWED_COPIES still carry a copy and are to import the definition instead.
"""

from __future__ import annotations

import ast
from pathlib import Path

from ground import mission
from onboard import agent, spec
from tests.conftest import REPO_ROOT

PACKAGES = ("onboard", "sim", "training", "ground")

# name -> the one module (path from the repository root) that defines it
DEFINITIONS = {
    "STALE_FRAME_PERIODS": "onboard/spec.py",
    "N_ACTIONS": "onboard/spec.py",
    "KEY_MIN_BYTES": "onboard/config.py",
    "ID_PATTERN": "onboard/keys.py",
    "ROBOT_STATES": "onboard/messages.py",
    "MISSION_TERMINAL_STATES": "onboard/messages.py",
}
# Older names of the same values, which no module may give a value of its own any more.
OLD_NAMES = {"STALE_PERIODS", "MIN_KEY_BYTES", "TERMINAL", "TERMINAL_STATES", "_STATES"}
GUARDED = set(DEFINITIONS) | OLD_NAMES
# Copies that remain for now, each to be replaced by an import of the definition.
ALLOWED_COPIES: dict[str, set[str]] = {}
# The id rule as text: written once (onboard/keys.py), compiled or embedded elsewhere from ID_PATTERN.
ID_RULE_TEXT = "[A-Za-z0-9][A-Za-z0-9_-]{0,63}"


def _is_literal(node: ast.AST) -> bool:
    return not any(isinstance(n, (ast.Name, ast.Attribute, ast.Call)) for n in ast.walk(node))


def _pairs(target: ast.AST, value: ast.AST | None) -> list[tuple[str, ast.AST | None]]:
    """(name, the value it gets, or None when the scan cannot tell) for each plain name an assignment sets."""
    if isinstance(target, ast.Name):
        return [(target.id, value)]
    if isinstance(target, (ast.Tuple, ast.List)):
        values = value.elts if isinstance(value, (ast.Tuple, ast.List)) else None
        if values is not None and len(values) == len(target.elts):
            return [p for t, v in zip(target.elts, values, strict=True) for p in _pairs(t, v)]
        return [p for t in target.elts for p in _pairs(t, None)]
    return []


def literal_assignments(path: Path, names: set[str]) -> list[tuple[int, str]]:
    """(line, name) of every assignment in the file that gives one of `names` a literal value."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Assign):
            pairs = [p for t in node.targets for p in _pairs(t, node.value)]
        elif isinstance(node, (ast.AnnAssign, ast.AugAssign)) and node.value is not None:
            pairs = _pairs(node.target, node.value)
        else:
            continue
        found += [(node.lineno, n) for n, v in pairs if n in names and (v is None or _is_literal(v))]
    return sorted(found)


def copies_in_packages(root: Path) -> dict[str, set[str]]:
    """{file (path from root): guarded names it assigns a literal} outside each name's defining module."""
    out: dict[str, set[str]] = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            rel = path.relative_to(root).as_posix()
            for _, name in literal_assignments(path, GUARDED):
                if DEFINITIONS.get(name) != rel:
                    out.setdefault(rel, set()).add(name)
    return out


def test_guarded_constants_are_defined_once_and_imported_elsewhere():
    copies = copies_in_packages(REPO_ROOT)
    unexpected = {f: names - ALLOWED_COPIES.get(f, set()) for f, names in copies.items()}
    unexpected = {f: sorted(n) for f, n in unexpected.items() if n}
    assert unexpected == {}, f"import these from their defining module ({DEFINITIONS}) instead: {unexpected}"


def test_the_id_rule_is_written_out_only_where_it_is_defined():
    where = [
        path.relative_to(REPO_ROOT).as_posix()
        for package in PACKAGES
        for path in sorted((REPO_ROOT / package).rglob("*.py"))
        if ID_RULE_TEXT in path.read_text()
    ]
    assert where == [DEFINITIONS["ID_PATTERN"]]


def test_the_allow_list_names_only_copies_that_are_still_there():
    copies = copies_in_packages(REPO_ROOT)
    gone = {f: sorted(names - copies.get(f, set())) for f, names in ALLOWED_COPIES.items()}
    assert {f: n for f, n in gone.items() if n} == {}, (
        "these no longer copy the constant: drop them from the list"
    )


def test_the_definition_is_where_the_table_says_and_the_modules_read_it():
    for name, module in DEFINITIONS.items():
        assert [n for _, n in literal_assignments(REPO_ROOT / module, {name})] == [name]
    assert mission.STALE_FRAME_PERIODS is spec.STALE_FRAME_PERIODS
    assert agent.spec is spec and not hasattr(agent, "STALE_PERIODS")


def test_the_scan_finds_literal_copies_and_lets_imports_and_derived_values_pass(tmp_path):
    # The scanner itself, on one file with each case, so a scan that finds nothing cannot pass silently.
    f = tmp_path / "mod.py"
    f.write_text(
        "from onboard.spec import STALE_FRAME_PERIODS\n"
        "STALE_PERIODS = 3\n"
        "STALE_FRAME_PERIODS: int = 2 + 1\n"
        "X, STALE_PERIODS = 1, 4\n"
        "STALE_PERIODS = STALE_FRAME_PERIODS\n"
        "import onboard.spec as s\n"
        "STALE_PERIODS = s.STALE_FRAME_PERIODS * 2\n"
        "class C:\n    STALE_FRAME_PERIODS = 5\n"
        "def f():\n    STALE_PERIODS = int('3')\n"
        "OTHER = 3\n"
    )
    found = literal_assignments(f, GUARDED)
    assert found == [
        (2, "STALE_PERIODS"),
        (3, "STALE_FRAME_PERIODS"),
        (4, "STALE_PERIODS"),
        (9, "STALE_FRAME_PERIODS"),
    ]
