"""A real `meca onboard` agent waits for a router started after it, flies, outlives a router restart, and does
not drive again on its own.

Every piece is a real process on 127.0.0.1: `meca router`, a `meca ground` station (mock mocap source: static
bodies at the mission's mocap rate, and the mission's heartbeat while it runs) and the agent of r1, each a
client of the router with the shipped robot client config (it waits and reconnects). The station and the
agent start 5 s before the router and wait for it. The mission is started with `meca mission start` as from
another shell. The router is killed mid-mission: the agent holds (stale mocap, then no heartbeat: the link is
lost). A new router on the same port: the station and the agent
reconnect, mocap and heartbeats are fresh again, and the agent reports its status but stays in HOLD
(`onboard.link_watch`) until a new `meca mission start`, after which it runs again.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import REPO_ROOT, free_port, wait_until
from tests.ground import test_mission_cli
from tests.ground.helpers import start_real_agents, stop_processes
from tests.ground.test_station import StateWatch
from tests.onboard.test_agent_waits_for_router import IDS3, robot_client_json5, waiting_fleet

pytestmark = [pytest.mark.slow, pytest.mark.timeout(150)]

model = test_mission_cli.model  # the fixture: a small exported policy and its manifest

TIME_LIMIT_S = 120.0  # longer than the test: the mission runs until the test ends it
ROUTER_LATE_S = 5.0  # the router starts this long after the station and the agent
HOLD_WATCH_S = 2.0  # how long the reconnected agent must keep holding with fresh mocap and heartbeats


def _meca(*args: str, log: Path | None = None) -> subprocess.Popen:
    """`meca ARGS` as a process of its own; output to `log` (or discarded)."""
    out = open(log, "w") if log is not None else subprocess.DEVNULL  # noqa: SIM115 (the child has a copy)
    try:
        return subprocess.Popen(
            [sys.executable, "-m", "onboard", *args], cwd=REPO_ROOT, stdout=out, stderr=subprocess.STDOUT
        )
    finally:
        if log is not None:
            out.close()


def _router(port: int, folder: Path, n: int) -> subprocess.Popen:
    proc = _meca("router", "--port", str(port), "--loopback", log=folder / f"router-{n}.log")
    ok = wait_until(
        lambda: "listening" in (folder / f"router-{n}.log").read_text() or proc.poll() is not None, 20
    )
    assert ok and proc.poll() is None, (folder / f"router-{n}.log").read_text()
    return proc


def _start_mission(files, mission_id: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "onboard", "mission", "start", "--fleet", str(files.fleet),
         "--mission", str(files.mission), "--mission-id", mission_id],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    # Only r1 has an agent (one target needs three robots in the fleet): the command reports r2 and r3 lost
    # and exits 1; r1's state is read from the roster.
    assert out.returncode == 1 and "start: robot r2 is LOST" in out.stdout, out.stdout + out.stderr
    assert "Traceback" not in out.stderr, out.stderr


def _r1(watch: StateWatch):
    watch.state()  # pumps the roster
    return watch.roster.health_of("r1")


def _log(folder: Path, name: str) -> str:
    return (folder / f"{name}.log").read_text(encoding="utf-8", errors="replace")


def test_an_agent_waits_for_a_late_router_flies_and_after_a_router_restart_runs_again_only_after_a_new_start(
    tmp_path, model
):
    port = free_port()
    files = waiting_fleet(tmp_path, port)  # r1..r3, one target; robots use the shipped robot client config
    mission = files.mission.read_text(encoding="utf-8")
    assert "time_limit_s: 5.0\n" in mission
    files.mission.write_text(mission.replace("time_limit_s: 5.0\n", f"time_limit_s: {TIME_LIMIT_S}\n"))
    # The station reconnects as the agent does: the robot client config (never gives up) for its session too.
    ground_cfg = tmp_path / "client-ground-wait.json5"
    ground_cfg.write_text(robot_client_json5(port), encoding="utf-8")
    procs: dict[str, subprocess.Popen] = {}
    watch = None
    try:
        # Station and agent first; the router comes up ROUTER_LATE_S later: both wait for it.
        procs["ground"] = _meca(
            "ground", "--fleet", str(files.fleet), "--mission", str(files.mission), "--zenoh", str(ground_cfg),
            "--source", "mock", "--no-view", log=tmp_path / "ground.log",
        )  # fmt: skip
        procs.update(start_real_agents(files, model, tmp_path, ("r1",)))
        time.sleep(ROUTER_LATE_S)
        assert procs["r1"].poll() is None and procs["ground"].poll() is None, _log(tmp_path, "r1")
        procs["router"] = _router(port, tmp_path, 1)
        watch = StateWatch(port, IDS3)
        up = lambda: (h := _r1(watch)).token and h.state == "IDLE" and watch.state() is not None  # noqa: E731
        assert wait_until(lambda: up() or procs["r1"].poll() is not None, timeout_s=60.0), _log(
            tmp_path, "r1"
        )
        assert up(), _log(tmp_path, "r1")
        assert watch.state().state == "IDLE"

        _start_mission(files, "m-before")
        assert wait_until(lambda: _r1(watch).state == "RUNNING", timeout_s=10.0), _log(tmp_path, "r1")
        assert watch.state().state == "RUNNING" and watch.state().mission_id == "m-before"

        # The router dies mid-mission (kill -9: no goodbye to anyone).
        watch.close()
        watch = None
        os.kill(procs["router"].pid, signal.SIGKILL)
        procs["router"].wait(timeout=10)
        killed = time.monotonic()
        # mocap goes stale at once (3 policy periods) and the heartbeat after its 1 s timeout: the link is lost
        assert wait_until(lambda: "link lost" in _log(tmp_path, "r1"), timeout_s=10.0), _log(tmp_path, "r1")
        log = _log(tmp_path, "r1")
        assert "RUNNING -> HOLD" in log and "holding until a new start" in log, log
        assert procs["r1"].poll() is None and procs["ground"].poll() is None

        # A new router on the same port: the station and the agent reconnect by themselves.
        procs["router"] = _router(port, tmp_path, 2)
        watch = StateWatch(port, IDS3)
        back = lambda: (h := _r1(watch)).token and h.statuses >= 3 and h.health == "alive"  # noqa: E731
        assert wait_until(back, timeout_s=20.0), (_r1(watch), _log(tmp_path, "r1"))
        print(f"r1 heard again {time.monotonic() - killed:.1f} s after the router was killed")
        # The station flies on (mission RUNNING, mocap and heartbeats fresh at the agent): r1 still holds.
        assert wait_until(
            lambda: (h := _r1(watch)).mocap_age_ms is not None and h.mocap_age_ms < 200, 10.0
        ), _r1(watch)
        deadline = time.monotonic() + HOLD_WATCH_S
        while time.monotonic() < deadline:
            h = _r1(watch)
            assert h.state == "HOLD", (h, _log(tmp_path, "r1"))
            time.sleep(0.05)
        state = watch.state()
        assert state is not None and state.state == "RUNNING" and state.mission_id == "m-before", state
        assert _r1(watch).mocap_age_ms < 200  # fresh frames: only the latch holds it

        # A new start: the agent arms and runs again.
        _start_mission(files, "m-after")
        assert wait_until(lambda: _r1(watch).state == "RUNNING", timeout_s=10.0), _log(tmp_path, "r1")
        assert watch.state().mission_id == "m-after"
        assert "HOLD -> ARMED" in _log(tmp_path, "r1")
    finally:
        if watch is not None:
            watch.close()
        stop_processes(procs)
