"""The onboard agent as a real process on real zenoh sessions (127.0.0.1, scouting off), with torch, pymunk,
scipy and onnx unimportable in it: watchdogs, e-stop, mission authentication, malformed input, shutdown,
model checks, and `meca bench onboard`. Also its zenoh-free parts (frame reading, velocities, the slot)."""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from onboard import keys, protocol, spec
from onboard.agent import ALIVE_ROLE
from onboard.bench_onboard import (
    TICK_STAGES,
    agent_zenoh_config,
    decoder_at_revision,
    format_table,
    match_commands,
    run_bench,
)
from onboard.clock import Clock, RealClock, ScaledClock
from onboard.commands import cpu_list
from onboard.config import load_fleet, load_mission
from onboard.errors import MecaError
from onboard.frame_reader import FrameReader, VelocityEstimator
from onboard.model import PolicyModel, file_sha256
from onboard.observation import build_observation
from onboard.protocol import MissionSigner, MocapBody, MocapFrame, RobotCommand, RobotStatus
from onboard.safety import KIND_CODES
from onboard.slots import LatencyWindow, LatestSlot
from tests.conftest import REPO_ROOT, free_port, wait_until
from tests.messages import At, mocap_frame

FLEET_FILE = REPO_ROOT / "deploy" / "fleet.yaml"
MISSION_FILE = REPO_ROOT / "deploy" / "mission.yaml"
FLEET = "demo"  # deploy/fleet.yaml
ROBOT = "r1"
PERIOD_S = 0.1  # policy period of deploy/mission.yaml
STALE_S = 3 * PERIOD_S
HEARTBEAT_TIMEOUT_S = 1.0  # deploy/mission.yaml
KEY_HEX = secrets.token_hex(32)
KEY = bytes.fromhex(KEY_HEX)
PADS = {"robots": 5, "targets": 2, "obstacles": 2}

# Runs `meca` with torch, pymunk, scipy and onnx unimportable: the agent must need only the onboard extra.
BLOCKED_MECA = """
import importlib.abc, sys
BLOCKED = {"torch", "pymunk", "scipy", "onnx"}
class Absent(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by test_agent)", name=name)
        return None
sys.meta_path.insert(0, Absent())
from onboard.cli import main
sys.argv[0] = "meca"
sys.exit(main())
"""


# --- A policy model, exported once per session in this (torch-enabled) process ----------------------------


class Model:
    def __init__(self, path: Path, manifest: Path) -> None:
        self.path, self.manifest = path, manifest


@pytest.fixture(scope="session")
def model(tmp_path_factory: pytest.TempPathFactory) -> Model:
    pytest.importorskip("torch")
    import torch

    from training.export import export_onnx, update_manifest
    from training.networks import Actor, ActorConfig

    folder = tmp_path_factory.mktemp("model")
    torch.manual_seed(0)
    actor = Actor(ActorConfig(hidden=32)).eval()
    with torch.no_grad():
        actor.policy_head[-1].weight.normal_()  # O(1) logits, so actions vary with the observation
    path = folder / "policy.onnx"
    meta = export_onnx(actor, path, PADS, verify=False)
    update_manifest(folder / "manifest.yaml", "policy", path, meta)
    return Model(path, folder / "manifest.yaml")


def meca_env() -> dict[str, str]:
    env = {
        k: v for k, v in os.environ.items() if k not in ("MECA_FLEET_KEY", "MECA_TIME_SCALE", "MECA_EPOCH_NS")
    }
    env["MECA_FLEET_KEY"] = KEY_HEX
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO_ROOT), env.get("PYTHONPATH")) if p)
    return env


def run_meca_blocked(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", BLOCKED_MECA, *args],
        cwd=REPO_ROOT,
        env=meca_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


# --- The harness: this process is mocap bridge, mission control and robot base -----------------------------


class Inbox:
    """A zenoh callback that stamps arrival (wall ns) and appends; nothing else."""

    def __init__(self, decode: Callable[[bytes], object]) -> None:
        self._decode = decode
        self._lock = threading.Lock()
        self._raw: list[tuple[int, bytes]] = []

    def __call__(self, sample) -> None:
        now = time.time_ns()
        payload = sample.payload.to_bytes()
        with self._lock:
            self._raw.append((now, payload))

    def items(self) -> list[tuple[int, object]]:
        with self._lock:
            raw = list(self._raw)
        return [(t, self._decode(p)) for t, p in raw]

    def since(self, t_ns: int) -> list:
        return [m for t, m in self.items() if t >= t_ns]


def frame(seq: int, t_ns: int, *, ego_valid: bool = True) -> MocapFrame:
    """r1 at the origin, the other robots, both targets and both obstacles of the deploy files nearby."""
    return mocap_frame(
        seq,
        t_ns,
        robots={"r1": At((0.0, 0.0), valid=ego_valid)} | {f"r{i}": (0.5 * (i - 3), 0.8) for i in range(2, 7)},
        targets={"t1": (0.6, -0.5), "t2": (-0.6, -0.5)},
        obstacles={"o1": (0.4, 0.3), "o2": (-0.5, -0.4)},
    )


class Harness:
    """A running agent process for r1 and this process's zenoh peer that it connects to.

    feed_frames / feed_heartbeats switch the background feeder (mocap at 50 Hz, heartbeats at 10 Hz, wall
    time); message t_ns are on `clock`, the run's clock. last_*_ns: wall time of the last one sent.
    """

    def __init__(self, session, port: int, proc: subprocess.Popen, log_path: Path, clock: Clock) -> None:
        self.session, self.port, self.proc, self.log_path, self.clock = session, port, proc, log_path, clock
        self.signer = MissionSigner(KEY, FLEET, sender="ground", clock=clock.now_ns)
        self.commands = Inbox(protocol.decode_robot_command)
        self.statuses = Inbox(protocol.decode_robot_status)
        self.feed_frames = threading.Event()
        self.feed_heartbeats = threading.Event()
        self.last_frame_ns = 0
        self.last_heartbeat_ns = 0
        self._seq = 0
        self._quit = threading.Event()
        self._feeder = threading.Thread(target=self._feed, daemon=True)

    def log(self) -> str:
        return self.log_path.read_text()

    def exit_code(self, timeout_s: float) -> int:
        """The process's exit code once it exits; a failure with its log if it has not within timeout_s."""
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the agent did not exit within {timeout_s} s; its log:\n{self.log()}")

    def close(self) -> None:
        self._quit.set()
        if self._feeder.is_alive():
            self._feeder.join(timeout=2)
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def _feed(self) -> None:
        n = 0
        while not self._quit.wait(0.02):
            if self.feed_frames.is_set():
                self.publish_frame()
            if self.feed_heartbeats.is_set() and n % 5 == 0:
                self.last_heartbeat_ns = time.time_ns()  # before sending: the agent hears it later
                self.send("heartbeat")
            n += 1

    def publish_frame(self, **kwargs) -> None:
        self._seq += 1
        now = time.time_ns()
        t_ns = self.clock.now_ns()
        self.session.put(keys.mocap(FLEET), protocol.encode(frame(self._seq, t_ns, **kwargs)))
        self.last_frame_ns = now

    def send(self, kind: str, mission_id: str = "m-1") -> bytes:
        """Sign and send; the feeder's heartbeats and the test's commands leave in seq order (`publish`)."""
        return self.signer.publish(
            lambda payload: self.session.put(keys.mission(FLEET), payload), kind, mission_id
        )

    def put_mission(self, payload: bytes) -> None:
        self.session.put(keys.mission(FLEET), payload)

    def latest_status(self) -> RobotStatus | None:
        items = self.statuses.items()
        return items[-1][1] if items else None

    def wait_state(self, want: str, timeout_s: float = 5.0) -> bool:
        def seen() -> bool:
            s = self.latest_status()
            return s is not None and s.state == want

        return wait_until(seen, timeout_s=timeout_s)

    def run_mission(self) -> None:
        """Feed frames and heartbeats, start, and wait until RUNNING."""
        self.feed_frames.set()
        self.feed_heartbeats.set()
        self.send("start")
        assert self.wait_state("RUNNING"), self.log()


def start_agent(
    model: Model, zenoh_factory, folder: Path, extra_args: tuple[str, ...] = (), clock: Clock | None = None
) -> Harness:
    """An agent process for r1 connected to a new zenoh peer of this process; returns once it is up."""
    port = free_port()
    session = zenoh_factory(listen_port=port)
    config = folder / "agent.json5"
    config.write_text(agent_zenoh_config(port))
    log_path = folder / "agent.log"
    args = ["onboard", "--robot", ROBOT, "--fleet", str(FLEET_FILE), "--mission", str(MISSION_FILE)]
    args += [
        "--model",
        str(model.path),
        "--manifest",
        str(model.manifest),
        "--zenoh",
        str(config),
        *extra_args,
    ]
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            [sys.executable, "-c", BLOCKED_MECA, *args], cwd=REPO_ROOT, env=meca_env(), stdout=log, stderr=log
        )
    h = Harness(session, port, proc, log_path, clock or RealClock())
    session.declare_subscriber(keys.robot_cmd(FLEET, ROBOT), h.commands)
    session.declare_subscriber(keys.robot_status(FLEET, ROBOT), h.statuses)
    alive = threading.Event()
    session.liveliness().declare_subscriber(
        keys.alive(FLEET, ALIVE_ROLE, ROBOT), lambda _s: alive.set(), history=True
    )
    # The token is declared after the subscriptions: once it is seen, the agent hears us.
    wait_until(lambda: alive.is_set() or proc.poll() is not None, timeout_s=60.0)
    if not alive.is_set():
        h.close()
        pytest.fail(f"agent exited with {proc.poll()}: {h.log()}")
    h._feeder.start()
    return h


@pytest.fixture
def agent_factory(model: Model, zenoh_factory, tmp_path: Path) -> Iterator[Callable[..., Harness]]:
    started: list[Harness] = []

    def make(extra_args: tuple[str, ...] = (), clock: Clock | None = None) -> Harness:
        folder = tmp_path / f"agent{len(started)}"
        folder.mkdir()
        h = start_agent(model, zenoh_factory, folder, extra_args, clock)
        started.append(h)
        return h

    yield make
    for h in started:
        h.close()


@pytest.fixture
def agent(agent_factory) -> Harness:
    return agent_factory()


def is_zero(cmd: RobotCommand) -> bool:
    return cmd.velocity_mps == (0.0, 0.0) and cmd.action == 0


# --- Acceptance: a real agent process -----------------------------------------------------------------------


@pytest.mark.slow
def test_agent_runs_the_policy_at_10_hz_and_reports_status_at_2_hz_or_more(agent: Harness, model: Model):
    agent.run_mission()
    t0 = time.time_ns()
    time.sleep(1.0)
    t1 = time.time_ns()
    cmds = [c for t, c in agent.commands.items() if t0 <= t < t1]
    assert 8 <= len(cmds) <= 12  # 10 Hz, the policy rate
    assert all(c.mode == "run" and c.robot_id == ROBOT for c in cmds)
    assert len({c.seq for c in cmds}) == len(cmds)
    # The policy's own answer to the (static) frame, computed here with the same model and observation code.
    fleet, mission = load_fleet(FLEET_FILE), load_mission(MISSION_FILE)
    f = frame(1, 1)
    view, _ = FrameReader(fleet.robot(ROBOT), fleet, mission).read(f, VelocityEstimator().update(f))
    action, _ = PolicyModel(model.path, model.manifest).act(view.observation(view.pads(PADS)))
    # From rest, the training dynamics give v' = a dt = 0.5 m/s along the action; nothing is near enough for
    # the safety layer to change that.
    want = tuple(spec.ACTION_DIRECTIONS[action] * spec.ACCEL_MPS2 * spec.DT_S)
    assert all(c.action == action and c.velocity_mps == pytest.approx(want) for c in cmds)
    statuses = [s for t, s in agent.statuses.items() if t0 <= t < t1]
    assert len(statuses) >= 2
    last = statuses[-1]
    assert last.state == "RUNNING"
    assert last.model_sha256 == file_sha256(model.path)
    assert last.latency_p50_us is not None and 0 < last.latency_p50_us <= last.latency_p99_us
    assert last.mocap_age_ms is not None and last.mocap_age_ms < 1000 * STALE_S
    assert last.malformed == 0 and last.auth_rejected == 0


@pytest.mark.slow
def test_a_start_runs_the_first_policy_tick_at_once_and_rephases_the_10_hz_clock_to_it(agent: Harness):
    # Targets flee from the mission start: a robot that waited for its next 10 Hz tick would start up to one
    # period late (HIL flights before this: first commands 16-98 ms after the start).
    agent.feed_frames.set()
    agent.feed_heartbeats.set()
    time.sleep(0.3)  # fresh frames and heartbeats: the agent is ready when the start comes
    for i in range(3):  # the old 10 Hz phase would pass a 40 ms bound 3 times in a row about 6% of the time
        t_send = time.time_ns()
        agent.send("start", f"m-{i}")
        assert wait_until(lambda t=t_send: len(agent.commands.since(t)) >= 4, timeout_s=3.0), agent.log()
        runs = [(t, c) for t, c in agent.commands.items() if t >= t_send and c.mode == "run"]
        first = runs[0][0]
        assert (first - t_send) * 1e-9 <= 0.04, agent.log()
        # the next tick follows the first one by a period (re-phased to the start: on the old phase it would
        # come 0-100 ms after it); the upper bound allows a loaded host's scheduling delay but not a lost tick
        second = runs[1][0]
        assert 0.07 <= (second - first) * 1e-9 <= 0.17
        agent.send("stop", f"m-{i}")
        assert agent.wait_state("STOPPED", timeout_s=2.0), agent.log()


@pytest.mark.slow
def test_stale_mocap_puts_the_agent_in_hold_within_one_tick_and_fresh_mocap_resumes(agent: Harness):
    agent.run_mission()
    agent.feed_frames.clear()
    time.sleep(0.05)  # the feeder may be mid-publish
    last_frame_ns = agent.last_frame_ns
    assert agent.wait_state("HOLD", timeout_s=3.0), agent.log()
    time.sleep(0.3)
    after = agent.commands.since(last_frame_ns)
    first_hold = next(c for c in after if c.mode == "hold")
    # Stale once older than 3 policy periods; the next tick (<= 1 period later) holds.
    assert STALE_S <= (first_hold.t_ns - last_frame_ns) * 1e-9 <= STALE_S + PERIOD_S + 0.08
    holding = [c for c in after if c.t_ns >= first_hold.t_ns]
    assert all(c.mode == "hold" and is_zero(c) for c in holding)
    assert len(holding) >= 2  # zero-velocity commands keep coming at the tick rate
    assert agent.latest_status().mocap_age_ms > 1000 * STALE_S
    agent.feed_frames.set()
    assert agent.wait_state("RUNNING", timeout_s=3.0), agent.log()
    assert "RUNNING -> HOLD (unready: mocap stale" in agent.log()


@pytest.mark.slow
def test_lost_mission_heartbeat_puts_the_agent_in_hold_and_it_resumes_when_heartbeats_return(agent: Harness):
    agent.run_mission()
    agent.feed_heartbeats.clear()
    time.sleep(0.05)  # the feeder may be mid-send
    last_heartbeat_ns = agent.last_heartbeat_ns
    assert agent.wait_state("HOLD", timeout_s=4.0), agent.log()
    first_hold = next(c for c in agent.commands.since(last_heartbeat_ns) if c.mode == "hold")
    # Holds once the last heartbeat is older than the timeout, at the next tick (<= 1 period later).
    silent_s = (first_hold.t_ns - last_heartbeat_ns) * 1e-9
    assert HEARTBEAT_TIMEOUT_S <= silent_s <= HEARTBEAT_TIMEOUT_S + PERIOD_S + 0.08
    agent.feed_heartbeats.set()
    assert agent.wait_state("RUNNING", timeout_s=3.0), agent.log()
    assert "no mission heartbeat" in agent.log()


@pytest.mark.slow
def test_frames_without_a_valid_own_body_put_the_agent_in_hold(agent: Harness):
    agent.run_mission()
    agent.feed_frames.clear()
    time.sleep(0.05)
    stop_feeding = threading.Event()

    def feed_invalid() -> None:
        while not stop_feeding.wait(0.02):
            agent.publish_frame(ego_valid=False)

    t = threading.Thread(target=feed_invalid, daemon=True)
    t.start()
    try:
        assert agent.wait_state("HOLD", timeout_s=3.0), agent.log()
        assert agent.latest_status().mocap_age_ms < 1000 * STALE_S  # fresh frames, but without a valid r1
    finally:
        stop_feeding.set()
        t.join()
    assert "marked invalid" in agent.log()


@pytest.mark.slow
def test_estop_is_obeyed_within_one_tick_and_stays_latched(agent: Harness):
    agent.run_mission()
    t_send = time.time_ns()
    agent.send("estop")
    assert wait_until(lambda: any(c.mode == "estop" for c in agent.commands.since(t_send)), timeout_s=2.0)
    t_recv = next(t for t, c in agent.commands.items() if t >= t_send and c.mode == "estop")
    assert (t_recv - t_send) * 1e-9 <= PERIOD_S
    assert agent.wait_state("ESTOP", timeout_s=2.0)
    # Latched: an authentic start, of the same mission or another, does not move the robot again.
    agent.send("start", "m-1")
    agent.send("start", "m-2")
    t_after = time.time_ns()
    time.sleep(0.5)
    later = agent.commands.since(t_after)
    assert len(later) >= 3
    assert all(c.mode == "estop" and is_zero(c) for c in later)
    assert agent.latest_status().state == "ESTOP"


@pytest.mark.slow
def test_forged_replayed_stale_and_foreign_mission_commands_are_ignored_and_counted(agent: Harness):
    agent.run_mission()
    agent.send("stop")
    assert agent.wait_state("STOPPED")
    stop_bytes = agent.send("stop")  # authentic, accepted (a no-op in STOPPED); replayed below
    agent.send("start", "m-2")
    assert agent.wait_state("RUNNING"), agent.log()

    forger = MissionSigner(b"\x01" * 32, FLEET, sender="ground")
    agent.put_mission(forger.sign("estop", "m-2"))  # forged: wrong key
    agent.put_mission(stop_bytes)  # replayed: seq not above the last accepted
    old = protocol.MissionCommand(
        time.time_ns() + 10**9, time.time_ns() - 10 * 10**9, "stop", "m-2", FLEET, "ops", {}
    )
    agent.put_mission(protocol.sign_mission(old, KEY))  # stale: 10 s old
    agent.put_mission(MissionSigner(KEY, "otherfleet", sender="ground").sign("estop", "m-2"))  # other fleet
    assert wait_until(lambda: agent.latest_status().auth_rejected == 4, timeout_s=3.0), agent.latest_status()
    t_check = time.time_ns()
    time.sleep(0.3)
    assert agent.latest_status().state == "RUNNING"
    assert all(c.mode == "run" for c in agent.commands.since(t_check))
    assert agent.latest_status().malformed == 0
    assert "bad_mac 1, replayed 1, stale 1, wrong_fleet 1" in agent.log()


@pytest.mark.slow
def test_a_stream_of_malformed_frames_is_counted_while_the_agent_keeps_running(agent: Harness):
    agent.run_mission()
    good = protocol.encode(frame(10**6, time.time_ns())).decode()
    bad = [
        b"",
        b"\xff\xfe not utf-8",
        b"[1, 2, 3]",
        good.replace('"v":1', '"v":2').encode(),  # wrong version
        good.replace('"seq":1000000', '"seq":-1').encode(),
        good.replace("0.6,-0.5", "NaN,-0.5").encode(),
        b"{" * 100_000,  # oversized
        good.replace('"kind":"target"', '"kind":"ghost"').encode(),
    ]
    # The callback keeps the newest payload undecoded and a tick decodes the one it takes: of a burst of bad
    # payloads with no good frame after it, the ones a tick took are counted malformed (the last one at least),
    # the others were replaced unread (dropped).
    agent.feed_frames.clear()
    time.sleep(0.05)  # the feeder may be mid-publish
    seq = agent.latest_status().seq
    assert wait_until(lambda: agent.latest_status().seq > seq, timeout_s=2.0)  # a status after the last frame
    before = agent.latest_status()
    n = 200
    for i in range(n):  # blocking on congestion: zenoh's default (drop) may lose some on a loaded machine
        agent.session.put(
            keys.mocap(FLEET), bad[i % len(bad)], congestion_control=zenoh.CongestionControl.BLOCK
        )

    def taken_or_dropped() -> int:
        s = agent.latest_status()
        return s.malformed - before.malformed + s.dropped - before.dropped

    assert wait_until(lambda: taken_or_dropped() >= n, timeout_s=5.0), agent.latest_status()
    mocap_malformed = agent.latest_status().malformed - before.malformed
    assert mocap_malformed >= 1 and taken_or_dropped() <= n + 1  # + the last good frame, if it was not taken
    agent.feed_frames.set()
    agent.put_mission(b'{"v":1,"payload":{},"mac":"00"}')  # a malformed mission command counts too
    want = before.malformed + mocap_malformed + 1
    assert wait_until(lambda: agent.latest_status().malformed == want, timeout_s=5.0), agent.latest_status()
    seq = agent.latest_status().seq
    assert wait_until(lambda: agent.latest_status().seq >= seq + 2, timeout_s=2.0)  # still publishing status
    assert agent.proc.poll() is None
    assert agent.wait_state("RUNNING", timeout_s=3.0), agent.log()  # good frames again (it may have held)
    # Logged by topic with the last error, at most a line a second: not one line per payload.
    assert wait_until(lambda: "mission 1" in agent.log(), timeout_s=3.0), agent.log()
    lines = [ln for ln in agent.log().splitlines() if "malformed payload(s)" in ln]
    assert 1 <= len(lines) <= 3, lines
    assert "mocap" in lines[0] and "mocap: " in lines[0]  # the count and the decoder's own reason
    assert any("mission 1" in ln and "mission: " in ln for ln in lines), lines
    # Only malformed frames for a while: stale -> HOLD; then valid frames again: RUNNING.
    agent.feed_frames.clear()
    stop_bad = threading.Event()

    def flood() -> None:
        while not stop_bad.wait(0.01):
            agent.session.put(keys.mocap(FLEET), bad[3])

    t = threading.Thread(target=flood, daemon=True)
    t.start()
    try:
        assert agent.wait_state("HOLD", timeout_s=3.0)
    finally:
        stop_bad.set()
        t.join()
    agent.feed_frames.set()
    assert agent.wait_state("RUNNING", timeout_s=3.0), agent.log()
    assert agent.latest_status().malformed > want


@pytest.mark.slow
def test_sigterm_sends_a_final_zero_command_and_exits_cleanly_within_one_second(agent: Harness):
    agent.run_mission()
    time.sleep(0.3)
    t0 = time.monotonic()
    agent.proc.send_signal(signal.SIGTERM)
    rc = agent.exit_code(timeout_s=5)
    elapsed_s = time.monotonic() - t0
    assert rc == 0, agent.log()
    assert elapsed_s <= 1.0, f"exit took {elapsed_s:.3f} s"
    assert wait_until(lambda: agent.commands.items()[-1][1].mode == "stop", timeout_s=1.0)
    last = agent.commands.items()[-1][1]
    assert is_zero(last)
    assert "stopping: last command sent (zero velocity, mode stop), closing the session" in agent.log()
    assert "stopped (session closed)" in agent.log()


@pytest.mark.slow
def test_a_scaled_clock_runs_the_policy_faster_than_real_time(agent_factory):
    epoch_ns = time.time_ns()
    clock = ScaledClock(4.0, epoch_ns)
    agent = agent_factory(("--time-scale", "4", "--epoch-ns", str(epoch_ns)), clock=clock)
    agent.run_mission()
    t0 = time.time_ns()
    time.sleep(0.5)
    t1 = time.time_ns()
    cmds = [c for t, c in agent.commands.items() if t0 <= t < t1]
    assert 15 <= len(cmds) <= 25  # 10 Hz of clock time is 40 Hz of wall time
    assert all(c.mode == "run" for c in cmds)
    assert clock.now_ns() - cmds[-1].t_ns < 0.5e9  # stamped on the scaled clock, not the wall clock


@pytest.mark.slow
def test_sigint_also_exits_cleanly(agent: Harness):
    t0 = time.monotonic()
    agent.proc.send_signal(signal.SIGINT)
    assert agent.exit_code(timeout_s=5) == 0
    assert time.monotonic() - t0 <= 1.0


# --- Refusing to start ------------------------------------------------------------------------------------


def agent_args(model_path: Path, manifest: Path, robot: str = ROBOT) -> list[str]:
    return [
        "onboard",
        "--robot",
        robot,
        "--fleet",
        str(FLEET_FILE),
        "--mission",
        str(MISSION_FILE),
        "--model",
        str(model_path),
        "--manifest",
        str(manifest),
    ]


def assert_refused(result: subprocess.CompletedProcess[str], *fragments: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("meca: error: "), result.stderr
    for fragment in fragments:
        assert fragment in lines[0]


@pytest.mark.slow
def test_missing_model_refuses_to_start_with_one_line_and_exit_code_2(model: Model, tmp_path: Path):
    assert_refused(
        run_meca_blocked(*agent_args(tmp_path / "nope.onnx", model.manifest)), "no such model file"
    )


@pytest.mark.slow
def test_model_whose_sha256_is_not_the_manifests_refuses_to_start(model: Model, tmp_path: Path):
    import yaml

    manifest = tmp_path / "manifest.yaml"
    entries = yaml.safe_load(model.manifest.read_text())["models"]
    entries[0]["sha256"] = "0" * 64
    entries[0]["file"] = str(model.path)
    manifest.write_text(yaml.safe_dump({"models": entries}))
    assert_refused(run_meca_blocked(*agent_args(model.path, manifest)), "does not match", "file changed")


@pytest.mark.slow
def test_model_with_incompatible_metadata_refuses_to_start(model: Model, tmp_path: Path):
    onnx = pytest.importorskip("onnx")
    from training.export import update_manifest

    m = onnx.load(str(model.path))
    for prop in m.metadata_props:
        if prop.key == "obs_layout_version":
            prop.value = str(spec.OBS_LAYOUT_VERSION + 1)
    path = tmp_path / "future.onnx"
    onnx.save(m, str(path))
    manifest = tmp_path / "manifest.yaml"
    update_manifest(manifest, "future", path, {})
    assert_refused(run_meca_blocked(*agent_args(path, manifest)), "observation layout version")


@pytest.mark.slow
def test_pinning_to_a_cpu_the_process_cannot_use_refuses_to_start(model: Model):
    assert_refused(
        run_meca_blocked(*agent_args(model.path, model.manifest), "--cpus", "4095"),
        "--cpus 4095: CPU 4095 is not available",
    )


def test_cpu_lists_parse_like_taskset():
    assert cpu_list("3") == (3,) and cpu_list("2,3") == (2, 3) and cpu_list("0-2,5") == (0, 1, 2, 5)
    for bad in ("", "a", "3-1", "-1"):
        with pytest.raises(argparse.ArgumentTypeError):
            cpu_list(bad)


@pytest.mark.slow
def test_unknown_or_disabled_robot_refuses_to_start(model: Model):
    assert_refused(run_meca_blocked(*agent_args(model.path, model.manifest, robot="r99")), "no robot 'r99'")


# --- The bench ----------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_bench_onboard_measures_latency_and_inference_of_a_real_agent(model: Model, monkeypatch):
    monkeypatch.setenv("MECA_FLEET_KEY", KEY_HEX)
    own = os.sched_getaffinity(0)
    pin = (max(own),)  # the agent pinned to one CPU, this process on the others (as --agent-cpus does)
    git = (REPO_ROOT / ".git").exists()
    result = run_bench(
        FLEET_FILE,
        MISSION_FILE,
        model.path,
        model.manifest,
        duration_s=1.0,
        warmup_s=0.5,
        agent_cpus=pin,
        decoder_baseline="HEAD" if git else None,  # the committed decoder timed beside the working tree's
    )
    assert os.sched_getaffinity(0) == own and result["agent_cpus"] == list(pin)
    json.dumps(result)
    assert set(result) >= {"latency_us", "inference_us", "frames"}
    lat, inf = result["latency_us"], result["inference_us"]
    assert result["frames_published"] == 100
    # Most frames are answered within one frame period even on a loaded machine (what matters here is that
    # the measurement works; the numbers themselves are recorded by hand with the load average).
    assert result["frames"] + result["unanswered"] == 100 and result["frames"] >= 50
    assert 0 < lat["p50"] <= lat["p99"] < 50_000  # microseconds; the 2 ms goal is checked by hand (load)
    assert 0 < inf["p50"] <= inf["p99"] < 50_000
    split = result["latency_split_us"]  # the two legs, each part of the whole
    assert 0 < split["to_command_stamp"]["p50"] < lat["p99"]
    assert 0 < split["stamp_to_received"]["p50"] < lat["p99"]
    assert result["agent_state"] == "RUNNING"
    iso = result["inference_isolated_us"]  # the same call alone in the bench's process
    assert iso["period_ms"] == pytest.approx(10.0)
    for k in ("back_to_back", "every_period"):
        assert 0 < iso[k]["p50"] <= iso[k]["p99"] < 50_000
    stages = result["tick_stages_us"]  # one tick's compute, stage by stage
    if git:
        assert result["decoder_baseline"]["rev"] == "HEAD" and result["decoder_baseline"]["speedup_p50"] > 0
        assert stages.pop("decode_baseline")["p50"] > 0
    assert set(stages) == {*TICK_STAGES, "total"}
    assert all(0 < stages[k]["p50"] <= stages[k]["p99"] for k in stages)
    assert stages["total"]["p50"] >= max(stages[k]["p50"] for k in TICK_STAGES)
    assert "one tick's compute" in format_table(result)


def test_a_decoder_baseline_of_an_unknown_revision_is_one_clear_error():
    with pytest.raises(MecaError, match="no-such-revision"):
        decoder_at_revision("no-such-revision")


def test_bench_matches_each_command_to_the_newest_frame_published_before_it():
    frames = np.array([1_000, 2_000, 3_000, 4_000], dtype=np.int64)

    def cmd(t_ns: int, mode: str = "run") -> RobotCommand:
        return RobotCommand(0, t_ns, "r1", 0, (0.0, 0.0), mode)

    commands = [(1_600, cmd(1_500)), (2_900, cmd(2_100)), (3_000, cmd(2_500)), (4_100, cmd(4_050, "hold"))]
    latencies, unanswered, stamped = match_commands(frames, commands, first_measured=1)
    # frame 0 is warm-up; frame 1 answered at 2_900 (the second command for it is ignored); 2, 3 unanswered
    assert latencies.tolist() == [0.9] and unanswered == 2
    assert stamped.tolist() == [0.1]  # frame 1 published at 2_000, its command stamped at 2_100


# --- Zenoh-free parts ---------------------------------------------------------------------------------------


def test_latest_slot_keeps_the_newest_item_and_counts_the_ones_never_taken():
    slot = LatestSlot()
    assert slot.take() == (None, False)
    slot.put(1)
    slot.put(2)
    slot.put(3)
    assert slot.take() == (3, True) and slot.dropped == 2
    assert slot.take() == (3, False)
    slot.put(4)
    assert slot.take() == (4, True) and slot.dropped == 2


def test_latency_window_percentiles_cover_the_last_values_only():
    w = LatencyWindow(100)
    assert w.percentiles() == (None, None)
    for v in range(1000):
        w.add(float(v))
    p50, p99 = w.percentiles()
    assert len(w) == 100 and p50 == pytest.approx(949.5) and p99 == pytest.approx(998.01)


def test_velocity_comes_from_the_frame_or_a_finite_difference_of_positions():
    est = VelocityEstimator()
    a = MocapFrame(
        1,
        1_000_000_000,
        (
            MocapBody("r1", "robot", (0.0, 0.0), None, valid=True),
            MocapBody("t1", "target", (1.0, 1.0), (0.2, 0.0), valid=True),
        ),
    )
    b = MocapFrame(
        2,
        1_100_000_000,
        (
            MocapBody("r1", "robot", (0.05, -0.02), None, valid=True),
            MocapBody("t1", "target", (1.0, 1.0), (0.2, 0.0), valid=True),
        ),
    )
    assert est.update(a) == {"r1": (0.0, 0.0), "t1": (0.2, 0.0)}  # no history yet: 0
    assert est.estimated == {"r1"}
    v = est.update(b)
    assert v["r1"] == pytest.approx((0.5, -0.2)) and v["t1"] == (0.2, 0.0)


def test_frame_reader_builds_the_trainers_observation_with_masks_and_raised_pads():
    fleet, mission = load_fleet(FLEET_FILE), load_mission(MISSION_FILE)
    reader = FrameReader(fleet.robot("r1"), fleet, mission)
    bodies = [MocapBody("r1", "robot", (0.1, 0.2), (0.3, 0.0), valid=True)]
    bodies += [
        MocapBody(f"r{i}", "robot", (0.1 * i, 0.0), (0.0, 0.1), valid=True) for i in range(2, 9)
    ]  # 7 others
    bodies += [MocapBody("r9", "robot", (0.0, 0.5), (0.0, 0.0), valid=False)]
    bodies += [
        MocapBody("t1", "target", (0.5, 0.5), (0.1, 0.1), valid=True),
        MocapBody("t2", "target", (-3.0, 0.0), (0, 0), valid=True),
    ]
    bodies += [
        MocapBody("o1", "obstacle", (0.4, 0.3), None, valid=True)
    ]  # o2 is missing: taken from mission.yaml
    f = MocapFrame(1, 1, tuple(bodies))
    # r9 was tracked a frame before (a body invalid since the agent started holds it: test_shield_memory)
    seen = tuple(MocapBody(b.id, b.kind, b.position_m, b.velocity_mps, True) for b in bodies)
    assert reader.read(MocapFrame(0, 0, seen), VelocityEstimator().update(MocapFrame(0, 0, seen)))[0]
    velocities = VelocityEstimator().update(f)
    view, why = reader.read(f, velocities)
    assert why == "" and view is not None
    pads = view.pads(PADS)
    assert pads == (8, 2, 2)  # 8 other robots (one invalid) > the model's 5
    obs = view.observation(pads)
    others = [b for b in bodies[1:9]]
    want = build_observation(
        np.array([0.1, 0.2]),
        np.array([0.3, 0.0]),
        np.array([b.position_m for b in others]),
        np.array([b.velocity_mps for b in others]),
        np.array([b.valid for b in others]),
        np.array([[0.5, 0.5], [-3.0, 0.0]]),
        np.array([[0.1, 0.1], [0.0, 0.0]]),
        None,
        np.array([[0.4, 0.3], [-0.5, -0.4]]),
        None,
        pads,
    )
    for key in spec.OBS_KEYS:
        np.testing.assert_array_equal(obs[key], want[key])
    assert obs["robots_mask"].sum() == 7 and obs["targets_mask"].tolist() == [1.0, 0.0]  # t2 beyond D_o
    # the valid bodies, the mission obstacle the frame lacks, and r9 kept at its last pose as a static disc
    assert len(view.neighbors) == 7 + 2 + 2 + 1
    assert view.neighbors.positions_m[-1] == (0.0, 0.5) and view.neighbors.kinds[-1] == KIND_CODES["obstacle"]


def test_frame_reader_refuses_frames_without_a_valid_own_body():
    fleet, mission = load_fleet(FLEET_FILE), load_mission(MISSION_FILE)
    reader = FrameReader(fleet.robot("r1"), fleet, mission)
    missing = MocapFrame(1, 1, (MocapBody("r2", "robot", (0.0, 0.0), velocity_mps=None, valid=True),))
    lost = MocapFrame(1, 1, (MocapBody("r1", "robot", (0.0, 0.0), valid=False, velocity_mps=None),))
    assert reader.read(missing, {})[0] is None and "not in the mocap frame" in reader.read(missing, {})[1]
    assert reader.read(lost, {})[0] is None and "invalid" in reader.read(lost, {})[1]
