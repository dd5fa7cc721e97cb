"""The product's text speaks of the product: no references to how it was developed.

Every tracked (or new, not ignored) *.py, *.md, *.yaml, *.yml, *.toml and *.json5 file is scanned for phrases
that point at development history instead of at the code: numbered work sessions and issues, a design
document that is not in the repository, and the machine it was developed on. Comments say what the code
does and why; measured figures live in docs/results.md.

Each pattern is written with a character class so that this file's own text does not match it.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUFFIXES = (".py", ".md", ".yaml", ".yml", ".toml", ".json5")
SKIP_DIRS = (".venv/", "runs/")

# (pattern, flags): the [x] classes keep the literal phrases out of this file.
PATTERNS = [
    (r"\b[s]essions? [0-9]", re.IGNORECASE),
    (r"\b[i]ssue [0-9]", re.IGNORECASE),
    (r"\b[i]ssue #", re.IGNORECASE),
    (r"\b[t]his 2-core", re.IGNORECASE),
    (r"\b[D]ESIGN section", 0),
    (r"\b[D]ESIGN [0-9]", 0),
    (r"\b[D]ESIGN\.md", 0),
    (r"\b[d]evelopment session", re.IGNORECASE),
]
COMPILED = [re.compile(p, f) for p, f in PATTERNS]


def product_files() -> list[Path]:
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    files = []
    for rel in out.splitlines():
        if rel.endswith(SUFFIXES) and not rel.startswith(SKIP_DIRS) and (ROOT / rel).is_file():
            files.append(ROOT / rel)
    return files


def hits(path: Path) -> list[str]:
    text = path.read_text(encoding="utf-8", errors="replace")
    rel = path.relative_to(ROOT).as_posix()
    found = []
    for n, line in enumerate(text.splitlines(), 1):
        for rx in COMPILED:
            m = rx.search(line)
            if m:
                found.append(f"{rel}:{n}: {m.group(0)!r} in {line.strip()[:100]!r}")
    return found


def test_patterns_do_not_match_this_file_literally():
    assert hits(Path(__file__)) == []


def test_patterns_catch_history_and_spare_product_words():
    # each "~" is dropped before the check, so that the source line holds no match
    bad_lines = (
        "sess~ion 2: a run",
        "Sess~ions 3-4",
        "see iss~ue 4",
        "iss~ue #7",
        "on th~is 2-core machine",
        "DES~IGN section 3",
        "DES~IGN 5",
        "DES~IGN.md",
        "a develop~ment session",
    )
    for bad in (line.replace("~", "") for line in bad_lines):
        assert any(rx.search(bad) for rx in COMPILED), bad
    for fine in (
        "the zenoh session closes",
        "onnxruntime.InferenceSession(path)",
        "the session lease",
        'scope="session"',
        "a loaded 2-core host",
        "the design of the ring",
    ):
        assert not any(rx.search(fine) for rx in COMPILED), fine


@pytest.mark.skipif(
    shutil.which("git") is None or not (ROOT / ".git").exists(), reason="needs a git checkout"
)
def test_no_development_history_in_product_text():
    files = product_files()
    assert files, "git ls-files listed no product files"
    found = [h for f in files for h in hits(f)]
    assert not found, "development history in product text:\n" + "\n".join(found)
