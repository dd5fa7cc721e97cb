"""The mission setup of a flight (`Setup`): robots, targets, obstacles, radii and the task parameters, read from
the log's metadata records (the recorder's `config_metadata`), with the mocap bodies' kinds and the paper's
values where the metadata lacks them."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ground.flightlog.flight import Flight
from onboard import spec


@dataclass(frozen=True)
class Setup:
    """What the review needs from the fleet and mission metadata (paper defaults where it is missing)."""

    robot_ids: tuple[str, ...]
    target_ids: tuple[str, ...]
    obstacle_ids: tuple[str, ...]
    radii_m: Mapping[str, float]
    obstacle_pos_m: Mapping[str, tuple[float, float]]
    rho_m: float
    d_thred_m: float
    criterion: str
    time_limit_s: float | None
    policy_period_s: float
    arena_m: tuple[tuple[float, float], tuple[float, float]] | None
    model_sha256: str


def _json_field(record: Mapping[str, str], key: str, default: Any = None) -> Any:
    value = record.get(key)
    if value is None:
        return default
    try:
        return json.loads(value)
    except ValueError:
        return value


def flight_setup(flight: Flight, warnings: list[str]) -> Setup:
    """Robots, targets, obstacles, radii and the task parameters of the flight, from its metadata records (the
    recorder's `config_metadata`), falling back to the bodies' kinds in the mocap frames and the paper's values."""
    fleet_md = flight.metadata.get("fleet", {})
    mission_md = flight.metadata.get("mission", {})
    kinds = dict(zip(flight.mocap.ids, flight.mocap.kinds, strict=True)) if flight.mocap else {}
    radii: dict[str, float] = {}
    robots_cfg = _json_field(fleet_md, "robots") or []
    robot_ids = tuple(r["id"] for r in robots_cfg if r.get("enabled", True))
    radii.update({r["id"]: float(r.get("radius_m", spec.ROBOT_RADIUS_M)) for r in robots_cfg})
    if not robot_ids:
        robot_ids = tuple(b for b, k in kinds.items() if k == "robot")
        if fleet_md == {}:
            warnings.append("no fleet metadata: robots are the mocap bodies of kind robot, radius 0.05 m")
    targets_cfg = _json_field(mission_md, "targets") or []
    obstacles_cfg = _json_field(mission_md, "obstacles") or []
    target_ids = tuple(t["id"] for t in targets_cfg)
    radii.update({t["id"]: float(t.get("radius_m", spec.TARGET_RADIUS_M)) for t in targets_cfg})
    obstacle_pos = {o["id"]: (float(o["position_m"][0]), float(o["position_m"][1])) for o in obstacles_cfg}
    radii.update({o["id"]: float(o.get("radius_m", spec.OBSTACLE_RADIUS_M)) for o in obstacles_cfg})
    if not mission_md:
        warnings.append(
            "no mission metadata: targets and obstacles are the mocap bodies of those kinds, with the paper's "
            f"radii, rho {spec.RHO_M} m and D_thred {spec.D_THRED_M} m"
        )
        target_ids = tuple(b for b, k in kinds.items() if k == "target")
    obstacle_ids = tuple(obstacle_pos) or tuple(b for b, k in kinds.items() if k == "obstacle")
    defaults = {
        "robot": spec.ROBOT_RADIUS_M,
        "target": spec.TARGET_RADIUS_M,
        "obstacle": spec.OBSTACLE_RADIUS_M,
    }
    for b, k in kinds.items():
        radii.setdefault(b, defaults.get(k, spec.ROBOT_RADIUS_M))
    arena = _json_field(mission_md, "arena")
    rate = float(_json_field(mission_md, "policy_rate_hz", 1.0 / spec.DT_S))
    limit = _json_field(mission_md, "time_limit_s")
    return Setup(
        robot_ids=robot_ids,
        target_ids=target_ids,
        obstacle_ids=obstacle_ids,
        radii_m=radii,
        obstacle_pos_m=obstacle_pos,
        rho_m=float(_json_field(mission_md, "rho_m", spec.RHO_M)),
        d_thred_m=float(_json_field(mission_md, "d_thred_m", spec.D_THRED_M)),
        criterion=str(mission_md.get("success", "paper")),
        time_limit_s=None if limit is None else float(limit),
        policy_period_s=1.0 / rate,
        arena_m=None if not arena else (tuple(arena["x_m"]), tuple(arena["y_m"])),
        model_sha256=flight.metadata.get("model", {}).get("sha256", ""),
    )
