"""The suite's xdist grouping (tests/conftest.py) names files that exist: a renamed file would leave the group
silently and run its latency bounds beside the rest of the suite."""

from __future__ import annotations

from tests.conftest import HEAVY_FILES, HEAVY_TESTS, REALTIME_FILES, REPO_ROOT


def test_every_grouped_file_and_test_exists():
    for path in (*HEAVY_FILES, *REALTIME_FILES):
        assert (REPO_ROOT / path).is_file(), path
    for node in HEAVY_TESTS:
        path, name = node.split("::", 1)
        assert f"def {name}(" in (REPO_ROOT / path).read_text(), node
