"""`meca hil --foxglove PORT`: while a simulated HIL mission flies, a real WebSocket client (Foxglove's
protocol) connects to the ground station's live view, subscribes to the scene and a robot's plot channel, and
gets messages that validate against the schemas the server advertises."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import time

import pytest

from tests.conftest import REPO_ROOT, free_port

jsonschema = pytest.importorskip("jsonschema")
websockets_sync = pytest.importorskip("websockets.sync.client")
pytest.importorskip("foxglove")

from ground.foxglove_live import SCENE_TOPIC, robot_topic  # noqa: E402
from tests.ground.test_foxglove_live import MESSAGE_DATA, SUBPROTOCOLS, advertised  # noqa: E402

pytestmark = [pytest.mark.hil, pytest.mark.slow]


def _connect(port: int, proc: subprocess.Popen, timeout_s: float = 60.0):
    """A client of the live view once the mission's ground station serves it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            return websockets_sync.connect(
                f"ws://127.0.0.1:{port}", subprotocols=list(SUBPROTOCOLS), open_timeout=2.0
            )
        except OSError:
            time.sleep(0.1)
    raise AssertionError(f"no live view on port {port} (meca hil exit code {proc.poll()})")


def test_a_foxglove_client_gets_valid_scene_and_plot_messages_while_a_hil_mission_flies(tmp_path):
    port = free_port()
    cmd = [sys.executable, "-m", "onboard", "hil", "--missions", "1", "--seed", "2", "--out", str(tmp_path)]
    proc = subprocess.Popen(
        [*cmd, "--foxglove", str(port), "--json"],
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    got: dict[int, list[dict]] = {1: [], 2: []}
    try:
        with _connect(port, proc) as ws:
            wanted = {1: SCENE_TOPIC, 2: robot_topic("r1")}
            channels = advertised(ws, set(wanted.values()), timeout_s=10.0)
            validators = {}
            for sid, topic in wanted.items():
                schema = json.loads(channels[topic]["schema"])
                validators[sid] = jsonschema.validators.validator_for(schema)(schema)
            subscriptions = [{"id": sid, "channelId": channels[t]["id"]} for sid, t in wanted.items()]
            ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
            end = time.monotonic() + 3.0
            while time.monotonic() < end and not (len(got[1]) >= 5 and len(got[2]) >= 5):
                frame = ws.recv(timeout=3.0)
                if isinstance(frame, str):
                    continue
                assert frame[0] == MESSAGE_DATA
                sid, _t_ns = struct.unpack_from("<IQ", frame, 1)
                payload = json.loads(frame[13:])
                validators[sid].validate(payload)
                got[sid].append(payload)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=30)
    assert proc.returncode == 0, err[-3000:]
    assert json.loads(out)["missions"] == 1
    assert len(got[1]) >= 5 and len(got[2]) >= 5, {k: len(v) for k, v in got.items()}
    assert {e["metadata"][0]["value"] for e in got[1][-1]["entities"]} >= {"robot", "target"}
    assert got[2][-1]["robot_id"] == "r1"
