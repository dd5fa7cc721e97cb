"""A subscriber whose link is dead does not stall a real agent's commands and statuses to everyone else.

A zenoh router forwards each publication on the receiving link's task to every matching subscriber; a
publication sent with congestion control BLOCK waits there while the slowest link's queue is full, up to zenoh's
wait_before_close (5 s), and everything else arriving on that link waits behind it. Here a process subscribed
to the whole fleet (as a recorder is) is stopped with SIGSTOP, and the router's link to it is filled until its
queues are full: the agent's commands (10 Hz in every state, IDLE included) and statuses (5 Hz) must still
reach a live subscriber without a gap. A trickle keeps the queue full meanwhile, and a probe afterwards shows
that the link was still congested then: a blocking publication to it stalls for at least a second.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from onboard import keys
from tests.conftest import REPO_ROOT, wait_until
from tests.ground import test_mission_cli
from tests.ground.helpers import FLEET, Hub, client_session, start_real_agents, stop_processes, write_files

pytestmark = pytest.mark.slow

model = test_mission_cli.model  # the fixture: a small exported policy and its manifest

ROBOT = "r1"
WINDOW_S = 3.0  # how long the live subscriber watches the agent's output with the dead link in place
FLOOD_BYTES = 40 << 20  # more than the dead link's socket buffers and zenoh queues hold
CHUNK = 32 << 10  # below zenoh's batch size: no fragmentation

# A client subscribed to the fleet's every key that never reads again once stopped (SIGSTOP).
DEAD_SUBSCRIBER = """
import sys, time
from onboard.zsession import ZenohSession, loopback_config
zs = ZenohSession(loopback_config(None, (int(sys.argv[1]),), mode="client"), handle_signals=False)
zs.session.declare_subscriber(sys.argv[2], lambda sample: None)
print("subscribed", flush=True)
time.sleep(600)
"""


class Arrivals:
    """A zenoh callback that keeps the arrival time [monotonic s] of each sample."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.times: list[float] = []

    def __call__(self, _sample: zenoh.Sample) -> None:
        now = time.monotonic()
        with self._lock:
            self.times.append(now)

    def between(self, t0: float, t1: float) -> list[float]:
        with self._lock:
            return [t for t in self.times if t0 <= t <= t1]


def longest_silence(times: list[float], t0: float, t1: float) -> float:
    """The longest interval [s] of [t0, t1] without an arrival."""
    edges = [t0, *times, t1]
    return max(b - a for a, b in zip(edges, edges[1:], strict=False))


def test_a_stopped_subscriber_does_not_stall_the_agents_commands_or_statuses(tmp_path, model):
    hub = Hub()
    files = write_files(tmp_path, hub.port, n_robots=3, n_targets=1)
    observer = client_session(hub.port)
    cmds, statuses = Arrivals(), Arrivals()
    observer.session.declare_subscriber(keys.robot_cmd(FLEET, ROBOT), cmds)
    observer.session.declare_subscriber(keys.robot_status(FLEET, ROBOT), statuses)
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join(filter(None, (str(REPO_ROOT), os.environ.get("PYTHONPATH"))))
    )
    dead = subprocess.Popen(
        [sys.executable, "-c", DEAD_SUBSCRIBER, str(hub.port), f"meca/{FLEET}/**"],
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    procs = {}
    probe = None
    stopped = False
    trickler = None
    trickle_stop = threading.Event()
    try:
        assert dead.stdout is not None and dead.stdout.readline().strip() == "subscribed"
        procs = start_real_agents(files, model, tmp_path, (ROBOT,))
        flowing = lambda: len(cmds.between(time.monotonic() - 1.0, time.monotonic())) >= 5  # noqa: E731
        assert wait_until(lambda: flowing() or procs[ROBOT].poll() is not None, timeout_s=60.0), (
            tmp_path / f"{ROBOT}.log"
        ).read_text()
        assert procs[ROBOT].poll() is None, (tmp_path / f"{ROBOT}.log").read_text()

        os.kill(dead.pid, signal.SIGSTOP)
        stopped = True
        chunk = bytes(CHUNK)
        flood_key = f"meca/{FLEET}/flood"
        for _ in range(FLOOD_BYTES // CHUNK):  # dropped by the router once the dead link's queue is full
            hub.session.put(flood_key, chunk, congestion_control=zenoh.CongestionControl.DROP)

        # On a loaded host the link's task drains the queue into the socket buffers more slowly than the flood
        # comes, so much of the flood is dropped early and the buffers may still take the rest: a trickle
        # (3 MB/s, light beside the agent) keeps the queue full until the probes are out.
        def trickle() -> None:
            while not trickle_stop.wait(0.01):
                hub.session.put(flood_key, chunk, congestion_control=zenoh.CongestionControl.DROP)

        trickler = threading.Thread(target=trickle, daemon=True)
        trickler.start()

        t0 = time.monotonic()
        time.sleep(WINDOW_S)
        t1 = time.monotonic()
        assert procs[ROBOT].poll() is None, (tmp_path / f"{ROBOT}.log").read_text()
        got_cmds, got_statuses = cmds.between(t0, t1), statuses.between(t0, t1)
        # 10 Hz commands and 5 Hz statuses; a blocked router would hold them for up to 5 s
        assert len(got_cmds) >= 0.5 * 10 * WINDOW_S, len(got_cmds)
        assert longest_silence(got_cmds, t0, t1) < 1.0, longest_silence(got_cmds, t0, t1)
        assert len(got_statuses) >= 0.5 * 5 * WINDOW_S, len(got_statuses)
        assert longest_silence(got_statuses, t0, t1) < 1.0, longest_silence(got_statuses, t0, t1)

        # The link was congested all along: blocking publications to it (express, so each takes one of the
        # priority's queued batches) stall the router, and the observer gets the later ones late.
        probes = Arrivals()
        probe_key = f"meca/{FLEET}/probe"
        observer.session.declare_subscriber(probe_key, probes)
        probe = client_session(hub.port)
        pub = probe.session.declare_publisher(
            probe_key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.DATA_LOW,
            express=True,
        )
        time.sleep(0.5)  # the observer's subscription reaches the router
        sent = time.monotonic()
        for i in range(5):
            pub.put(b"probe %d" % i)
        trickle_stop.set()
        assert wait_until(lambda: len(probes.times) == 5, timeout_s=15.0), len(probes.times)
        assert probes.times[-1] - sent >= 1.0, probes.times[-1] - sent
    finally:
        if trickler is not None:
            trickle_stop.set()
            trickler.join(timeout=2)
        stop_processes(procs)
        if stopped:
            os.kill(dead.pid, signal.SIGCONT)
        dead.kill()
        dead.wait(timeout=10)
        for zs in (probe, observer):
            if zs is not None:
                zs.close()
        hub.close()
