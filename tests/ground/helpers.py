"""Shared pieces of the ground tests: fleet/mission files on loopback, a zenoh hub, a fake agent, a manual clock.

The fake agent is a real zenoh participant that follows the agent protocol (onboard.agent): liveliness token
meca/<fleet>/alive/robot/<id>, signed mission commands checked with MissionVerifier, RobotStatus at 10 Hz,
state IDLE -> RUNNING on start, STOPPED on stop, ESTOP (latched) on an authentic estop. It runs in a thread
of the test process (`FakeAgent`) or as its own process (`python -m tests.ground.helpers agent ...`), so a
test can kill -9 it.
"""

from __future__ import annotations

import argparse
import json
import queue
import secrets
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from onboard import keys, protocol, robot_auth
from onboard.protocol import MissionVerifier, WireError
from onboard.zsession import ZenohSession, load_config, loopback_config
from tests.conftest import REPO_ROOT, free_port, wait_until
from tests.messages import robot_status

FLEET = "gtest"


@dataclass(frozen=True)
class Files:
    fleet: Path
    mission: Path
    zenoh: Path  # client config that connects to the hub
    key: bytes
    port: int


def client_json5(port: int) -> str:
    """A zenoh client config that connects to 127.0.0.1:port, multicast scouting off."""
    conf = {"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}
    conf["scouting"] = {"multicast": {"enabled": False}}
    return json.dumps(conf) + "\n"  # JSON is JSON5


def write_files(
    folder: Path,
    port: int,
    *,
    n_robots: int = 6,
    n_targets: int = 2,
    bodies: dict[str, str] | None = None,
    time_limit_s: float = 5.0,
    success: str = "paper",
    target_speed: float = 0.4,
    disabled: tuple[str, ...] = (),
) -> Files:
    """A fleet (robots r1..rN, body names from `bodies` or the ids), a mission (targets t1..tK, obstacles o1,
    o2), a random fleet key and a client zenoh config for the hub on `port`, all in `folder`."""
    folder.mkdir(parents=True, exist_ok=True)
    key = secrets.token_bytes(32)
    (folder / "fleet.key").write_text(key.hex() + "\n")
    (folder / "fleet.key").chmod(0o600)  # agents refuse a key others may read
    (folder / "client.json5").write_text(client_json5(port))
    bodies = bodies or {}
    robots = []
    for i in range(1, n_robots + 1):
        rid = f"r{i}"
        extra = ", enabled: false" if rid in disabled else ""
        robots.append(f"  - {{id: {rid}, body: {bodies.get(rid, rid)}{extra}}}")
    (folder / "fleet.yaml").write_text(
        "fileversion: 1\n"
        f"fleet: {FLEET}\n"
        "backend: sim\n"
        "auth: {key_file: fleet.key, key_env: MECA_GTEST_NO_SUCH_VAR}\n"
        "zenoh: {ground: client.json5, robot: client.json5, plant: client.json5}\n"
        "all: {type: omni_base}\n"
        "robot_types:\n  omni_base: {radius_m: 0.05, max_speed_mps: 1.0, max_accel_mps2: 8.0}\n"
        "robots:\n" + "\n".join(robots) + "\n"
    )
    targets = "\n".join(
        f"  - {{id: t{k}, body: {bodies.get(f't{k}', f't{k}')}}}" for k in range(1, n_targets + 1)
    )
    (folder / "mission.yaml").write_text(
        "fileversion: 1\n"
        "model: no-model.onnx\n"
        f"targets:\n{targets}\n"
        "obstacles:\n  - {id: o1, position_m: [0.4, 0.3]}\n  - {id: o2, position_m: [-0.5, -0.4]}\n"
        f"time_limit_s: {time_limit_s}\n"
        f"success: {success}\n"
        f"target_max_speed_mps: {target_speed}\n"
        "heartbeat: {period_s: 0.1, timeout_s: 1.0}\n"
    )
    return Files(folder / "fleet.yaml", folder / "mission.yaml", folder / "client.json5", key, port)


class Hub:
    """A zenoh router in the test process on 127.0.0.1:port; every other participant is a client of it."""

    def __init__(self, port: int | None = None) -> None:
        self.port = port or free_port()
        self.zs = ZenohSession(loopback_config(self.port, mode="router"), handle_signals=False)
        self.session = self.zs.session

    def close(self) -> None:
        self.zs.close()


def client_session(port: int) -> ZenohSession:
    return ZenohSession(loopback_config(None, (port,), mode="client"), handle_signals=False)


class FakeAgent:
    """A fake onboard agent in a thread with its own zenoh client session (see the module docstring).

    ignore: mission kinds it drops (e.g. {"estop"} for an agent that never confirms).
    """

    def __init__(
        self,
        port: int,
        robot_id: str,
        key: bytes,
        fleet: str = FLEET,
        status_hz: float = 10.0,
        ignore: frozenset[str] = frozenset(),
        zenoh_config: Path | None = None,
    ) -> None:
        self.robot_id = robot_id
        self.fleet = fleet
        self.state = "IDLE"
        self.accepted: list[protocol.MissionCommand] = []
        self.rejected = 0
        self.ignore = ignore
        self.status_period_s = 1.0 / status_hz
        self._verifier = MissionVerifier(key, fleet=fleet)
        self._robot_key = robot_auth.derive_robot_key(
            key, robot_id
        )  # the fleets here keep robot_keys derived
        self._inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self._quit = threading.Event()
        if zenoh_config is not None:
            self.zs = ZenohSession(load_config(zenoh_config), handle_signals=False)
        else:
            self.zs = client_session(port)
        s = self.zs.session
        self._sub = s.declare_subscriber(
            keys.mission(fleet), lambda sample: self._inbox.put(sample.payload.to_bytes())
        )
        self._pub = s.declare_publisher(keys.robot_status(fleet, robot_id))
        # The token last: once it is seen, this agent hears the mission topic.
        self._token = s.liveliness().declare_token(keys.alive(fleet, "robot", robot_id))
        self._seq = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _handle(self, payload: bytes) -> None:
        try:
            cmd = self._verifier.verify(payload)
        except WireError:
            self.rejected += 1
            return
        self.accepted.append(cmd)
        if cmd.kind in self.ignore or self.state == "ESTOP":
            return
        if cmd.kind == "estop":
            self.state = "ESTOP"
        elif cmd.kind == "start":
            self.state = "RUNNING"
        elif cmd.kind == "stop":
            self.state = "STOPPED"

    def kinds(self) -> list[str]:
        return [c.kind for c in list(self.accepted)]

    def _run(self) -> None:
        next_status = 0.0
        while not self._quit.is_set():
            while True:
                try:
                    self._handle(self._inbox.get_nowait())
                except queue.Empty:
                    break
            now = time.monotonic()
            if now >= next_status:
                next_status = now + self.status_period_s
                self._seq += 1
                msg = robot_status(self._seq, time.time_ns(), self.robot_id, self.state, latency_p99_us=150.0)
                self._pub.put(robot_auth.sign(msg, self._robot_key))
            self._quit.wait(0.005)

    def close(self) -> None:
        self._quit.set()
        self._thread.join(timeout=2.0)
        self.zs.close()


def start_agent_process(files: Files, robot_id: str, log: Path) -> subprocess.Popen:
    """A fake agent in its own process (kill -9 it to test loss detection); prints READY once declared."""
    cmd = [
        sys.executable,
        "-m",
        "tests.ground.helpers",
        "agent",
        "--robot",
        robot_id,
        "--port",
        str(files.port),
    ]
    cmd += ["--key", files.key.hex(), "--fleet-name", FLEET]
    with open(log, "w") as err:  # the child has its own copy of the descriptor
        return subprocess.Popen(cmd, cwd=REPO_ROOT, stdout=subprocess.PIPE, stderr=err, text=True)


def wait_ready(proc: subprocess.Popen, timeout_s: float = 30.0) -> None:
    assert proc.stdout is not None
    line = proc.stdout.readline()  # blocks until the child prints READY or exits
    assert line.strip() == "READY", f"fake agent exited with {proc.poll()}: {line!r}"


class ManualClock:
    """A clock that moves only when told (now_ns, sleep, wait advance it), for state machine tests."""

    scale = 1.0

    def __init__(self, t_ns: int = 1_700_000_000_000_000_000) -> None:
        self.t_ns = t_ns

    def now_ns(self) -> int:
        return self.t_ns

    def advance(self, seconds: float) -> None:
        self.t_ns += round(seconds * 1e9)

    def sleep(self, seconds: float) -> None:
        self.advance(max(0.0, seconds))

    def wait(self, event: threading.Event, seconds: float) -> bool:
        if not event.is_set():
            self.advance(max(0.0, seconds))
        return event.is_set()


def _agent_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--robot", required=True)
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--key", required=True)
    p.add_argument("--fleet-name", default=FLEET)
    a = p.parse_args(argv)
    agent = FakeAgent(a.port, a.robot, bytes.fromhex(a.key), fleet=a.fleet_name)
    print("READY", flush=True)
    try:
        wait_until(lambda: False, timeout_s=120.0, interval_s=0.1)  # until killed
    finally:
        agent.close()
    return 0


if __name__ == "__main__":
    if sys.argv[1:2] == ["agent"]:
        sys.exit(_agent_main(sys.argv[2:]))


def start_real_agents(
    files: Files, model: tuple[Path, Path], folder: Path, ids
) -> dict[str, subprocess.Popen]:
    """`meca onboard` processes for `ids` with the fleet and mission of `files` and model (ONNX, manifest);
    each logs to folder/<id>.log."""
    model_path, manifest = model
    procs = {}
    for rid in ids:
        args = ["onboard", "--robot", rid, "--fleet", str(files.fleet), "--mission", str(files.mission)]
        args += ["--model", str(model_path), "--manifest", str(manifest)]
        with open(folder / f"{rid}.log", "w") as log:  # the child has its own copy
            procs[rid] = subprocess.Popen(
                [sys.executable, "-m", "onboard.cli", *args], cwd=REPO_ROOT, stdout=log, stderr=log
            )
    return procs


def stop_processes(procs: dict[str, subprocess.Popen]) -> None:
    """SIGTERM every process still running, then wait up to 10 s each, SIGKILL what is left."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs.values():
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
