"""Every wire message of the fleet: dataclasses, strict JSON codec, JSON Schemas and mission authentication.

Encoding: UTF-8 JSON objects, compact, keys sorted, every message with `"v": 1`; pairs such as positions are
2-element arrays; time stamps are integer nanoseconds (`t_ns`, wall clock of the sender's clock object).
Decoding is strict and raises only `WireError` (a `ProtocolError`) whose `reason` says why, so a process can
count and drop a bad message and carry on:

    malformed   not UTF-8 JSON, wrong type (a bool is not a number), missing/unknown/duplicate field,
                non-finite number (also the `NaN`/`Infinity` literals), value out of range, nesting
    oversized   payload over MAX_PAYLOAD_BYTES, or more than MAX_BODIES bodies
    version     `v` is not PROTOCOL_VERSION
    bad_mac, replayed, stale, future, wrong_fleet   mission authentication (`AuthError`, see MissionVerifier)

Validation is hand-written (a frame of 10 bodies decodes in tens of microseconds); the JSON Schemas in SCHEMAS
describe the same messages for MCAP/Foxglove and for tests, and are never run on the hot path.

Mission commands travel in a `SignedMission` envelope, `{"mac": hex, "payload": {...}, "v": 1}`, where mac
is HMAC-SHA256 with the fleet key over MAC_DOMAIN + the canonical encoding of the payload (this module's
encoding of the decoded command, so what is authenticated is exactly what the receiver acts on).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import numbers
import re
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar

from onboard.errors import ConfigError, ProtocolError
from onboard.keys import ID_RE

PROTOCOL_VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024  # a 256-body frame is about 25 KiB
MAX_BODIES = 256
MAX_PARAMS = 64
MAX_PARAM_STR_LEN = 256
MAX_UINT = 2**63 - 1  # seq, t_ns and counters fit a signed 64-bit integer in any language
# Sanity bounds, not physics: they only reject garbage (the safety layer enforces the real speed limit).
POSITION_LIMIT_M = 1.0e4
VELOCITY_LIMIT_MPS = 1.0e2
DURATION_LIMIT = 1.0e12  # mocap age [ms] and latencies [us]
MIN_KEY_BYTES = 32  # as onboard.config.KEY_MIN_BYTES: shorter HMAC-SHA256 keys add no strength

BODY_KINDS = ("robot", "target", "obstacle")
COMMAND_MODES = ("run", "hold", "stop", "estop")
ROBOT_STATES = ("IDLE", "ARMED", "RUNNING", "HOLD", "STOPPED", "ESTOP")
MISSION_KINDS = ("start", "stop", "estop", "heartbeat")
MISSION_STATES = ("IDLE", "ARMED", "RUNNING", "SUCCEEDED", "ABORTED", "TIMED_OUT")  # ground.mission
ROSTER_HEALTH = ("alive", "stale", "lost")  # ground.roster
SUCCESS_CRITERIA = ("paper", "strict")  # sim.task.success
MAX_REASON_LEN = 256
N_ACTIONS = 5  # onboard.spec.N_ACTIONS; repeated so this module stays free of numpy

DECODE_REASONS = ("malformed", "oversized", "version")
AUTH_REASONS = ("bad_mac", "replayed", "stale", "future", "wrong_fleet")

MAC_DOMAIN = b"meca.MissionCommand.v1\n"  # domain separation: a MAC over a mission can't be reused elsewhere
_MISSION_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.:-]{0,127}\Z")
_SHA256_RE = re.compile(r"(?:[0-9a-f]{64})?\Z")
_MAC_RE = re.compile(r"[0-9a-f]{64}\Z")


class WireError(ProtocolError):
    """A message was rejected; `reason` is one of DECODE_REASONS or AUTH_REASONS, for counting."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class AuthError(WireError):
    """A well-formed mission command failed authentication (forged, altered, replayed, stale, other fleet)."""


def _bad(message: str) -> WireError:
    return WireError("malformed", message)


# --- Field checks: fast paths for the exact JSON types, numpy scalars accepted when code builds a message ---


def _uint(name: str, x: Any, hi: int = MAX_UINT) -> int:
    if type(x) is not int:
        if isinstance(x, bool) or not isinstance(x, numbers.Integral):
            raise _bad(f"{name}: expected an integer, got {type(x).__name__}")
        x = int(x)
    if x < 0 or x > hi:
        raise _bad(f"{name}: {x!r:.40} outside 0..{hi}")
    return x


def _float(name: str, x: Any, limit: float) -> float:
    t = type(x)
    if t is not float:
        if t is bool or not isinstance(x, numbers.Real):
            raise _bad(f"{name}: expected a number, got {t.__name__}")
        try:
            x = float(x)
        except OverflowError:
            raise _bad(f"{name}: {x!r:.40} is too large") from None
    if not -limit <= x <= limit:  # also false for NaN
        raise _bad(f"{name}: {x!r:.40} is not finite or outside +-{limit:g}")
    return x


def _opt_duration(name: str, x: Any) -> float | None:
    if x is None:
        return None
    x = _float(name, x, DURATION_LIMIT)
    if x < 0.0:
        raise _bad(f"{name}: {x!r} is negative")
    return x


def _pair(name: str, v: Any, limit: float) -> tuple[float, float]:
    if (type(v) is list or type(v) is tuple) and len(v) == 2:  # fast path: what the decoder sees
        x, y = v
        if type(x) is float and type(y) is float and -limit <= x <= limit and -limit <= y <= limit:
            return (x, y)
    if type(v) is not tuple and type(v) is not list:
        if hasattr(v, "shape") and hasattr(v, "tolist"):  # a numpy array from code
            v = v.tolist()
        if type(v) is not tuple and type(v) is not list:
            raise _bad(f"{name}: expected [x, y], got {type(v).__name__}")
    if len(v) != 2:
        raise _bad(f"{name}: expected 2 numbers, got {len(v)}")
    return (_float(name, v[0], limit), _float(name, v[1], limit))


_VALID_IDS: set[str] = set()  # ids repeat in every frame: skip the regex for ones already seen


def _id(name: str, x: Any) -> str:
    if type(x) is str and x in _VALID_IDS:
        return x
    if type(x) is not str or ID_RE.match(x) is None:
        raise _bad(f"{name}: {x!r:.40} is not a valid id")
    if len(_VALID_IDS) < 4096:  # bounded: a flood of new ids can't grow it without limit
        _VALID_IDS.add(x)
    return x


def _choice(name: str, x: Any, choices: tuple[str, ...]) -> str:
    if type(x) is not str or x not in choices:
        raise _bad(f"{name}: {x!r:.40} is not one of {', '.join(choices)}")
    return x


def _bool(name: str, x: Any) -> bool:
    if type(x) is not bool:
        raise _bad(f"{name}: expected true or false, got {type(x).__name__}")
    return x


def _params(name: str, p: Any) -> Mapping[str, int | float | str]:
    if not isinstance(p, Mapping):
        raise _bad(f"{name}: expected an object, got {type(p).__name__}")
    if len(p) > MAX_PARAMS:
        raise _bad(f"{name}: {len(p)} entries, at most {MAX_PARAMS}")
    out: dict[str, int | float | str] = {}
    for k, v in p.items():
        _id(f"{name} key", k)
        t = type(v)
        if t not in (str, int, float) and not isinstance(v, bool):  # numpy scalars from code
            if isinstance(v, numbers.Integral):
                v = int(v)
            elif isinstance(v, numbers.Real):
                v = float(v)
            t = type(v)
        if t is str:
            if len(v) > MAX_PARAM_STR_LEN or not v.isprintable():
                raise _bad(f"{name}.{k}: string too long or not printable")
        elif t is int:
            if not -MAX_UINT <= v <= MAX_UINT:
                raise _bad(f"{name}.{k}: {v!r:.40} outside +-{MAX_UINT}")
        elif t is float:
            if not -1e300 <= v <= 1e300:
                raise _bad(f"{name}.{k}: {v!r:.40} is not finite")
        else:
            raise _bad(f"{name}.{k}: expected a number or string, got {t.__name__}")
        out[k] = v
    return MappingProxyType(out)


_set = object.__setattr__  # how frozen dataclasses set their own fields
_new = object.__new__


# --- Messages -----------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MocapBody:
    """One tracked body. position_m [m, world frame]; velocity_mps [m/s] or None when the source has none.

    valid is False when the tracker lost the body this frame (its last pose is repeated).
    """

    id: str
    kind: str
    position_m: tuple[float, float]
    velocity_mps: tuple[float, float] | None = None
    valid: bool = True

    def __post_init__(self) -> None:
        _, _, position, velocity, _ = _body_fields(
            self.id, self.kind, self.position_m, self.velocity_mps, self.valid
        )
        _set(self, "position_m", position)
        _set(self, "velocity_mps", velocity)


def _body_fields(
    id: Any, kind: Any, position_m: Any, velocity_mps: Any, valid: Any
) -> tuple[str, str, tuple[float, float], tuple[float, float] | None, bool]:
    """The checked and normalized fields of a MocapBody (shared by its constructor and the fast decoder)."""
    return (
        _id("body.id", id),
        _choice("body.kind", kind, BODY_KINDS),
        _pair("body.position_m", position_m, POSITION_LIMIT_M),
        None if velocity_mps is None else _pair("body.velocity_mps", velocity_mps, VELOCITY_LIMIT_MPS),
        _bool("body.valid", valid),
    )


@dataclass(frozen=True, slots=True)
class MocapFrame:
    """All bodies of the arena at capture time t_ns [ns]; seq counts frames from the source."""

    SCHEMA_NAME: ClassVar[str] = "meca.MocapFrame"

    seq: int
    t_ns: int
    bodies: tuple[MocapBody, ...]

    def __post_init__(self) -> None:
        _set(self, "seq", _uint("seq", self.seq))
        _set(self, "t_ns", _uint("t_ns", self.t_ns))
        bodies = self.bodies
        if type(bodies) is not tuple:
            if not isinstance(bodies, (list, tuple)):
                raise _bad(f"bodies: expected a sequence, got {type(bodies).__name__}")
            bodies = tuple(bodies)
            _set(self, "bodies", bodies)
        if len(bodies) > MAX_BODIES:
            raise WireError("oversized", f"bodies: {len(bodies)} bodies, at most {MAX_BODIES}")
        ids = set()
        for b in bodies:
            if type(b) is not MocapBody:
                raise _bad(f"bodies: expected MocapBody, got {type(b).__name__}")
            ids.add(b.id)
        if len(ids) != len(bodies):
            raise _bad("bodies: duplicate body id")

    def find(self, body_id: str) -> MocapBody | None:
        """The body with this id, None if the frame has none."""
        return next((b for b in self.bodies if b.id == body_id), None)

    def of_kind(self, kind: str) -> tuple[MocapBody, ...]:
        """The bodies of one kind ("robot", "target" or "obstacle"), in frame order."""
        return tuple(b for b in self.bodies if b.kind == kind)


@dataclass(frozen=True, slots=True)
class RobotCommand:
    """What an agent tells its robot's base: the policy's action and the velocity setpoint [m/s, world frame].

    mode: "run" (track velocity_mps), "hold" (zero velocity, ready to resume), "stop" (mission over), "estop".
    """

    SCHEMA_NAME: ClassVar[str] = "meca.RobotCommand"

    seq: int
    t_ns: int
    robot_id: str
    action: int
    velocity_mps: tuple[float, float]
    mode: str = "run"

    def __post_init__(self) -> None:
        _set(self, "seq", _uint("seq", self.seq))
        _set(self, "t_ns", _uint("t_ns", self.t_ns))
        _id("robot_id", self.robot_id)
        _set(self, "action", _uint("action", self.action, N_ACTIONS - 1))
        _set(self, "velocity_mps", _pair("velocity_mps", self.velocity_mps, VELOCITY_LIMIT_MPS))
        _choice("mode", self.mode, COMMAND_MODES)


@dataclass(frozen=True, slots=True)
class RobotStatus:
    """An agent's heartbeat. mocap_age_ms [ms] of the newest frame used; inference latency percentiles [us];
    None where nothing was measured yet. dropped/malformed/auth_rejected count messages since start.
    model_sha256 is the loaded model file's hex digest, "" when none is loaded.
    """

    SCHEMA_NAME: ClassVar[str] = "meca.RobotStatus"

    seq: int
    t_ns: int
    robot_id: str
    state: str
    mocap_age_ms: float | None = None
    latency_p50_us: float | None = None
    latency_p99_us: float | None = None
    dropped: int = 0
    malformed: int = 0
    auth_rejected: int = 0
    model_sha256: str = ""

    def __post_init__(self) -> None:
        _set(self, "seq", _uint("seq", self.seq))
        _set(self, "t_ns", _uint("t_ns", self.t_ns))
        _id("robot_id", self.robot_id)
        _choice("state", self.state, ROBOT_STATES)
        _set(self, "mocap_age_ms", _opt_duration("mocap_age_ms", self.mocap_age_ms))
        _set(self, "latency_p50_us", _opt_duration("latency_p50_us", self.latency_p50_us))
        _set(self, "latency_p99_us", _opt_duration("latency_p99_us", self.latency_p99_us))
        _set(self, "dropped", _uint("dropped", self.dropped))
        _set(self, "malformed", _uint("malformed", self.malformed))
        _set(self, "auth_rejected", _uint("auth_rejected", self.auth_rejected))
        if type(self.model_sha256) is not str or _SHA256_RE.match(self.model_sha256) is None:
            raise _bad(f"model_sha256: {self.model_sha256!r:.80} is not 64 lowercase hex digits or empty")


@dataclass(frozen=True, slots=True)
class MissionCommand:
    """A mission control order to a fleet. sender names the issuing process: seq must grow per sender.

    Senders should draw seq from a wall clock (MissionSigner does) so it keeps growing across restarts.
    params: string -> number or string (scenario settings for "start").
    """

    SCHEMA_NAME: ClassVar[str] = "meca.MissionCommand"

    seq: int
    t_ns: int
    kind: str
    mission_id: str
    fleet: str
    sender: str = "ground"
    params: Mapping[str, int | float | str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _set(self, "seq", _uint("seq", self.seq))
        _set(self, "t_ns", _uint("t_ns", self.t_ns))
        _choice("kind", self.kind, MISSION_KINDS)
        if type(self.mission_id) is not str or _MISSION_ID_RE.match(self.mission_id) is None:
            raise _bad(f"mission_id: {self.mission_id!r:.40} is not a valid mission id")
        _id("fleet", self.fleet)
        _id("sender", self.sender)
        _set(self, "params", _params("params", self.params))


@dataclass(frozen=True, slots=True)
class SignedMission:
    """A MissionCommand with its MAC (hex). Decoding one does NOT authenticate it: use MissionVerifier."""

    SCHEMA_NAME: ClassVar[str] = "meca.SignedMission"

    command: MissionCommand
    mac: str

    def __post_init__(self) -> None:
        if type(self.command) is not MissionCommand:
            raise _bad(f"command: expected MissionCommand, got {type(self.command).__name__}")
        if type(self.mac) is not str or _MAC_RE.match(self.mac) is None:
            raise _bad("mac: expected 64 lowercase hex digits")


BODY_NAME_MAX_LEN = 64
_VALID_NAMES: set[str] = set()  # as _VALID_IDS: names repeat in every raw frame


def _body_name(name: str, x: Any) -> str:
    """A mocap system's rigid-body name: printable, 1..64 characters, no surrounding spaces (any script)."""
    if type(x) is str and x in _VALID_NAMES:
        return x
    if type(x) is not str or not 0 < len(x) <= BODY_NAME_MAX_LEN or not x.isprintable() or x != x.strip():
        raise _bad(f"{name}: {x!r:.40} is not a printable body name of 1 to {BODY_NAME_MAX_LEN} characters")
    if len(_VALID_NAMES) < 4096:
        _VALID_NAMES.add(x)
    return x


@dataclass(frozen=True, slots=True)
class RawBody:
    """One rigid body as a mocap system reports it: its name in that system and position_m [m, world frame]."""

    name: str
    position_m: tuple[float, float]

    def __post_init__(self) -> None:
        _body_name("body.name", self.name)
        _set(self, "position_m", _pair("body.position_m", self.position_m, POSITION_LIMIT_M))


@dataclass(frozen=True, slots=True)
class RawMocapFrame:
    """What a mocap system (or the sim plant) emits before the ground bridge: positions only, by body name.

    t_ns [ns] is the capture time; a body the system did not see this frame is absent; seq counts the
    system's frames (a gap is a dropped frame).
    """

    SCHEMA_NAME: ClassVar[str] = "meca.RawMocapFrame"

    seq: int
    t_ns: int
    bodies: tuple[RawBody, ...]

    def __post_init__(self) -> None:
        _set(self, "seq", _uint("seq", self.seq))
        _set(self, "t_ns", _uint("t_ns", self.t_ns))
        bodies = self.bodies
        if type(bodies) is not tuple:
            if not isinstance(bodies, (list, tuple)):
                raise _bad(f"bodies: expected a sequence, got {type(bodies).__name__}")
            bodies = tuple(bodies)
            _set(self, "bodies", bodies)
        if len(bodies) > MAX_BODIES:
            raise WireError("oversized", f"bodies: {len(bodies)} bodies, at most {MAX_BODIES}")
        names = set()
        for b in bodies:
            if type(b) is not RawBody:
                raise _bad(f"bodies: expected RawBody, got {type(b).__name__}")
            names.add(b.name)
        if len(names) != len(bodies):
            raise _bad("bodies: duplicate body name")


def _reason(name: str, x: Any) -> str:
    if type(x) is not str or len(x) > MAX_REASON_LEN or not x.isprintable():
        raise _bad(f"{name}: expected a printable string of at most {MAX_REASON_LEN} characters")
    return x


def _id_map(name: str, m: Any, values: tuple[str, ...] | None) -> Mapping[str, str]:
    """An object of id -> id (values None) or id -> one of `values`, at most MAX_BODIES entries."""
    if not isinstance(m, Mapping):
        raise _bad(f"{name}: expected an object, got {type(m).__name__}")
    if len(m) > MAX_BODIES:
        raise WireError("oversized", f"{name}: {len(m)} entries, at most {MAX_BODIES}")
    out = {}
    for k, v in m.items():
        _id(f"{name} key", k)
        out[k] = _id(f"{name}.{k}", v) if values is None else _choice(f"{name}.{k}", v, values)
    return MappingProxyType(out)


@dataclass(frozen=True, slots=True)
class MissionState:
    """Mission control's view of the mission, published by the ground station several times a second.

    mission_id is "" before the first mission. state: one of MISSION_STATES (table in ground/mission.py);
    criterion: the success criterion that ends the mission ("paper" or "strict"); elapsed_s [s] since the
    mission started RUNNING (None before); time_limit_s [s]; success_paper / success_strict: both criteria
    on the newest mocap frame (sim.task.success); groups: robot id -> target id of the live assignment (empty
    when not every robot and target is tracked); robots: robot id -> roster health; mocap_rate_hz [Hz] of
    the bridge (None before 0.2 s of frames); reason: why the mission is in its state (e.g. "time limit").
    """

    SCHEMA_NAME: ClassVar[str] = "meca.MissionState"

    seq: int
    t_ns: int
    mission_id: str
    state: str
    criterion: str
    time_limit_s: float
    elapsed_s: float | None = None
    success_paper: bool = False
    success_strict: bool = False
    groups: Mapping[str, str] = field(default_factory=dict)
    robots: Mapping[str, str] = field(default_factory=dict)
    mocap_rate_hz: float | None = None
    reason: str = ""

    def __post_init__(self) -> None:
        _set(self, "seq", _uint("seq", self.seq))
        _set(self, "t_ns", _uint("t_ns", self.t_ns))
        if type(self.mission_id) is not str or (
            self.mission_id and _MISSION_ID_RE.match(self.mission_id) is None
        ):
            raise _bad(f"mission_id: {self.mission_id!r:.40} is not a valid mission id or empty")
        _choice("state", self.state, MISSION_STATES)
        _choice("criterion", self.criterion, SUCCESS_CRITERIA)
        _set(self, "time_limit_s", _opt_duration("time_limit_s", self.time_limit_s))
        if self.time_limit_s is None:
            raise _bad("time_limit_s: expected a number, got null")
        _set(self, "elapsed_s", _opt_duration("elapsed_s", self.elapsed_s))
        _bool("success_paper", self.success_paper)
        _bool("success_strict", self.success_strict)
        _set(self, "groups", _id_map("groups", self.groups, None))
        _set(self, "robots", _id_map("robots", self.robots, ROSTER_HEALTH))
        _set(self, "mocap_rate_hz", _opt_duration("mocap_rate_hz", self.mocap_rate_hz))
        _reason("reason", self.reason)


Message = (
    MocapFrame | RobotCommand | RobotStatus | MissionCommand | SignedMission | RawMocapFrame | MissionState
)
MESSAGE_TYPES: dict[str, type] = {
    c.SCHEMA_NAME: c
    for c in (
        MocapFrame,
        RobotCommand,
        RobotStatus,
        MissionCommand,
        SignedMission,
        RawMocapFrame,
        MissionState,
    )
}
# keys.parse(key).topic -> schema name of what is published there (alive tokens carry no payload).
TOPIC_SCHEMAS = {
    "mocap": MocapFrame.SCHEMA_NAME,
    "mission": SignedMission.SCHEMA_NAME,
    "cmd": RobotCommand.SCHEMA_NAME,
    "status": RobotStatus.SCHEMA_NAME,
    "mocap_raw": RawMocapFrame.SCHEMA_NAME,
    "mission_state": MissionState.SCHEMA_NAME,
}


# --- Encoding -----------------------------------------------------------------------------------------------

# The canonical form: also the bytes a mission MAC covers.
_ENCODER = json.JSONEncoder(ensure_ascii=True, allow_nan=False, sort_keys=True, separators=(",", ":"))


def _body_obj(b: MocapBody) -> dict[str, Any]:
    return {
        "id": b.id,
        "kind": b.kind,
        "position_m": list(b.position_m),
        "velocity_mps": None if b.velocity_mps is None else list(b.velocity_mps),
        "valid": b.valid,
    }


def _mission_obj(m: MissionCommand) -> dict[str, Any]:
    return {
        "v": PROTOCOL_VERSION,
        "seq": m.seq,
        "t_ns": m.t_ns,
        "kind": m.kind,
        "mission_id": m.mission_id,
        "fleet": m.fleet,
        "sender": m.sender,
        "params": dict(m.params),
    }


def to_obj(msg: Message) -> dict[str, Any]:
    """The JSON object of a message (what `encode` serializes)."""
    t = type(msg)
    if t is MocapFrame:
        return {
            "v": PROTOCOL_VERSION,
            "seq": msg.seq,
            "t_ns": msg.t_ns,
            "bodies": [_body_obj(b) for b in msg.bodies],
        }
    if t is RobotCommand:
        return {
            "v": PROTOCOL_VERSION,
            "seq": msg.seq,
            "t_ns": msg.t_ns,
            "robot_id": msg.robot_id,
            "action": msg.action,
            "velocity_mps": list(msg.velocity_mps),
            "mode": msg.mode,
        }
    if t is RobotStatus:
        return {
            "v": PROTOCOL_VERSION,
            "seq": msg.seq,
            "t_ns": msg.t_ns,
            "robot_id": msg.robot_id,
            "state": msg.state,
            "mocap_age_ms": msg.mocap_age_ms,
            "latency_p50_us": msg.latency_p50_us,
            "latency_p99_us": msg.latency_p99_us,
            "dropped": msg.dropped,
            "malformed": msg.malformed,
            "auth_rejected": msg.auth_rejected,
            "model_sha256": msg.model_sha256,
        }
    if t is MissionCommand:
        return _mission_obj(msg)
    if t is SignedMission:
        return {"v": PROTOCOL_VERSION, "payload": _mission_obj(msg.command), "mac": msg.mac}
    if t is RawMocapFrame:
        return {
            "v": PROTOCOL_VERSION,
            "seq": msg.seq,
            "t_ns": msg.t_ns,
            "bodies": [{"name": b.name, "position_m": list(b.position_m)} for b in msg.bodies],
        }
    if t is MissionState:
        return {
            "v": PROTOCOL_VERSION,
            "seq": msg.seq,
            "t_ns": msg.t_ns,
            "mission_id": msg.mission_id,
            "state": msg.state,
            "criterion": msg.criterion,
            "time_limit_s": msg.time_limit_s,
            "elapsed_s": msg.elapsed_s,
            "success_paper": msg.success_paper,
            "success_strict": msg.success_strict,
            "groups": dict(msg.groups),
            "robots": dict(msg.robots),
            "mocap_rate_hz": msg.mocap_rate_hz,
            "reason": msg.reason,
        }
    raise TypeError(f"not a wire message: {t.__name__}")


def encode(msg: Message) -> bytes:
    """Canonical JSON bytes of a message; raises WireError("oversized") above MAX_PAYLOAD_BYTES."""
    data = _ENCODER.encode(to_obj(msg)).encode("ascii")
    if len(data) > MAX_PAYLOAD_BYTES:
        raise WireError(
            "oversized", f"{type(msg).__name__} encodes to {len(data)} bytes > {MAX_PAYLOAD_BYTES}"
        )
    return data


# --- Decoding -----------------------------------------------------------------------------------------------


def _reject_constant(name: str) -> float:
    raise _bad(f"non-finite number literal {name}")


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    d = dict(pairs)
    if len(d) != len(pairs):
        raise _bad("duplicate field in object")
    return d


_DECODER = json.JSONDecoder(parse_constant=_reject_constant, object_pairs_hook=_no_duplicates)

_FRAME_KEYS = frozenset(("v", "seq", "t_ns", "bodies"))
_BODY_KEYS = frozenset(("id", "kind", "position_m", "velocity_mps", "valid"))
_CMD_KEYS = frozenset(("v", "seq", "t_ns", "robot_id", "action", "velocity_mps", "mode"))
_STATUS_KEYS = frozenset(
    (
        "v",
        "seq",
        "t_ns",
        "robot_id",
        "state",
        "mocap_age_ms",
        "latency_p50_us",
        "latency_p99_us",
        "dropped",
        "malformed",
        "auth_rejected",
        "model_sha256",
    )
)
_MISSION_KEYS = frozenset(("v", "seq", "t_ns", "kind", "mission_id", "fleet", "sender", "params"))
_SIGNED_KEYS = frozenset(("v", "payload", "mac"))
_RAW_FRAME_KEYS = frozenset(("v", "seq", "t_ns", "bodies"))
_RAW_BODY_KEYS = frozenset(("name", "position_m"))
_STATE_KEYS = frozenset(
    (
        "v",
        "seq",
        "t_ns",
        "mission_id",
        "state",
        "criterion",
        "time_limit_s",
        "elapsed_s",
        "success_paper",
        "success_strict",
        "groups",
        "robots",
        "mocap_rate_hz",
        "reason",
    )
)


def _fields(name: str, obj: Any, keys: frozenset[str]) -> dict[str, Any]:
    if type(obj) is not dict:
        raise _bad(f"{name}: expected an object, got {type(obj).__name__}")
    if obj.keys() != keys:
        missing = sorted(keys - obj.keys())
        unknown = sorted(obj.keys() - keys)
        raise _bad(f"{name}: missing fields {missing}, unknown fields {[k[:40] for k in unknown[:5]]}")
    return obj


def _version(name: str, obj: dict[str, Any]) -> None:
    v = obj.get("v")
    if type(v) is not int or v != PROTOCOL_VERSION:
        raise WireError("version", f"{name}: protocol version {v!r:.40}, expected {PROTOCOL_VERSION}")


def _loads(name: str, payload: Any) -> dict[str, Any]:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise _bad(f"{name}: payload must be bytes, got {type(payload).__name__}")
    size = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if size > MAX_PAYLOAD_BYTES:
        raise WireError("oversized", f"{name}: {size} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        obj = _DECODER.decode(str(payload, "utf-8"))
    except RecursionError:
        raise _bad(f"{name}: nesting too deep") from None
    except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise _bad(f"{name}: not UTF-8 JSON ({str(exc)[:80]})") from None
    if type(obj) is not dict:
        raise _bad(f"{name}: expected a JSON object, got {type(obj).__name__}")
    _version(name, obj)
    return obj


def _body_from(obj: Any) -> MocapBody:
    o = _fields("body", obj, _BODY_KEYS)
    return _checked_body(o["id"], o["kind"], o["position_m"], o["velocity_mps"], o["valid"])


def _checked_body(id_: Any, kind: Any, position: Any, velocity: Any, valid: Any) -> MocapBody:
    """A MocapBody from raw field values, checked once by _body_fields."""
    id_, kind, position, velocity, valid = _body_fields(id_, kind, position, velocity, valid)
    # Bypasses __init__/__post_init__, which would run _body_fields again: bodies are the hot path.
    b = _new(MocapBody)
    _set(b, "id", id_)
    _set(b, "kind", kind)
    _set(b, "position_m", position)
    _set(b, "velocity_mps", velocity)
    _set(b, "valid", valid)
    return b


def _frame_from(obj: dict[str, Any]) -> MocapFrame:
    o = _fields("MocapFrame", obj, _FRAME_KEYS)
    bodies = o["bodies"]
    if type(bodies) is not list:
        raise _bad(f"bodies: expected an array, got {type(bodies).__name__}")
    if len(bodies) > MAX_BODIES:
        raise WireError("oversized", f"bodies: {len(bodies)} bodies, at most {MAX_BODIES}")
    return MocapFrame(o["seq"], o["t_ns"], tuple([_body_from(b) for b in bodies]))


def _command_from(obj: dict[str, Any]) -> RobotCommand:
    o = _fields("RobotCommand", obj, _CMD_KEYS)
    return RobotCommand(o["seq"], o["t_ns"], o["robot_id"], o["action"], o["velocity_mps"], o["mode"])


def _status_from(obj: dict[str, Any]) -> RobotStatus:
    o = _fields("RobotStatus", obj, _STATUS_KEYS)
    return RobotStatus(
        o["seq"],
        o["t_ns"],
        o["robot_id"],
        o["state"],
        o["mocap_age_ms"],
        o["latency_p50_us"],
        o["latency_p99_us"],
        o["dropped"],
        o["malformed"],
        o["auth_rejected"],
        o["model_sha256"],
    )


def _mission_from(obj: Any) -> MissionCommand:
    o = _fields("MissionCommand", obj, _MISSION_KEYS)
    _version("MissionCommand", o)
    return MissionCommand(
        o["seq"], o["t_ns"], o["kind"], o["mission_id"], o["fleet"], o["sender"], o["params"]
    )


def _signed_from(obj: dict[str, Any]) -> SignedMission:
    o = _fields("SignedMission", obj, _SIGNED_KEYS)
    return SignedMission(_mission_from(o["payload"]), o["mac"])


def _raw_frame_from(obj: dict[str, Any]) -> RawMocapFrame:
    o = _fields("RawMocapFrame", obj, _RAW_FRAME_KEYS)
    bodies = o["bodies"]
    if type(bodies) is not list:
        raise _bad(f"bodies: expected an array, got {type(bodies).__name__}")
    if len(bodies) > MAX_BODIES:
        raise WireError("oversized", f"bodies: {len(bodies)} bodies, at most {MAX_BODIES}")
    out = []
    for b in bodies:
        ob = _fields("body", b, _RAW_BODY_KEYS)
        out.append(RawBody(ob["name"], ob["position_m"]))
    return RawMocapFrame(o["seq"], o["t_ns"], tuple(out))


def _mission_state_from(obj: dict[str, Any]) -> MissionState:
    o = _fields("MissionState", obj, _STATE_KEYS)
    return MissionState(
        o["seq"],
        o["t_ns"],
        o["mission_id"],
        o["state"],
        o["criterion"],
        o["time_limit_s"],
        o["elapsed_s"],
        o["success_paper"],
        o["success_strict"],
        o["groups"],
        o["robots"],
        o["mocap_rate_hz"],
        o["reason"],
    )


_FROM_OBJ: dict[type, Callable[[dict[str, Any]], Any]] = {
    MocapFrame: _frame_from,
    RobotCommand: _command_from,
    RobotStatus: _status_from,
    MissionCommand: _mission_from,
    SignedMission: _signed_from,
    RawMocapFrame: _raw_frame_from,
    MissionState: _mission_state_from,
}


def decode(cls: type, payload: bytes) -> Any:
    """Decode `payload` as a message of type `cls`; raises WireError (a ProtocolError) and nothing else."""
    from_obj = _FROM_OBJ.get(cls)
    if from_obj is None:
        raise _bad(f"not a wire message type: {cls!r:.60}")
    try:
        return from_obj(_loads(cls.__name__, payload))
    except ProtocolError:
        raise
    except (
        TypeError,
        ValueError,
        KeyError,
        IndexError,
        AttributeError,
        OverflowError,
        RecursionError,
    ) as exc:
        # Defence in depth: the checks above should leave nothing that gets here.
        raise _bad(f"{cls.__name__}: {type(exc).__name__}: {str(exc)[:80]}") from None


# The mocap frame is the agents' hot path (100 Hz, every body of the arena). Frames as `encode` writes them (keys
# sorted) take a fast path: the C decoder returns every object as its list of (key, value) pairs, so a frame whose
# keys are exactly the canonical ones in canonical order has no duplicate and no missing or unknown field, with no
# Python call per object; each field is then checked by the same functions as on the general path. Any other
# frame (other key order, or anything wrong) goes the general way, which also words the error.
_PAIRS_DECODER = json.JSONDecoder(parse_constant=_reject_constant, object_pairs_hook=list)
_FRAME_ORDER = ("bodies", "seq", "t_ns", "v")
_BODY_ORDER = ("id", "kind", "position_m", "valid", "velocity_mps")


def _fast_frame(payload: Any) -> MocapFrame | None:
    """The frame, if `payload` is a canonical, valid one; None sends it the general way."""
    if type(payload) is not bytes or len(payload) > MAX_PAYLOAD_BYTES:
        return None
    top = _PAIRS_DECODER.decode(str(payload, "utf-8"))
    if type(top) is not list or len(top) != 4 or tuple(k for k, _ in top) != _FRAME_ORDER:
        return None
    (_, raw_bodies), (_, seq), (_, t_ns), (_, version) = top
    if type(version) is not int or version != PROTOCOL_VERSION:
        return None
    if type(raw_bodies) is not list or len(raw_bodies) > MAX_BODIES:
        return None
    bodies = []
    for raw in raw_bodies:
        if type(raw) is not list or len(raw) != 5:
            return None
        (k0, id_), (k1, kind), (k2, position), (k3, valid), (k4, velocity) = raw
        if (k0, k1, k2, k3, k4) != _BODY_ORDER:
            return None
        bodies.append(_checked_body(id_, kind, position, velocity, valid))
    return MocapFrame(seq, t_ns, tuple(bodies))


def decode_mocap_frame(payload: bytes) -> MocapFrame:
    try:
        frame = _fast_frame(payload)
    except (ProtocolError, TypeError, ValueError, KeyError, IndexError, AttributeError, RecursionError):
        frame = None  # the general path decides, and words the error
    return frame if frame is not None else decode(MocapFrame, payload)


def decode_robot_command(payload: bytes) -> RobotCommand:
    return decode(RobotCommand, payload)


def decode_robot_status(payload: bytes) -> RobotStatus:
    return decode(RobotStatus, payload)


def decode_mission_command(payload: bytes) -> MissionCommand:
    return decode(MissionCommand, payload)


def decode_raw_mocap_frame(payload: bytes) -> RawMocapFrame:
    return decode(RawMocapFrame, payload)


def decode_mission_state(payload: bytes) -> MissionState:
    return decode(MissionState, payload)


def decode_signed_mission(payload: bytes) -> SignedMission:
    """Decode a mission envelope WITHOUT authenticating it (logs, review); agents use MissionVerifier."""
    return decode(SignedMission, payload)


# --- Mission authentication ---------------------------------------------------------------------------------


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, (bytes, bytearray)):
        raise ConfigError(f"fleet key must be bytes, got {type(key).__name__}")
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(f"fleet key is {len(key)} bytes, need at least {MIN_KEY_BYTES}")
    return bytes(key)


def mission_mac(cmd: MissionCommand, key: bytes) -> str:
    """HMAC-SHA256 (hex) of a mission command with the fleet key, over MAC_DOMAIN + its canonical encoding."""
    data = MAC_DOMAIN + _ENCODER.encode(_mission_obj(cmd)).encode("ascii")
    return hmac.new(_check_key(key), data, hashlib.sha256).hexdigest()


def sign_mission(cmd: MissionCommand, key: bytes) -> bytes:
    """The wire bytes of `cmd` in a SignedMission envelope."""
    return encode(SignedMission(cmd, mission_mac(cmd, key)))


class MissionSigner:
    """Mission control's side: builds, numbers and signs commands.

    seq is max(last + 1, clock()) so it keeps growing across restarts of mission control (agents remember the
    last seq per sender). clock() returns wall time [ns]: pass the process's clock object's method.
    """

    def __init__(
        self, key: bytes, fleet: str, sender: str = "ground", clock: Callable[[], int] = time.time_ns
    ) -> None:
        self._key = _check_key(key)
        self.fleet = _id("fleet", fleet)
        self.sender = _id("sender", sender)
        self._clock = clock
        self._last_seq = -1
        self._lock = threading.Lock()

    def command(
        self, kind: str, mission_id: str, params: Mapping[str, int | float | str] | None = None
    ) -> MissionCommand:
        with self._lock:
            now = int(self._clock())
            self._last_seq = max(self._last_seq + 1, now)
            seq = self._last_seq
        return MissionCommand(seq, now, kind, mission_id, self.fleet, self.sender, dict(params or {}))

    def sign(
        self, kind: str, mission_id: str, params: Mapping[str, int | float | str] | None = None
    ) -> bytes:
        """Wire bytes of a new signed command."""
        return sign_mission(self.command(kind, mission_id, params), self._key)


class MissionVerifier:
    """An agent's side: decodes a SignedMission payload and accepts it only if authentic and fresh.

    Rejections raise AuthError with reason bad_mac (forged or altered), wrong_fleet (fleet given and differs),
    replayed (seq not above the last accepted seq of that sender), stale / future (t_ns more than window_ns
    [ns] before / after clock() [ns, wall time]); malformed payloads raise WireError as `decode` does.
    Only an accepted command updates the per-sender seq. Thread-safe.
    """

    def __init__(
        self,
        key: bytes,
        window_ns: int = 2_000_000_000,
        clock: Callable[[], int] = time.time_ns,
        *,
        fleet: str | None = None,
    ) -> None:
        self._key = _check_key(key)
        if window_ns <= 0:
            raise ConfigError(f"mission time window must be positive, got {window_ns} ns")
        self.window_ns = int(window_ns)
        self._clock = clock
        self.fleet = None if fleet is None else _id("fleet", fleet)
        self._last_seq: dict[str, int] = {}
        self._lock = threading.Lock()

    def last_seq(self, sender: str) -> int | None:
        """The seq of the last command accepted from `sender`, None if none yet."""
        return self._last_seq.get(sender)

    def verify(self, payload: bytes) -> MissionCommand:
        signed = decode(SignedMission, payload)
        cmd = signed.command
        if not hmac.compare_digest(mission_mac(cmd, self._key), signed.mac):
            raise AuthError(
                "bad_mac", f"mission seq {cmd.seq} from {cmd.sender}: bad MAC (forged or altered)"
            )
        if self.fleet is not None and cmd.fleet != self.fleet:
            raise AuthError("wrong_fleet", f"mission for fleet {cmd.fleet!r}, this is fleet {self.fleet!r}")
        with self._lock:
            last = self._last_seq.get(cmd.sender)
            if last is not None and cmd.seq <= last:
                raise AuthError("replayed", f"mission seq {cmd.seq} from {cmd.sender} not above {last}")
            now = int(self._clock())
            if cmd.t_ns < now - self.window_ns:
                raise AuthError("stale", f"mission t_ns {cmd.t_ns} is {(now - cmd.t_ns) / 1e9:.3f} s old")
            if cmd.t_ns > now + self.window_ns:
                raise AuthError("future", f"mission t_ns {cmd.t_ns} is {(cmd.t_ns - now) / 1e9:.3f} s ahead")
            self._last_seq[cmd.sender] = cmd.seq
        return cmd


# --- JSON Schemas (draft 2020-12), one per message, for MCAP channels and tests -----------------------------

_DRAFT = "https://json-schema.org/draft/2020-12/schema"
_UINT = {"type": "integer", "minimum": 0, "maximum": MAX_UINT}
_ID_SCHEMA = {"type": "string", "pattern": "^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$"}


def _num(limit: float) -> dict[str, Any]:
    return {"type": "number", "minimum": -limit, "maximum": limit}


def _pair_schema(limit: float, description: str) -> dict[str, Any]:
    return {
        "type": "array",
        "description": description,
        "prefixItems": [_num(limit), _num(limit)],
        "items": False,
        "minItems": 2,
    }


def _duration_schema(description: str) -> dict[str, Any]:
    return {
        "description": description,
        "anyOf": [{"type": "null"}, {"type": "number", "minimum": 0, "maximum": DURATION_LIMIT}],
    }


def _object(title: str, description: str, properties: dict[str, Any], **extra: Any) -> dict[str, Any]:
    return {
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": sorted(properties),
        "additionalProperties": False,
        **extra,
    }


_BODY_SCHEMA = _object(
    "meca.MocapBody",
    "One tracked body.",
    {
        "id": _ID_SCHEMA,
        "kind": {"enum": list(BODY_KINDS)},
        "position_m": _pair_schema(POSITION_LIMIT_M, "position [m, world frame]"),
        "velocity_mps": {
            "anyOf": [{"type": "null"}, _pair_schema(VELOCITY_LIMIT_MPS, "velocity [m/s, world frame]")]
        },
        "valid": {"type": "boolean"},
    },
)

_MISSION_PROPS = {
    "v": {"const": PROTOCOL_VERSION},
    "seq": _UINT,
    "t_ns": {**_UINT, "description": "send time [ns, wall clock]"},
    "kind": {"enum": list(MISSION_KINDS)},
    "mission_id": {"type": "string", "pattern": "^[A-Za-z0-9][A-Za-z0-9_.:-]{0,127}$"},
    "fleet": _ID_SCHEMA,
    "sender": _ID_SCHEMA,
    "params": {
        "type": "object",
        "maxProperties": MAX_PARAMS,
        "propertyNames": _ID_SCHEMA,
        "additionalProperties": {
            "anyOf": [
                {"type": "string", "maxLength": MAX_PARAM_STR_LEN},
                {"type": "integer", "minimum": -MAX_UINT, "maximum": MAX_UINT},
                {"type": "number", "minimum": -1e300, "maximum": 1e300},
            ]
        },
    },
}
_MISSION_SCHEMA = _object("meca.MissionCommand", "A mission control order (unsigned form).", _MISSION_PROPS)

SCHEMAS: dict[str, dict[str, Any]] = {
    MocapFrame.SCHEMA_NAME: {
        "$schema": _DRAFT,
        **_object(
            MocapFrame.SCHEMA_NAME,
            "All tracked bodies of the arena at one capture time.",
            {
                "v": {"const": PROTOCOL_VERSION},
                "seq": _UINT,
                "t_ns": {**_UINT, "description": "capture time [ns, wall clock]"},
                "bodies": {"type": "array", "maxItems": MAX_BODIES, "items": {"$ref": "#/$defs/MocapBody"}},
            },
            **{"$defs": {"MocapBody": _BODY_SCHEMA}},
        ),
    },
    RobotCommand.SCHEMA_NAME: {
        "$schema": _DRAFT,
        **_object(
            RobotCommand.SCHEMA_NAME,
            "An agent's command to its robot base.",
            {
                "v": {"const": PROTOCOL_VERSION},
                "seq": _UINT,
                "t_ns": _UINT,
                "robot_id": _ID_SCHEMA,
                "action": {"type": "integer", "minimum": 0, "maximum": N_ACTIONS - 1},
                "velocity_mps": _pair_schema(VELOCITY_LIMIT_MPS, "velocity setpoint [m/s, world frame]"),
                "mode": {"enum": list(COMMAND_MODES)},
            },
        ),
    },
    RobotStatus.SCHEMA_NAME: {
        "$schema": _DRAFT,
        **_object(
            RobotStatus.SCHEMA_NAME,
            "An agent's status heartbeat.",
            {
                "v": {"const": PROTOCOL_VERSION},
                "seq": _UINT,
                "t_ns": _UINT,
                "robot_id": _ID_SCHEMA,
                "state": {"enum": list(ROBOT_STATES)},
                "mocap_age_ms": _duration_schema("age of the newest mocap frame [ms]"),
                "latency_p50_us": _duration_schema("median inference latency [us]"),
                "latency_p99_us": _duration_schema("99th percentile inference latency [us]"),
                "dropped": _UINT,
                "malformed": _UINT,
                "auth_rejected": _UINT,
                "model_sha256": {"type": "string", "pattern": "^([0-9a-f]{64})?$"},
            },
        ),
    },
    MissionCommand.SCHEMA_NAME: {"$schema": _DRAFT, **_MISSION_SCHEMA},
    RawMocapFrame.SCHEMA_NAME: {
        "$schema": _DRAFT,
        **_object(
            RawMocapFrame.SCHEMA_NAME,
            "Raw mocap output before the ground bridge: positions by rigid-body name, seen bodies only.",
            {
                "v": {"const": PROTOCOL_VERSION},
                "seq": _UINT,
                "t_ns": {**_UINT, "description": "capture time [ns, wall clock]"},
                "bodies": {
                    "type": "array",
                    "maxItems": MAX_BODIES,
                    "items": _object(
                        "meca.RawBody",
                        "One rigid body as the mocap system names it.",
                        {
                            "name": {"type": "string", "minLength": 1, "maxLength": BODY_NAME_MAX_LEN},
                            "position_m": _pair_schema(POSITION_LIMIT_M, "position [m, world frame]"),
                        },
                    ),
                },
            },
        ),
    },
    MissionState.SCHEMA_NAME: {
        "$schema": _DRAFT,
        **_object(
            MissionState.SCHEMA_NAME,
            "Mission control's state, assignment, success flags and fleet roster.",
            {
                "v": {"const": PROTOCOL_VERSION},
                "seq": _UINT,
                "t_ns": {**_UINT, "description": "publish time [ns, wall clock]"},
                "mission_id": {"type": "string", "pattern": "^([A-Za-z0-9][A-Za-z0-9_.:-]{0,127})?$"},
                "state": {"enum": list(MISSION_STATES)},
                "criterion": {"enum": list(SUCCESS_CRITERIA)},
                "time_limit_s": {"type": "number", "minimum": 0, "maximum": DURATION_LIMIT},
                "elapsed_s": _duration_schema("time since the mission started running [s]"),
                "success_paper": {"type": "boolean"},
                "success_strict": {"type": "boolean"},
                "groups": {
                    "type": "object",
                    "description": "robot id -> target id of the live assignment",
                    "maxProperties": MAX_BODIES,
                    "propertyNames": _ID_SCHEMA,
                    "additionalProperties": _ID_SCHEMA,
                },
                "robots": {
                    "type": "object",
                    "description": "robot id -> roster health",
                    "maxProperties": MAX_BODIES,
                    "propertyNames": _ID_SCHEMA,
                    "additionalProperties": {"enum": list(ROSTER_HEALTH)},
                },
                "mocap_rate_hz": _duration_schema("mocap frames per second at the bridge [Hz]"),
                "reason": {"type": "string", "maxLength": MAX_REASON_LEN},
            },
        ),
    },
    SignedMission.SCHEMA_NAME: {
        "$schema": _DRAFT,
        **_object(
            SignedMission.SCHEMA_NAME,
            "A mission command with its HMAC-SHA256 (hex) under the fleet key.",
            {
                "v": {"const": PROTOCOL_VERSION},
                "payload": {"$ref": "#/$defs/MissionCommand"},
                "mac": {"type": "string", "pattern": "^[0-9a-f]{64}$"},
            },
            **{"$defs": {"MissionCommand": _MISSION_SCHEMA}},
        ),
    },
}
