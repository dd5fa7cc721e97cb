"""A robot's command frame (`command_frame: world | body`): the rotation (onboard.heading), the fleet key and its
layers, the command's `frame` field on the wire, the plant's headings and body-frame commands, and, with every
process real (zenoh router on 127.0.0.1, `meca sim plant`, `meca onboard` with onnxruntime and the shipped
model; this process is the mocap bridge and mission control), a body-frame robot turned 90 degrees that moves
where the policy asked, as the same robot in the world frame does, and holds while its heading is missing."""

from __future__ import annotations

import collections
import json
import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from onboard import keys, protocol, robot_auth
from onboard.config import load_fleet, load_mission
from onboard.errors import ConfigError
from onboard.heading import BODY, WORLD, HeadingGuard, rotate, to_body, to_world
from onboard.protocol import MissionSigner, MocapBody, RobotCommand, WireError
from sim.plant import Plant
from sim.scene import RobotSpec, Scene
from tests.conftest import REPO_ROOT, wait_until
from tests.ground.helpers import (
    FLEET,
    Files,
    Hub,
    client_session,
    start_real_agents,
    stop_processes,
    write_files,
)

MODEL = REPO_ROOT / "deploy" / "models" / "meca_rg.onnx"
MANIFEST = REPO_ROOT / "deploy" / "models" / "manifest.yaml"
QUARTER = math.pi / 2
R1_LINE = "  - {id: r1, body: r1}"

angles = st.floats(-math.pi, math.pi, allow_nan=False)
components = st.floats(-5.0, 5.0, allow_nan=False)


# --- The rotation -------------------------------------------------------------------------------------------


def test_a_quarter_turn_maps_the_world_axes_onto_the_body_axes():
    # A robot facing world +y: world +x is on its right (body -y), world +y straight ahead (body +x).
    assert to_body((1.0, 0.0), QUARTER) == pytest.approx((0.0, -1.0), abs=1e-12)
    assert to_body((0.0, 1.0), QUARTER) == pytest.approx((1.0, 0.0), abs=1e-12)
    assert to_world((1.0, 0.0), QUARTER) == pytest.approx((0.0, 1.0), abs=1e-12)
    assert to_body((0.3, -0.4), math.pi) == pytest.approx((-0.3, 0.4), abs=1e-12)
    assert to_body((0.3, -0.4), 0.0) == (0.3, -0.4)
    assert rotate((1.0, 0.0), math.pi / 4) == pytest.approx((math.sqrt(0.5), math.sqrt(0.5)))


@settings(max_examples=300, deadline=None)
@given(angles, components, components)
def test_body_then_world_is_the_identity_and_keeps_the_speed(yaw, vx, vy):
    b = to_body((vx, vy), yaw)
    assert math.hypot(*b) == pytest.approx(math.hypot(vx, vy), abs=1e-9)
    assert to_world(b, yaw) == pytest.approx((vx, vy), abs=1e-9)
    # the same heading seen as yaw + 2 pi (the wrapped value a mocap system may give) rotates the same way
    assert to_body((vx, vy), yaw + 2 * math.pi) == pytest.approx(b, abs=1e-9)


# --- The agent's guard --------------------------------------------------------------------------------------


def ego(yaw: float | None) -> MocapBody:
    return MocapBody("r1", "robot", (0.0, 0.0), (0.0, 0.0), True, yaw)


def test_a_world_frame_robot_needs_no_heading_and_sends_the_world_setpoint():
    lines: list[str] = []
    guard = HeadingGuard(WORLD, lines.append)
    view = object()
    assert guard.admit(view, "", ego(None)) == (view, "")
    assert guard.velocity((0.5, -0.25)) == (0.5, -0.25)
    assert guard.held_ticks == 0 and lines == []


def test_a_body_frame_robot_without_a_heading_holds_with_one_line_and_resumes_when_it_is_back():
    lines: list[str] = []
    guard = HeadingGuard(BODY, lines.append)
    view = object()
    assert guard.admit(view, "", ego(QUARTER)) == (view, "")
    assert guard.velocity((0.5, 0.0)) == pytest.approx((0.0, -0.5), abs=1e-12)
    for _ in range(5):
        got, why = guard.admit(view, "", ego(None))
        assert got is None and "no heading" in why and "command_frame is body" in why
    assert guard.held_ticks == 5 and guard.episodes == 1
    assert len(lines) == 1 and "time 1 since start" in lines[0]
    assert guard.admit(view, "", ego(-QUARTER)) == (view, "")
    assert len(lines) == 2 and "is back after 5 held tick(s)" in lines[1]
    assert guard.velocity((0.5, 0.0)) == pytest.approx((0.0, 0.5), abs=1e-12)  # the newest heading
    guard.admit(view, "", ego(None))
    assert guard.episodes == 2 and len(lines) == 3 and "time 2 since start" in lines[2]
    # A view the frame reader refused keeps its own reason and is not counted as a missing heading.
    assert guard.admit(None, "own body lost", ego(None)) == (None, "own body lost")
    assert guard.held_ticks == 6


def test_a_body_frame_guard_refuses_to_rotate_before_any_heading_and_checks_its_frame():
    with pytest.raises(RuntimeError, match="needs a heading"):
        HeadingGuard(BODY, print).velocity((0.1, 0.0))
    with pytest.raises(ValueError, match="command_frame must be one of world, body"):
        HeadingGuard("robot", print)


# --- The fleet key ------------------------------------------------------------------------------------------


def fleet_text(
    types: str = "", robots: str = "  - {id: r1}\n  - {id: r2}\n  - {id: r3}\n", all_: str = ""
) -> str:
    return (
        "fileversion: 1\nfleet: f\nbackend: sim\nauth: {key_file: k.key}\n"
        "zenoh: {ground: z.json5, robot: z.json5, plant: z.json5}\n"
        f"all: {{type: omni{all_}}}\n"
        f"robot_types:\n  omni: {{radius_m: 0.05, max_speed_mps: 1.0, max_accel_mps2: 8.0{types}}}\n"
        f"robots:\n{robots}"
    )


def test_command_frame_defaults_to_world_and_the_most_specific_layer_wins(tmp_path):
    path = tmp_path / "fleet.yaml"
    path.write_text(fleet_text())
    assert [r.command_frame for r in load_fleet(path).robots] == ["world"] * 3
    assert {r.command_frame for r in load_fleet(REPO_ROOT / "deploy" / "fleet.yaml").robots} == {"world"}
    robots = "  - {id: r1}\n  - {id: r2, command_frame: world}\n  - {id: r3}\n"
    path.write_text(fleet_text(types=", command_frame: body", robots=robots))
    assert [r.command_frame for r in load_fleet(path).robots] == ["body", "world", "body"]
    path.write_text(fleet_text(all_=", command_frame: body"))
    assert [r.command_frame for r in load_fleet(path).robots] == ["body"] * 3
    path.write_text(fleet_text(all_=", command_frame: body", types=", command_frame: world"))
    assert [r.command_frame for r in load_fleet(path).robots] == ["world"] * 3


def test_the_config_loader_knows_the_same_frames_as_the_agent():
    from onboard import config
    from onboard.heading import COMMAND_FRAMES

    assert config._LAYER["command_frame"].choices == COMMAND_FRAMES == protocol.COMMAND_FRAMES
    assert config.RobotConfig.__dataclass_fields__["command_frame"].default == WORLD


@pytest.mark.parametrize(
    ("types", "robots", "where"),
    [
        (", command_frame: robot", "  - {id: r1}\n", "robot_types.omni.command_frame"),
        ("", "  - {id: r1, command_frame: Body}\n", "robots[0].command_frame"),
        ("", "  - {id: r1, command_frame: 1}\n", "robots[0].command_frame"),
    ],
)
def test_a_bad_command_frame_is_one_error_naming_file_and_key(tmp_path, types, robots, where):
    path = tmp_path / "fleet.yaml"
    path.write_text(fleet_text(types=types, robots=robots))
    with pytest.raises(ConfigError) as exc:
        load_fleet(path)
    message = str(exc.value)
    assert "\n" not in message and str(path) in message and where in message
    assert "'world', 'body'" in message


# --- The command's frame on the wire ------------------------------------------------------------------------

# Canonical bytes of a command as agents encoded it before commands carried a frame.
OLD_COMMAND = b'{"action":4,"mode":"run","robot_id":"r1","seq":3,"t_ns":7,"v":1,"velocity_mps":[0.0,-0.5]}'


def test_a_world_frame_command_keeps_its_old_bytes_and_a_body_frame_one_says_so():
    old = protocol.decode_robot_command(OLD_COMMAND)
    assert old.frame == "world"
    assert protocol.encode(old) == OLD_COMMAND
    assert protocol.encode(RobotCommand(3, 7, "r1", 4, (0.0, -0.5), "run")) == OLD_COMMAND
    body = RobotCommand(3, 7, "r1", 4, (0.0, -0.5), "run", frame="body")
    payload = protocol.encode(body)
    assert b'"frame":"body"' in payload and protocol.decode_robot_command(payload) == body
    # the robot's MAC covers the frame: a body-frame command relabelled world fails verification
    key = robot_auth.derive_robot_key(bytes(32), "r1")
    signed = robot_auth.sign(body, key)
    relabelled = protocol.decode_robot_command(signed.replace(b'"frame":"body",', b""))
    verifier = robot_auth.RobotVerifier(
        RobotCommand, robot_auth.RobotKeys({"r1": key}, "test"), clock=lambda: 7
    )
    verifier.check(protocol.decode_robot_command(signed), "r1")
    with pytest.raises(WireError, match="bad MAC") as exc:
        verifier.check(relabelled, "r1")
    assert exc.value.reason == "bad_mac"


def test_an_unknown_frame_is_rejected_with_its_path():
    bad = OLD_COMMAND.replace(b'"mode"', b'"frame":"robot","mode"')
    with pytest.raises(WireError, match=r"\$\.frame") as exc:
        protocol.decode_robot_command(bad)
    assert exc.value.reason == "malformed"
    schema = protocol.SCHEMAS[RobotCommand.SCHEMA_NAME]
    assert "frame" in schema["properties"] and "frame" not in schema.get("required", [])


# --- The plant ----------------------------------------------------------------------------------------------


def two_robots(frame_r1: str) -> Scene:
    return Scene(robots=(RobotSpec("r1", "r1", command_frame=frame_r1), RobotSpec("r2", "r2")))


def test_a_plant_robot_turned_a_quarter_moves_in_the_world_as_its_body_frame_command_says():
    plant = Plant(
        two_robots(BODY), positions={"r1": (-0.6, -0.6), "r2": (0.6, -0.6)}, headings={"r1": QUARTER}
    )
    assert plant.headings() == pytest.approx([QUARTER, 0.0])
    start, _ = plant.state()
    want_world = (0.3, 0.2)
    for k in range(6):  # a command every 0.1 s, as an agent sends them
        plant.set_command("r1", to_body(want_world, QUARTER), frame=BODY)  # what a body-frame agent sends
        plant.set_command("r2", want_world)  # the same setpoint to a world-frame robot
        plant.advance_to(0.1 * (k + 1))
    pos, vel = plant.state()
    d1, d2 = pos[0] - start[0], pos[1] - start[1]
    assert np.hypot(*d2) > 0.1
    assert d1 == pytest.approx(d2, abs=1e-9)  # the same motion in the world
    assert vel[0] == pytest.approx(want_world, abs=1e-3)
    assert plant.headings() == pytest.approx([QUARTER, 0.0])  # no rotation dynamics: kept
    # Ahead in the body (+x) is world +y for a robot facing +y.
    plant.set_command("r1", (0.4, 0.0), frame=BODY)
    plant.advance_to(0.85)
    assert plant.velocity("r1") == pytest.approx((0.0, 0.4), abs=5e-3)  # after 5 motor time constants
    # A reset keeps the start headings.
    plant.reset(seed=3)
    assert plant.headings() == pytest.approx([QUARTER, 0.0])


def test_the_plant_without_headings_is_as_before_and_refuses_bad_ones():
    plant = Plant(two_robots(WORLD), positions={"r1": (-0.6, 0.0), "r2": (0.6, 0.0)})
    assert plant.headings().tolist() == [0.0, 0.0]
    plant.set_command("r1", (0.5, 0.0))
    plant.advance_to(0.25)
    assert plant.velocity("r1")[0] > 0.45 and abs(plant.velocity("r1")[1]) < 1e-12
    with pytest.raises(ConfigError, match="headings: no robot or target 'r9'"):
        Plant(two_robots(WORLD), headings={"r9": 0.0})
    with pytest.raises(ConfigError, match="headings: r1: expected a finite yaw"):
        Plant(two_robots(WORLD), headings={"r1": float("nan")})
    with pytest.raises(ValueError, match="frame must be one of"):
        plant.set_command("r1", (0.1, 0.0), frame="robot")
    with pytest.raises(ConfigError, match="command_frame must be one of"):
        Scene(robots=(RobotSpec("r1", "r1", command_frame="Body"),))


def test_the_plant_node_takes_a_robot_s_commands_only_in_its_command_frame(tmp_path):
    from onboard.clock import RealClock
    from sim.plant_node import NodeOptions, PlantNode

    files = body_frame_files(tmp_path, 7447)
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"r1": [0.0, 0.0, QUARTER], "r2": [0.5, 0.5]}))
    node = PlantNode(NodeOptions(files.fleet, files.mission, positions_path=poses), clock=RealClock())
    assert node.plant.headings()[:2] == pytest.approx([QUARTER, 0.0])
    node.start_ns = time.time_ns()
    key = robot_auth.derive_robot_key(files.key, "r1")
    for seq, frame in enumerate((WORLD, BODY)):
        cmd = RobotCommand(seq + 1, time.time_ns(), "r1", 1, (0.5, 0.0), "run", frame=frame)
        node._apply_command(keys.robot_cmd(FLEET, "r1"), robot_auth.sign(cmd, key), time.time_ns(), 0.0)
    assert node.counts["commands_wrong_frame"] == 1 and node.counts["commands"] == 1
    node.plant.advance_to(0.25)  # within the command's timeout
    vx, vy = node.plant.velocity("r1")
    assert abs(vx) < 1e-9 and vy > 0.45  # body +x of a robot facing world +y


def test_a_poses_file_gives_positions_and_headings_and_refuses_a_bad_entry(tmp_path):
    from sim.plant_node import load_poses

    path = tmp_path / "poses.yaml"
    path.write_text("r1: [0.5, -0.5, 1.5]\nt1: [0.0, 0.25]\n")
    assert load_poses(path) == ({"r1": (0.5, -0.5), "t1": (0.0, 0.25)}, {"r1": 1.5})
    path.write_text("r1: [0.5, -0.5, 1.5, 0.0]\n")
    with pytest.raises(ConfigError, match=r"expected \[x, y\] in metres or \[x, y, yaw\]"):
        load_poses(path)


# --- Every process real -------------------------------------------------------------------------------------

# Start poses: r1 in the open, its heading set per test; r2, r3 and t1 where the plant's defaults would not
# put them in r1's way before the comparison ends.
POSES = {"r1": [-0.3, 0.5], "r2": [0.9, 0.9], "r3": [-0.9, -0.9], "t1": [0.5, -0.5]}
COMPARE_S = 0.8  # compare where r1 is this long after its first run command


def body_frame_files(folder: Path, port: int, frame: str = BODY) -> Files:
    """helpers.write_files' fleet of r1..r3 (one target) for a router on port, with r1 in `frame`."""
    files = write_files(folder, port, n_robots=3, n_targets=1)
    text = files.fleet.read_text()
    assert text.count(R1_LINE) == 1, "helpers.write_files changed: update this test"
    files.fleet.write_text(text.replace(R1_LINE, R1_LINE[:-1] + f", command_frame: {frame}}}"))
    assert load_fleet(files.fleet).robot("r1").command_frame == frame
    return files


class Flight:
    """A router in this process, `meca sim plant` and `meca onboard --robot r1` as processes; this process
    relays the plant's raw mocap through the ground's MocapBridge (with `strip_yaw` set, r1's heading is left
    out of the frames), signs the start and the heartbeats, and keeps r1's commands, statuses and raw poses."""

    def __init__(self, folder: Path, frame: str, yaw: float) -> None:
        from ground.bridge import MocapBridge, body_specs, obstacle_bodies

        folder.mkdir(parents=True)
        self.folder = folder
        self.hub = Hub()
        self.files = body_frame_files(folder, self.hub.port, frame)
        fleet, mission = load_fleet(self.files.fleet), load_mission(self.files.mission)
        self.bridge = MocapBridge(body_specs(fleet, mission), obstacle_bodies(mission))
        self.strip_yaw = threading.Event()
        self.zs = client_session(self.hub.port)
        s = self.zs.session
        self._raw: collections.deque[bytes] = collections.deque()
        self._lock = threading.Lock()
        self.poses: list[tuple[int, tuple[float, float], float | None]] = []  # (t_ns, r1 position, yaw)
        self.commands: list[tuple[int, RobotCommand]] = []  # (receive wall ns, command)
        self.states: list[str] = []
        self._mocap_pub = s.declare_publisher(keys.mocap(FLEET))
        s.declare_subscriber(
            keys.raw_mocap(FLEET), lambda sample: self._raw.append(sample.payload.to_bytes())
        )
        s.declare_subscriber(keys.robot_cmd(FLEET, "r1"), self._on_cmd)
        s.declare_subscriber(keys.robot_status(FLEET, "r1"), self._on_status)
        self.signer = MissionSigner(self.files.key, FLEET, sender="ground")
        self._quit = threading.Event()
        self._heartbeats = threading.Event()
        self._relay = threading.Thread(target=self._pump, daemon=True)
        self._relay.start()
        poses = {**POSES, "r1": [*POSES["r1"], yaw]}
        (folder / "poses.json").write_text(json.dumps(poses))
        plant_args = ["sim", "plant", "--fleet", str(self.files.fleet), "--mission", str(self.files.mission)]
        plant_args += ["--positions", str(folder / "poses.json"), "--targets", "static", "--seed", "1"]
        with open(folder / "plant.log", "w") as log:
            self.plant = subprocess.Popen(
                [sys.executable, "-m", "onboard", *plant_args], cwd=REPO_ROOT, stdout=log, stderr=log
            )
        self.procs = {"plant": self.plant}
        self.procs.update(start_real_agents(self.files, (MODEL, MANIFEST), folder, ("r1",)))

    def _on_cmd(self, sample) -> None:
        cmd = protocol.decode_robot_command(sample.payload.to_bytes())
        with self._lock:
            self.commands.append((time.time_ns(), cmd))

    def _on_status(self, sample) -> None:
        status = protocol.decode_robot_status(sample.payload.to_bytes())
        with self._lock:
            self.states.append(status.state)

    def _pump(self) -> None:
        """The bridge's loop, off the zenoh threads: raw frame -> MocapFrame, published; heartbeats."""
        next_heartbeat = 0.0
        while not self._quit.wait(0.002):
            while self._raw:
                raw = protocol.decode_raw_mocap_frame(self._raw.popleft())
                frame = self.bridge.process(raw)
                if frame is None:
                    continue
                r1 = frame.find("r1")
                if r1 is not None:
                    with self._lock:
                        self.poses.append((frame.t_ns, r1.position_m, r1.yaw_rad))
                if self.strip_yaw.is_set():
                    bodies = tuple(
                        MocapBody(b.id, b.kind, b.position_m, b.velocity_mps, b.valid) if b.id == "r1" else b
                        for b in frame.bodies
                    )
                    frame = protocol.MocapFrame(frame.seq, frame.t_ns, bodies, source=frame.source)
                self._mocap_pub.put(protocol.encode(frame))
            if self._heartbeats.is_set() and time.monotonic() >= next_heartbeat:
                next_heartbeat = time.monotonic() + 0.1
                self.send("heartbeat")

    def send(self, kind: str) -> None:
        """Sign and send in seq order with the relay thread's heartbeats (`MissionSigner.publish`): a start
        signed before a heartbeat but sent after it would be refused as a replay."""
        self.signer.publish(lambda payload: self.zs.session.put(keys.mission(FLEET), payload), kind, "m-1")

    def log(self, name: str = "r1") -> str:
        return (self.folder / f"{name}.log").read_text(errors="replace")

    def wait_up(self) -> None:
        def up() -> bool:
            tokens = [
                str(r.ok.key_expr) for r in self.zs.session.liveliness().get(keys.alive_all(FLEET)) if r.ok
            ]
            return keys.alive(FLEET, "robot", "r1") in tokens and any("/alive/plant/" in t for t in tokens)

        for name, proc in self.procs.items():
            assert proc.poll() is None, f"{name} exited with {proc.returncode}:\n{self.log(name)}"
        assert wait_until(up, timeout_s=60.0, interval_s=0.2), f"{self.log('plant')}\n{self.log()}"
        assert wait_until(lambda: len(self.poses) >= 20, timeout_s=10.0), self.log("plant")

    def start(self) -> int:
        """Sign the start and keep the heartbeats going; returns once r1 runs: its first run command's wall ns."""
        self._heartbeats.set()
        self.send("start")
        assert wait_until(lambda: self.runs(), timeout_s=10.0), self.log()
        return self.runs()[0][0]

    def runs(self, since_ns: int = 0) -> list[tuple[int, RobotCommand]]:
        with self._lock:
            return [(t, c) for t, c in self.commands if t >= since_ns and c.mode == "run"]

    def position_at(self, wall_ns: int) -> np.ndarray:
        """r1's raw position in the first frame captured at or after wall_ns (the plant's clock is real time)."""
        assert wait_until(lambda: self.poses and self.poses[-1][0] >= wall_ns, timeout_s=5.0)
        with self._lock:
            return np.array(next(p for t, p, _ in self.poses if t >= wall_ns))

    def close(self) -> None:
        self._quit.set()
        self._relay.join(timeout=2.0)
        stop_processes(self.procs)
        self.zs.close()
        self.hub.close()


def fly(folder: Path, frame: str, yaw: float) -> tuple[Flight, RobotCommand, np.ndarray]:
    """A Flight up and started; (it, r1's first run command, r1's displacement [m] COMPARE_S after it)."""
    flight = Flight(folder, frame, yaw)
    try:
        flight.wait_up()
        start = flight.position_at(time.time_ns())
        t_first = flight.start()
        first = flight.runs()[0][1]
        moved = flight.position_at(t_first + round(COMPARE_S * 1e9)) - start
        return flight, first, moved
    except BaseException:
        flight.close()
        raise


@pytest.mark.slow
def test_a_body_frame_robot_turned_90_degrees_moves_where_the_policy_asked_and_holds_without_a_heading(
    tmp_path,
):
    if not MODEL.exists():
        pytest.skip("no shipped model in deploy/models")
    # The reference: r1 in the world frame (its heading, 90 degrees, published but unused).
    world, first_w, moved_w = fly(tmp_path / "world", WORLD, QUARTER)
    try:
        assert all(c.frame == WORLD for _, c in world.commands)
    finally:
        world.close()
    assert np.hypot(*moved_w) > 0.15, moved_w  # the policy drives r1 somewhere

    body, first_b, moved_b = fly(tmp_path / "body", BODY, QUARTER)
    try:
        assert all(c.frame == BODY for _, c in body.commands)
        assert all(yaw == pytest.approx(QUARTER) for _, _, yaw in body.poses)  # the plant keeps the heading
        # Both runs start from the same frame: the same action, whose world setpoint the body-frame agent sent
        # turned into r1's body frame.
        assert first_b.action == first_w.action != 0
        assert to_world(first_b.velocity_mps, QUARTER) == pytest.approx(first_w.velocity_mps, abs=1e-9)
        assert first_b.velocity_mps != pytest.approx(first_w.velocity_mps, abs=0.1)
        # And r1 moved where it moved in the world frame (two runs of real processes: a few cm apart), not a
        # quarter turn off.
        gap = np.hypot(*(moved_b - moved_w))
        assert gap <= 0.25 * np.hypot(*moved_w), (moved_w, moved_b)
        cos = float(moved_b @ moved_w) / (np.hypot(*moved_b) * np.hypot(*moved_w))
        assert cos > 0.95, (moved_w, moved_b)

        # Frames without r1's heading: it holds (zero commands, HOLD) with one line in its log, and resumes.
        t_strip = time.time_ns()
        body.strip_yaw.set()
        assert wait_until(lambda: body.states[-1:] == ["HOLD"], timeout_s=3.0), body.log()
        time.sleep(0.5)
        t_held = time.time_ns()
        time.sleep(0.5)
        with body._lock:
            held = [c for t, c in body.commands if t >= t_held]
        assert len(held) >= 3 and all(c.mode == "hold" and c.velocity_mps == (0.0, 0.0) for c in held)
        still = body.position_at(t_held + round(0.1e9))
        assert np.hypot(*(body.position_at(time.time_ns()) - still)) < 0.01  # braked to a stop
        log = body.log()
        assert log.count("has no heading (yaw_rad) in the mocap frame and its command_frame is body") == 2, (
            log
        )
        assert log.count("(time 1 since start)") == 1  # the guard's line, beside the RUNNING -> HOLD one
        t_back = time.time_ns()
        body.strip_yaw.clear()
        assert wait_until(lambda: body.runs(since_ns=t_back), timeout_s=3.0), body.log()
        assert "heading of 'r1' is back after" in body.log()
        assert not any(c.mode == "run" for t, c in body.commands if t_strip + 0.2e9 <= t < t_held + 0.5e9)
    finally:
        body.close()
