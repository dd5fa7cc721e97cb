"""Wire messages for tests, every field given: those a test does not care about at neutral values.

The declarations (onboard/messages.py) have few defaults, since every field is required on the wire; tests
that need one heartbeat, one mission state or one mocap frame build it here instead of writing the neutral
fields out each time."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from onboard.protocol import MissionState, MocapBody, MocapFrame, RobotStatus

Point = tuple[float, float]
STILL: Point = (0.0, 0.0)


def robot_status(seq: int, t_ns: int, robot_id: str, state: str, **fields: Any) -> RobotStatus:
    """A status with nothing measured yet and zero counters, unless `fields` say otherwise."""
    neutral: dict[str, Any] = dict(
        mocap_age_ms=None,
        latency_p50_us=None,
        latency_p99_us=None,
        dropped=0,
        malformed=0,
        auth_rejected=0,
        model_sha256="",
    )
    return RobotStatus(seq, t_ns, robot_id, state, **{**neutral, **fields})


def mission_state(
    seq: int, t_ns: int, mission_id: str, state: str, criterion: str, time_limit_s: float, **fields: Any
) -> MissionState:
    """A mission state with no success, no assignment and no roster, unless `fields` say otherwise."""
    neutral: dict[str, Any] = dict(
        elapsed_s=None,
        success_paper=False,
        success_strict=False,
        groups={},
        robots={},
        mocap_rate_hz=None,
        reason="",
    )
    return MissionState(seq, t_ns, mission_id, state, criterion, time_limit_s, **{**neutral, **fields})


@dataclass(frozen=True)
class At:
    """One body of `mocap_frame` whose velocity or validity is not its kind's default."""

    p: Point  # position [m]
    v: Point | None = STILL  # velocity [m/s]; None: the source has none
    valid: bool = True


def _bodies(kind: str, entries: Mapping[str, Point | At] | None, default_v: Point | None) -> list[MocapBody]:
    out = []
    for body_id, entry in (entries or {}).items():
        at = entry if isinstance(entry, At) else At(entry, default_v)
        out.append(MocapBody(body_id, kind, at.p, at.v, valid=at.valid))
    return out


def mocap_frame(
    seq: int,
    t_ns: int,
    robots: Mapping[str, Point | At] | None = None,
    targets: Mapping[str, Point | At] | None = None,
    obstacles: Mapping[str, Point | At] | None = None,
    source: str = "test",
) -> MocapFrame:
    """A MocapFrame of the robots, then the targets, then the obstacles, each {id: position or At} in order,
    published by `source`.

    A body given by its position alone is valid; robots and targets then stand still (velocity (0, 0)),
    obstacles have no velocity (None)."""
    bodies = _bodies("robot", robots, STILL) + _bodies("target", targets, STILL)
    bodies += _bodies("obstacle", obstacles, None)
    return MocapFrame(seq, t_ns, tuple(bodies), source=source)
