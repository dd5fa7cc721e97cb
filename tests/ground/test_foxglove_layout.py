"""deploy/foxglove/layout.json loads as JSON and names only topics that the live view publishes AND the flight
recorder records, and only fields their schemas have: one layout for a live station and a recorded flight."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from typing import Any

import pytest

from ground import foxglove
from ground.recorder import LOG_TOPIC, SCENE_TOPIC
from onboard import keys, protocol
from onboard.config import load_fleet
from tests.conftest import REPO_ROOT

pytest.importorskip("foxglove")

from ground.foxglove_live import fleet_topics, layout, topics, wire_schema  # noqa: E402

LAYOUT = REPO_ROOT / "deploy" / "foxglove" / "layout.json"
FLEET = load_fleet(REPO_ROOT / "deploy" / "fleet.yaml")
# a path's first field, and each filter's field: `topic.field[...]{field=="x"}.field[0]`
_FIELD = re.compile(r"\.([A-Za-z_][A-Za-z0-9_]*)")
_FILTER = re.compile(r"\{([A-Za-z_][A-Za-z0-9_]*)==")


def _panels(node: Any) -> Iterator[dict[str, Any]]:
    if isinstance(node, dict):
        if node.get("type") == "panel":
            yield node
        for value in node.values():
            yield from _panels(value)
    elif isinstance(node, list):
        for value in node:
            yield from _panels(value)


def _paths(panel: dict[str, Any]) -> list[str]:
    """The message paths (topic, or topic.field...) a panel reads."""
    config = panel["config"]
    out = list(config.get("topics", {}))
    out += [config[k] for k in ("topicToRender", "topicPath") if k in config]
    out += [series["value"] for series in config.get("paths", [])]
    return out


def _topic(path: str) -> str:
    """The topic of a message path (no topic of ours holds a `.`)."""
    return path.partition(".")[0]


def recorded_topics(fleet: str, robot_ids: tuple[str, ...]) -> set[str]:
    """What the recorder records with a JSON Schema for this fleet (ground.recorder.FlightRecorder): its scene
    and log channels, and every key under the one it subscribes to (`keys.all_under`) that names a known
    topic (onboard.protocol.TOPIC_SCHEMAS), each under its key."""
    candidates = [
        keys.mocap(fleet),
        keys.mission(fleet),
        keys.mission_state(fleet),
        keys.raw_mocap(fleet),
        keys.plant_truth(fleet),
        keys.plant_control(fleet),
        *(keys.robot_cmd(fleet, r) for r in robot_ids),
        *(keys.robot_status(fleet, r) for r in robot_ids),
    ]
    under = keys.all_under(fleet).removesuffix("**")
    recorded = {SCENE_TOPIC, LOG_TOPIC}
    for key in candidates:
        if key.startswith(under) and keys.parse(key).topic in protocol.TOPIC_SCHEMAS:
            recorded.add(key)
    return recorded


def _schema_of(topic: str) -> dict[str, Any]:
    if topic == SCENE_TOPIC:
        return foxglove.schema(foxglove.SCENE_UPDATE)
    if topic == LOG_TOPIC:
        return foxglove.schema(foxglove.LOG)
    return json.loads(wire_schema(protocol.TOPIC_SCHEMAS[keys.parse(topic).topic]))


def test_the_layout_file_is_the_one_the_builder_makes():
    assert json.loads(LAYOUT.read_text()) == layout(FLEET.fleet, FLEET.robot_ids)


def test_the_layout_names_only_topics_the_live_view_publishes_and_the_recorder_records():
    panels = list(_panels(json.loads(LAYOUT.read_text())))
    kinds = {p["panelType"] for p in panels}
    assert {"ThreeDee", "Log", "Table", "RawMessages", "Plot"} <= kinds, kinds
    live = set(topics(FLEET.robot_ids, FLEET.fleet))
    recorded = recorded_topics(FLEET.fleet, FLEET.robot_ids)
    assert set(fleet_topics(FLEET.fleet, FLEET.robot_ids)) <= recorded
    named = set()
    for panel in panels:
        for path in _paths(panel):
            topic = _topic(path)
            named.add(topic)
            assert topic in live, ("not published by the live view", panel["panelType"], path)
            assert topic in recorded, ("not recorded", panel["panelType"], path)
            schema = _schema_of(topic)
            fields = _FIELD.findall(path[len(topic) :])
            if fields:
                assert fields[0] in schema["properties"], path
            for name in _FILTER.findall(path):  # a filter on the frame's bodies: a field of a body
                assert name in schema["$defs"]["MocapBody"]["properties"], path
    assert {SCENE_TOPIC, LOG_TOPIC, keys.mocap(FLEET.fleet), keys.mission_state(FLEET.fleet)} <= named
    three = next(p for p in panels if p["panelType"] == "ThreeDee")
    assert three["config"]["followTf"] == foxglove.FRAME_ID
    log = next(p for p in panels if p["panelType"] == "Log")
    assert log["config"]["topicToRender"] == LOG_TOPIC
    plotted = {_topic(s["value"]) for p in panels if p["panelType"] == "Plot" for s in p["config"]["paths"]}
    statuses = {keys.robot_status(FLEET.fleet, r) for r in FLEET.robot_ids}
    assert statuses <= plotted, "a status plot per robot of the fleet"
    speeds = {
        s["label"]
        for p in panels
        if p["panelType"] == "Plot"
        for s in p["config"]["paths"]
        if "{" in s["value"]
    }
    assert speeds == set(FLEET.robot_ids), "a mocap velocity series per robot"


class _Subscriber:
    def undeclare(self) -> None:
        pass


class _Session:
    """What FlightRecorder asks of a zenoh session; the test hands it the messages itself (`enqueue`)."""

    def declare_subscriber(self, *_: Any, **__: Any) -> _Subscriber:
        return _Subscriber()

    def liveliness(self) -> _Session:
        return self


def test_the_relayed_topics_and_schemas_are_the_ones_the_recorder_writes(tmp_path):
    from mcap.reader import make_reader

    from ground.recorder import FlightRecorder

    fleet, rid = FLEET.fleet, FLEET.robot_ids[0]
    body = protocol.MocapBody(
        id=rid, kind="robot", position_m=(0.0, 0.0), velocity_mps=(0.1, 0.0), valid=True
    )
    frame = protocol.encode(protocol.MocapFrame(seq=1, t_ns=1, bodies=(body,)))
    state = protocol.encode(
        protocol.MissionState(
            seq=1, t_ns=1, mission_id="m", state="IDLE", criterion="paper", time_limit_s=1.0, elapsed_s=None,
            success_paper=False, success_strict=False, groups={}, robots={rid: "alive"}, mocap_rate_hz=None,
            reason="",
        )
    )  # fmt: skip
    path = tmp_path / "flight.mcap"
    recorder = FlightRecorder(_Session(), fleet, path, {}, scene_rate_hz=0)
    recorder.start()
    recorder.enqueue(keys.mocap(fleet), frame, 1)
    recorder.enqueue(keys.mission_state(fleet), state, 2)
    recorder.close()
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    by_topic = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values() if c.schema_id}
    for topic in (keys.mocap(fleet), keys.mission_state(fleet)):
        name = protocol.TOPIC_SCHEMAS[keys.parse(topic).topic]
        assert topic in fleet_topics(fleet, FLEET.robot_ids)
        assert (by_topic[topic].name, by_topic[topic].data) == (name, wire_schema(name))
