"""The ground station's Foxglove live view with a real WebSocket client (foxglove.websocket.v1): it advertises
the recorder's scene and log channels, the fleet's own topics as the recorder records them and the per-robot
ones, and sends JSON that validates against the advertised schemas, the scene and mocap at most at their
rate. Bad input: a busy port is one line and exit 2; a client that drops its connection costs nothing else."""

from __future__ import annotations

import contextlib
import json
import socket
import struct
import time

import pytest

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
jsonschema = pytest.importorskip("jsonschema")

from ground import foxglove  # noqa: E402
from ground.foxglove_live import (  # noqa: E402
    DEFAULT_HOST,
    DEFAULT_PORT,
    FLEET_TOPIC,
    SCENE_RATE_HZ,
    robot_topic,
    topics,
    wire_schema,
)
from ground.recorder import LOG_TOPIC, SCENE_TOPIC  # noqa: E402
from ground.station import StationOptions  # noqa: E402
from onboard import keys, protocol  # noqa: E402
from onboard.cli import build_parser  # noqa: E402
from tests.cli import meca  # noqa: E402
from tests.conftest import wait_until  # noqa: E402
from tests.ground.helpers import FLEET, FakeAgent, write_files  # noqa: E402
from tests.ground.test_station import IDS, Station  # noqa: E402

# foxglove-sdk 0.30 accepts only its renamed subprotocol; the messages are those of foxglove.websocket.v1.
SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
MESSAGE_DATA = 0x01


def _recv_json(ws, op: str, timeout_s: float = 5.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        frame = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
        if isinstance(frame, str):
            msg = json.loads(frame)
            if msg.get("op") == op:
                return msg


def advertised(ws, want: set[str], timeout_s: float = 5.0) -> dict[str, dict]:
    """topic -> channel of the server's advertise messages, once every topic of `want` was advertised."""
    channels: dict[str, dict] = {}
    deadline = time.monotonic() + timeout_s
    while not want <= set(channels) and time.monotonic() < deadline:
        for ch in _recv_json(ws, "advertise", deadline - time.monotonic())["channels"]:
            channels[ch["topic"]] = ch
    assert want <= set(channels), sorted(channels)
    return channels


def test_meca_ground_foxglove_defaults_to_port_8765_on_loopback():
    parser = build_parser()
    assert parser.parse_args(["ground"]).foxglove is None
    args = parser.parse_args(["ground", "--foxglove"])
    assert (args.foxglove, args.foxglove_host) == (DEFAULT_PORT, DEFAULT_HOST)
    args = parser.parse_args(["ground", "--foxglove", "9000", "--foxglove-host", "0.0.0.0"])
    assert (args.foxglove, args.foxglove_host) == (9000, "0.0.0.0")
    assert StationOptions().foxglove_port is None and StationOptions().foxglove_host == DEFAULT_HOST


@pytest.mark.slow
def test_a_foxglove_client_gets_the_scene_and_robot_channels_as_valid_json(hub, tmp_path):
    files = write_files(tmp_path / "cfg", hub.port)
    agents = [FakeAgent(hub.port, rid, files.key) for rid in IDS]
    station = Station(files, StationOptions(source="mock", view=False, start=True, foxglove_port=0))
    try:
        assert wait_until(lambda: station.station.foxglove is not None, timeout_s=5.0)
        port = station.station.foxglove.port
        assert port > 0
        with websockets_sync.connect(
            f"ws://127.0.0.1:{port}", subprotocols=list(SUBPROTOCOLS), open_timeout=5.0
        ) as ws:
            assert ws.subprotocol in SUBPROTOCOLS
            info = _recv_json(ws, "serverInfo")
            assert info["name"].startswith("meca ground")
            channels = advertised(ws, set(topics(IDS, FLEET)))
            # the recorder's schema names and bytes: a live view and a flight log are read the same way
            assert channels[SCENE_TOPIC]["schemaName"] == foxglove.SCENE_UPDATE
            assert channels[LOG_TOPIC]["schemaName"] == foxglove.LOG
            assert json.loads(channels[SCENE_TOPIC]["schema"]) == foxglove.schema(foxglove.SCENE_UPDATE)
            # the fleet's own topics: the recorder's topic, schema name and schema bytes
            for topic, name in (
                (keys.mocap(FLEET), "meca.MocapFrame"),
                (keys.robot_status(FLEET, "r1"), "meca.RobotStatus"),
                (keys.mission_state(FLEET), "meca.MissionState"),
            ):
                assert channels[topic]["schemaName"] == name
                assert channels[topic]["schema"].encode() == wire_schema(name)

            wanted = {
                1: SCENE_TOPIC,
                2: robot_topic("r1"),
                3: FLEET_TOPIC,
                4: keys.mocap(FLEET),
                5: keys.robot_status(FLEET, "r1"),
                6: keys.mission_state(FLEET),
            }
            validators = {}
            for sid, topic in wanted.items():
                ch = channels[topic]
                assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
                schema = json.loads(ch["schema"])
                validators[sid] = jsonschema.validators.validator_for(schema)(schema)
            ws.send(
                json.dumps(
                    {
                        "op": "subscribe",
                        "subscriptions": [
                            {"id": sid, "channelId": channels[t]["id"]} for sid, t in wanted.items()
                        ],
                    }
                )
            )
            got: dict[int, list[tuple[int, dict]]] = {sid: [] for sid in wanted}
            start = time.monotonic()
            while time.monotonic() - start < 2.0:
                frame = ws.recv(timeout=2.0)
                if isinstance(frame, str):
                    continue
                assert frame[0] == MESSAGE_DATA
                sid, t_ns = struct.unpack_from("<IQ", frame, 1)
                payload = json.loads(frame[13:])
                validators[sid].validate(payload)
                got[sid].append((t_ns, payload))
                if sid in (4, 5, 6):  # the wire bytes as they came: they decode strictly
                    topic = wanted[sid]
                    cls = protocol.MESSAGE_TYPES[protocol.TOPIC_SCHEMAS[keys.parse(topic).topic]]
                    protocol.decode(cls, bytes(frame[13:]))
            elapsed_s = time.monotonic() - start
    finally:
        station.stop()
        for a in agents:
            a.close()

    scenes = got[1]
    assert scenes, "no scene"
    assert len(scenes) <= SCENE_RATE_HZ * elapsed_s + 3, f"{len(scenes)} scenes in {elapsed_s:.2f} s"
    kinds = {e["metadata"][0]["value"] for e in scenes[-1][1]["entities"]}
    assert kinds == {"robot", "target", "obstacle"}
    robot = [p for _, p in got[2]]
    assert robot and robot[-1]["robot_id"] == "r1"
    assert robot[-1]["health"] == "alive" and robot[-1]["state"] is not None
    assert robot[-1]["tracked"] is True and robot[-1]["speed_mps"] is not None
    assert robot[-1]["status_latency_ms"] is not None
    fleet = [p for _, p in got[3]]
    assert fleet and [r["robot_id"] for r in fleet[-1]["robots"]] == list(IDS)
    mocap = [p for _, p in got[4]]
    assert mocap and {b["id"] for b in mocap[-1]["bodies"]} >= set(IDS)
    assert len(mocap) <= SCENE_RATE_HZ * elapsed_s + 3, f"{len(mocap)} mocap frames in {elapsed_s:.2f} s"
    status = [p for _, p in got[5]]
    assert status and status[-1]["robot_id"] == "r1"
    assert [p["state"] for _, p in got[6]][-1:] and got[6][-1][1]["robots"].keys() == set(IDS)


def _connect(stack: contextlib.ExitStack, port: int):
    url = f"ws://127.0.0.1:{port}"
    ws = stack.enter_context(websockets_sync.connect(url, subprotocols=list(SUBPROTOCOLS), open_timeout=5.0))
    return ws, advertised(ws, set(topics(IDS, FLEET)))


def _subscribe(ws, channels: dict[str, dict], wanted: dict[int, str]) -> None:
    subs = [{"id": sid, "channelId": channels[t]["id"]} for sid, t in wanted.items()]
    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))


def _messages(ws, seconds: float) -> list[tuple[int, bytes]]:
    out = []
    end = time.monotonic() + seconds
    while (left := end - time.monotonic()) > 0:
        try:
            frame = ws.recv(timeout=left)
        except TimeoutError:
            break
        if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
            out.append((struct.unpack_from("<I", frame, 1)[0], bytes(frame[13:])))
    return out


def test_a_busy_foxglove_port_is_one_line_naming_it_and_exit_2():
    with socket.socket() as busy:
        busy.bind((DEFAULT_HOST, 0))
        busy.listen()
        port = busy.getsockname()[1]
        done = meca(
            "ground",
            "--fleet",
            "deploy/fleet.yaml",
            "--mission",
            "deploy/mission.yaml",
            "--source",
            "mock",
            "--no-view",
            "--dev",
            "--foxglove",
            str(port),
        )
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and f"{DEFAULT_HOST}:{port}" in lines[0], done.stderr
    assert "Traceback" not in done.stdout + done.stderr


@pytest.mark.slow
def test_a_client_that_drops_mid_stream_costs_the_other_clients_and_the_station_nothing(hub, tmp_path):
    files = write_files(tmp_path / "cfg", hub.port)
    agents = [FakeAgent(hub.port, rid, files.key) for rid in IDS]
    station = Station(files, StationOptions(source="mock", view=False, start=True, foxglove_port=0))
    wanted = {1: SCENE_TOPIC, 2: keys.mocap(FLEET), 3: keys.robot_status(FLEET, "r1"), 4: robot_topic("r1")}
    stack = contextlib.ExitStack()
    try:
        assert wait_until(lambda: station.station.foxglove is not None, timeout_s=5.0)
        live = station.station.foxglove
        stays, channels = _connect(stack, live.port)
        drops, _ = _connect(stack, live.port)
        validators = {}
        for sid, topic in wanted.items():
            schema = json.loads(channels[topic]["schema"])
            validators[sid] = jsonschema.validators.validator_for(schema)(schema)
        _subscribe(stays, channels, wanted)
        _subscribe(drops, channels, wanted)
        assert {sid for sid, _ in _messages(drops, 1.0)} == set(wanted), "the dropping client got nothing"
        # mid-stream, without a close frame: the TCP connection just goes away (reset, as a killed client's)
        raw = drops.socket
        raw.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        raw.close()
        _messages(stays, 0.5)  # what was in flight when it dropped
        after = _messages(stays, 2.0)
        for sid, payload in after:
            validators[sid].validate(json.loads(payload))
        assert {sid for sid, _ in after} == set(wanted), "the other client stopped getting messages"
        assert sum(1 for sid, _ in after if sid == 1) >= 10, "the scene stalled"
        assert station.thread.is_alive() and station.rc is None, "the station stopped"
        assert live._thread is not None and live._thread.is_alive(), "the view's publishing thread died"
        _subscribe(stays, channels, {9: LOG_TOPIC})
        logs = [json.loads(p) for sid, p in _messages(stays, 0.5) if sid == 9]
        assert not [m for m in logs if "live view" in m["message"]], logs
    finally:
        stack.close()
        station.stop()
        for a in agents:
            a.close()
