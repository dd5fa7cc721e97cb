"""The flight recorder over real zenoh sessions into real MCAP files: nothing lost at a fleet's rates, every
message valid against the schema stored in the file, flushing, closing, raw rejects, logs, scene, metadata and
the `meca log record` process."""

from __future__ import annotations

import io
import json
import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import jsonschema
import pytest
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import breakup_chunk

from ground import foxglove
from ground.flightlog.reader import MCAP_MAGIC
from ground.flightlog.recover import recover
from ground.recorder import (
    ALIVE_SCHEMA_NAME,
    LOG_TOPIC,
    RAW_ENCODING,
    SCENE_TOPIC,
    TF_TOPIC,
    FlightRecorder,
    RecorderError,
    body_radii,
)
from onboard import keys, protocol
from onboard.clock import RealClock, ScaledClock
from tests.conftest import free_port, wait_until
from tests.ground.test_recover import read_mcap, start_recorder
from tests.messages import robot_status

FLEET = "lab1"
UPSTREAM_DIR = Path(__file__).resolve().parents[3] / "shared" / "foxglove-schemas"


def make_validator(schema_data: bytes) -> jsonschema.protocols.Validator:
    schema = json.loads(schema_data)
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


class GrowingFileValidator:
    """Validates the messages of an MCAP file while its recorder still writes it, so the slow jsonschema work
    overlaps the recording: each poll() reads the records completed since the last one and validates every
    message against the schema stored in the file for its channel. `validated` counts (topic, schema name,
    log_time, data) of the messages validated; finish() validates what the final file holds beyond those."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = len(MCAP_MAGIC)
        self.schemas: dict[int, tuple[str, jsonschema.protocols.Validator]] = {}
        self.channels: dict[int, tuple[str, str, int]] = {}
        self.validated: Counter[tuple[str, str | None, int, bytes]] = Counter()

    def poll(self) -> None:
        size = self.path.stat().st_size
        with open(self.path, "rb") as f:
            f.seek(self.offset)
            while self.offset + 9 <= size:
                opcode, length = struct.unpack("<BQ", f.read(9))
                if self.offset + 9 + length > size:  # not completely written yet
                    break
                body = ReadDataStream(io.BytesIO(f.read(length)))
                self.offset += 9 + length
                if opcode == Opcode.CHUNK:
                    records = breakup_chunk(Chunk.read(body), validate_crc=True)
                elif opcode == Opcode.SCHEMA:
                    records = [Schema.read(body)]
                elif opcode == Opcode.CHANNEL:
                    records = [Channel.read(body)]
                else:
                    continue
                for r in records:
                    if isinstance(r, Schema):
                        self.schemas[r.id] = (r.name, make_validator(r.data))
                    elif isinstance(r, Channel):
                        self.channels[r.id] = (r.topic, r.message_encoding, r.schema_id)
                    elif isinstance(r, Message):
                        topic, encoding, schema_id = self.channels[r.channel_id]
                        assert encoding == "json" and schema_id in self.schemas, topic
                        name, validator = self.schemas[schema_id]
                        validator.validate(json.loads(r.data))
                        self.validated[(topic, name, r.log_time, r.data)] += 1

    def finish(self, msgs: list) -> int:
        """Check that every message of the final file was validated, validating those not seen yet (against
        the final file's schemas); returns how many had to be validated here."""
        with open(self.path, "rb") as f:
            summary = SeekingReader(f).get_summary()
        validators = {s.name: make_validator(s.data) for s in summary.schemas.values()}
        late = 0
        for m in msgs:
            key = (m.topic, m.schema, m.log_time, m.data)
            if self.validated[key] > 0:
                self.validated[key] -= 1
                continue
            assert m.encoding == "json" and m.schema is not None, m.topic
            validators[m.schema].validate(json.loads(m.data))
            late += 1
        assert sum(self.validated.values()) == 0  # nothing validated that is not in the final file
        return late


def reliable_publisher(session, key):
    import zenoh

    pub = session.declare_publisher(
        key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
    )
    assert wait_until(lambda: pub.matching_status.matching, 10.0), f"no subscriber matched {key}"
    return pub


def arena(tick: int, n_robots: int, t_ns: int) -> protocol.MocapFrame:
    """n_robots robots on a circle around two targets, two obstacles; all moving with time."""
    phase = tick * 0.01
    bodies = [
        protocol.MocapBody(
            f"r{i + 1}",
            "robot",
            (math.cos(phase + i) * 0.8, math.sin(phase + i) * 0.8),
            (-math.sin(phase + i) * 0.8, math.cos(phase + i) * 0.8),
            valid=(tick + i) % 97 != 0,
        )
        for i in range(n_robots)
    ]
    bodies += [
        protocol.MocapBody("t1", "target", (0.3 * math.cos(phase), 0.2), (0.0, 0.1), valid=True),
        protocol.MocapBody("t2", "target", (-0.3, 0.2 * math.sin(phase)), None, valid=True),
        protocol.MocapBody("o1", "obstacle", (0.4, 0.3), None, valid=True),
        protocol.MocapBody("o2", "obstacle", (-0.5, -0.4), None, valid=True),
    ]
    return protocol.MocapFrame(tick, t_ns, tuple(bodies), source="test")


def publish_fleet(port: int, fleet: str, duration_s: float, rate_hz: float, n_robots: int) -> None:
    """The simulated fleet (run in its own process): one zenoh session for the mocap source and one per robot,
    each robot with its liveliness token, all publishing at rate_hz with reliable QoS (congestion control
    BLOCK). Prints one JSON line: the messages published per key and how late the ticks ran."""
    import zenoh

    from onboard.zsession import ZenohSession, loopback_config

    clock = RealClock()
    qos = {"congestion_control": zenoh.CongestionControl.BLOCK, "reliability": zenoh.Reliability.RELIABLE}
    robots = [f"r{i + 1}" for i in range(n_robots)]
    sessions = [
        ZenohSession(loopback_config(None, (port,)), handle_signals=False) for _ in range(n_robots + 1)
    ]
    mocap = sessions[0].session.declare_publisher(keys.mocap(fleet), **qos)
    status = [
        s.session.declare_publisher(keys.robot_status(fleet, r), **qos)
        for s, r in zip(sessions[1:], robots, strict=True)
    ]
    tokens = [
        s.session.liveliness().declare_token(keys.alive(fleet, "agent", r))
        for s, r in zip(sessions[1:], robots, strict=True)
    ]
    deadline = time.monotonic() + 20.0
    while not all(p.matching_status.matching for p in [mocap, *status]):
        if time.monotonic() > deadline:
            print(json.dumps({"error": "no subscriber matched within 20 s"}), flush=True)
            sys.exit(3)
        clock.sleep(0.01)
    counts: Counter[str] = Counter()
    period_ns = int(1e9 / rate_hz)
    t0 = clock.now_ns()
    late_ns = 0
    for tick in range(round(duration_s * rate_hz)):
        due = t0 + tick * period_ns
        now = clock.now_ns()
        if now < due:
            clock.sleep((due - now) / 1e9)
        else:
            late_ns = max(late_ns, now - due)
        t = clock.now_ns()
        mocap.put(protocol.encode(arena(tick, n_robots, t)))
        counts[keys.mocap(fleet)] += 1
        for r, pub in zip(robots, status, strict=True):
            msg = robot_status(
                tick,
                clock.now_ns(),
                r,
                "RUNNING",
                mocap_age_ms=4.0,
                latency_p50_us=700.0,
                latency_p99_us=1200.0 + tick % 50,
            )
            pub.put(protocol.encode(msg))
            counts[keys.robot_status(fleet, r)] += 1
    wall_s = (clock.now_ns() - t0) / 1e9
    for token in tokens:
        token.undeclare()
    clock.sleep(0.5)  # let the token deletions reach the recorder before the sessions go
    for s in sessions:
        s.close()
    print(json.dumps({"counts": counts, "max_late_s": late_ns / 1e9, "wall_s": wall_s}), flush=True)


@pytest.mark.slow
def test_ten_robots_status_and_mocap_at_100_hz_for_60_s_are_all_recorded_and_valid(
    repo_root, tmp_path, zenoh_factory
):
    duration_s, rate_hz, n_robots = 60.0, 100.0, 10
    port = free_port()
    session = zenoh_factory(listen_port=port)
    path = tmp_path / "flight.mcap"
    rec = FlightRecorder(session, FLEET, path, {"mission": {"rho_m": "0.2"}}, clock=RealClock())
    rec.start()
    code = (
        "import sys; from tests.ground.test_recorder import publish_fleet; "
        f"publish_fleet({port}, {FLEET!r}, {duration_s}, {rate_hz}, {n_robots})"
    )
    t_start = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-c", code], cwd=repo_root, stdout=subprocess.PIPE, text=True)
    max_backlog = 0
    validator = GrowingFileValidator(path)
    try:
        annotated = False
        while proc.poll() is None:
            time.sleep(0.1)
            validator.poll()
            max_backlog = max(max_backlog, rec.stats()["backlog"])
            if not annotated and rec.counts().get(keys.mocap(FLEET), 0) > 500:
                groups = {f"r{i + 1}": ("t1" if i < 5 else "t2") for i in range(n_robots)}
                rec.set_annotation(groups, 0.2)
                rec.log_event("info", "mission m-001 started")
                annotated = True
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, out
    published = json.loads(out.strip().splitlines()[-1])
    counts = published["counts"]
    assert sum(counts.values()) == round(duration_s * rate_hz) * (n_robots + 1)
    assert wait_until(lambda: all(rec.counts().get(k, 0) >= n for k, n in counts.items()), timeout_s=30)
    alive = f"meca/{FLEET}/alive"
    assert wait_until(lambda: rec.counts().get(alive, 0) >= 2 * n_robots, timeout_s=10)
    t0 = time.perf_counter()
    rec.close()
    close_s = time.perf_counter() - t0
    record_s = time.monotonic() - t_start
    assert close_s < 1.0

    # Per-topic counts in the file equal what was published: nothing lost, nothing duplicated.
    msgs, meta, summary = read_mcap(path)
    in_file = Counter(m.topic for m in msgs)
    assert {k: in_file[k] for k in counts} == counts
    assert set(in_file) == {*counts, alive, SCENE_TOPIC, TF_TOPIC, LOG_TOPIC}
    assert rec.stats()["dropped"] == rec.stats()["rejected"] == 0
    assert summary.statistics.message_count == len(msgs)

    # Every message validates against the schema stored in the file for its channel (most were validated
    # while the recording ran).
    t0 = time.perf_counter()
    validated_late = validator.finish(msgs)
    validate_s = time.perf_counter() - t0
    schemas = {m.topic: m.schema for m in msgs}
    assert schemas[keys.mocap(FLEET)] == "meca.MocapFrame"
    assert schemas[keys.robot_status(FLEET, "r1")] == "meca.RobotStatus"
    assert (schemas[SCENE_TOPIC], schemas[LOG_TOPIC], schemas[alive]) == (
        foxglove.SCENE_UPDATE,
        foxglove.LOG,
        ALIVE_SCHEMA_NAME,
    )
    stored = {s.name: s.data for s in summary.schemas.values()}
    assert json.loads(stored["meca.MocapFrame"]) == protocol.SCHEMAS["meca.MocapFrame"]
    if (UPSTREAM_DIR / "SceneUpdate.json").is_file():  # the well-known schemas are the upstream files
        assert stored[foxglove.SCENE_UPDATE] == (UPSTREAM_DIR / "SceneUpdate.json").read_bytes()
        assert stored[foxglove.LOG] == (UPSTREAM_DIR / "Log.json").read_bytes()

    # Send time (the message's t_ns) is publish_time; receive time is log_time, after it.
    latencies = []
    for m in msgs:
        if m.topic.startswith(f"meca/{FLEET}/") and m.topic != alive:
            assert m.publish_time == json.loads(m.data)["t_ns"]
            latencies.append(m.log_time - m.publish_time)
    assert min(latencies) >= 0
    latencies.sort()
    p50, p99 = latencies[len(latencies) // 2], latencies[int(0.99 * len(latencies))]

    # Scene at 10 Hz of mocap time, robots coloured by group once annotated; start, mission and stop logged.
    scenes = [json.loads(m.data) for m in msgs if m.topic == SCENE_TOPIC]
    frame_times = [m.publish_time for m in msgs if m.topic == keys.mocap(FLEET)]
    expected_scenes = (frame_times[-1] - frame_times[0]) // 100_000_000 + 1
    # A stall of the publisher longer than 0.1 s restarts the scene grid (one scene fewer each time).
    assert 0.97 * expected_scenes <= len(scenes) <= expected_scenes
    last = {e["id"]: {kv["key"]: kv["value"] for kv in e["metadata"]} for e in scenes[-1]["entities"]}
    assert last["robot/r1"]["group"] == "t1" and last["robot/r10"]["group"] == "t2"
    logs = [json.loads(m.data)["message"] for m in msgs if m.topic == LOG_TOPIC]
    assert logs[0].startswith("recorder started") and "mission m-001 started" in logs
    assert logs[-1].startswith(f"recorder stopped: {len(msgs) - 1} messages written")
    events = Counter(
        (json.loads(m.data)["id"], json.loads(m.data)["alive"]) for m in msgs if m.topic == alive
    )
    assert events == Counter({(f"r{i + 1}", a): 1 for i in range(n_robots) for a in (True, False)})
    assert meta["mission"] == [{"rho_m": "0.2"}] and meta["recorder"][0]["clock_scale"] == "1"
    assert int(meta["recorder_end"][0]["messages"]) == len(msgs)
    print(
        f"\nrecorded {len(msgs)} messages in {record_s:.1f} s (publisher wall {published['wall_s']:.1f} s, "
        f"max tick lateness {published['max_late_s'] * 1e3:.1f} ms), max backlog {max_backlog}, "
        f"close {close_s * 1e3:.0f} ms, file {path.stat().st_size / 1e6:.2f} MB, "
        f"latency p50 {p50 / 1e6:.2f} ms p99 {p99 / 1e6:.2f} ms, "
        f"validated after the recording: {validated_late} messages in {validate_s:.1f} s"
    )


# --- Fast behaviour tests on one pair of sessions ---------------------------------------------------------


@pytest.fixture
def recording(zenoh_pair, tmp_path):
    """A started recorder on the pair's listener and a way to publish reliably from the connector."""
    recs = []

    def make(**kwargs) -> FlightRecorder:
        rec = FlightRecorder(zenoh_pair.listener, FLEET, tmp_path / f"r{len(recs)}.mcap", {}, **kwargs)
        rec.start()
        recs.append(rec)
        return rec

    yield make
    for rec in recs:
        rec.close()


def status(seq: int, robot: str = "r1", t_ns: int | None = None) -> bytes:
    return protocol.encode(robot_status(seq, t_ns or time.time_ns(), robot, "IDLE"))


def test_close_finishes_a_complete_file_quickly_and_twice_is_harmless(recording, zenoh_pair):
    rec = recording()
    pub = reliable_publisher(zenoh_pair.connector, keys.robot_status(FLEET, "r1"))
    for i in range(200):
        pub.put(status(i))
    assert wait_until(lambda: rec.counts().get(keys.robot_status(FLEET, "r1"), 0) == 200)
    t0 = time.perf_counter()
    rec.close()
    assert time.perf_counter() - t0 < 1.0
    rec.close()
    rec.log_event("info", "after close")  # ignored, no error
    msgs, meta, _ = read_mcap(rec.path)
    assert [protocol.decode_robot_status(m.data).seq for m in msgs if m.topic.endswith("/status")] == list(
        range(200)
    )
    assert meta["recorder_end"][0]["messages"] == str(len(msgs))


@pytest.mark.slow
def test_no_message_waits_longer_than_the_flush_interval_before_reaching_the_file(
    recording, zenoh_pair, tmp_path
):
    flush_s = 0.5
    rec = recording(flush_interval_s=flush_s)
    pub = reliable_publisher(zenoh_pair.connector, keys.robot_status(FLEET, "r2"))
    snapshot, fixed = tmp_path / "snapshot.mcap", tmp_path / "fixed.mcap"
    time.sleep(1.0)  # let the start log be flushed: measure from a quiet writer
    for seq in (1, 2):
        pub.put(status(seq, "r2"))
        t_put = time.monotonic()

        def on_disk(seq=seq) -> bool:
            shutil.copyfile(rec.path, snapshot)  # what a kill -9 would leave now
            recover(snapshot, fixed)
            return any(
                m.topic.endswith("/r2/status") and json.loads(m.data)["seq"] == seq
                for m in read_mcap(fixed)[0]
            )

        assert wait_until(on_disk, timeout_s=5.0, interval_s=0.02)
        waited = time.monotonic() - t_put
        assert waited <= flush_s + 0.15, f"message {seq} reached the file after {waited:.3f} s"
        time.sleep(1.5 * flush_s)  # the second message arrives long after the last flush


def test_payloads_that_fail_strict_decoding_are_kept_raw_beside_the_valid_ones(recording, zenoh_pair):
    rec = recording()
    key = keys.robot_status(FLEET, "r1")
    pub = reliable_publisher(zenoh_pair.connector, key)
    pub.put(status(1, t_ns=123))
    pub.put(b'{"v": 1, "seq": "one"}')
    pub.put(b"\xff\x00 not json")
    pub.put(status(2, t_ns=456))
    assert wait_until(lambda: rec.counts().get(key, 0) == 4)
    rec.close()
    msgs, _, summary = read_mcap(rec.path)
    on_key = [m for m in msgs if m.topic == key]
    assert [(m.encoding, m.schema) for m in on_key] == [
        ("json", "meca.RobotStatus"),
        (RAW_ENCODING, None),
        (RAW_ENCODING, None),
        ("json", "meca.RobotStatus"),
    ]
    assert [m.data for m in on_key[1:3]] == [b'{"v": 1, "seq": "one"}', b"\xff\x00 not json"]
    assert on_key[0].publish_time == 123 and on_key[3].publish_time == 456
    assert on_key[1].publish_time == on_key[1].log_time  # no send time to trust: the receive time
    raw = [c for c in summary.channels.values() if c.message_encoding == RAW_ENCODING]
    assert [(c.topic, dict(c.metadata)) for c in raw] == [(key, {"meca.rejected": "true"})]
    assert rec.stats()["rejected"] == 2


def test_keys_outside_the_protocol_are_recorded_schemaless(recording, zenoh_pair):
    rec = recording()
    key = f"meca/{FLEET}/debug/plant"
    pub = reliable_publisher(zenoh_pair.connector, key)
    pub.put(b'{"t_ns": 777, "note": "hello"}')
    pub.put(b"binary \x00")
    assert wait_until(lambda: rec.counts().get(key, 0) == 2)
    rec.close()
    msgs = [m for m in read_mcap(rec.path)[0] if m.topic == key]
    assert [(m.encoding, m.schema, m.publish_time) for m in msgs][0] == ("json", None, 777)
    assert msgs[1].encoding == RAW_ENCODING


def test_mission_envelopes_take_the_send_time_of_the_signed_command(recording, zenoh_pair):
    rec = recording()
    pub = reliable_publisher(zenoh_pair.connector, keys.mission(FLEET))
    signer = protocol.MissionSigner(b"k" * 32, FLEET, clock=lambda: 1_700_000_000_000_000_000)
    pub.put(signer.sign("start", "m-001"))
    assert wait_until(lambda: rec.counts().get(keys.mission(FLEET), 0) == 1)
    rec.close()
    (m,) = [m for m in read_mcap(rec.path)[0] if m.topic == keys.mission(FLEET)]
    assert (m.schema, m.publish_time) == ("meca.SignedMission", 1_700_000_000_000_000_000)


def test_log_events_and_group_annotation_reach_the_log_and_scene(recording, zenoh_pair):
    rec = recording(scene_rate_hz=50.0, radii_m={"o1": 0.11, "target": 0.07})
    pub = reliable_publisher(zenoh_pair.connector, keys.mocap(FLEET))
    t0 = time.time_ns()
    for tick in range(5):
        pub.put(protocol.encode(arena(tick, 4, t0 + tick * 10_000_000)))
    assert wait_until(lambda: rec.counts().get(keys.mocap(FLEET), 0) == 5)
    rec.set_annotation({"r1": "t2", "r2": "t2", "r3": "t2"}, 0.3)
    rec.log_event("warning", "r4 lost", t_ns=t0 + 42)
    with pytest.raises(ValueError, match="log level"):
        rec.log_event("loud", "x")
    for tick in range(5, 10):
        pub.put(protocol.encode(arena(tick, 4, t0 + tick * 10_000_000)))
    assert wait_until(lambda: rec.counts().get(keys.mocap(FLEET), 0) == 10)
    rec.close()
    msgs = read_mcap(rec.path)[0]
    scenes = [json.loads(m.data) for m in msgs if m.topic == SCENE_TOPIC]
    assert len(scenes) == 5  # 50 Hz of mocap time: every second 100 Hz frame
    before = {e["id"]: e for e in scenes[0]["entities"]}
    after = {e["id"]: e for e in scenes[-1]["entities"]}
    assert not before["target/t1"]["lines"] and "group" not in str(before["robot/r1"]["metadata"])
    assert {"key": "group", "value": "t2"} in after["robot/r1"]["metadata"]
    assert after["obstacle/o1"]["cylinders"][0]["size"]["x"] == pytest.approx(0.22)
    assert after["target/t1"]["cylinders"][0]["size"]["x"] == pytest.approx(0.14)
    assert after["obstacle/o2"]["cylinders"][0]["size"]["x"] == pytest.approx(
        2 * foxglove.DEFAULT_RADII_M["obstacle"]
    )
    point = after["target/t2"]["lines"][0]["points"][0]
    assert math.hypot(point["x"], point["y"]) == pytest.approx(0.3)
    (log,) = [m for m in msgs if m.topic == LOG_TOPIC and b"r4 lost" in m.data]
    assert log.publish_time == t0 + 42 and json.loads(log.data)["level"] == 3


def test_liveliness_tokens_are_recorded_as_alive_events(recording, zenoh_pair):
    rec = recording()
    token = zenoh_pair.connector.liveliness().declare_token(keys.alive(FLEET, "agent", "r7"))
    alive = f"meca/{FLEET}/alive"
    assert wait_until(lambda: rec.counts().get(alive, 0) == 1, timeout_s=10)
    token.undeclare()
    assert wait_until(lambda: rec.counts().get(alive, 0) == 2, timeout_s=10)
    rec.close()
    events = [json.loads(m.data) for m in read_mcap(rec.path)[0] if m.topic == alive]
    assert [(e["key"], e["role"], e["id"], e["alive"]) for e in events] == [
        (keys.alive(FLEET, "agent", "r7"), "agent", "r7", True),
        (keys.alive(FLEET, "agent", "r7"), "agent", "r7", False),
    ]


def test_metadata_records_hold_the_callers_data_and_the_recorder_clock(zenoh_pair, tmp_path):
    clock = ScaledClock(4.0)
    meta_in = {"fleet": {"fleet": FLEET}, "model": {"sha256": "ab" * 32, "size": 1234}}
    rec = FlightRecorder(zenoh_pair.listener, FLEET, tmp_path / "sub" / "m.mcap", meta_in, clock=clock)
    rec.start()
    rec.close()
    _, meta, _ = read_mcap(rec.path)
    assert meta["fleet"] == [{"fleet": FLEET}]
    assert meta["model"] == [{"sha256": "ab" * 32, "size": "1234"}]  # non-strings stored as JSON
    assert meta["recorder"][0]["clock_scale"] == "4"
    assert abs(int(meta["recorder"][0]["start_time_ns"]) - clock.now_ns()) < 60e9


def test_body_radii_come_from_the_fleet_and_mission_files(repo_root):
    from onboard.config import load_fleet, load_mission

    fleet = load_fleet(repo_root / "deploy" / "fleet.yaml")
    mission = load_mission(repo_root / "deploy" / "mission.yaml")
    radii = body_radii(fleet, mission)
    assert set(radii) == {*fleet.robot_ids, *mission.target_ids, *mission.obstacle_ids}
    assert radii["o1"] == mission.obstacles[0].radius_m and radii["r1"] == fleet.robots[0].radius_m


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full (Linux) to simulate a full disk")
def test_a_flight_log_that_cannot_be_written_is_a_recorder_error_at_start(zenoh_pair):
    rec = FlightRecorder(zenoh_pair.listener, FLEET, Path("/dev/full"), {})
    with pytest.raises(RecorderError, match="No space left"):
        rec.start()


def test_recorder_refuses_bad_arguments(zenoh_pair, tmp_path):
    with pytest.raises(keys.KeyExprError):
        FlightRecorder(zenoh_pair.listener, "bad/fleet", tmp_path / "x.mcap", {})
    with pytest.raises(ValueError, match="flush_interval_s"):
        FlightRecorder(zenoh_pair.listener, FLEET, tmp_path / "x.mcap", {}, flush_interval_s=0)
    rec = FlightRecorder(zenoh_pair.listener, FLEET, tmp_path / "x.mcap", {})
    rec.start()
    with pytest.raises(RuntimeError, match="already"):
        rec.start()
    rec.close()


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_meca_log_record_finishes_the_file_on_a_signal(repo_root, tmp_path, zenoh_factory, sig):
    port = free_port()
    out = tmp_path / "flight.mcap"
    proc, lines = start_recorder(repo_root, tmp_path, out, port)
    try:
        assert lines.get(timeout=60).startswith("recording meca/demo/**")
        session = zenoh_factory(connect_ports=(port,))
        pub = reliable_publisher(session, keys.robot_status("demo", "r3"))
        for i in range(50):
            pub.put(status(i, "r3"))
        time.sleep(0.3)
        os.kill(proc.pid, sig)
        assert proc.wait(10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    report = "".join(lines.get_nowait() for _ in range(lines.qsize()))
    assert "wrote " in report and keys.robot_status("demo", "r3") in report
    msgs, meta, _ = read_mcap(out)  # complete: summary and footer
    assert sum(1 for m in msgs if m.topic == keys.robot_status("demo", "r3")) == 50
    assert meta["fleet"][0]["fleet"] == "demo" and "fleet: demo" in meta["fleet"][0]["text"]
    assert json.loads(meta["mission"][0]["rho_m"]) == 0.2 and "sha256" in meta["model"][0]
    assert meta["software"][0]["meca_hil"] and "recorder_end" in meta
