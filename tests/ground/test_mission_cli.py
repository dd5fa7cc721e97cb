"""`meca mission start|stop|estop|status` against fake agents (real zenoh participants that follow the agent
protocol, in threads or in their own processes) and, where torch can export a model, real agent processes.

Acceptance: `meca mission estop` with one agent process killed beforehand reports that robot as lost, returns
non-zero, and every live agent is in ESTOP."""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import time
from pathlib import Path

import pytest

from ground.station import StationOptions
from onboard.cli import main
from tests.conftest import wait_until
from tests.ground.helpers import (
    FakeAgent,
    Files,
    start_agent_process,
    start_real_agents,
    stop_processes,
    wait_ready,
    write_files,
)
from tests.ground.test_station import StateWatch, Station

pytestmark = pytest.mark.slow

IDS3 = ("r1", "r2", "r3")


def meca(*argv: str) -> tuple[int, str]:
    """Run `meca ...` in this process (its own zenoh session, as from another shell); (exit code, stdout)."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(list(argv))
    return rc, out.getvalue()


def mission_args(action: str, files: Files, *extra: str) -> list[str]:
    return ["mission", action, "--fleet", str(files.fleet), "--mission", str(files.mission), *extra]


@pytest.fixture
def fleet3(hub, tmp_path) -> Files:
    return write_files(tmp_path, hub.port, n_robots=3, n_targets=1)


@pytest.fixture
def agents(fleet3, hub):
    made = [FakeAgent(hub.port, rid, fleet3.key) for rid in IDS3]
    yield made
    for a in made:
        a.close()


def test_estop_with_one_agent_process_killed_reports_it_lost_and_every_live_agent_is_in_estop(
    hub, fleet3, tmp_path
):
    procs = {rid: start_agent_process(fleet3, rid, tmp_path / f"{rid}.log") for rid in IDS3}
    watch = StateWatch(hub.port, IDS3)
    try:
        for p in procs.values():
            wait_ready(p)
        assert wait_until(lambda: (watch.state(), watch.roster.health())[1] == dict.fromkeys(IDS3, "alive"))
        os.kill(procs["r2"].pid, signal.SIGKILL)
        procs["r2"].wait()
        t0 = time.monotonic()
        rc, out = meca(*mission_args("estop", fleet3))
        took_s = time.monotonic() - t0
        assert rc == 1, out
        assert "robot r2 is LOST" in out, out
        assert "r1" in out and "r3" in out and "did not confirm" not in out
        watch.state()
        snap = watch.roster.snapshot()
        assert snap["r2"].health == "lost"
        assert snap["r1"].state == "ESTOP" and snap["r3"].state == "ESTOP"
        assert took_s < 3.0, took_s  # gather 1 s, then it returns as soon as the live ones confirmed
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
            p.wait()
        watch.close()


def test_estop_with_every_agent_alive_returns_zero_once_all_confirmed(fleet3, agents):
    rc, out = meca(*mission_args("estop", fleet3, "--json"))
    assert rc == 0, out
    report = json.loads(out)
    assert report["lost"] == [] and report["not_confirmed"] == []
    assert {r: v["state"] for r, v in report["robots"].items()} == dict.fromkeys(IDS3, "ESTOP")
    assert all(a.state == "ESTOP" and "estop" in a.kinds() for a in agents)
    # Copies go out every 50 ms until every robot confirmed: one when the confirmations beat the second.
    assert report["sent"] >= 1
    assert all(a.rejected == 0 for a in agents)  # every copy freshly signed: no replays


def test_estop_names_an_agent_that_does_not_confirm(hub, fleet3):
    made = [FakeAgent(hub.port, "r1", fleet3.key), FakeAgent(hub.port, "r2", fleet3.key)]
    made.append(FakeAgent(hub.port, "r3", fleet3.key, ignore=frozenset({"estop"})))
    try:
        rc, out = meca(*mission_args("estop", fleet3, "--timeout", "1.5"))
    finally:
        for a in made:
            a.close()
    assert rc == 1
    assert "robot r3 did not confirm: reports IDLE, not ESTOP" in out, out


def test_a_command_signed_with_another_key_is_rejected_by_the_agents(hub, fleet3, agents, tmp_path):
    other = write_files(tmp_path / "other", hub.port, n_robots=3, n_targets=1)  # same fleet, new random key
    rc, out = meca(*mission_args("estop", other, "--timeout", "1.5"))
    assert rc == 1
    assert all(a.state == "IDLE" and a.rejected > 0 for a in agents)
    assert "did not confirm" in out


def test_start_then_stop_are_confirmed_by_every_agent(fleet3, agents):
    rc, out = meca(*mission_args("start", fleet3, "--mission-id", "m-cli-1"))
    assert rc == 0, out
    assert "every robot confirmed ARMED/RUNNING/HOLD" in out
    starts = [c for a in agents for c in a.accepted if c.kind == "start"]
    assert len(starts) == 3 and {c.mission_id for c in starts} == {"m-cli-1"}
    assert dict(starts[0].params) == {"time_limit_s": 5.0, "success": "paper"}
    assert "no ground station heard" in out  # nobody sends the heartbeat: agents would hold
    rc, out = meca(*mission_args("stop", fleet3))
    assert rc == 0, out
    assert all(a.state == "STOPPED" for a in agents)


def test_status_prints_the_roster_and_the_stations_mission_state(hub, fleet3, agents):
    station = Station(fleet3, StationOptions(source="mock", view=False))
    try:
        rc, out = meca(*mission_args("status", fleet3))
        assert rc == 0
        assert "mission -: IDLE" in out, out
        for rid in IDS3:
            assert f"  {rid}" in out and "alive" in out
        rc, out = meca(*mission_args("status", fleet3, "--json"))
        report = json.loads(out)
        assert report["mission"]["state"] == "IDLE"
        assert report["mission"]["mocap_rate_hz"] == pytest.approx(100.0, rel=0.15)
        assert {r: v["health"] for r, v in report["robots"].items()} == dict.fromkeys(IDS3, "alive")
        assert all(0 <= v["latency_ms"] < 100 for v in report["robots"].values())
    finally:
        station.stop()


def test_start_from_a_shell_is_taken_over_by_the_running_station(hub, fleet3, agents):
    station = Station(fleet3, StationOptions(source="mock", view=False))
    watch = StateWatch(hub.port)
    try:
        watch.wait_state("IDLE")
        rc, out = meca(*mission_args("start", fleet3, "--mission-id", "m-shell"))
        assert rc == 0, out
        state = watch.wait_state("RUNNING")
        assert state.mission_id == "m-shell"
        assert wait_until(lambda: agents[0].kinds().count("heartbeat") >= 3, timeout_s=5.0)
        rc, out = meca(*mission_args("estop", fleet3))
        assert rc == 0, out
        assert watch.wait_state("ABORTED").mission_id == "m-shell"
    finally:
        station.stop()
        watch.close()


def test_status_with_nobody_there_reports_every_robot_lost(fleet3):
    rc, out = meca(*mission_args("status", fleet3, "--gather", "0.5"))
    assert rc == 1  # as the help says: a robot is lost
    assert "no ground station heard" in out
    assert out.count("lost") == 3 and "never heard" in out


def test_mission_commands_need_a_readable_fleet_key(fleet3, capsys):
    (fleet3.fleet.parent / "fleet.key").write_text("not hex\n")
    assert main(mission_args("estop", fleet3)) == 2
    assert "the key is not hex" in capsys.readouterr().err


# --- With the real onboard agent ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    pytest.importorskip("torch")
    pytest.importorskip("onboard.agent")
    import torch

    from training.export import export_onnx, update_manifest
    from training.networks import Actor, ActorConfig

    folder = tmp_path_factory.mktemp("model")
    torch.manual_seed(0)
    path = folder / "policy.onnx"
    meta = export_onnx(
        Actor(ActorConfig(hidden=32)).eval(), path, {"robots": 5, "targets": 2, "obstacles": 2}
    )
    update_manifest(folder / "manifest.yaml", "policy", path, meta)
    return path, folder / "manifest.yaml"


def test_real_agents_estop_with_one_killed_reports_it_lost_and_the_others_latch_estop(hub, tmp_path, model):
    files = write_files(tmp_path, hub.port, n_robots=3, n_targets=1)
    watch = StateWatch(hub.port, IDS3)
    procs = start_real_agents(files, model, tmp_path, IDS3)
    try:
        alive = lambda: (watch.state(), watch.roster.health())[1] == dict.fromkeys(IDS3, "alive")  # noqa: E731
        ok = wait_until(lambda: alive() or any(p.poll() is not None for p in procs.values()), timeout_s=60.0)
        logs = {r: Path(tmp_path / f"{r}.log").read_text() for r in IDS3}
        assert ok and alive(), logs
        os.kill(procs["r3"].pid, signal.SIGKILL)
        procs["r3"].wait()
        rc, out = meca(*mission_args("estop", files))
        assert rc == 1, out
        assert "robot r3 is LOST" in out, out
        watch.state()
        snap = watch.roster.snapshot()
        assert snap["r1"].state == "ESTOP" and snap["r2"].state == "ESTOP", snap
    finally:
        stop_processes(procs)
        watch.close()
