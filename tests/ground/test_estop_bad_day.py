"""An e-stop that works on a bad day, and confirmations that can't be forged, against real agent processes and
real zenoh: an e-stop signed by a console whose clock is 3 s ahead, or by a restarted ground station whose
clock is 1.5 s behind, stops every agent; a console without the fleet key stops them with the e-stop-only key
(and says it cannot authenticate their confirmations); forged ESTOP statuses leave `meca mission estop`
exiting non-zero while a robot still runs."""

from __future__ import annotations

import secrets
import threading
import time
from pathlib import Path

import pytest

from onboard import keys, protocol, robot_auth
from onboard.auth import MissionSigner
from tests.conftest import wait_until
from tests.ground.helpers import (
    FLEET,
    FakeAgent,
    client_session,
    start_real_agents,
    stop_processes,
    write_files,
)
from tests.ground.test_mission_cli import IDS3, meca, mission_args, model  # noqa: F401 - model: a fixture
from tests.ground.test_station import StateWatch
from tests.messages import robot_status

pytestmark = pytest.mark.slow


def _all_alive(watch: StateWatch, procs, tmp_path: Path) -> None:
    def alive() -> bool:
        watch.state()
        return watch.roster.health() == dict.fromkeys(IDS3, "alive")

    ok = wait_until(lambda: alive() or any(p.poll() is not None for p in procs.values()), timeout_s=60.0)
    assert ok and alive(), {r: (tmp_path / f"{r}.log").read_text() for r in IDS3}


def _states(watch: StateWatch) -> dict[str, str | None]:
    watch.state()
    return {r: h.state for r, h in watch.roster.snapshot().items()}


@pytest.mark.parametrize("console", ["3 s ahead", "restarted 1.5 s behind"])
def test_an_estop_from_a_skewed_or_restarted_console_stops_every_real_agent(hub, tmp_path, model, console):  # noqa: F811
    files = write_files(tmp_path, hub.port, n_robots=3, n_targets=1)
    watch = StateWatch(hub.port, IDS3)
    procs = start_real_agents(files, model, tmp_path, IDS3)
    sender = client_session(hub.port)
    try:
        _all_alive(watch, procs, tmp_path)
        pub = sender.session.declare_publisher(keys.mission(FLEET))
        assert wait_until(lambda: pub.matching_status.matching, timeout_s=5.0)
        time.sleep(0.2)  # every agent's subscription known
        if console == "3 s ahead":
            signer = MissionSigner(
                files.key, FLEET, sender="ground", clock=lambda: time.time_ns() + 3_000_000_000
            )
        else:  # the station was heard first; its restart then signs with a clock (and seq) 1.5 s behind
            for _ in range(3):
                pub.put(MissionSigner(files.key, FLEET, sender="ground").sign("stop", "m1"))
                time.sleep(0.05)
            signer = MissionSigner(
                files.key, FLEET, sender="ground", clock=lambda: time.time_ns() - 1_500_000_000
            )
        for _ in range(5):
            pub.put(signer.sign("estop", "m1"))
            time.sleep(0.05)
        assert wait_until(lambda: _states(watch) == dict.fromkeys(IDS3, "ESTOP"), timeout_s=5.0), _states(
            watch
        )
        pub.undeclare()
    finally:
        sender.close()
        stop_processes(procs)
        watch.close()


def test_a_console_without_the_fleet_key_stops_the_fleet_with_the_estop_key(hub, tmp_path, model, capfd):  # noqa: F811
    files = write_files(tmp_path, hub.port, n_robots=3, n_targets=1)
    (tmp_path / "estop.key").write_text(secrets.token_hex(32) + "\n")
    (tmp_path / "estop.key").chmod(0o600)
    text = files.fleet.read_text().replace("auth: {", "auth: {estop_key_file: estop.key, ")
    files.fleet.write_text(text)  # the agents' fleet file
    console = tmp_path / "console.yaml"  # the console's: the same fleet, no fleet key
    console.write_text(text.replace("key_file: fleet.key", "key_file: absent.key"))
    watch = StateWatch(hub.port, IDS3)
    procs = start_real_agents(files, model, tmp_path, IDS3)
    try:
        _all_alive(watch, procs, tmp_path)
        rc, out = meca("mission", "start", "--fleet", str(console), "--mission", str(files.mission))
        assert rc != 0  # no fleet key: nothing but an e-stop can be sent
        rc, out = meca("mission", "estop", "--fleet", str(console), "--mission", str(files.mission))
        err = capfd.readouterr().err
        assert "signing with the e-stop key instead" in err and "absent.key" in err
        assert rc == 1 and "no confirmation can be authenticated" in out, out
        assert wait_until(lambda: _states(watch) == dict.fromkeys(IDS3, "ESTOP"), timeout_s=5.0), _states(
            watch
        )
    finally:
        stop_processes(procs)
        watch.close()


def test_forged_estop_statuses_leave_mission_estop_non_zero_while_a_robot_runs(hub, tmp_path):
    files = write_files(tmp_path, hub.port, n_robots=3, n_targets=1)
    agents = [
        FakeAgent(hub.port, rid, files.key, ignore=frozenset({"estop"}) if rid == "r1" else frozenset())
        for rid in IDS3
    ]
    agents[0].state = "RUNNING"  # r1 never obeys the e-stop
    forger = client_session(hub.port)
    quit_ = threading.Event()
    other_key = robot_auth.derive_robot_key(files.key, "r2")

    def forge() -> None:  # ESTOP for r1 at 20 Hz: unsigned, and signed with r2's key
        pub = forger.session.declare_publisher(keys.robot_status(FLEET, "r1"))
        seq = 10_000
        while not quit_.is_set():
            msg = robot_status(seq, time.time_ns(), "r1", "ESTOP")
            pub.put(protocol.encode(msg))
            pub.put(robot_auth.sign(msg, other_key))
            seq += 1
            quit_.wait(0.05)

    thread = threading.Thread(target=forge, daemon=True)
    thread.start()
    try:
        time.sleep(0.5)
        rc, out = meca(*mission_args("estop", files, "--timeout", "1.5"))
        assert rc == 1, out
        assert "robot r1 did not confirm: reports RUNNING" in out, out
        assert "statuses that failed authentication" in out, out
        assert agents[1].state == "ESTOP" and agents[2].state == "ESTOP"
    finally:
        quit_.set()
        thread.join(2)
        forger.close()
        for a in agents:
            a.close()
