"""The ground station on real zenoh: a mission from ARMED to its end with fake agents, live success from the sim
source, loss of an agent, the recording, the views, and `meca ground` as a process that SIGTERM ends."""

from __future__ import annotations

import contextlib
import io
import math
import signal
import subprocess
import sys
import threading
import time

import pytest

from ground.mission import MissionParams
from ground.monitor import ChangePrinter, StationView, render
from ground.roster import FleetWatch, RobotHealth, Roster
from ground.station import GroundStation, StationOptions
from onboard import keys, protocol
from onboard.clock import RealClock
from onboard.config import load_fleet, load_mission
from onboard.protocol import MissionState, RawBody, RawMocapFrame
from onboard.zsession import ZenohSession, load_config
from tests.conftest import REPO_ROOT, wait_until
from tests.ground.helpers import FLEET, FakeAgent, Files, client_session, write_files
from tests.messages import mission_state

IDS = ("r1", "r2", "r3", "r4", "r5", "r6")


class Text(io.StringIO):
    """A thread-safe text sink for the station's output."""

    def __init__(self) -> None:
        super().__init__()
        self._lock = threading.Lock()

    def write(self, s: str) -> int:
        with self._lock:
            return super().write(s)

    def text(self) -> str:
        with self._lock:
            return self.getvalue()


class Station:
    """A GroundStation running in a thread of this process, with its own zenoh client session."""

    def __init__(self, files: Files, options: StationOptions) -> None:
        self.fleet, self.mission = load_fleet(files.fleet), load_mission(files.mission)
        self.zs = ZenohSession(load_config(files.zenoh), handle_signals=False)
        self.out = Text()
        self.station = GroundStation(
            self.fleet, self.mission, files.key, self.zs, RealClock(), options, self.out
        )
        self.rc: int | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self.rc = self.station.run()

    def stop(self) -> int | None:
        self.zs.stop.set()
        self.thread.join(timeout=10.0)
        assert not self.thread.is_alive(), "the station did not stop"
        self.zs.close()
        return self.rc


class StateWatch:
    """This test's own view of the fleet: the station's MissionState topic and the roster."""

    def __init__(self, port: int, ids: tuple[str, ...] = IDS) -> None:
        self.zs = client_session(port)
        self.roster = Roster(ids, RealClock())
        self.watch = FleetWatch(self.zs.session, FLEET, self.roster, RealClock(), mission_state=True)

    def state(self) -> MissionState | None:
        self.watch.pump()
        return self.watch.mission_state

    def wait_state(self, want: str, timeout_s: float = 10.0) -> MissionState:
        assert wait_until(lambda: (s := self.state()) is not None and s.state == want, timeout_s=timeout_s), (
            self.state()
        )
        return self.watch.mission_state

    def close(self) -> None:
        self.watch.close()
        self.zs.close()


class Plant:
    """Stands in for the sim plant: raw mocap at 100 Hz of robots on rings around still targets."""

    def __init__(self, session, positions: dict[str, tuple[float, float]]) -> None:
        self.session, self.positions = session, dict(positions)
        self._quit = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        while not self._quit.wait(0.01):
            seq += 1
            bodies = tuple(RawBody(n, p) for n, p in list(self.positions.items()))
            self.session.put(
                keys.raw_mocap(FLEET), protocol.encode(RawMocapFrame(seq, time.time_ns(), bodies))
            )

    def close(self) -> None:
        self._quit.set()
        self._thread.join()


@pytest.fixture
def agents_factory(hub):
    made: list[FakeAgent] = []

    def make(files: Files, ids=IDS) -> list[FakeAgent]:
        new = [FakeAgent(hub.port, rid, files.key) for rid in ids]
        made.extend(new)
        return new

    yield make
    for a in made:
        a.close()


def ring_positions() -> dict[str, tuple[float, float]]:
    """r1..r3 evenly on rho = 0.2 around t1 at (-0.5, 0), r4..r6 around t2 at (0.5, 0)."""
    out = {"t1": (-0.5, 0.0), "t2": (0.5, 0.0)}
    for k, (cx, ids) in enumerate(((-0.5, IDS[:3]), (0.5, IDS[3:]))):
        for i, rid in enumerate(ids):
            a = 2 * math.pi * i / 3 + k
            out[rid] = (cx + 0.2 * math.cos(a), 0.2 * math.sin(a))
    return out


def test_a_started_mission_runs_heartbeats_and_times_out_with_a_stop_to_every_agent(
    hub, agents_factory, tmp_path
):
    files = write_files(tmp_path, hub.port, time_limit_s=1.0)
    agents = agents_factory(files)
    watch = StateWatch(hub.port)
    frames: list[bytes] = []
    hub.session.declare_subscriber(keys.mocap(FLEET), lambda s: frames.append(s.payload.to_bytes()))
    station = Station(files, StationOptions(source="mock", view=False, start=True))
    try:
        armed_or_running = watch.wait_state("RUNNING")
        assert armed_or_running.groups  # the mock layout is tracked: a live assignment
        assert wait_until(lambda: all(a.state == "RUNNING" for a in agents), timeout_s=5.0)
        ended = watch.wait_state("TIMED_OUT", timeout_s=5.0)
        assert 1.0 <= ended.elapsed_s <= 1.25  # judged once per policy period (0.1 s)
        assert ended.robots == dict.fromkeys(IDS, "alive")
        assert wait_until(lambda: all(a.state == "STOPPED" for a in agents), timeout_s=5.0)
        for a in agents:
            kinds = a.kinds()
            assert kinds.count("start") == 1 and "stop" in kinds
            assert kinds.count("heartbeat") >= 8  # 1 s at heartbeat.period_s = 0.1
            assert a.rejected == 0
        got = [protocol.decode_mocap_frame(p) for p in frames]
        assert len(got) >= 80
        last = got[-1]
        assert len(last.of_kind("robot")) == 6 and len(last.of_kind("obstacle")) == 2
        assert all(b.valid for b in last.bodies)
    finally:
        rc = station.stop()
        watch.close()
    assert rc == 0
    out = station.out.text()
    for line in ("ARMED", "RUNNING", "TIMED_OUT: time limit 1 s", "robot r1 alive RUNNING", "mocap"):
        assert line in out, out


def test_live_success_from_the_sim_source_ends_the_mission_and_once_exits(hub, agents_factory, tmp_path):
    files = write_files(tmp_path, hub.port, time_limit_s=5.0)
    agents_factory(files)
    plant = Plant(hub.session, ring_positions())
    watch = StateWatch(hub.port)
    station = Station(files, StationOptions(source="sim", view=False, start=True, once=True))
    try:
        done = watch.wait_state("SUCCEEDED")
        assert done.success_paper and done.success_strict
        assert {r: done.groups[r] for r in IDS} == {r: "t1" if r in IDS[:3] else "t2" for r in IDS}
        station.thread.join(timeout=5.0)  # --once: the station ends by itself
        assert not station.thread.is_alive()
        assert station.rc == 0
    finally:
        station.stop()
        plant.close()
        watch.close()


def test_an_agent_that_dies_mid_mission_is_flagged_lost_within_500_ms(hub, agents_factory, tmp_path):
    files = write_files(tmp_path, hub.port, time_limit_s=30.0)
    agents = agents_factory(files)
    watch = StateWatch(hub.port)
    station = Station(files, StationOptions(source="mock", view=False, start=True))
    try:
        watch.wait_state("RUNNING")
        assert wait_until(lambda: station.station.roster.health().get("r3") == "alive", timeout_s=5.0)
        t0 = time.monotonic()
        agents[2].close()
        assert wait_until(lambda: station.station.roster.health()["r3"] == "lost", timeout_s=2.0)
        assert time.monotonic() - t0 < 0.5
        state = watch.wait_state("RUNNING")  # the others keep running
        assert wait_until(lambda: watch.state().robots.get("r3") == "lost", timeout_s=2.0)
        assert all(state.robots[r] == "alive" for r in IDS if r != "r3")
    finally:
        station.stop()
        watch.close()
    out = station.out.text()
    assert "robot r3 lost" in out and "warning robot r3 lost during mission" in out, out


def test_a_mission_command_from_another_shell_is_followed(hub, agents_factory, tmp_path):
    files = write_files(tmp_path, hub.port, time_limit_s=30.0)
    agents = agents_factory(files)
    watch = StateWatch(hub.port)
    station = Station(files, StationOptions(source="mock", view=False))
    try:
        watch.wait_state("IDLE")
        signer = protocol.MissionSigner(files.key, FLEET, sender="cli-7")
        pub = hub.session.declare_publisher(keys.mission(FLEET))
        assert wait_until(lambda: pub.matching_status.matching, timeout_s=5.0)
        pub.put(signer.sign("start", "m-from-cli"))
        state = watch.wait_state("RUNNING")
        assert state.mission_id == "m-from-cli"
        assert wait_until(lambda: agents[0].kinds().count("heartbeat") >= 3, timeout_s=5.0)
        forged = protocol.MissionSigner(b"x" * 32, FLEET, sender="cli-8").sign("estop", "m-from-cli")
        pub.put(forged)
        time.sleep(0.3)
        assert watch.state().state == "RUNNING"  # a forged estop changes nothing
        assert station.station.auth_rejected >= 1
        pub.put(signer.sign("estop", "m-from-cli"))
        assert "estop from cli-7" in watch.wait_state("ABORTED").reason
    finally:
        station.stop()
        watch.close()


def test_recording_holds_the_mocap_the_mission_state_and_the_mission_events(hub, agents_factory, tmp_path):
    pytest.importorskip("mcap")
    from mcap.reader import make_reader

    files = write_files(tmp_path, hub.port, time_limit_s=0.5)
    agents_factory(files)
    watch = StateWatch(hub.port)
    options = StationOptions(source="mock", view=False, start=True, record_dir=tmp_path / "flights")
    station = Station(files, options)
    try:
        watch.wait_state("TIMED_OUT")
        time.sleep(0.2)
    finally:
        station.stop()
        watch.close()
    (path,) = (tmp_path / "flights").glob("*.mcap")
    assert path.name == f"{station.station.control.mission_id}.mcap"
    counts: dict[str, int] = {}
    logs: list[str] = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/log":
                logs.append(message.data.decode())
            if channel.topic == keys.mission_state(FLEET):
                assert schema.name == MissionState.SCHEMA_NAME
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert counts[keys.mocap(FLEET)] >= 40
    assert counts[keys.mission_state(FLEET)] >= 5
    assert counts[keys.mission(FLEET)] >= 5  # start, heartbeats, stop
    assert any("ARMED -> RUNNING" in line for line in logs) and any("TIMED_OUT" in line for line in logs)
    assert meta["ground"]["mocap_source"] == "mock" and "mission" in meta and "fleet" in meta


def test_the_live_view_renders_robots_states_rates_and_the_mission():
    from rich.console import Console

    mission = mission_state(
        3, 1, "m-1", "RUNNING", "paper", 5.0, elapsed_s=1.5, groups={"r1": "t1"}, robots={"r1": "alive"}
    )
    robots = {
        "r1": RobotHealth("r1", "alive", "", True, "RUNNING", 0.05, 0.2, 1.25, 12.0, 180.0, 10),
        "r2": RobotHealth("r2", "lost", "liveliness token gone", False, "HOLD", 2.0, 0.2, None),
    }
    view = StationView(FLEET, "mock", 2.0, mission, robots, 99.7, 200, notes=("bridge: gated 1",))
    console = Console(file=io.StringIO(), width=140, color_system=None)
    console.print(render(view))
    text = console.file.getvalue()
    for fragment in ("m-1", "RUNNING", "1.5 s / 5 s", "100 Hz", "r1", "alive", "t1", "1.25 ms", "180 us"):
        assert fragment in text, text
    assert "lost" in text and "liveliness token gone" in text and "bridge: gated 1" in text


def test_the_change_printer_prints_one_line_per_change_only():
    out = io.StringIO()
    p = ChangePrinter(out)
    m = mission_state(1, 1, "m-1", "ARMED", "paper", 5.0)
    alive = {"r1": RobotHealth("r1", "alive", "", True, "IDLE", 0.1, 0.1, 1.0)}
    for t in range(5):
        p.update(StationView(FLEET, "sim", 0.1 * t, m, alive, 100.0, 10 * (t + 1)))
    lost = {"r1": RobotHealth("r1", "lost", "liveliness token gone", False, "IDLE", 0.5, 0.1, 1.0)}
    p.update(StationView(FLEET, "sim", 0.6, m, lost, 100.0, 60))
    p.update(StationView(FLEET, "sim", 1.5, m, lost, 100.0, 60))  # no frame for 0.9 s
    lines = out.getvalue().splitlines()
    assert [line.split("] ", 1)[1] for line in lines] == [
        "mission m-1 ARMED",
        "robot r1 alive IDLE",
        "mocap 100 Hz from sim",
        "robot r1 lost IDLE (liveliness token gone)",
        "mocap stopped after 60 frames",
    ]


def test_the_station_with_the_live_view_draws_it(hub, tmp_path):
    files = write_files(tmp_path, hub.port)
    station = Station(files, StationOptions(source="mock", view=True, mission=MissionParams()))
    try:
        assert wait_until(lambda: station.station.bridge.stats.frames_out > 50, timeout_s=5.0)
    finally:
        station.stop()
    text = station.out.text()  # not a terminal: rich draws the table once, when the view closes
    assert "fleet gtest" in text and "mocap mock:" in text and "r6" in text, text


@pytest.mark.slow
def test_meca_ground_runs_as_a_process_and_sigterm_ends_it_cleanly(hub, tmp_path):
    files = write_files(tmp_path, hub.port)
    watch = StateWatch(hub.port)
    args = [
        "ground",
        "--fleet",
        str(files.fleet),
        "--mission",
        str(files.mission),
        "--source",
        "mock",
        "--no-view",
    ]
    proc = subprocess.Popen(
        [sys.executable, "-m", "onboard.cli", *args],
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    # The printer's "mocap" line comes at its next view update, after the published state shows a rate:
    # read the output as it comes and send SIGTERM only once that line is out.
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    try:
        watch.wait_state("IDLE", timeout_s=30.0)
        assert wait_until(lambda: any("mocap" in line for line in lines), timeout_s=10.0), lines
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10.0)
        assert time.monotonic() - t0 < 2.0
        reader.join(timeout=5.0)
        err = proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        watch.close()
    out = "".join(lines)
    assert proc.returncode == 0, err
    assert "mission - IDLE" in out and "mocap" in out, out


@pytest.mark.slow
def test_meca_ground_with_motioncapture_missing_says_how_to_install_it(hub, tmp_path):
    files = write_files(tmp_path, hub.port)
    code = (
        "import sys; sys.modules['motioncapture'] = None\n"
        "from onboard.cli import main\n"
        f"sys.exit(main(['ground', '--fleet', {str(files.fleet)!r}, '--mission', {str(files.mission)!r},"
        " '--source', 'motioncapture', '--no-view']))\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "pip install motioncapture" in lines[0], done.stderr


def test_ground_command_help_has_a_description_and_examples():
    from onboard.cli import build_parser

    parser = build_parser()
    for argv in (["ground", "--help"], ["mission", "estop", "--help"], ["mission", "--help"]):
        buf = io.StringIO()
        with pytest.raises(SystemExit), contextlib.redirect_stdout(buf):
            parser.parse_args(argv)
        assert "Example" in buf.getvalue(), argv
