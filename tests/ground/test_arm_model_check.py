"""`meca mission start` refuses to arm a fleet whose live agents run another model than the mission's: the
check itself (ground.arm_check), and real `meca onboard` processes on real zenoh (127.0.0.1, scouting off),
one of them on another model, switched over zenoh (from the model server of `meca ground`) to the mission's
model before the start goes through."""

from __future__ import annotations

import time

from ground.arm_check import ExpectedModel, expected_model, refusal
from ground.roster import RobotHealth
from ground.station import StationOptions
from onboard.config import load_mission
from onboard.model_auth import sign_manifest
from tests.conftest import wait_until
from tests.ground.helpers import stop_processes, write_files
from tests.ground.test_station import Station
from tests.onboard.test_model_distribution import (
    Statuses,
    log_of,
    meca,
    mission_with_model,
    models,  # noqa: F401 - the fixture: policies a, b (and bad_spec) in one manifest
    start_agent,
)

IDS3 = ("r1", "r2", "r3")
SHA_A, SHA_B = "a" * 64, "b" * 64


def health(robot_id: str, state: str = "alive") -> RobotHealth:
    return RobotHealth(robot_id, state, "", state != "lost", "IDLE", 0.1, 0.2, 1.0)


def snapshot(lost: tuple[str, ...] = ()) -> dict[str, RobotHealth]:
    return {r: health(r, "lost" if r in lost else "alive") for r in IDS3}


def test_refusal_names_each_live_robot_on_another_model_or_silent():
    expected = ExpectedModel("a.onnx", SHA_A)
    assert refusal({"r1": SHA_A, "r2": SHA_A, "r3": SHA_A}, snapshot(), expected) == ""
    line = refusal({"r1": SHA_A, "r2": SHA_A, "r3": SHA_B}, snapshot(), expected)
    assert (
        line.startswith("robots r3 do not run the mission's model a.onnx") and "r3 runs bbbbbbbbbbbb" in line
    )
    assert "r1" not in line and "r2" not in line and "\n" not in line
    line = refusal({"r1": SHA_A, "r3": ""}, snapshot(), expected)
    assert (
        "robots r2, r3 do not run" in line
        and "r3 runs no model" in line
        and "r2 reported no model yet" in line
    )
    assert refusal({"r1": SHA_A, "r2": SHA_A, "r3": SHA_B}, snapshot(lost=("r3",)), expected) == ""


def test_without_the_missions_model_on_the_console_a_mixed_fleet_is_still_refused():
    unknown = ExpectedModel("a.onnx", None)
    assert refusal({"r1": SHA_A, "r2": SHA_A, "r3": SHA_A}, snapshot(), unknown) == ""
    line = refusal({"r1": SHA_A, "r2": SHA_A, "r3": SHA_B}, snapshot(), unknown)
    assert "r1, r2 run aaaaaaaaaaaa" in line and "r3 runs bbbbbbbbbbbb" in line


def test_the_expected_sha256_is_the_files_or_else_its_manifest_entrys(models, tmp_path):  # noqa: F811
    files = write_files(tmp_path, 7447, n_robots=3, n_targets=1)
    mission_with_model(files, models.a)
    assert expected_model(load_mission(files.mission)) == ExpectedModel("a.onnx", models.sha(models.a))
    text = files.mission.read_text().replace(str(models.a), str(models.folder / "gone.onnx"))
    files.mission.write_text(text)
    assert expected_model(load_mission(files.mission)) == ExpectedModel("gone.onnx", None)
    console = tmp_path / "console"  # a console with the manifest but not the file
    console.mkdir()
    (console / "manifest.yaml").write_text(models.manifest.read_text())
    files.mission.write_text(text.replace(str(models.folder / "gone.onnx"), str(console / "a.onnx")))
    assert expected_model(load_mission(files.mission)) == ExpectedModel("a.onnx", models.sha(models.a))


def test_a_mixed_model_fleet_is_refused_at_arm_naming_the_robot_until_it_runs_the_missions_model(
    hub,
    tmp_path,
    models,  # noqa: F811
):
    files = write_files(tmp_path, hub.port, n_robots=3, n_targets=1)
    mission_with_model(files, models.a)
    sign_manifest(models.manifest, files.key)
    station = Station(files, StationOptions(source="mock", view=False))  # it serves the manifest's models
    statuses = Statuses(hub.port)
    logs = {r: tmp_path / f"{r}.log" for r in IDS3}
    procs = {r: start_agent(files, r, tmp_path / f"{r}-models", logs[r]) for r in ("r1", "r2")}
    procs["r3"] = start_agent(
        files,
        "r3",
        tmp_path / "r3-models",
        logs["r3"],
        "--model",
        str(models.b),
        "--manifest",
        str(models.manifest),
    )
    sha_a, sha_b = models.sha(models.a), models.sha(models.b)
    try:
        want = {"r1": sha_a, "r2": sha_a, "r3": sha_b}
        up = lambda: all(statuses.sha(r) == want[r] for r in IDS3)  # noqa: E731
        ok = wait_until(lambda: up() or any(p.poll() is not None for p in procs.values()), timeout_s=90.0)
        assert ok and up(), {r: log_of(p) for r, p in logs.items()}
        mission = ("--fleet", str(files.fleet), "--mission", str(files.mission))

        rc, out = meca("mission", "start", *mission)
        refusals = [line for line in out.splitlines() if line.startswith("start: refused to arm")]
        assert rc == 1 and len(refusals) == 1, out
        assert "robots r3 do not run the mission's model a.onnx" in refusals[0], out
        assert f"r3 runs {sha_b[:12]}" in refusals[0] and "r1" not in refusals[0] and "r2" not in refusals[0]
        time.sleep(0.5)  # nothing was sent: every agent is still IDLE
        assert all(statuses.get(r).state == "IDLE" for r in IDS3), statuses.newest
        assert all("ARMED" not in log_of(p) for p in logs.values())

        rc, out = meca("models", "switch", "policy_a", *mission, "--robots", "r3", "--timeout", "30")
        assert rc == 0, (out, log_of(logs["r3"]))
        rc, out = meca("mission", "start", *mission)
        assert rc == 0 and "every robot confirmed" in out, out
        assert all(statuses.get(r).state in ("ARMED", "RUNNING", "HOLD") for r in IDS3), statuses.newest
    finally:
        stop_processes(procs)
        statuses.close()
        station.stop()
    assert "serving 3 model(s) of" in station.out.getvalue(), station.out.getvalue()


def test_start_refuses_a_fleet_whose_robots_report_no_model_once_heard(hub, tmp_path, models):  # noqa: F811
    """The fake agents of the mission tests report no model (""); with the mission's model on the console
    they do not run it, and start is refused naming all of them."""
    from tests.ground.helpers import FakeAgent

    files = write_files(tmp_path, hub.port, n_robots=3, n_targets=1)
    mission_with_model(files, models.a)
    agents = [FakeAgent(hub.port, r, files.key) for r in IDS3]
    try:
        rc, out = meca("mission", "start", "--fleet", str(files.fleet), "--mission", str(files.mission))
        assert rc == 1 and "start: refused to arm: robots r1, r2, r3 do not run" in out, out
        assert all(a.kinds() == [] for a in agents)  # no start went out
    finally:
        for a in agents:
            a.close()
