"""`meca sim plant` as a real process over zenoh on loopback: commands move robots in the raw mocap, the
control and mission-state topics act, bad commands are counted, SIGTERM exits cleanly within 1 s."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from onboard import config, keys, protocol, robot_auth
from onboard.clock import ScaledClock
from onboard.config import load_fleet
from onboard.errors import ConfigError
from onboard.protocol import RobotCommand
from sim.plant import PlantControl, decode_truth, encode_control
from tests.conftest import REPO_ROOT, free_port, wait_until
from tests.messages import mission_state

pytestmark = pytest.mark.slow

FLEET = "demo"  # deploy/fleet.yaml


def signed(cmd: RobotCommand) -> bytes:
    """A command as its agent sends it: with the MAC under the robot's key (deploy/fleet.yaml: derived from
    the demo fleet key)."""
    fleet = load_fleet(REPO_ROOT / "deploy" / "fleet.yaml")
    key = robot_auth.derive_robot_key(config.fleet_key(fleet, allow_dev=True), cmd.robot_id)
    return robot_auth.sign(cmd, key)


# Clear of each other, of r1's path along y = 0 and of the obstacles at (0.4, 0.3) and (-0.5, -0.4).
START = {
    "r1": [-0.6, 0.0],
    "r2": [0.6, 0.6],
    "r3": [-0.6, 0.8],
    "r4": [0.0, 0.8],
    "r5": [0.6, -0.8],
    "r6": [-0.1, -0.8],
    "t1": [0.0, -0.5],
    "t2": [0.9, -0.3],
}


class PlantProcess:
    """A `meca sim plant` child and what the test session hears from it."""

    def __init__(self, proc: subprocess.Popen, session: zenoh.Session) -> None:
        self.proc = proc
        self.session = session
        self.frames: list[protocol.RawMocapFrame] = []
        self.truths: list[dict] = []
        session.declare_subscriber(keys.raw_mocap(FLEET), self._on_frame)
        session.declare_subscriber(keys.plant_truth(FLEET), self._on_truth)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        self.frames.append(protocol.decode_raw_mocap_frame(sample.payload.to_bytes()))

    def _on_truth(self, sample: zenoh.Sample) -> None:
        self.truths.append(decode_truth(sample.payload.to_bytes()))

    def position(self, body: str) -> tuple[float, float] | None:
        for frame in reversed(self.frames):
            for b in frame.bodies:
                if b.name == body:
                    return b.position_m
        return None


@pytest.fixture
def start_plant(tmp_path: Path, zenoh_factory) -> Iterator:
    """start(*extra_args) -> PlantProcess: the plant as a subprocess (fleet and mission of deploy/, START
    positions, targets gated by the mission), connected to a test peer on a free port, up and publishing."""
    started: list[subprocess.Popen] = []

    def start(*extra: str) -> PlantProcess:
        port = free_port()
        session = zenoh_factory(listen_port=port)
        conf = {
            "mode": "peer",
            "listen": {"endpoints": []},
            "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        }
        (tmp_path / "zenoh.json5").write_text(json.dumps(conf))
        (tmp_path / "positions.json").write_text(json.dumps(START))
        cmd = [
            *(sys.executable, "-m", "onboard", "sim", "plant"),
            *("--fleet", "deploy/fleet.yaml", "--mission", "deploy/mission.yaml"),
            *("--zenoh", str(tmp_path / "zenoh.json5"), "--positions", str(tmp_path / "positions.json")),
            *("--seed", "5", "--truth-rate-hz", "20"),
            *extra,
        ]
        proc = subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        started.append(proc)
        child = PlantProcess(proc, session)
        if not wait_until(lambda: len(child.frames) >= 5, timeout_s=20.0):
            proc.kill()
            pytest.fail(f"no raw mocap from the plant (exit code {proc.poll()}): {proc.communicate()[1]}")
        tokens = [
            r.ok.key_expr for r in session.liveliness().get(keys.alive_role(FLEET, "plant"), timeout=5.0)
        ]
        assert [str(k) for k in tokens] == [keys.alive(FLEET, "plant", "sim")]
        return child

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.wait(5)
        proc.stdout.close()
        proc.stderr.close()


@pytest.fixture
def plant(start_plant) -> PlantProcess:
    return start_plant("--duration", "60")  # a safety net: the child never outlives a broken test by long


def send_commands(session: zenoh.Session, robot: str, v, seconds: float, seq0: int = 0) -> int:
    pub = session.declare_publisher(keys.robot_cmd(FLEET, robot))
    seq = seq0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pub.put(signed(RobotCommand(seq, time.time_ns(), robot, 1, v, "run")))
        seq += 1
        time.sleep(0.1)
    pub.undeclare()
    return seq


def test_a_command_moves_its_robot_in_the_raw_mocap_and_others_stay(plant):
    x0, y0 = plant.position("r1")
    assert (x0, y0) == pytest.approx(START["r1"], abs=1e-9)  # noise 0: the true start position
    r2_start = plant.position("r2")
    send_commands(plant.session, "r1", (0.5, 0.0), 1.0)
    x1, y1 = plant.position("r1")
    # about 0.5 m/s for 1 s, less the lag and the zenoh delay
    assert 0.3 < x1 - x0 < 0.6 and y1 == pytest.approx(y0, abs=1e-6)
    assert plant.position("r2") == pytest.approx(r2_start, abs=1e-9)
    # without commands it brakes to a stop after the 0.3 s timeout
    assert wait_until(lambda: plant.truths and plant.truths[-1]["robots"]["r1"]["braking"], timeout_s=2.0)
    time.sleep(0.5)
    x2, _ = plant.position("r1")
    time.sleep(0.3)
    assert plant.position("r1")[0] == pytest.approx(x2, abs=1e-4)
    # frames are 100 Hz in clock time (a frame skipped on a busy machine leaves a seq gap), in order, with
    # every body but the obstacles
    first = plant.frames[0]
    assert all(f.t_ns - first.t_ns == (f.seq - first.seq) * 10_000_000 for f in plant.frames)
    assert [f.seq for f in plant.frames] == sorted(f.seq for f in plant.frames)
    assert {b.name for b in plant.frames[-1].bodies} == {"r1", "r2", "r3", "r4", "r5", "r6", "t1", "t2"}
    # and every body's heading: the plant has no angular command, so it stays 0 while r1 drives
    assert all(b.yaw_rad == 0.0 for f in plant.frames for b in f.bodies)


def test_forged_replayed_and_another_robots_commands_leave_an_idle_robot_within_1_cm(plant):
    x0, y0 = plant.position("r1")
    fleet = load_fleet(REPO_ROOT / "deploy" / "fleet.yaml")
    r2_key = robot_auth.derive_robot_key(config.fleet_key(fleet, allow_dev=True), "r2")
    pub = plant.session.declare_publisher(keys.robot_cmd(FLEET, "r1"))
    end = time.monotonic() + 1.0
    seq = 0
    while time.monotonic() < end:  # 3 m/s at 20 Hz, three ways
        now = time.time_ns()
        pub.put(protocol.encode(RobotCommand(seq, now, "r1", 1, (3.0, 0.0), "run")))  # unsigned
        pub.put(robot_auth.sign(RobotCommand(seq, now, "r1", 1, (3.0, 0.0), "run"), r2_key))  # r2's key
        pub.put(signed(RobotCommand(seq, now - 3_000_000_000, "r1", 1, (3.0, 0.0), "run")))  # captured 3 s ago
        seq += 1
        time.sleep(0.05)
    time.sleep(0.3)
    x1, y1 = plant.position("r1")
    assert math.hypot(x1 - x0, y1 - y0) < 0.01
    assert wait_until(lambda: plant.truths and plant.truths[-1]["counts"]["commands_rejected"] >= 3 * seq - 3)
    assert plant.truths[-1]["counts"]["commands"] == 0
    send_commands(plant.session, "r1", (0.5, 0.0), 0.5)  # its own agent's commands still move it
    assert plant.position("r1")[0] - x0 > 0.1
    plant.proc.send_signal(signal.SIGTERM)
    plant.proc.wait(5)
    lines = [ln for ln in plant.proc.stderr.read().splitlines() if "command rejected (" in ln]
    assert 1 <= len(lines) <= 3  # about 60 rejections, one line a second at most


def test_control_topic_occludes_bad_commands_are_counted_and_targets_wait_for_the_mission(plant):
    s = plant.session
    s.put(keys.robot_cmd(FLEET, "r2"), b"not json")
    s.put(
        keys.robot_cmd(FLEET, "r2"),
        protocol.encode(RobotCommand(0, time.time_ns(), "r3", 0, (0.1, 0.0), mode="run")),
    )
    s.put(keys.plant_control(FLEET), b'{"v":1,"seq":0,"t_ns":0,"action":"explode"}')
    s.put(keys.plant_control(FLEET), encode_control(PlantControl(1, time.time_ns(), "occlude", "r4", 0.5)))

    def counts():
        return plant.truths[-1]["counts"] if plant.truths else {}

    # every count, as one truth shows them (the counts in the failure message if one never comes)
    want = {"controls": 1, "controls_rejected": 1, "commands_malformed": 2}
    assert wait_until(lambda: all(counts().get(k) == v for k, v in want.items()), timeout_s=3.0), counts()
    n = len(plant.frames)
    time.sleep(0.3)
    assert all("r4" not in {b.name for b in f.bodies} for f in plant.frames[n + 2 :])  # hidden now
    assert wait_until(lambda: "r4" in {b.name for b in plant.frames[-1].bodies}, timeout_s=2.0)  # back

    # The targets wait at their start until the mission runs, then flee.
    t1 = plant.position("t1")
    assert t1 == pytest.approx(START["t1"], abs=1e-9)
    state = mission_state(0, time.time_ns(), "m1", "RUNNING", "paper", 5.0)
    s.put(keys.mission_state(FLEET), protocol.encode(state))
    assert wait_until(lambda: abs(plant.position("t1")[1] - START["t1"][1]) > 0.05, timeout_s=3.0)
    assert plant.truths[-1]["targets_active"] and plant.truths[-1]["mission_state"] == "RUNNING"

    # SIGTERM: the session closes and the process exits 0 within 1 s.
    t0 = time.monotonic()
    plant.proc.send_signal(signal.SIGTERM)
    rc = plant.proc.wait(5)
    elapsed = time.monotonic() - t0
    assert rc == 0, plant.proc.stderr.read()
    assert elapsed < 1.0
    assert "down:" in plant.proc.stderr.read()


def test_a_scaled_clock_runs_the_plant_faster_than_real_time(start_plant):
    epoch = time.time_ns()
    clock = ScaledClock(4.0, epoch)
    plant = start_plant("--time-scale", "4", "--epoch-ns", str(epoch), "--duration", "4")
    n0, w0 = len(plant.frames), time.monotonic()
    time.sleep(0.5)
    n1, w1 = len(plant.frames), time.monotonic()
    # 100 Hz of clock time is 400 frames per wall second at 4x; a loaded CI machine makes the plant skip
    # captures it is too late for (counted as overruns), so only "clearly faster than real time" is asserted
    assert 200.0 < (n1 - n0) / (w1 - w0) < 480.0
    # stamped in clock ns: wall-clock stamps would be (4 - 1) x the wall time since the epoch, over 1.5 s, away;
    # 0.25 s of clock (60 ms of wall time) leaves room for the frame's delivery on a loaded host
    assert plant.frames[-1].t_ns == pytest.approx(clock.now_ns(), abs=250_000_000)
    assert abs(plant.frames[-1].t_ns - time.time_ns()) > 1_000_000_000
    x0 = plant.position("r1")[0]
    pub = plant.session.declare_publisher(keys.robot_cmd(FLEET, "r1"))
    for seq in range(5):  # 10 Hz of clock time for 0.5 clock seconds
        pub.put(signed(RobotCommand(seq, clock.now_ns(), "r1", 1, (0.5, 0.0), "run")))
        clock.sleep(0.1)
    # 0.5 clock s at up to 0.5 m/s, less the lag (and ~0.3 s of coasting before it brakes)
    assert wait_until(lambda: plant.position("r1")[0] - x0 > 0.2, timeout_s=1.0)
    assert plant.proc.wait(5) == 0  # --duration 4 clock seconds: 1 s of wall time


def test_fault_hooks_act_on_the_plant_and_its_mocap_without_a_network():
    from onboard.zsession import loopback_config
    from sim.plant_node import NodeOptions, PlantNode

    node = PlantNode(
        NodeOptions(Path("deploy/fleet.yaml"), Path("deploy/mission.yaml"), seed=2),
        zenoh_config=loopback_config(),
    )
    now = 1_000_000_000
    start = node.plant.state()[0]
    node.apply_control(PlantControl(0, now, "occlude", "r3", 0.5), now)
    assert node.mocap.occluded(now) == {"r3"} and node.mocap.occluded(now + 500_000_000) == set()
    node.apply_control(PlantControl(1, now, "latency", value=40.0, duration_s=1.0), now)
    assert node.mocap.latency_ms(now) == 40.0 and node.mocap.latency_ms(now + 1_000_000_000) == 0.0
    node.apply_control(PlantControl(2, now, "dropout", duration_s=0.3), now)
    assert node.mocap.capture(now + 100_000_000, start) is None
    assert node.mocap.capture(now + 300_000_000, start) is not None
    node.apply_control(PlantControl(3, now, "reset", value=11.0), now)
    assert node.plant.last_seed == 11 and not (node.plant.state()[0] == start).all()
    node.apply_control(PlantControl(4, now, "reset", value=2.0), now)
    assert (node.plant.state()[0] == start).all()  # the start layout of seed 2 again
    with pytest.raises(ConfigError):
        node.apply_control(PlantControl(5, now, "occlude", "nobody", 0.5), now)


def test_a_bad_target_escape_preset_is_refused_in_one_line_before_anything_starts():
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "onboard",
            "sim",
            "plant",
            "--target-escape",
            "vertex-f2-diag",
            "--duration",
            "0.1",
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "--target-escape" in lines[0] and "'diag'" in lines[0]
