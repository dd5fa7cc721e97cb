"""deploy/foxglove/layout.json names only topics the live view advertises (the scene and log ones being the
recorder's too), and only fields their schemas have."""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

from ground import foxglove
from ground.foxglove_live import FLEET_SCHEMA, FLEET_TOPIC, ROBOT_SCHEMA, ROBOT_TOPIC_PREFIX, topics
from ground.recorder import LOG_TOPIC, SCENE_TOPIC
from onboard.config import load_fleet
from tests.conftest import REPO_ROOT

LAYOUT = REPO_ROOT / "deploy" / "foxglove" / "layout.json"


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


def _split(path: str) -> tuple[str, list[str]]:
    topic, _, rest = path.partition(".")
    return topic, [f for f in rest.split(".") if f]


def test_the_layout_opens_the_scene_log_table_and_plots_of_the_live_topics():
    layout = json.loads(LAYOUT.read_text())
    panels = list(_panels(layout))
    kinds = {p["panelType"] for p in panels}
    assert {"ThreeDee", "Log", "Table", "Plot"} <= kinds, kinds
    robot_ids = load_fleet(REPO_ROOT / "deploy" / "fleet.yaml").robot_ids
    live = set(topics(robot_ids))
    named = set()
    for panel in panels:
        for path in _paths(panel):
            topic, fields = _split(path)
            named.add(topic)
            assert topic in live, (panel["panelType"], path)
            if topic.startswith(ROBOT_TOPIC_PREFIX):
                assert fields and fields[0] in ROBOT_SCHEMA["properties"], path
            elif topic == FLEET_TOPIC and fields:
                assert fields[0] in FLEET_SCHEMA["properties"], path
    # the scene and log are the recorder's channels: one layout for a live view and a recorded flight
    assert {SCENE_TOPIC, LOG_TOPIC} <= named
    three = next(p for p in panels if p["panelType"] == "ThreeDee")
    assert three["config"]["followTf"] == foxglove.FRAME_ID
    log = next(p for p in panels if p["panelType"] == "Log")
    assert log["config"]["topicToRender"] == LOG_TOPIC
    plotted = {
        _split(s["value"])[0] for p in panels if p["panelType"] == "Plot" for s in p["config"]["paths"]
    }
    assert plotted == {t for t in live if t.startswith(ROBOT_TOPIC_PREFIX)}, "a plot per robot of the fleet"
