"""The exit codes `meca mission status --help` states, from real `meca` processes: 1 when a robot is lost (as
when nothing runs), 0 when every enabled robot answers. Every zenoh session is a client of a router in this
process on 127.0.0.1 with multicast scouting off (tests.ground.helpers)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT
from tests.ground.helpers import FakeAgent, Hub, write_files

pytestmark = pytest.mark.slow  # real meca processes, several seconds each

IDS3 = ("r1", "r2", "r3")


@pytest.fixture
def hub():
    h = Hub()
    yield h
    h.close()


def meca_process(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "onboard", *argv],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def status_args(files, *extra: str) -> list[str]:
    return ["mission", "status", "--fleet", str(files.fleet), "--mission", str(files.mission), *extra]


def test_mission_status_with_nothing_running_exits_1_and_shows_every_robot_lost(hub, tmp_path):
    files = write_files(tmp_path, hub.port, n_robots=3, n_targets=1)
    out = meca_process(*status_args(files, "--gather", "0.5"))
    assert out.returncode == 1, out.stdout + out.stderr
    assert out.stdout.count("lost") == 3 and "no ground station heard" in out.stdout


def test_mission_status_exits_0_when_every_robot_answers_and_1_when_one_is_lost(hub, tmp_path):
    files = write_files(tmp_path, hub.port, n_robots=3, n_targets=1)
    agents = [FakeAgent(hub.port, rid, files.key) for rid in IDS3]
    try:
        out = meca_process(*status_args(files, "--gather", "1.0", "--json"))
        assert out.returncode == 0, out.stdout + out.stderr
        health = {r: v["health"] for r, v in json.loads(out.stdout)["robots"].items()}
        assert health == dict.fromkeys(IDS3, "alive")
        agents.pop().close()  # r3 gone: its liveliness token goes with its session
        out = meca_process(*status_args(files, "--gather", "1.0"))
        assert out.returncode == 1, out.stdout + out.stderr
        assert "r3" in out.stdout and "lost" in out.stdout
    finally:
        for a in agents:
            a.close()
