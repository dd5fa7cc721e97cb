"""Wire messages for tests, every field given: those a test does not care about at neutral values.

The declarations (onboard/messages.py) have no defaults, since every field is required on the wire; tests that
need one heartbeat or one mission state build it here instead of writing the neutral fields out each time."""

from __future__ import annotations

from typing import Any

from onboard.protocol import MissionState, RobotStatus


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
