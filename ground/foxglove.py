"""Foxglove well-known messages for flight logs: pure builders of foxglove.SceneUpdate, foxglove.FrameTransforms
and foxglove.Log, and their JSON Schemas.

Foxglove renders a JSON-encoded MCAP channel as a 3D scene or a log panel when the channel's schema has the
exact well-known name (`foxglove.SceneUpdate`, `foxglove.Log`) and the message fields match the upstream schemas
(github.com/foxglove/foxglove-sdk, `schemas/jsonschema/`). Those upstream files are read from the shared folder
`../shared/foxglove-schemas/` beside the repository (or MECA_FOXGLOVE_SCHEMAS) when it exists; otherwise
`generated_schema` builds the same structure here (a test checks it against the upstream files), so a recorder
never depends on that folder at run time.

Coordinates: the world frame `world` of the mocap system, x and y in metres on the floor, z up. Every robot
and target also has a frame of its own, `<kind>/<id>` (`body_frame_id`: the id of its scene entity too), at
its mocap pose: `frame_transforms` gives the transforms world -> body of one mocap frame (yaw about z from
the body's `yaw_rad`, 0 when the source gives none), with the scene's time stamp, so Foxglove draws each
body's axes where the scene draws its disc. The scene entities stay in `world` (their poses are the same
positions), so a scene reads the same with or without the transforms, as recordings made before them do.
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from onboard import spec
from onboard.protocol import MocapBody, MocapFrame

SCENE_UPDATE = "foxglove.SceneUpdate"
LOG = "foxglove.Log"
FRAME_TRANSFORMS = "foxglove.FrameTransforms"
SCHEMA_NAMES = (SCENE_UPDATE, LOG)  # the upstream files the shared folder holds
KNOWN_NAMES = (*SCHEMA_NAMES, FRAME_TRANSFORMS)  # upstream when the folder has it, else generated
SCHEMA_ENV = "MECA_FOXGLOVE_SCHEMAS"  # a folder holding SceneUpdate.json and Log.json
FRAME_ID = "world"
FRAME_KINDS = ("robot", "target")  # bodies with a frame of their own (obstacles are fixed in world)

# foxglove.LogLevel (Log.json): UNKNOWN 0, DEBUG 1, INFO 2, WARNING 3, ERROR 4, FATAL 5.
LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4, "fatal": 5}

# foxglove.SceneEntityDeletionType and foxglove.LineType.
_DELETE_ALL = 1
_LINE_LOOP = 1

# Default disc radii [m] per body kind (paper IV-A); a mission's own radii are passed as radii_m.
DEFAULT_RADII_M = {
    "robot": spec.ROBOT_RADIUS_M,
    "target": spec.TARGET_RADIUS_M,
    "obstacle": spec.OBSTACLE_RADIUS_M,
}
# Heights [m] of the drawn cylinders: only for the 3D view, the task is planar.
_HEIGHT_M = {"robot": 0.06, "target": 0.08, "obstacle": 0.15}
_CIRCLE_POINTS = 48
_CIRCLE_THICKNESS_M = 0.006
_LABEL_FONT_PX = 14.0
_INVALID_ALPHA = 0.3  # bodies the tracker lost this frame are drawn faint

# One colour per target (and its group of robots): matplotlib's tab10 without its grey.
_PALETTE = (
    (0.122, 0.467, 0.706),
    (1.000, 0.498, 0.055),
    (0.173, 0.627, 0.173),
    (0.839, 0.153, 0.157),
    (0.580, 0.404, 0.741),
    (0.549, 0.337, 0.294),
    (0.890, 0.467, 0.761),
    (0.737, 0.741, 0.133),
    (0.090, 0.745, 0.812),
)
_UNGROUPED = (0.75, 0.75, 0.75)  # robots with no group yet
_OBSTACLE = (0.30, 0.30, 0.30)
_LABEL = (1.0, 1.0, 1.0)


# --- Builders -----------------------------------------------------------------------------------------------


def timestamp(t_ns: int) -> dict[str, int]:
    """A foxglove `time` from integer nanoseconds (t_ns >= 0)."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    if sec < 0:
        raise ValueError(f"foxglove time must not be negative, got {t_ns} ns")
    return {"sec": sec, "nsec": nsec}


def log_level(level: str | int) -> int:
    """The foxglove.LogLevel number of a level name (debug, info, warning, error, fatal) or number 0..5."""
    if isinstance(level, int) and not isinstance(level, bool):
        if 0 <= level <= 5:
            return level
    elif isinstance(level, str) and level.lower() in LOG_LEVELS:
        return LOG_LEVELS[level.lower()]
    raise ValueError(f"unknown log level {level!r}: use one of debug, info, warning, error, fatal")


def log_message(
    level: str | int, message: str, t_ns: int, name: str, file: str = "", line: int = 0
) -> dict[str, Any]:
    """A foxglove.Log message: `name` is the process or component that logs (e.g. `meca.ground`)."""
    return {
        "timestamp": timestamp(t_ns),
        "level": log_level(level),
        "message": str(message),
        "name": str(name),
        "file": str(file),
        "line": int(line),
    }


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> dict[str, float]:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def _pose(x: float, y: float, z: float) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _entity(
    ts: dict[str, int], entity_id: str, metadata: dict[str, str], **primitives: list
) -> dict[str, Any]:
    entity: dict[str, Any] = {
        "timestamp": ts,
        "frame_id": FRAME_ID,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},  # until replaced: every update replaces the whole scene
        "frame_locked": False,
        "metadata": [{"key": k, "value": v} for k, v in metadata.items()],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"):
        entity[kind] = primitives.get(kind, [])
    return entity


def _disc(b: MocapBody, radius_m: float, rgb: tuple[float, float, float]) -> dict[str, Any]:
    height = _HEIGHT_M[b.kind]
    x, y = b.position_m
    return {
        "pose": _pose(x, y, height / 2),
        "size": {"x": 2 * radius_m, "y": 2 * radius_m, "z": height},
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": _color(rgb, 1.0 if b.valid else _INVALID_ALPHA),
    }


@functools.lru_cache(maxsize=8)
def _unit_circle(n: int) -> tuple[tuple[float, float], ...]:
    return tuple((math.cos(2 * math.pi * i / n), math.sin(2 * math.pi * i / n)) for i in range(n))


def _circle(x: float, y: float, radius_m: float, rgb: tuple[float, float, float]) -> dict[str, Any]:
    return {
        "type": _LINE_LOOP,
        "pose": _pose(x, y, 0.002),
        "thickness": _CIRCLE_THICKNESS_M,
        "scale_invariant": False,
        "points": [{"x": radius_m * c, "y": radius_m * s, "z": 0.0} for c, s in _unit_circle(_CIRCLE_POINTS)],
        "color": _color(rgb, 0.9),
        "colors": [],
        "indices": [],
    }


def _label(b: MocapBody) -> dict[str, Any]:
    x, y = b.position_m
    return {
        "pose": _pose(x, y, _HEIGHT_M[b.kind] + 0.05),
        "billboard": True,
        "font_size": _LABEL_FONT_PX,
        "scale_invariant": True,
        "color": _color(_LABEL),
        "text": b.id,
    }


def group_colors(target_ids: list[str] | tuple[str, ...]) -> dict[str, tuple[float, float, float]]:
    """The colour [r, g, b in 0..1] of each target and its group: palette order of the sorted target ids."""
    return {t: _PALETTE[i % len(_PALETTE)] for i, t in enumerate(sorted(target_ids))}


def scene_update(
    frame: MocapFrame,
    groups: Mapping[str, str] | None,
    rho: float | None,
    t_ns: int,
    radii_m: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    """A foxglove.SceneUpdate that replaces the whole scene with the bodies of one mocap frame.

    groups: robot id -> id of the target its group encircles (robots coloured like their target; robots
    without a group are grey); rho: encirclement radius [m], drawn as a circle around every target (none when
    None); t_ns: the scene's time stamp [ns]; radii_m: disc radius [m] per body id or per kind ("robot",
    "target", "obstacle"), else DEFAULT_RADII_M. Bodies lost by the tracker this frame are drawn faint.
    """
    ts = timestamp(t_ns)
    groups = groups or {}
    radii_m = radii_m or {}
    colors = group_colors([b.id for b in frame.bodies if b.kind == "target"])
    entities = []
    for b in frame.bodies:
        radius = float(radii_m.get(b.id, radii_m.get(b.kind, DEFAULT_RADII_M[b.kind])))
        metadata = {"kind": b.kind, "valid": "true" if b.valid else "false"}
        if b.kind == "robot":
            target = groups.get(b.id)
            rgb = colors.get(target, _UNGROUPED) if target is not None else _UNGROUPED
            if target is not None:
                metadata["group"] = target
            prims: dict[str, list] = {"cylinders": [_disc(b, radius, rgb)]}
        elif b.kind == "target":
            rgb = colors[b.id]
            prims = {"cylinders": [_disc(b, radius, rgb)]}
            if rho is not None:
                prims["lines"] = [_circle(*b.position_m, float(rho), rgb)]
                metadata["rho_m"] = f"{float(rho):g}"
        else:
            prims = {"cylinders": [_disc(b, radius, _OBSTACLE)]}
        prims["texts"] = [_label(b)]
        entities.append(_entity(ts, f"{b.kind}/{b.id}", metadata, **prims))
    # Delete everything older first, so a body that left the frame disappears (deletions apply before the
    # entities of the same message, and only to entities older than the deletion's time stamp).
    deletions = [{"timestamp": ts, "type": _DELETE_ALL, "id": ""}]
    return {"deletions": deletions, "entities": entities}


def body_frame_id(b: MocapBody) -> str:
    """The frame of a robot or target: `<kind>/<id>`, the id of its scene entity too."""
    return f"{b.kind}/{b.id}"


def frame_transforms(frame: MocapFrame, t_ns: int) -> dict[str, Any]:
    """A foxglove.FrameTransforms with one transform `world` -> `<kind>/<id>` per robot and target of the
    frame, at its position (z 0) and heading (rotation about z by yaw_rad, identity without one); t_ns: the
    time stamp [ns], the scene's for the same frame."""
    ts = timestamp(t_ns)
    transforms = []
    for b in frame.bodies:
        if b.kind not in FRAME_KINDS:
            continue
        half = 0.5 * float(b.yaw_rad) if b.yaw_rad is not None else 0.0
        x, y = b.position_m
        transforms.append(
            {
                "timestamp": ts,
                "parent_frame_id": FRAME_ID,
                "child_frame_id": body_frame_id(b),
                "translation": {"x": float(x), "y": float(y), "z": 0.0},
                "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)},
            }
        )
    return {"transforms": transforms}


# --- Schemas ------------------------------------------------------------------------------------------------


def schema_dir() -> Path | None:
    """The folder of the upstream Foxglove JSON schemas: $MECA_FOXGLOVE_SCHEMAS, else `../shared/
    foxglove-schemas/` beside the repository; None when it does not exist."""
    env = os.environ.get(SCHEMA_ENV)
    folder = Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "foxglove-schemas"
    return folder if folder.is_dir() else None


def upstream_schema_path(name: str) -> Path | None:
    """The upstream schema file of a well-known name (foxglove.SceneUpdate -> SceneUpdate.json), if present."""
    if name not in KNOWN_NAMES:
        raise KeyError(f"not a schema this module knows: {name!r}")
    folder = schema_dir()
    path = None if folder is None else folder / f"{name.removeprefix('foxglove.')}.json"
    return path if path is not None and path.is_file() else None


def schema_text(name: str) -> bytes:
    """The schema data for an MCAP schema record: the upstream file's bytes when present, else the generated
    schema as JSON."""
    path = upstream_schema_path(name)
    if path is not None:
        return path.read_bytes()
    return json.dumps(generated_schema(name), indent=1).encode()


def schema(name: str) -> dict[str, Any]:
    """The schema of a well-known name as a dict: upstream when present, else generated."""
    return json.loads(schema_text(name))


def _num(description: str = "", **extra: Any) -> dict[str, Any]:
    return {"type": "number", **({"description": description} if description else {}), **extra}


def _obj(title: str, props: dict[str, Any], required: bool = True, **extra: Any) -> dict[str, Any]:
    out: dict[str, Any] = {"title": title, **extra, "type": "object", "properties": props}
    if required:
        out["required"] = list(props)
    return out


def _arr(items: dict[str, Any], description: str = "") -> dict[str, Any]:
    return {"type": "array", "items": items, **({"description": description} if description else {})}


def _enum(title: str, names: tuple[str, ...]) -> dict[str, Any]:
    return {"title": title, "oneOf": [{"title": n, "const": i} for i, n in enumerate(names)]}


def _time(title: str = "time", signed: bool = False) -> dict[str, Any]:
    sec = {"type": "integer"} if signed else {"type": "integer", "minimum": 0}
    nsec = {"type": "integer", "minimum": 0, "maximum": 999_999_999}
    return _obj(title, {"sec": sec, "nsec": nsec}, required=False)


def _xyz(title: str, keys: str = "xyz") -> dict[str, Any]:
    return _obj(title, {k: _num() for k in keys})


def _pose_schema() -> dict[str, Any]:
    return _obj(
        "foxglove.Pose",
        {"position": _xyz("foxglove.Vector3"), "orientation": _xyz("foxglove.Quaternion", "xyzw")},
    )


def _color_schema() -> dict[str, Any]:
    return _xyz("foxglove.Color", "rgba")


def _primitives() -> dict[str, dict[str, Any]]:
    pose, color, vec3 = _pose_schema(), _color_schema(), _xyz("foxglove.Vector3")
    points = _arr(_xyz("foxglove.Point3"))
    colors = _arr(_color_schema())
    indices = _arr({"type": "integer", "minimum": 0})
    return {
        "arrows": _obj(
            "foxglove.ArrowPrimitive",
            {
                "pose": pose,
                "shaft_length": _num(),
                "shaft_diameter": _num(),
                "head_length": _num(),
                "head_diameter": _num(),
                "color": color,
            },
        ),
        "cubes": _obj("foxglove.CubePrimitive", {"pose": pose, "size": vec3, "color": color}),
        "spheres": _obj("foxglove.SpherePrimitive", {"pose": pose, "size": vec3, "color": color}),
        "cylinders": _obj(
            "foxglove.CylinderPrimitive",
            {"pose": pose, "size": vec3, "bottom_scale": _num(), "top_scale": _num(), "color": color},
        ),
        "lines": _obj(
            "foxglove.LinePrimitive",
            {
                "type": _enum("foxglove.LineType", ("LINE_STRIP", "LINE_LOOP", "LINE_LIST")),
                "pose": pose,
                "thickness": _num(),
                "scale_invariant": {"type": "boolean"},
                "points": points,
                "color": color,
                "colors": colors,
                "indices": indices,
            },
        ),
        "triangles": _obj(
            "foxglove.TriangleListPrimitive",
            {"pose": pose, "points": points, "color": color, "colors": colors, "indices": indices},
        ),
        "texts": _obj(
            "foxglove.TextPrimitive",
            {
                "pose": pose,
                "billboard": {"type": "boolean"},
                "font_size": _num(),
                "scale_invariant": {"type": "boolean"},
                "color": color,
                "text": {"type": "string"},
            },
        ),
        "models": _obj(
            "foxglove.ModelPrimitive",
            {
                "pose": pose,
                "scale": vec3,
                "color": color,
                "override_color": {"type": "boolean"},
                "url": {"type": "string"},
                "media_type": {"type": "string"},
                "data": {"type": "string", "contentEncoding": "base64"},
            },
        ),
    }


def frame_transform_schema() -> dict[str, Any]:
    """foxglove.FrameTransform (one item of FrameTransforms) with the upstream structure."""
    props = {
        "timestamp": _time(),
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _xyz("foxglove.Vector3"),
        "rotation": _xyz("foxglove.Quaternion", "xyzw"),
    }
    return _obj(
        "foxglove.FrameTransform", props, description="A transform between two reference frames in 3D space"
    )


def generated_schema(name: str) -> dict[str, Any]:
    """foxglove.SceneUpdate, foxglove.FrameTransforms or foxglove.Log as a JSON Schema with the upstream
    structure (titles, types, required fields, enum values), without the upstream descriptions: used when the
    upstream files are absent."""
    comment = "Generated by meca (ground/foxglove.py) after https://github.com/foxglove/foxglove-sdk"
    if name == FRAME_TRANSFORMS:
        props = {"transforms": _arr(frame_transform_schema(), "Array of transforms")}
        return _obj(
            FRAME_TRANSFORMS,
            props,
            description="An array of FrameTransform messages",
            **{"$comment": comment},
        )
    if name == LOG:
        props = {
            "timestamp": _time(),
            "level": _enum("foxglove.LogLevel", ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")),
            "message": {"type": "string"},
            "name": {"type": "string"},
            "file": {"type": "string"},
            "line": {"type": "integer", "minimum": 0},
        }
        return _obj(LOG, props, description="A log message", **{"$comment": comment})
    if name == SCENE_UPDATE:
        entity_props: dict[str, Any] = {
            "timestamp": _time(),
            "frame_id": {"type": "string"},
            "id": {"type": "string"},
            "lifetime": _time("duration", signed=True),
            "frame_locked": {"type": "boolean"},
            "metadata": _arr(
                _obj("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})
            ),
        }
        entity_props.update({k: _arr(v) for k, v in _primitives().items()})
        deletion = _obj(
            "foxglove.SceneEntityDeletion",
            {
                "timestamp": _time(),
                "type": _enum("foxglove.SceneEntityDeletionType", ("MATCHING_ID", "ALL")),
                "id": {"type": "string"},
            },
        )
        props = {
            "deletions": _arr(deletion),
            "entities": _arr(_obj("foxglove.SceneEntity", entity_props)),
        }
        description = "An update to the entities displayed in a 3D scene"
        return _obj(SCENE_UPDATE, props, description=description, **{"$comment": comment})
    raise KeyError(f"not a schema this module knows: {name!r}")
