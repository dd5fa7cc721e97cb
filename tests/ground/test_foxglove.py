"""foxglove.SceneUpdate and foxglove.Log builders against the upstream Foxglove JSON schemas, and the generated
fallback schemas against the upstream structure."""

from __future__ import annotations

import copy
import json
import math
from typing import Any

import jsonschema
import pytest

from ground import foxglove
from onboard.protocol import MocapFrame
from tests.conftest import REPO_ROOT
from tests.messages import At, mocap_frame

UPSTREAM_DIR = REPO_ROOT.parent / "shared" / "foxglove-schemas"
needs_upstream = pytest.mark.skipif(
    not (UPSTREAM_DIR / "SceneUpdate.json").is_file() or not (UPSTREAM_DIR / "Log.json").is_file(),
    reason=f"the upstream Foxglove schemas are absent: {UPSTREAM_DIR} (../shared/foxglove-schemas/ beside the "
    "repository) has no SceneUpdate.json and Log.json",
)

T_NS = 1_700_000_123_456_789_012


def upstream(name: str) -> dict[str, Any]:
    return json.loads((UPSTREAM_DIR / f"{name.removeprefix('foxglove.')}.json").read_text())


def validator(schema: dict[str, Any]) -> jsonschema.protocols.Validator:
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def arena_frame(valid_r2: bool = True) -> MocapFrame:
    robots = {
        "r1": At((0.25, -0.5), (0.1, 0.0)),
        "r2": At((-1.0, 1.0), (0.0, -0.3), valid=valid_r2),
        "r3": At((0.0, 0.3), None),
        "r4": At((0.4, 0.3), None),
    }
    targets = {"t1": At((0.0, 0.0), (0.05, 0.05)), "t2": At((1.0, 1.0), None)}
    return mocap_frame(7, T_NS, robots, targets, {"o1": (0.4, 0.4)})


SCENES = {
    "grouped_with_rho": (arena_frame(), {"r1": "t1", "r2": "t1", "r3": "t2"}, 0.2),
    "no_groups_no_rho": (arena_frame(valid_r2=False), None, None),
    "empty_frame": (MocapFrame(0, T_NS, ()), {}, 0.2),
}


@needs_upstream
@pytest.mark.parametrize("case", sorted(SCENES))
def test_scene_update_validates_against_upstream_schema(case):
    frame, groups, rho = SCENES[case]
    msg = foxglove.scene_update(frame, groups, rho, frame.t_ns)
    validator(upstream(foxglove.SCENE_UPDATE)).validate(json.loads(json.dumps(msg)))


@needs_upstream
@pytest.mark.parametrize("level", ["debug", "info", "warning", "error", "fatal", "WARN", 0, 5])
def test_log_message_validates_against_upstream_schema(level):
    msg = foxglove.log_message(level, "mission m-001 started", T_NS, "meca.ground", "station.py", 12)
    validator(upstream(foxglove.LOG)).validate(json.loads(json.dumps(msg)))


@needs_upstream
def test_upstream_validator_rejects_an_entity_missing_a_required_field():
    # The validation above could not pass by accident: a scene without one required array fails.
    msg = foxglove.scene_update(arena_frame(), {}, 0.2, T_NS)
    del msg["entities"][0]["models"]
    with pytest.raises(jsonschema.ValidationError, match="models"):
        validator(upstream(foxglove.SCENE_UPDATE)).validate(msg)


def structure(schema: Any) -> Any:
    """What a JSON Schema says about data (types, titles, required fields, properties, items, enum values and
    bounds), without its human-readable descriptions and comments."""
    if isinstance(schema, dict):
        return {k: structure(v) for k, v in schema.items() if k not in ("description", "$comment")}
    if isinstance(schema, list):
        return [structure(v) for v in schema]
    return schema


@needs_upstream
@pytest.mark.parametrize("name", foxglove.SCHEMA_NAMES)
def test_generated_schema_has_the_upstream_structure(name):
    assert structure(foxglove.generated_schema(name)) == structure(upstream(name))


@needs_upstream
@pytest.mark.parametrize("name", foxglove.SCHEMA_NAMES)
def test_schema_text_is_the_upstream_file_when_the_shared_folder_exists(name, monkeypatch):
    monkeypatch.setenv(foxglove.SCHEMA_ENV, str(UPSTREAM_DIR))
    assert (
        foxglove.schema_text(name) == (UPSTREAM_DIR / f"{name.removeprefix('foxglove.')}.json").read_bytes()
    )


@pytest.mark.parametrize("name", foxglove.SCHEMA_NAMES)
def test_schema_text_falls_back_to_the_generated_schema_without_the_shared_folder(
    name, monkeypatch, tmp_path
):
    monkeypatch.setenv(foxglove.SCHEMA_ENV, str(tmp_path / "nowhere"))
    assert foxglove.schema_dir() is None
    data = json.loads(foxglove.schema_text(name))
    assert data == foxglove.generated_schema(name)
    assert data["title"] == name


@pytest.mark.parametrize("case", sorted(SCENES))
def test_scene_update_validates_against_generated_schema(case):
    frame, groups, rho = SCENES[case]
    msg = foxglove.scene_update(frame, groups, rho, frame.t_ns)
    validator(foxglove.generated_schema(foxglove.SCENE_UPDATE)).validate(json.loads(json.dumps(msg)))


def entities_by_id(msg: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {e["id"]: e for e in msg["entities"]}


def rgb(entity: dict[str, Any]) -> tuple[float, float, float]:
    c = entity["cylinders"][0]["color"]
    return (c["r"], c["g"], c["b"])


def test_robots_take_the_colour_of_their_groups_target_and_ungrouped_robots_are_grey():
    msg = foxglove.scene_update(arena_frame(), {"r1": "t1", "r2": "t1", "r3": "t2"}, 0.2, T_NS)
    e = entities_by_id(msg)
    assert rgb(e["robot/r1"]) == rgb(e["robot/r2"]) == rgb(e["target/t1"])
    assert rgb(e["robot/r3"]) == rgb(e["target/t2"]) != rgb(e["target/t1"])
    assert rgb(e["robot/r4"]) not in (rgb(e["target/t1"]), rgb(e["target/t2"]))
    meta = {kv["key"]: kv["value"] for kv in e["robot/r1"]["metadata"]}
    assert meta == {"kind": "robot", "valid": "true", "group": "t1"}


def test_every_target_has_a_closed_rho_circle_centred_on_it():
    rho = 0.2
    msg = foxglove.scene_update(arena_frame(), {}, rho, T_NS)
    e = entities_by_id(msg)
    for tid, (x, y) in (("t1", (0.0, 0.0)), ("t2", (1.0, 1.0))):
        (line,) = e[f"target/{tid}"]["lines"]
        assert line["type"] == 1  # LINE_LOOP: the circle is closed
        assert (line["pose"]["position"]["x"], line["pose"]["position"]["y"]) == (x, y)
        radii = [math.hypot(p["x"], p["y"]) for p in line["points"]]
        assert len(radii) >= 32 and max(abs(r - rho) for r in radii) < 1e-12
    assert all(not ent["lines"] for ent in msg["entities"] if not ent["id"].startswith("target/"))


def test_without_rho_no_circle_is_drawn():
    msg = foxglove.scene_update(arena_frame(), {}, None, T_NS)
    assert all(not ent["lines"] for ent in msg["entities"])


def test_discs_have_the_body_position_and_radius_and_lost_bodies_are_faint():
    msg = foxglove.scene_update(
        arena_frame(valid_r2=False), {}, 0.2, T_NS, radii_m={"obstacle": 0.12, "r1": 0.07}
    )
    e = entities_by_id(msg)
    r1, r2, o1 = (e[k]["cylinders"][0] for k in ("robot/r1", "robot/r2", "obstacle/o1"))
    assert (r1["pose"]["position"]["x"], r1["pose"]["position"]["y"]) == (0.25, -0.5)
    assert r1["size"]["x"] == r1["size"]["y"] == pytest.approx(0.14)
    assert o1["size"]["x"] == pytest.approx(0.24)
    assert e["target/t1"]["cylinders"][0]["size"]["x"] == pytest.approx(
        2 * foxglove.DEFAULT_RADII_M["target"]
    )
    assert r1["color"]["a"] == 1.0 and r2["color"]["a"] < 0.5
    assert {t["text"] for ent in msg["entities"] for t in ent["texts"]} == {
        b.id for b in arena_frame().bodies
    }


def test_scene_update_replaces_the_previous_scene_and_carries_the_time_stamp():
    msg = foxglove.scene_update(arena_frame(), {}, 0.2, T_NS)
    ts = {"sec": T_NS // 10**9, "nsec": T_NS % 10**9}
    assert msg["deletions"] == [{"timestamp": ts, "type": 1, "id": ""}]
    assert all(ent["timestamp"] == ts and ent["frame_id"] == "world" for ent in msg["entities"])
    assert len(msg["entities"]) == len(arena_frame().bodies)


def test_scene_update_does_not_change_its_inputs():
    groups = {"r1": "t1"}
    before = copy.deepcopy(groups)
    foxglove.scene_update(arena_frame(), groups, 0.2, T_NS)
    assert groups == before


@pytest.mark.parametrize("level", ["verbose", 6, -1, True, None])
def test_unknown_log_levels_are_rejected(level):
    with pytest.raises(ValueError, match="log level"):
        foxglove.log_level(level)


def test_log_levels_map_to_foxglove_numbers():
    assert [foxglove.log_level(n) for n in ("debug", "info", "warning", "error", "fatal")] == [1, 2, 3, 4, 5]
    msg = foxglove.log_message("error", "lost r3", 1_500_000_001, "meca.ground")
    assert msg["timestamp"] == {"sec": 1, "nsec": 500_000_001} and msg["level"] == 4
