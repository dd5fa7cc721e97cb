"""`meca log replay FLIGHT.mcap --foxglove PORT` with a real WebSocket client: the live view's channels and schemas,
schema-valid /scene and /tf (rebuilt from a recording made before /tf existed), at the recorded pace scaled by
--rate. Bad input: a busy port is one line naming it and exit 2; zenoh-only options are refused the same way."""

from __future__ import annotations

import json
import os
import re
import socket
import struct
import subprocess
import sys
import time

import pytest

pytest.importorskip("foxglove")
websockets_sync = pytest.importorskip("websockets.sync.client")
jsonschema = pytest.importorskip("jsonschema")

from websockets.exceptions import ConnectionClosed  # noqa: E402

from ground import foxglove  # noqa: E402
from ground.foxglove_live import DEFAULT_HOST, FLEET_TOPIC, robot_topic, topics, wire_schema  # noqa: E402
from ground.recorder import LOG_TOPIC, SCENE_TOPIC, TF_TOPIC  # noqa: E402
from onboard import keys  # noqa: E402
from tests.cli import ROOT, meca  # noqa: E402
from tests.ground.test_foxglove_live import MESSAGE_DATA, SUBPROTOCOLS, advertised  # noqa: E402

DEMO = ROOT / "tests" / "data" / "flight-demo-v1.mcap"  # recorded before /tf: no frame transforms in it
FLEET = "demo"
IDS = tuple(f"r{i}" for i in range(1, 7))
RATE = 2.0


def _mcap_span_s() -> float:
    from mcap.reader import make_reader

    with DEMO.open("rb") as f:
        stats = make_reader(f).get_summary().statistics
    return (stats.message_end_time - stats.message_start_time) * 1e-9


def _start_replay(*extra: str) -> tuple[subprocess.Popen, int]:
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    )
    proc = subprocess.Popen(
        [sys.executable, "-m", "onboard", "log", "replay", str(DEMO), "--foxglove", "0", *extra],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    found = re.search(r"ws://127\.0\.0\.1:(\d+)", line)
    if found is None:
        proc.kill()
        pytest.fail(f"no URL in {line!r}: {proc.stderr.read()}")
    return proc, int(found.group(1))


@pytest.mark.slow
def test_a_foxglove_client_gets_the_recorded_flight_on_the_live_views_channels_at_the_recorded_pace():
    assert b"/tf" not in DEMO.read_bytes()  # the replay adds what the recording lacks
    proc, port = _start_replay("--rate", str(RATE))
    wanted = {
        1: SCENE_TOPIC,
        2: TF_TOPIC,
        3: LOG_TOPIC,
        4: keys.mocap(FLEET),
        5: keys.mission_state(FLEET),
        6: FLEET_TOPIC,
        7: robot_topic("r1"),
    }
    got: dict[int, list[tuple[float, dict]]] = {sid: [] for sid in wanted}
    try:
        with websockets_sync.connect(
            f"ws://127.0.0.1:{port}", subprotocols=list(SUBPROTOCOLS), open_timeout=5.0
        ) as ws:
            channels = advertised(ws, set(topics(IDS, FLEET)))
            # the live view's schema names and bytes (and so the recorder's)
            assert channels[SCENE_TOPIC]["schemaName"] == foxglove.SCENE_UPDATE
            assert json.loads(channels[SCENE_TOPIC]["schema"]) == foxglove.schema(foxglove.SCENE_UPDATE)
            assert channels[TF_TOPIC]["schemaName"] == foxglove.FRAME_TRANSFORMS
            assert channels[LOG_TOPIC]["schemaName"] == foxglove.LOG
            name = "meca.MocapFrame"
            assert channels[keys.mocap(FLEET)]["schemaName"] == name
            assert channels[keys.mocap(FLEET)]["schema"].encode() == wire_schema(name)
            validators = {}
            for sid, topic in wanted.items():
                schema = json.loads(channels[topic]["schema"])
                validators[sid] = jsonschema.validators.validator_for(schema)(schema)
            subs = [{"id": sid, "channelId": channels[t]["id"]} for sid, t in wanted.items()]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))  # the replay starts now
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline:
                try:
                    frame = ws.recv(timeout=5.0)
                except (ConnectionClosed, TimeoutError):
                    break  # the server closes after the last message
                if isinstance(frame, str):
                    continue
                assert frame[0] == MESSAGE_DATA
                sid = struct.unpack_from("<I", frame, 1)[0]
                payload = json.loads(frame[13:])
                validators[sid].validate(payload)
                got[sid].append((time.monotonic(), payload))
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, err
    assert re.search(r"served \d+ messages of fleet demo", out), out

    scenes = got[1]
    assert len(scenes) >= 10, f"{len(scenes)} scenes"
    # recorded pace: the flight's span at RATE, the scene at most at the view's 20 Hz
    span_s = scenes[-1][0] - scenes[0][0]
    expected_s = _mcap_span_s() / RATE
    assert 0.6 * expected_s <= span_s <= expected_s + 1.5, (span_s, expected_s)
    assert len(scenes) <= 20.0 * span_s + 3
    last = scenes[-1][1]
    kinds = {e["metadata"][0]["value"] for e in last["entities"]}
    assert kinds == {"robot", "target", "obstacle"}
    # restamped: the scene's time stamps are the replay's (now), not the flight's
    ts = last["entities"][0]["timestamp"]
    assert abs(ts["sec"] + ts["nsec"] * 1e-9 - time.time()) < 60.0
    # the frames of the scene's robots and targets, at the same places and time stamps
    tf_by_stamp = {}
    for _, msg in got[2]:
        for t in msg["transforms"]:
            tf_by_stamp[(t["timestamp"]["sec"], t["timestamp"]["nsec"], t["child_frame_id"])] = t
    matched = 0
    for _, scene in scenes:
        for e in scene["entities"]:
            if e["id"].split("/")[0] not in foxglove.FRAME_KINDS:
                continue
            t = tf_by_stamp.get((e["timestamp"]["sec"], e["timestamp"]["nsec"], e["id"]))
            assert t is not None, f"no frame for {e['id']} at the scene's time stamp"
            disc = e["cylinders"][0]["pose"]["position"]
            assert (disc["x"], disc["y"]) == (t["translation"]["x"], t["translation"]["y"])
            matched += 1
    assert matched >= 8 * len(scenes)  # 6 robots and 2 targets in every scene
    assert got[4] and {b["id"] for b in got[4][-1][1]["bodies"]} >= set(IDS)
    assert got[5] and got[5][-1][1]["robots"].keys() == set(IDS)
    fleet_rows = got[6][-1][1]
    assert fleet_rows["fleet"] == FLEET and [r["robot_id"] for r in fleet_rows["robots"]] == list(IDS)
    assert fleet_rows["mission_state"] is not None
    assert got[7] and got[7][-1][1]["state"] is not None
    assert got[3], "the recorded /log events"


def test_a_busy_replay_port_is_one_line_naming_it_and_exit_2():
    with socket.socket() as busy:
        busy.bind((DEFAULT_HOST, 0))
        busy.listen()
        port = busy.getsockname()[1]
        done = meca("log", "replay", str(DEMO), "--foxglove", str(port), "--no-wait")
    assert done.returncode == 2, (done.returncode, done.stdout, done.stderr)
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and f"{DEFAULT_HOST}:{port}" in lines[0], done.stderr
    assert "Traceback" not in done.stdout + done.stderr


def test_zenoh_only_options_are_refused_with_foxglove():
    done = meca("log", "replay", str(DEMO), "--foxglove", "0", "--as-fleet", "other")
    assert done.returncode == 2 and len(done.stderr.splitlines()) == 1, done.stderr
    assert "--as-fleet" in done.stderr


def test_replay_foxglove_defaults_to_port_8765_on_loopback():
    from onboard.cli import build_parser

    args = build_parser().parse_args(["log", "replay", "f.mcap", "--foxglove"])
    assert (args.foxglove, args.foxglove_host, args.no_wait) == (8765, DEFAULT_HOST, False)
    assert build_parser().parse_args(["log", "replay", "f.mcap"]).foxglove is None
