"""The heading of a mocap body, from libmotioncapture's quaternion to a body-frame agent's command.

Real processes on 127.0.0.1: a zenoh router (this process), `meca ground` reading libmotioncapture's `mock`
system (static rigid bodies with position and orientation, 100 Hz) through the real bindings, and the real
`meca onboard` agent of r1 with `command_frame: body`, started by `meca mission start`. The bodies do not move
(no plant), so r1's policy sees the same observation every tick and asks for the same world-frame setpoints in
two flights that differ only in r1's orientation: identity, then 90 degrees about z. The agent turns each
setpoint into r1's body frame by the heading it got from the bridge, so the second flight's commands are the
first's rotated by -90 degrees. Without the heading a body-frame agent would not leave HOLD
(tests/onboard/test_command_frame.py), so commands in mode run show that the yaw reached it.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path

import pytest

from onboard import keys
from onboard.protocol import RobotCommand, decode
from tests.conftest import REPO_ROOT, wait_until
from tests.ground import test_mission_cli
from tests.ground.helpers import FLEET, Files, client_session, start_real_agents, stop_processes, write_files

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]

model = test_mission_cli.model  # the fixture: a small exported policy and its manifest

RUN_COMMANDS = 5  # commands in mode run compared between the two flights
# Static bodies: the robots' mocap names are their ids, the target's t1 (tests.ground.helpers.write_files).
POSITIONS = {"r1": (-0.9, 0.7), "r2": (1.0, -1.0), "r3": (-1.1, -0.9), "t1": (0.7, 0.8)}
QUATERNIONS = {"identity": (1.0, 0.0, 0.0, 0.0), "quarter": (0.7071068, 0.0, 0.0, 0.7071068)}  # w, x, y, z


def _motioncapture() -> None:
    try:
        import motioncapture  # noqa: F401
    except ModuleNotFoundError:
        pytest.skip("libmotioncapture's Python bindings are not installed (the mocap extra)")


def _rigid_bodies(r1_orientation: str) -> str:
    """libmotioncapture mock's `rigid_bodies`: name(x,y,z,qw,qx,qy,qz) separated by ';'."""
    parts = []
    for name, (x, y) in POSITIONS.items():
        qw, qx, qy, qz = QUATERNIONS[r1_orientation if name == "r1" else "identity"]
        parts.append(f"{name}({x},{y},0,{qw},{qx},{qy},{qz})")
    return ";".join(parts)


def _body_frame_files(folder: Path, port: int) -> Files:
    files = write_files(folder, port, n_robots=3, n_targets=1, time_limit_s=60.0)
    text = files.fleet.read_text()
    plain = "omni_base: {radius_m: 0.05,"
    assert plain in text
    files.fleet.write_text(text.replace(plain, "omni_base: {command_frame: body, radius_m: 0.05,"))
    return files


def _fly(folder: Path, hub, model, r1_orientation: str) -> list[RobotCommand]:
    """One flight: ground on the mock, r1's agent, a start; r1's first RUN_COMMANDS commands in mode run."""
    files = _body_frame_files(folder, hub.port)
    commands: list[RobotCommand] = []
    watch = client_session(hub.port)
    watch.session.declare_subscriber(
        keys.robot_cmd(FLEET, "r1"), lambda s: commands.append(decode(RobotCommand, s.payload.to_bytes()))
    )
    ground_log = folder / "ground.log"
    with open(ground_log, "w") as log:
        ground = subprocess.Popen(
            [sys.executable, "-m", "onboard", "ground", "--fleet", str(files.fleet), "--mission",
             str(files.mission), "--source", "motioncapture", "--mocap-type", "mock",
             "--mocap-opt", f"rigid_bodies={_rigid_bodies(r1_orientation)}", "--mocap-opt", "frequency=100",
             "--no-view"],
            cwd=REPO_ROOT, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    procs = {"ground": ground, **start_real_agents(files, model, folder, ("r1",))}
    try:
        assert wait_until(lambda: len(commands) >= 3, 30), (folder / "r1.log").read_text()
        start = subprocess.run(
            [sys.executable, "-m", "onboard", "mission", "start", "--fleet", str(files.fleet),
             "--mission", str(files.mission)],
            cwd=REPO_ROOT, capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        # only r1 has an agent: the start reports r2 and r3 lost and exits 1, and r1 runs
        assert "Traceback" not in start.stderr, start.stderr
        assert "start: robot r2 is LOST" in start.stdout, start.stdout + start.stderr

        def running() -> list[RobotCommand]:
            return [c for c in list(commands) if c.mode == "run"]

        ok = wait_until(lambda: len(running()) >= RUN_COMMANDS, 20)
        assert ok, f"r1 never ran:\n{(folder / 'r1.log').read_text()}\n{ground_log.read_text()}"
        return running()[:RUN_COMMANDS]
    finally:
        stop_processes(procs)
        watch.close()
        time.sleep(0.2)


def test_the_yaw_of_a_mock_body_s_quaternion_turns_a_body_frame_agent_s_commands(tmp_path, hub, model):
    _motioncapture()
    straight = _fly(tmp_path / "identity", hub, model, "identity")
    turned = _fly(tmp_path / "quarter", hub, model, "quarter")
    assert all(c.frame == "body" for c in straight + turned)
    assert any(math.hypot(*c.velocity_mps) > 0.01 for c in straight), [c.velocity_mps for c in straight]
    for a, b in zip(straight, turned, strict=True):
        assert a.action == b.action  # the same observation, the same policy
        vx, vy = a.velocity_mps  # at heading 0 the body frame is the world frame
        # R(-90 deg) (vx, vy) = (vy, -vx); the mock's quaternion is 90 degrees to within 2e-5 rad
        assert b.velocity_mps[0] == pytest.approx(vy, abs=1e-4)
        assert b.velocity_mps[1] == pytest.approx(-vx, abs=1e-4)
