"""Zenoh key expressions of a MECA fleet, built here and nowhere else.

Layout, for fleet `<fleet>`:

    meca/<fleet>/mocap                  MocapFrame, all bodies, from the mocap bridge or the sim plant
    meca/<fleet>/mission                SignedMission (start/stop/estop/heartbeat) from mission control
    meca/<fleet>/robot/<id>/cmd         RobotCommand from the robot's agent to its base (real or simulated)
    meca/<fleet>/robot/<id>/status      RobotStatus heartbeat from the robot's agent
    meca/<fleet>/alive/<role>/<id>      liveliness token of one process (role: robot, ground, plant, ...)
    meca/<fleet>/plant/mocap_raw        RawMocapFrame, positions by body name, from the sim plant to the bridge
    meca/<fleet>/plant/truth            the sim plant's ground truth (JSON, sim.plant.Plant.truth), ~10 Hz
    meca/<fleet>/plant/control          fault and reset orders to the sim plant (JSON, sim.plant.PlantControl)
    meca/<fleet>/ground/mission_state   MissionState from the ground station's mission control

Fleet, robot and role ids are single key chunks: ASCII letters, digits, `_` and `-`, starting with a letter or
digit, at most 64 characters. That excludes every character zenoh gives a meaning to (`/ * $ # ?`) and keeps
ids safe in file names and MCAP channel names.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from onboard.errors import MecaError

ROOT = "meca"
ID_MAX_LEN = 64
# `\Z`, not `$`: `$` also matches before a trailing newline.
ID_PATTERN = "[A-Za-z0-9][A-Za-z0-9_-]{0,63}"  # an id: fleet, robot, body, role, node (1-64 characters)
ID_RE = re.compile(ID_PATTERN + r"\Z")

# Topic names, as returned by `parse`; `onboard.protocol.TOPIC_SCHEMAS` maps them to message schemas.
MOCAP = "mocap"
MISSION = "mission"
CMD = "cmd"
STATUS = "status"
ALIVE = "alive"
MOCAP_RAW = "mocap_raw"
MISSION_STATE = "mission_state"
PLANT_TRUTH = "truth"
PLANT_CONTROL = "control"


class KeyExprError(MecaError, ValueError):
    """A fleet, robot or role id cannot be used in a key expression, or a key is not one of ours."""


def check_id(value: object, what: str = "id") -> str:
    """Return `value` if it is a valid id chunk, else raise KeyExprError naming `what`."""
    if type(value) is not str or ID_RE.match(value) is None:
        raise KeyExprError(
            f"invalid {what} {value!r:.80}: use 1-{ID_MAX_LEN} ASCII letters, digits, '_' or '-', "
            "starting with a letter or digit"
        )
    return value


def _fleet(fleet: str) -> str:
    return f"{ROOT}/{check_id(fleet, 'fleet id')}"


def mocap(fleet: str) -> str:
    """Mocap frames of the whole arena."""
    return f"{_fleet(fleet)}/{MOCAP}"


def mission(fleet: str) -> str:
    """Signed mission commands."""
    return f"{_fleet(fleet)}/{MISSION}"


def robot_cmd(fleet: str, robot_id: str) -> str:
    """Velocity commands to one robot's base."""
    return f"{_fleet(fleet)}/robot/{check_id(robot_id, 'robot id')}/{CMD}"


def robot_status(fleet: str, robot_id: str) -> str:
    """Status heartbeats of one robot's agent."""
    return f"{_fleet(fleet)}/robot/{check_id(robot_id, 'robot id')}/{STATUS}"


def alive(fleet: str, role: str, node_id: str) -> str:
    """Liveliness token of one process."""
    return f"{_fleet(fleet)}/{ALIVE}/{check_id(role, 'role')}/{check_id(node_id, 'node id')}"


def raw_mocap(fleet: str) -> str:
    """Raw mocap output of the sim plant (positions by body name), which the ground bridge turns into frames."""
    return f"{_fleet(fleet)}/plant/{MOCAP_RAW}"


def plant_truth(fleet: str) -> str:
    """Ground truth of the sim plant (positions, velocities, contacts, minimum separations)."""
    return f"{_fleet(fleet)}/plant/{PLANT_TRUTH}"


def plant_control(fleet: str) -> str:
    """Fault injection and reset orders to the sim plant (occlusion, dropout, latency, noise, reset)."""
    return f"{_fleet(fleet)}/plant/{PLANT_CONTROL}"


def mission_state(fleet: str) -> str:
    """Mission control's state, assignment and roster, from the ground station."""
    return f"{_fleet(fleet)}/ground/{MISSION_STATE}"


# --- Wildcards, for subscribers only ------------------------------------------------------------------------


def all_under(fleet: str) -> str:
    """Everything the fleet publishes (what the recorder subscribes to)."""
    return f"{_fleet(fleet)}/**"


def all_cmd(fleet: str) -> str:
    """Commands to every robot (what the sim plant subscribes to)."""
    return f"{_fleet(fleet)}/robot/*/{CMD}"


def all_status(fleet: str) -> str:
    """Status of every robot (what the fleet monitor subscribes to)."""
    return f"{_fleet(fleet)}/robot/*/{STATUS}"


def alive_all(fleet: str) -> str:
    """Liveliness tokens of every process of the fleet."""
    return f"{_fleet(fleet)}/{ALIVE}/**"


def alive_role(fleet: str, role: str) -> str:
    """Liveliness tokens of every process of one role."""
    return f"{_fleet(fleet)}/{ALIVE}/{check_id(role, 'role')}/*"


@dataclass(frozen=True)
class ParsedKey:
    """What a concrete key names: `topic` is one of mocap, mission, cmd, status, alive, mocap_raw,
    mission_state, truth, control."""

    fleet: str
    topic: str
    robot_id: str | None = None  # for cmd and status
    role: str | None = None  # for alive
    node_id: str | None = None  # for alive


def parse(key: str) -> ParsedKey:
    """Split a concrete key built by this module (e.g. a received sample's key) into its parts.

    Raises KeyExprError for anything else, including wildcards.
    """
    parts = str(key).split("/")
    try:
        if len(parts) < 3 or parts[0] != ROOT:
            raise KeyExprError(f"not a {ROOT} key: {key!r:.120}")
        fleet = check_id(parts[1], "fleet id")
        rest = parts[2:]
        if rest in ([MOCAP], [MISSION]):
            return ParsedKey(fleet, rest[0])
        if rest in (
            ["plant", MOCAP_RAW],
            ["ground", MISSION_STATE],
            ["plant", PLANT_TRUTH],
            ["plant", PLANT_CONTROL],
        ):
            return ParsedKey(fleet, rest[1])
        if len(rest) == 3 and rest[0] == "robot" and rest[2] in (CMD, STATUS):
            return ParsedKey(fleet, rest[2], robot_id=check_id(rest[1], "robot id"))
        if len(rest) == 3 and rest[0] == ALIVE:
            return ParsedKey(
                fleet, ALIVE, role=check_id(rest[1], "role"), node_id=check_id(rest[2], "node id")
            )
    except KeyExprError as exc:
        raise KeyExprError(f"unknown key {key!r:.120}: {exc}") from None
    raise KeyExprError(f"unknown key {key!r:.120}")
