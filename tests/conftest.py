"""Fixtures and helpers shared by the whole test suite: repo paths, free ports, zenoh sessions on loopback.

Helpers are plain functions too: `from tests.conftest import free_port, wait_until`.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import pytest

if TYPE_CHECKING:
    import zenoh

REPO_ROOT = Path(__file__).resolve().parents[1]


# Fixtures that run real HIL missions (`meca hil`): a test that requests one is a `hil` test.
HIL_FIXTURES = frozenset({"hil_flights"})


# Tests that load every core for seconds (torch training on two threads, 10 robots at 100 Hz for a minute).
# With pytest-xdist (`--dist loadgroup`) they share one worker, so no two of them run at once.
HEAVY_FILES = ("tests/training/test_mappo.py", "tests/sim/test_multihost_netns.py")
HEAVY_TESTS = frozenset(
    {
        "tests/ground/test_recorder.py::test_ten_robots_status_and_mocap_at_100_hz_for_60_s_are_all_recorded_and_valid"
    }
)
# Tests whose bounds are real-time latencies of agent, base, station and plant processes (a tick within a
# period, a wheel command within 0.2 s of the watchdog, a killed agent flagged within 0.5 s, a mission timed out
# within a policy period, replay at its pace). With the HIL runs they are `realtime` tests: `make test` runs
# them after the rest, one at a time, on an otherwise idle host. On two cores a neighbouring test's process tree
# can hold a core for hundreds of milliseconds, enough to break a HIL command-latency bound or stretch an
# agent's tick: a bound that holds on the robot's computer would then fail on the test host's load, not on the
# code.
REALTIME_FILES = (
    "tests/onboard/test_agent.py",
    "tests/onboard/test_base_driver.py",
    "tests/onboard/test_command_frame.py",
    "tests/onboard/test_plausible_mocap.py",
    "tests/onboard/test_router_restart_mission.py",
    "tests/ground/test_mission_cli.py",
    "tests/ground/test_replay_foxglove.py",
    "tests/ground/test_roster.py",
    "tests/ground/test_station.py",
    "tests/sim/test_plant_node.py",
)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark the tests of HIL_FIXTURES `hil`, every `hil` test `slow` too, and the HIL tests and those of
    REALTIME_FILES `realtime` (pyproject.toml registers all three), so that `-m "not slow"` leaves every HIL run
    out and `-m "not realtime"` / `-m realtime` split the suite as `make test` runs it. The heavy, HIL and
    realtime tests share one xdist group: a plain `pytest -n auto --dist loadgroup` never runs two at once."""
    for item in items:
        uses_hil = HIL_FIXTURES.intersection(getattr(item, "fixturenames", ()))
        if uses_hil and not item.get_closest_marker("hil"):
            item.add_marker(pytest.mark.hil)
        if item.get_closest_marker("hil") and not item.get_closest_marker("slow"):
            item.add_marker(pytest.mark.slow)
        path = item.nodeid.split("::", 1)[0]
        if item.get_closest_marker("hil") or path in REALTIME_FILES:
            item.add_marker(pytest.mark.realtime)
        if item.get_closest_marker("realtime") or path in HEAVY_FILES or item.nodeid in HEAVY_TESTS:
            item.add_marker(pytest.mark.xdist_group("heavy"))


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (the OS picks it; a race is possible but rare)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(pred: Callable[[], Any], timeout_s: float = 5.0, interval_s: float = 0.01) -> bool:
    """Poll pred() until it is truthy (True) or timeout_s [s] passes (False). Wall clock on purpose: it waits
    for other threads and processes."""
    deadline = time.monotonic() + timeout_s
    while True:
        if pred():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(interval_s)


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (tests must not use absolute paths)."""
    return REPO_ROOT


@pytest.fixture
def zenoh_factory() -> Iterator[Callable[..., zenoh.Session]]:
    """make(listen_port=None, connect_ports=(), mode="peer", gossip=False) -> an open zenoh.Session on
    127.0.0.1 with multicast scouting off; every session made is closed at teardown."""
    from onboard.zsession import ZenohSession, loopback_config

    opened: list[ZenohSession] = []

    def make(
        listen_port: int | None = None,
        connect_ports: tuple[int, ...] = (),
        mode: str = "peer",
        gossip: bool = False,
    ) -> zenoh.Session:
        zs = ZenohSession(
            loopback_config(listen_port, connect_ports, mode=mode, gossip=gossip), handle_signals=False
        )
        opened.append(zs)
        return zs.session

    yield make
    for zs in reversed(opened):
        zs.close()


class ZenohPair(NamedTuple):
    listener: zenoh.Session  # listens on tcp/127.0.0.1:port
    connector: zenoh.Session  # connected to it
    port: int


@pytest.fixture
def zenoh_pair(zenoh_factory: Callable[..., zenoh.Session]) -> ZenohPair:
    """Two real zenoh peers on loopback, connected to each other before the test starts."""
    port = free_port()
    listener = zenoh_factory(listen_port=port)
    connector = zenoh_factory(connect_ports=(port,))
    if not wait_until(lambda: any(True for _ in connector.info.peers_zid()), timeout_s=10.0):
        pytest.fail(f"zenoh peers did not connect on tcp/127.0.0.1:{port} within 10 s")
    return ZenohPair(listener, connector, port)


def run_meca_json(*args: str, timeout: float = 120) -> dict:
    """`meca ARGS...` (ARGS include --json) in a subprocess; its one JSON object (asserts exit code 0)."""
    out = subprocess.run(
        [sys.executable, "-m", "onboard", *args],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout)


def run_hil(out_dir: Path, *args: str) -> dict:
    """`meca hil --out OUT_DIR --json ARGS...` in a subprocess; its JSON summary (asserts exit code 0)."""
    return run_meca_json("hil", "--out", str(out_dir), "--json", *args, timeout=240)
