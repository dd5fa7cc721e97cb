"""The ground station's Foxglove live view with a real WebSocket client (foxglove.websocket.v1): it advertises
the recorder's scene and log channels and the per-robot ones, and sends JSON that validates against the
advertised schemas, the scene at most at its rate."""

from __future__ import annotations

import json
import struct
import time

import pytest

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
jsonschema = pytest.importorskip("jsonschema")

from ground import foxglove  # noqa: E402
from ground.foxglove_live import DEFAULT_HOST, DEFAULT_PORT, FLEET_TOPIC, SCENE_RATE_HZ, robot_topic, topics  # noqa: E402
from ground.recorder import LOG_TOPIC, SCENE_TOPIC  # noqa: E402
from ground.station import StationOptions  # noqa: E402
from onboard.cli import build_parser  # noqa: E402
from tests.conftest import wait_until  # noqa: E402
from tests.ground.helpers import FakeAgent, write_files  # noqa: E402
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
            channels: dict[str, dict] = {}
            deadline = time.monotonic() + 5.0
            while not set(topics(IDS)) <= set(channels) and time.monotonic() < deadline:
                for ch in _recv_json(ws, "advertise", deadline - time.monotonic())["channels"]:
                    channels[ch["topic"]] = ch
            assert set(topics(IDS)) <= set(channels), sorted(channels)
            # the recorder's schema names and bytes: a live view and a flight log are read the same way
            assert channels[SCENE_TOPIC]["schemaName"] == foxglove.SCENE_UPDATE
            assert channels[LOG_TOPIC]["schemaName"] == foxglove.LOG
            assert json.loads(channels[SCENE_TOPIC]["schema"]) == foxglove.schema(foxglove.SCENE_UPDATE)

            wanted = {1: SCENE_TOPIC, 2: robot_topic("r1"), 3: FLEET_TOPIC}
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
