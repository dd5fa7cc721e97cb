"""Frame transforms (/tf): the foxglove.FrameTransforms builder against the upstream FrameTransform schema and the
scene it goes with, and the flight recorder writing it before each scene; a recording with /tf still reviews."""

from __future__ import annotations

import json
import math
import time

import jsonschema
import pytest

from ground import foxglove
from ground.recorder import SCENE_TOPIC, TF_TOPIC, FlightRecorder
from onboard import keys, protocol
from onboard.protocol import MocapBody, MocapFrame
from tests.conftest import REPO_ROOT, wait_until
from tests.ground.test_recorder import FLEET, arena, reliable_publisher
from tests.ground.test_recover import read_mcap

UPSTREAM = REPO_ROOT.parent / "shared" / "foxglove-schemas" / "FrameTransform.json"
needs_upstream = pytest.mark.skipif(
    not UPSTREAM.is_file(), reason=f"the upstream Foxglove FrameTransform schema is absent: {UPSTREAM}"
)
T_NS = 1_700_000_123_456_789_012


def structure(schema):
    if isinstance(schema, dict):
        return {k: structure(v) for k, v in schema.items() if k not in ("description", "$comment")}
    if isinstance(schema, list):
        return [structure(v) for v in schema]
    return schema


def headed_frame() -> MocapFrame:
    bodies = (
        MocapBody("r1", "robot", (0.25, -0.5), (0.1, 0.0), True, yaw_rad=math.pi / 2),
        MocapBody("r2", "robot", (-1.0, 1.0), None, False),  # no heading from the source, lost this frame
        MocapBody("t1", "target", (0.0, 0.3), (0.0, 0.0), True, yaw_rad=-0.6),
        MocapBody("o1", "obstacle", (0.4, 0.4), None, True),
    )
    return MocapFrame(seq=3, t_ns=T_NS, bodies=bodies)


def by_child(msg: dict) -> dict[str, dict]:
    return {t["child_frame_id"]: t for t in msg["transforms"]}


@needs_upstream
def test_frame_transforms_validate_against_the_upstream_schema_and_its_structure_is_upstreams():
    upstream = json.loads(UPSTREAM.read_text())
    assert structure(foxglove.frame_transform_schema()) == structure(upstream)
    msg = json.loads(json.dumps(foxglove.frame_transforms(headed_frame(), T_NS)))
    v = jsonschema.validators.validator_for(upstream)(upstream)
    for t in msg["transforms"]:
        v.validate(t)
    broken = dict(msg["transforms"][0])
    del broken["rotation"]
    with pytest.raises(jsonschema.ValidationError, match="rotation"):
        v.validate(broken)


def test_frame_transforms_validate_against_the_schema_the_channels_carry(monkeypatch, tmp_path):
    msg = json.loads(json.dumps(foxglove.frame_transforms(headed_frame(), T_NS)))
    jsonschema.validate(msg, foxglove.schema(foxglove.FRAME_TRANSFORMS))
    monkeypatch.setenv(foxglove.SCHEMA_ENV, str(tmp_path / "nowhere"))  # without the shared folder: generated
    assert json.loads(foxglove.schema_text(foxglove.FRAME_TRANSFORMS)) == foxglove.generated_schema(
        foxglove.FRAME_TRANSFORMS
    )
    jsonschema.validate(msg, foxglove.generated_schema(foxglove.FRAME_TRANSFORMS))


def test_one_frame_per_robot_and_target_at_its_pose_under_world():
    msg = foxglove.frame_transforms(headed_frame(), T_NS)
    tf = by_child(msg)
    assert set(tf) == {"robot/r1", "robot/r2", "target/t1"}  # obstacles are fixed in world
    assert {t["parent_frame_id"] for t in msg["transforms"]} == {foxglove.FRAME_ID}
    assert all(t["timestamp"] == {"sec": T_NS // 10**9, "nsec": T_NS % 10**9} for t in msg["transforms"])
    r1 = tf["robot/r1"]
    assert r1["translation"] == {"x": 0.25, "y": -0.5, "z": 0.0}
    q = r1["rotation"]
    assert (q["x"], q["y"]) == (0.0, 0.0) and math.isclose(2 * math.atan2(q["z"], q["w"]), math.pi / 2)
    assert tf["robot/r2"]["rotation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}  # no yaw_rad: 0
    q = tf["target/t1"]["rotation"]
    assert math.isclose(2 * math.atan2(q["z"], q["w"]), -0.6)
    assert all(math.isclose(math.hypot(*t["rotation"].values()), 1.0) for t in msg["transforms"])


def test_every_robot_and_target_entity_of_the_scene_names_its_frame_at_the_same_place_and_time():
    frame = headed_frame()
    scene = foxglove.scene_update(frame, {"r1": "t1"}, 0.2, frame.t_ns)
    tf = by_child(foxglove.frame_transforms(frame, frame.t_ns))
    movable = [e for e in scene["entities"] if e["id"].split("/")[0] in foxglove.FRAME_KINDS]
    assert {e["id"] for e in movable} == set(tf)
    for e in movable:
        t = tf[e["id"]]
        assert e["frame_id"] == t["parent_frame_id"] == foxglove.FRAME_ID
        assert e["timestamp"] == t["timestamp"]
        disc = e["cylinders"][0]["pose"]["position"]
        assert (disc["x"], disc["y"]) == (t["translation"]["x"], t["translation"]["y"])
    assert foxglove.body_frame_id(frame.bodies[0]) == "robot/r1"


def test_the_recorder_writes_the_frames_just_before_each_scene_and_the_flight_still_reviews(
    zenoh_pair, tmp_path
):
    from ground.flightlog.review import review

    path = tmp_path / "flight.mcap"
    rec = FlightRecorder(zenoh_pair.listener, FLEET, path, {}, scene_rate_hz=50.0)
    rec.start()
    try:
        pub = reliable_publisher(zenoh_pair.connector, keys.mocap(FLEET))
        t0 = time.time_ns()
        for tick in range(10):
            pub.put(protocol.encode(arena(tick, 4, t0 + tick * 10_000_000)))
        assert wait_until(lambda: rec.counts().get(keys.mocap(FLEET), 0) == 10)
    finally:
        rec.close()
    msgs = read_mcap(path)[0]
    drawn = [m for m in msgs if m.topic in (SCENE_TOPIC, TF_TOPIC)]
    assert [m.topic for m in drawn] == [TF_TOPIC, SCENE_TOPIC] * 5  # 50 Hz of 100 Hz mocap time
    for tf_rec, scene_rec in zip(drawn[::2], drawn[1::2], strict=True):
        assert tf_rec.schema == foxglove.FRAME_TRANSFORMS and tf_rec.encoding == "json"
        assert tf_rec.publish_time == scene_rec.publish_time and tf_rec.log_time == scene_rec.log_time
        tf = by_child(json.loads(tf_rec.data))
        scene = json.loads(scene_rec.data)
        jsonschema.validate(json.loads(tf_rec.data), foxglove.schema(foxglove.FRAME_TRANSFORMS))
        for e in scene["entities"]:
            if e["id"].startswith(("robot/", "target/")):
                disc = e["cylinders"][0]["pose"]["position"]
                assert (disc["x"], disc["y"]) == (
                    tf[e["id"]]["translation"]["x"],
                    tf[e["id"]]["translation"]["y"],
                )
    result = review(path)  # the review reads the flight with its /tf channel as it reads one without
    assert result.complete and result.topics[TF_TOPIC] == 5 and result.topics[keys.mocap(FLEET)] == 10
    assert result.mocap and not [w for w in result.warnings if "/tf" in w], result.warnings
