"""A real `meca onboard` agent with the shipped robot client config outlives the network: it waits for a router
that is not up yet, and reconnects when the router goes away and a new one takes its port."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.conftest import free_port, wait_until
from tests.ground import test_mission_cli
from tests.ground.helpers import Files, Hub, start_real_agents, stop_processes, write_files
from tests.ground.test_station import StateWatch

pytestmark = pytest.mark.slow

model = test_mission_cli.model  # the fixture: a small exported policy and its manifest

ROOT = Path(__file__).resolve().parents[2]
ROBOT_CONFIG = ROOT / "deploy" / "zenoh" / "client-robot.json5"
EXAMPLE_ENDPOINT = "tcp/192.168.1.10:7447"
IDS3 = ("r1", "r2", "r3")


def robot_client_json5(port: int) -> str:
    """deploy/zenoh/client-robot.json5 (its connect timeout and retry settings) aimed at 127.0.0.1:port."""
    text = ROBOT_CONFIG.read_text(encoding="utf-8")
    assert text.count(EXAMPLE_ENDPOINT) == 1, f"{ROBOT_CONFIG} no longer connects to {EXAMPLE_ENDPOINT}"
    return text.replace(EXAMPLE_ENDPOINT, f"tcp/127.0.0.1:{port}")


def waiting_fleet(folder: Path, port: int) -> Files:
    """write_files' fleet, whose robots use the shipped robot client config instead of a plain client."""
    files = write_files(folder, port, n_robots=3, n_targets=1)
    (folder / "client-robot.json5").write_text(robot_client_json5(port), encoding="utf-8")
    fleet = files.fleet.read_text(encoding="utf-8")
    assert "robot: client.json5" in fleet
    files.fleet.write_text(
        fleet.replace("robot: client.json5", "robot: client-robot.json5"), encoding="utf-8"
    )
    return files


def _heard(watch: StateWatch, robot_id: str, statuses: int) -> bool:
    watch.watch.pump()
    health = watch.roster.health_of(robot_id)
    return health.token and health.statuses >= statuses


def _router_hears(port: int, folder: Path) -> tuple[Hub, StateWatch]:
    """A router on `port` and a watch of it, once it hears r1's token and three of its statuses."""
    hub = Hub(port)
    watch = StateWatch(port, IDS3)
    assert wait_until(lambda: _heard(watch, "r1", 3), timeout_s=10.0), (
        watch.roster.health_of("r1"),
        _log(folder, "r1"),
    )
    return hub, watch


def _log(folder: Path, robot_id: str) -> str:
    return (folder / f"{robot_id}.log").read_text(encoding="utf-8", errors="replace")


def test_the_shipped_robot_config_never_gives_up_connecting():
    import zenoh

    connect = zenoh.Config.from_file(str(ROBOT_CONFIG)).get_json("connect")
    assert '"exit_on_failure":false' in connect and '"timeout_ms":-1' in connect, connect


def test_an_agent_started_before_the_router_waits_for_it_and_reconnects_to_a_new_one(tmp_path, model):
    port = free_port()  # nothing listens here until the first Hub
    files = waiting_fleet(tmp_path, port)
    procs = start_real_agents(files, model, tmp_path, ("r1",))
    agent = procs["r1"]
    hub = watch = None
    try:
        time.sleep(3.0)
        assert agent.poll() is None, f"the agent exited with {agent.returncode}:\n{_log(tmp_path, 'r1')}"

        hub, watch = _router_hears(port, tmp_path)

        # The router goes away: the agent keeps running and retrying.
        watch.close()
        hub.close()
        watch = hub = None
        time.sleep(3.0)
        assert agent.poll() is None, f"the agent exited with {agent.returncode}:\n{_log(tmp_path, 'r1')}"

        # A new router on the same port: the agent's session reconnects and its statuses flow again.
        hub, watch = _router_hears(port, tmp_path)
        assert agent.poll() is None
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(timeout=10) == 0, _log(tmp_path, "r1")
    finally:
        stop_processes(procs)
        if watch is not None:
            watch.close()
        if hub is not None:
            hub.close()


def test_an_agent_waiting_for_the_router_ends_on_sigterm(tmp_path, model):
    # systemctl stop sends SIGTERM; an agent that is still waiting for the router ends on it at once (it has
    # sent nothing yet), not after the unit's TimeoutStopSec.
    files = waiting_fleet(tmp_path, free_port())
    procs = start_real_agents(files, model, tmp_path, ("r1",))
    try:
        time.sleep(3.0)
        agent = procs["r1"]
        assert agent.poll() is None, _log(tmp_path, "r1")
        t0 = time.monotonic()
        agent.send_signal(signal.SIGTERM)
        try:
            agent.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pytest.fail(f"still running 10 s after SIGTERM:\n{_log(tmp_path, 'r1')}")
        assert time.monotonic() - t0 < 2.0  # the default action: at once
    finally:
        stop_processes(procs)
