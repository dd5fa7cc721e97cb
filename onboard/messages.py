"""Every wire message of the fleet, declared once as a msgspec Struct: the codec and the JSON Schemas follow.

Encoding: UTF-8 JSON objects, compact, keys sorted, every message with `"v": 1` (the Struct's tag); pairs such
as positions are 2-element arrays; time stamps are integer nanoseconds (`t_ns`, wall clock of the sender's
clock object). Decoding is strict and raises only `WireError` (a `ProtocolError`) whose `reason` says why and
whose message names the field by its path (`$.bodies[0].kind`), so a process can count and drop a bad
message and carry on:

    malformed   not UTF-8 JSON, wrong type (a bool is not a number), missing or unknown field, non-finite
                number (the `NaN`/`Infinity` literals are not JSON), value out of range
    oversized   payload over MAX_PAYLOAD_BYTES, or more than MAX_BODIES bodies / map entries
    version     `v` missing or not PROTOCOL_VERSION

The declarations carry the constraints (msgspec `Meta`), so one declaration gives the decoder's checks, the
JSON Schemas of the MCAP channels (`SCHEMAS`, generated) and the encoder. Checks a Struct cannot state live in
`__post_init__`, which msgspec runs on decoding and on construction: unique body ids and names, printable
strings, the plant control's cross-field rules.

Every field is required on the wire: a sender that leaves out `valid` must not have its body read as valid, so
no field has a default (the plant control's optional fields excepted, as its format always had them, a
mocap frame's `source`, a body's `yaw_rad` and a command's `frame`, which messages recorded before them lack).

Messages built in code are checked when they are encoded: `encode` runs the decoder over its own output, so
what leaves a process is exactly what a receiver accepts, and a bad value raises WireError at the sender with
its path. Code may build messages from numpy values: the encoder writes them as plain numbers.

Duplicate keys in an object are read last-wins, as msgspec reads them. Every reader in the stack (agents,
ground, plant, recorder, review) decodes with this module, so no two of them can read one payload two ways;
the mission MAC covers the canonical re-encoding of the decoded command (onboard.auth), so a duplicate key
cannot make an authenticated command mean something other than what the agent acts on.
"""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Mapping
from typing import Annotated, Any, ClassVar, Literal

import msgspec

from onboard.errors import ProtocolError
from onboard.heading import COMMAND_FRAMES  # the frames of a command's velocity
from onboard.keys import ID_PATTERN
from onboard.spec import N_ACTIONS

__all__ = [
    "AUTH_REASONS",
    "BODY_KINDS",
    "BODY_NAME_MAX_LEN",
    "COMMAND_FRAMES",
    "COMMAND_MODES",
    "CONTROL_ACTIONS",
    "DECODE_REASONS",
    "MAX_BODIES",
    "MAX_PAYLOAD_BYTES",
    "MAX_UINT",
    "MESSAGE_TYPES",
    "MISSION_KINDS",
    "MISSION_STATES",
    "PROTOCOL_VERSION",
    "ROBOT_STATES",
    "ROSTER_HEALTH",
    "SCHEMAS",
    "SUCCESS_CRITERIA",
    "TOPIC_SCHEMAS",
    "AuthError",
    "MissionCommand",
    "MissionState",
    "MocapBody",
    "MocapFrame",
    "ModelEntry",
    "ModelSwitch",
    "PlantControl",
    "PlantTruth",
    "RawBody",
    "RawMocapFrame",
    "RobotCommand",
    "RobotStatus",
    "SignedMission",
    "SignedModelSwitch",
    "WireError",
    "decode",
    "encode",
    "size_limit",
    "to_obj",
]

PROTOCOL_VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024  # a 256-body frame is about 25 KiB
MAX_BODIES = 256
MAX_PARAMS = 64
MAX_PARAM_STR_LEN = 256
MAX_UINT = 2**63 - 1  # seq, t_ns and counters fit a signed 64-bit integer in any language
MAX_REASON_LEN = 256
BODY_NAME_MAX_LEN = 64

POSITION_LIMIT_M = 1.0e4
VELOCITY_LIMIT_MPS = 1.0e2
DURATION_LIMIT = 1.0e12  # mocap age [ms] and latencies [us]

BODY_KINDS = ("robot", "target", "obstacle")
COMMAND_MODES = ("run", "hold", "stop", "estop")
ROBOT_STATES = ("IDLE", "ARMED", "RUNNING", "HOLD", "STOPPED", "ESTOP")
MISSION_KINDS = ("start", "stop", "estop", "heartbeat")
MISSION_STATES = ("IDLE", "ARMED", "RUNNING", "SUCCEEDED", "ABORTED", "TIMED_OUT")  # ground.mission
MISSION_TERMINAL_STATES = ("SUCCEEDED", "ABORTED", "TIMED_OUT")
ROSTER_HEALTH = ("alive", "stale", "lost")  # ground.roster
SUCCESS_CRITERIA = ("paper", "strict")  # sim.task.success

CONTROL_ACTIONS = ("occlude", "dropout", "latency", "noise", "reset")
CONTROL_MAX_BYTES = 4096
TRUTH_MAX_BYTES = 1 << 20
MAX_FAULT_DURATION_S = 3600.0
# The plant control's value range per action: dropout [%], latency [ms], noise [mm], reset (the seed)
CONTROL_VALUE_RANGE = {
    "dropout": (0.0, 100.0),
    "latency": (0.0, 10_000.0),
    "noise": (0.0, 1000.0),
    "reset": (0.0, 2.0**53),
}

DECODE_REASONS = ("malformed", "oversized", "version")
AUTH_REASONS = (
    "bad_mac",
    "replayed",
    "stale",
    "future",
    "wrong_fleet",
    "unsigned",
    "unknown_robot",
    "wrong_robot",
)


class WireError(ProtocolError):
    """A message was rejected; `reason` is one of DECODE_REASONS or AUTH_REASONS, for counting."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class AuthError(WireError):
    """A well-formed mission command failed authentication (forged, altered, replayed, stale, other fleet)."""


def _bad(message: str) -> WireError:
    return WireError("malformed", message)


# --- Field types --------------------------------------------------------------------------------------------
# Patterns end in \Z (Python's $ also matches before a final newline); the schemas get ECMA's $ instead.

Id = Annotated[str, msgspec.Meta(pattern=f"^{ID_PATTERN}\\Z")]
# A body id in a mocap frame: the same rule, checked by the frame (MocapFrame.__post_init__) against the ids
# it has seen already instead of by a regular expression per body (the agents' hot path: measured at about
# half of a 14-body frame's decoding time); the schema states the pattern all the same.
BodyId = Annotated[
    str, msgspec.Meta(min_length=1, max_length=64, extra_json_schema={"pattern": f"^{ID_PATTERN}$"})
]
_ID_RE = re.compile(f"{ID_PATTERN}\\Z")
UInt = Annotated[int, msgspec.Meta(ge=0, le=MAX_UINT)]
_PosF = Annotated[float, msgspec.Meta(ge=-POSITION_LIMIT_M, le=POSITION_LIMIT_M)]
_VelF = Annotated[float, msgspec.Meta(ge=-VELOCITY_LIMIT_MPS, le=VELOCITY_LIMIT_MPS)]
Position = Annotated[tuple[_PosF, _PosF], msgspec.Meta(description="position [m, world frame]")]
Velocity = Annotated[tuple[_VelF, _VelF], msgspec.Meta(description="velocity [m/s, world frame]")]
Duration = Annotated[float, msgspec.Meta(ge=0.0, le=DURATION_LIMIT)]
Yaw = Annotated[float, msgspec.Meta(ge=-math.pi, le=math.pi, description="heading about world z [rad]")]
_MISSION_ID = "[A-Za-z0-9][A-Za-z0-9_.:-]{0,127}"
MissionId = Annotated[str, msgspec.Meta(pattern=f"^{_MISSION_ID}\\Z")]
Sha256 = Annotated[str, msgspec.Meta(pattern="^(?:[0-9a-f]{64})?\\Z")]
# A mocap publisher's id: an id that may also hold "." and ":" (host names, "bridge:<host>:<pid>"), or "".
SourceId = Annotated[str, msgspec.Meta(pattern=f"^(?:{_MISSION_ID})?\\Z")]
Mac = Annotated[str, msgspec.Meta(pattern="^[0-9a-f]{64}\\Z")]
ParamValue = (
    Annotated[str, msgspec.Meta(max_length=MAX_PARAM_STR_LEN)]
    | Annotated[int, msgspec.Meta(ge=-MAX_UINT, le=MAX_UINT)]
    | Annotated[float, msgspec.Meta(ge=-1e300, le=1e300)]
)

# Struct options: immutable, no unknown fields, no GC tracking (messages hold no reference cycles).
_NESTED = dict(frozen=True, forbid_unknown_fields=True, gc=False)
_MESSAGE = dict(_NESTED, tag_field="v", tag=PROTOCOL_VERSION)

_PRINTABLE: set[str] = set()  # strings repeat in every frame: skip the check for ones already seen
_SEEN_IDS: set[str] = set()  # body ids that passed the id rule
_BODY_ID = operator.attrgetter("id")


def _printable(where: str, s: str, strip: bool = False) -> None:
    if s in _PRINTABLE:
        return
    if not s.isprintable() or (strip and s != s.strip()):
        raise _bad(f"{where}: {s!r:.40} is not printable" + (" or has surrounding spaces" if strip else ""))
    if len(_PRINTABLE) < 4096:  # bounded: a flood of new strings can't grow it without limit
        _PRINTABLE.add(s)


# --- Messages -----------------------------------------------------------------------------------------------


class _OtherVersion(msgspec.Struct, tag_field="v", tag=0):
    """Never a valid message. Decoding `cls | _OtherVersion`, a union tagged by `v`, makes msgspec read `v`
    first and require it, so a missing or foreign version is reported as such before any other field."""


class MocapBody(msgspec.Struct, omit_defaults=True, **_NESTED):
    """One tracked body. velocity_mps is null when the source has none; valid is false when the tracker lost
    the body this frame (its last pose is repeated). yaw_rad: heading about world z [rad], None (left out on
    the wire) when the source gives none and in frames recorded before bodies carried it; nothing may
    require it."""

    id: BodyId
    kind: Literal[BODY_KINDS]  # type: ignore[valid-type]
    position_m: Position
    velocity_mps: Velocity | None
    valid: bool
    yaw_rad: Yaw | None = None


class MocapFrame(msgspec.Struct, omit_defaults=True, **_MESSAGE):
    """All tracked bodies of the arena at capture time t_ns [ns, wall clock]; seq counts the source's frames.

    source: the id of the process that published the frame (e.g. "bridge:<host>:<pid>"), so an agent can
    tell two publishers apart (onboard.mocap_check); "" (left out on the wire) in frames recorded before
    frames carried it."""

    SCHEMA_NAME: ClassVar[str] = "meca.MocapFrame"

    seq: UInt
    t_ns: UInt
    bodies: Annotated[tuple[MocapBody, ...], msgspec.Meta(max_length=MAX_BODIES)]
    source: SourceId = ""

    def __post_init__(self) -> None:
        bodies = self.bodies
        if len(bodies) > MAX_BODIES:
            raise WireError("oversized", f"bodies: {len(bodies)} bodies, at most {MAX_BODIES}")
        try:
            ids = set(map(_BODY_ID, bodies))
        except (TypeError, AttributeError):  # code built it of something else: encode words the error
            return
        if len(ids) != len(bodies):
            raise _bad("bodies: duplicate body id")
        if not ids <= _SEEN_IDS:
            for i, b in enumerate(bodies):
                x = b.id
                if x not in _SEEN_IDS:
                    if type(x) is not str or _ID_RE.match(x) is None:
                        raise _bad(f"$.bodies[{i}].id: {x!r:.40} is not a valid id")
                    if len(_SEEN_IDS) < 4096:  # bounded: a flood of new ids can't grow it without limit
                        _SEEN_IDS.add(x)

    def find(self, body_id: str) -> MocapBody | None:
        """The body with this id, None if the frame has none."""
        return next((b for b in self.bodies if b.id == body_id), None)

    def of_kind(self, kind: str) -> tuple[MocapBody, ...]:
        """The bodies of one kind ("robot", "target" or "obstacle"), in frame order."""
        return tuple(b for b in self.bodies if b.kind == kind)


class RobotCommand(msgspec.Struct, omit_defaults=True, **_MESSAGE):
    """An agent's command to its robot base: the policy's action and the velocity setpoint [m/s, world frame].

    mode: "run" (track velocity_mps), "hold" (zero velocity, ready to resume), "stop" (mission over), "estop".
    mac: HMAC-SHA256 (hex) under the robot's key (onboard.robot_auth), "" (left out on the wire) unsigned.
    frame: the frame of velocity_mps (onboard.heading): "world", or "body" (the robot's own, x ahead, rotated by
    its mocap heading); "world" is left out on the wire, so commands recorded before the field read as world.
    """

    SCHEMA_NAME: ClassVar[str] = "meca.RobotCommand"

    seq: UInt
    t_ns: UInt
    robot_id: Id
    action: Annotated[int, msgspec.Meta(ge=0, le=N_ACTIONS - 1)]
    velocity_mps: Annotated[Velocity, msgspec.Meta(description="velocity setpoint [m/s, in `frame`]")]
    mode: Literal[COMMAND_MODES]  # type: ignore[valid-type]
    mac: Sha256 = ""
    frame: Literal[COMMAND_FRAMES] = "world"  # type: ignore[valid-type]


class RobotStatus(msgspec.Struct, omit_defaults=True, **_MESSAGE):
    """An agent's status heartbeat. mocap_age_ms [ms]: age of the newest frame used; latency_p50_us,
    latency_p99_us [us]: inference latency percentiles; null where nothing was measured yet.
    dropped / malformed / auth_rejected count messages since start. model_sha256: the loaded model file's
    hex digest, "" when none is loaded. mac: as RobotCommand's."""

    SCHEMA_NAME: ClassVar[str] = "meca.RobotStatus"

    seq: UInt
    t_ns: UInt
    robot_id: Id
    state: Literal[ROBOT_STATES]  # type: ignore[valid-type]
    mocap_age_ms: Duration | None
    latency_p50_us: Duration | None
    latency_p99_us: Duration | None
    dropped: UInt
    malformed: UInt
    auth_rejected: UInt
    model_sha256: Sha256
    mac: Sha256 = ""


class MissionCommand(msgspec.Struct, **_MESSAGE):
    """A mission control order to a fleet (unsigned form). sender names the issuing process: seq must grow
    per sender, so senders draw it from a wall clock (onboard.auth.MissionSigner does) to keep it growing
    across restarts. params: scenario settings for "start", name -> number or printable string."""

    SCHEMA_NAME: ClassVar[str] = "meca.MissionCommand"

    seq: UInt
    t_ns: Annotated[int, msgspec.Meta(ge=0, le=MAX_UINT, description="send time [ns, wall clock]")]
    kind: Literal[MISSION_KINDS]  # type: ignore[valid-type]
    mission_id: MissionId
    fleet: Id
    sender: Id
    params: Annotated[dict[Id, ParamValue], msgspec.Meta(max_length=MAX_PARAMS)]

    def __post_init__(self) -> None:
        if isinstance(self.params, Mapping):
            for k, v in self.params.items():
                if type(v) is str:
                    _printable(f"params.{k}", v)


class SignedMission(msgspec.Struct, **_MESSAGE):
    """A mission command with its HMAC-SHA256 (hex) under the fleet key. Decoding one does NOT authenticate
    it: agents use onboard.auth.MissionVerifier."""

    SCHEMA_NAME: ClassVar[str] = "meca.SignedMission"

    # The union makes the payload's own `v` required, as at the top level (see _OtherVersion).
    command: MissionCommand | _OtherVersion = msgspec.field(name="payload")
    mac: Mac = msgspec.field()

    def __post_init__(self) -> None:
        if type(self.command) is _OtherVersion:
            raise WireError("version", f"payload: protocol version 0, expected {PROTOCOL_VERSION}")


ModelName = Annotated[str, msgspec.Meta(pattern=f"^{_MISSION_ID}\\Z")]  # e.g. meca_rg_ring
_MetaKey = Annotated[str, msgspec.Meta(min_length=1, max_length=BODY_NAME_MAX_LEN)]
_MetaValue = Annotated[str, msgspec.Meta(max_length=1024)]


class ModelEntry(msgspec.Struct, omit_defaults=True, **_MESSAGE):
    """A model manifest entry as a model server hands it out with the model's bytes: name, the file's sha256,
    its ONNX metadata, and signature: HMAC-SHA256 (hex) under the fleet key over the canonical encoding of
    the entry without it (onboard.model_auth); "" (left out on the wire) unsigned, which no agent accepts."""

    SCHEMA_NAME: ClassVar[str] = "meca.ModelEntry"

    name: ModelName
    sha256: Mac
    metadata: Annotated[dict[_MetaKey, _MetaValue], msgspec.Meta(max_length=MAX_PARAMS)]
    signature: Sha256 = ""


class ModelSwitch(msgspec.Struct, **_MESSAGE):
    """An order to run another model of the fleet (unsigned form): its manifest name and sha256; robots: the
    ids it is for, empty for every robot; seq grows per sender as a mission command's (onboard.model_fetch)."""

    SCHEMA_NAME: ClassVar[str] = "meca.ModelSwitch"

    seq: UInt
    t_ns: Annotated[int, msgspec.Meta(ge=0, le=MAX_UINT, description="send time [ns, wall clock]")]
    fleet: Id
    sender: Id
    robots: Annotated[tuple[Id, ...], msgspec.Meta(max_length=MAX_BODIES)]
    name: ModelName
    sha256: Mac


class SignedModelSwitch(msgspec.Struct, **_MESSAGE):
    """A model switch with its HMAC-SHA256 (hex) under the fleet key; decoding does NOT authenticate it."""

    SCHEMA_NAME: ClassVar[str] = "meca.SignedModelSwitch"

    switch: ModelSwitch | _OtherVersion = msgspec.field(name="payload")
    mac: Mac = msgspec.field()

    def __post_init__(self) -> None:
        if type(self.switch) is _OtherVersion:
            raise WireError("version", f"payload: protocol version 0, expected {PROTOCOL_VERSION}")


class RawBody(msgspec.Struct, omit_defaults=True, **_NESTED):
    """One rigid body as a mocap system reports it: its name in that system (printable, any script, no
    surrounding spaces), its position and its heading about world z [rad] (None, left out on the wire,
    when the system gives none)."""

    name: Annotated[str, msgspec.Meta(min_length=1, max_length=BODY_NAME_MAX_LEN)]
    position_m: Position
    yaw_rad: Yaw | None = None


class RawMocapFrame(msgspec.Struct, **_MESSAGE):
    """What a mocap system (or the sim plant) emits before the ground bridge: poses by body name.

    t_ns [ns] is the capture time; a body the system did not see this frame is absent; seq counts the
    system's frames (a gap is a dropped frame)."""

    SCHEMA_NAME: ClassVar[str] = "meca.RawMocapFrame"

    seq: UInt
    t_ns: UInt
    bodies: Annotated[tuple[RawBody, ...], msgspec.Meta(max_length=MAX_BODIES)]

    def __post_init__(self) -> None:
        bodies = self.bodies
        if len(bodies) > MAX_BODIES:
            raise WireError("oversized", f"bodies: {len(bodies)} bodies, at most {MAX_BODIES}")
        try:
            for b in bodies:
                _printable("body.name", b.name, strip=True)
            unique = len({b.name for b in bodies}) == len(bodies)
        except (TypeError, AttributeError):  # code built it of something else: encode words the error
            return
        if not unique:
            raise _bad("bodies: duplicate body name")


class MissionState(msgspec.Struct, **_MESSAGE):
    """Mission control's view of the mission, published by the ground station several times a second.

    mission_id is "" before the first mission; state: table in ground/mission.py; criterion: the success test
    that ends the mission; elapsed_s [s] since the mission started RUNNING (null before); time_limit_s [s];
    success_paper / success_strict: both criteria on the newest mocap frame (sim.task.success); groups: robot
    id -> target id of the live assignment (empty when not every robot and target is tracked); robots: robot
    id -> roster health; mocap_rate_hz [Hz] of the bridge (null before 0.2 s of frames); reason: why the
    mission is in its state (e.g. "time limit")."""

    SCHEMA_NAME: ClassVar[str] = "meca.MissionState"

    seq: UInt
    t_ns: UInt
    mission_id: Annotated[str, msgspec.Meta(pattern=f"^(?:{_MISSION_ID})?\\Z")]
    state: Literal[MISSION_STATES]  # type: ignore[valid-type]
    criterion: Literal[SUCCESS_CRITERIA]  # type: ignore[valid-type]
    time_limit_s: Duration
    elapsed_s: Duration | None
    success_paper: bool
    success_strict: bool
    groups: Annotated[dict[Id, Id], msgspec.Meta(max_length=MAX_BODIES)]
    robots: Annotated[dict[Id, Literal[ROSTER_HEALTH]], msgspec.Meta(max_length=MAX_BODIES)]  # type: ignore
    mocap_rate_hz: Duration | None
    reason: Annotated[str, msgspec.Meta(max_length=MAX_REASON_LEN)]

    def __post_init__(self) -> None:
        if self.reason and type(self.reason) is str:
            _printable("reason", self.reason)


class PlantControl(msgspec.Struct, **_MESSAGE):
    """A fault or reset order to the sim plant (sim.plant module doc: what each action does).

    body: the rigid-body name an occlusion hides; duration_s [s] of an occlusion or dropout; value: dropout
    [% of frames], latency [ms], noise [mm, standard deviation], reset (the new seed, null: the same)."""

    SCHEMA_NAME: ClassVar[str] = "meca.PlantControl"

    seq: UInt
    t_ns: UInt
    action: Literal[CONTROL_ACTIONS]  # type: ignore[valid-type]
    body: Annotated[str, msgspec.Meta(max_length=BODY_NAME_MAX_LEN)] = ""
    duration_s: Annotated[float, msgspec.Meta(ge=0.0, le=MAX_FAULT_DURATION_S)] = 0.0
    value: float | None = None

    def __post_init__(self) -> None:
        def bad(message: str) -> WireError:
            return _bad(f"plant control: {message}")

        if self.body and not self.body.isprintable():
            raise bad("body: expected a printable string")
        v, d = self.value, self.duration_s
        if v is not None:
            lo, hi = CONTROL_VALUE_RANGE.get(self.action, (-math.inf, math.inf))
            if not lo <= v <= hi:
                raise bad(f"value: expected a number in [{lo:g}, {hi:g}] for {self.action}, got {v!r:.40}")
        if self.action == "occlude" and (not self.body or d <= 0.0):
            raise bad("occlude needs a body and duration_s > 0")
        if self.action == "dropout" and d <= 0.0:
            raise bad("dropout needs duration_s > 0")
        if self.action in ("latency", "noise") and v is None:
            raise bad(f"{self.action} needs a value")
        if self.action == "reset" and v is not None and v != math.floor(v):
            raise bad("reset: value (the seed) must be an integer")


class TruthRobot(msgspec.Struct, frozen=True, gc=False):
    """A robot's true state in the plant: braking while its command is stale; cmd_age_s [s], null before
    the first command."""

    position_m: tuple[float, float]
    velocity_mps: tuple[float, float]
    braking: bool
    cmd_age_s: float | None


class TruthTarget(msgspec.Struct, frozen=True, gc=False):
    position_m: tuple[float, float]
    velocity_mps: tuple[float, float]


class PlantTruth(msgspec.Struct, frozen=True, gc=False, tag_field="v", tag=PROTOCOL_VERSION):
    """The sim plant's ground truth for tests and HIL reports (sim.plant.Plant.truth): capture time t_ns
    [ns], plant time sim_time_s [s], resets and the last seed, contact events per kind since reset
    (contacts) and per pair ("a|b"), gaps per kind now and their minimum since reset [m] (null: no pair of
    that kind). Unknown fields are allowed: a node may add its own."""

    SCHEMA_NAME: ClassVar[str] = "meca.PlantTruth"

    t_ns: UInt
    sim_time_s: float
    resets: UInt
    seed: int | None
    targets_active: bool
    robots: dict[str, TruthRobot]
    targets: dict[str, TruthTarget]
    contacts: dict[str, UInt]
    contact_pairs: dict[str, UInt]
    separation_m: dict[str, float | None]
    min_separation_m: dict[str, float | None]


Message = (
    MocapFrame
    | RobotCommand
    | RobotStatus
    | MissionCommand
    | SignedMission
    | RawMocapFrame
    | MissionState
    | PlantControl
    | PlantTruth
    | ModelEntry
    | ModelSwitch
    | SignedModelSwitch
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
        PlantControl,
        PlantTruth,
        ModelEntry,
        ModelSwitch,
        SignedModelSwitch,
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
_MAX_BYTES = {PlantControl: CONTROL_MAX_BYTES, PlantTruth: TRUTH_MAX_BYTES}


def size_limit(cls: type) -> int:
    """The largest payload [bytes] a message of type cls may have (decoders refuse more before parsing)."""
    return _MAX_BYTES.get(cls, MAX_PAYLOAD_BYTES)


# --- Codec --------------------------------------------------------------------------------------------------


def _enc_hook(obj: Any) -> Any:
    """numpy scalars and arrays (and other number-likes) from code, as plain JSON numbers and arrays."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, Mapping):
        return dict(obj)
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_ENCODER = msgspec.json.Encoder(enc_hook=_enc_hook, order="sorted")


_DECODERS: dict[type, msgspec.json.Decoder] = {
    cls: msgspec.json.Decoder(cls | _OtherVersion) for cls in MESSAGE_TYPES.values()
}
# The union makes msgspec find `v` before decoding, a scan of the whole payload where `v` comes last, as it does
# in most canonical encodings (keys sorted). A payload that ends in `,"v":1}` has `v` = 1 as a member of its
# outermost object (the final brace closes the object that holds it), so the plain decoder is enough there.
_PLAIN: dict[type, msgspec.json.Decoder] = {cls: msgspec.json.Decoder(cls) for cls in MESSAGE_TYPES.values()}
_V_LAST = b',"v":%d}' % PROTOCOL_VERSION
_LIMITS = {cls: size_limit(cls) for cls in MESSAGE_TYPES.values()}


def _wire_error(cls: type, exc: msgspec.MsgspecError) -> WireError:
    text = str(exc)
    if isinstance(exc, msgspec.ValidationError):
        if text.endswith(("- at `$.v`", "- at `$.payload.v`")) or text == "Object missing required field `v`":
            return WireError("version", f"{cls.__name__}: protocol version: {text}")
        if "of length <=" in text and ("$.bodies`" in text or text.endswith(("$.groups`", "$.robots`"))):
            return WireError("oversized", f"{cls.__name__}: {text}")
        return _bad(f"{cls.__name__}: {text}")
    return _bad(f"{cls.__name__}: not UTF-8 JSON ({text[:80]})")


def decode(cls: type, payload: bytes | bytearray | memoryview) -> Any:
    """Decode `payload` as a message of type `cls`; raises WireError (a ProtocolError) and nothing else."""
    plain = _PLAIN.get(cls)
    if plain is None:
        raise _bad(f"not a wire message type: {cls!r:.60}")
    if type(payload) is not bytes:  # zenoh and mcap hand over bytes; others are copied once
        if not isinstance(payload, (bytearray, memoryview)):
            raise _bad(f"{cls.__name__}: payload must be bytes, got {type(payload).__name__}")
        payload = bytes(payload)
    if len(payload) > _LIMITS[cls]:
        raise WireError("oversized", f"{cls.__name__}: {len(payload)} bytes > {_LIMITS[cls]}")
    try:
        msg = plain.decode(payload) if payload.endswith(_V_LAST) else _DECODERS[cls].decode(payload)
    except msgspec.MsgspecError as exc:
        raise _wire_error(cls, exc) from None
    except ProtocolError:
        raise
    except (TypeError, ValueError, RecursionError, OverflowError) as exc:  # defence in depth
        raise _bad(f"{cls.__name__}: {type(exc).__name__}: {str(exc)[:80]}") from None
    if type(msg) is not cls:
        raise WireError("version", f"{cls.__name__}: protocol version 0, expected {PROTOCOL_VERSION}")
    return msg


def encode(msg: Message) -> bytes:
    """Canonical JSON bytes of a message (compact, keys sorted). Raises WireError when the message is not
    one its receiver would accept (checked by decoding the bytes: the error names the field's path), and
    WireError("oversized") above the size limit."""
    cls = type(msg)
    if cls not in _DECODERS:
        raise TypeError(f"not a wire message: {cls.__name__}")
    try:
        data = _ENCODER.encode(msg)
    except (TypeError, ValueError, NotImplementedError, OverflowError) as exc:
        raise _bad(f"{cls.__name__}: cannot encode: {str(exc)[:80]}") from None
    # What a receiver does: raises with the field's path. Re-encoding the decoded message makes the bytes
    # canonical also for values code gave as other types (an int for a float field is written as 1.0).
    return _ENCODER.encode(decode(cls, data))


def canonical(msg: Message) -> bytes:
    """The canonical bytes of a message without the receiver's check (what a MAC covers: onboard.auth)."""
    return _ENCODER.encode(msg)


def to_obj(msg: Message) -> dict[str, Any]:
    """The JSON object of a message (what `encode` serializes)."""
    return msgspec.json.decode(_ENCODER.encode(msg))


def decode_mocap_frame(payload: bytes) -> MocapFrame:
    return decode(MocapFrame, payload)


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


# --- JSON Schemas (draft 2020-12), generated from the declarations, for MCAP channels and tests ------------

_DRAFT = "https://json-schema.org/draft/2020-12/schema"


_OTHER_REF = {"$ref": "#/$defs/_OtherVersion"}


def _ecma(node: Any) -> Any:
    """A msgspec schema with ECMA-262 patterns (\\Z -> $), without the _OtherVersion branches."""
    if isinstance(node, dict):
        out = {k: _ecma(v) for k, v in node.items()}
        if isinstance(out.get("pattern"), str):
            out["pattern"] = out["pattern"].replace("\\Z", "$")
        if isinstance(out.get("anyOf"), list) and _OTHER_REF in out["anyOf"]:
            rest = [x for x in out.pop("anyOf") if x != _OTHER_REF]
            out.pop("discriminator", None)
            out.update(rest[0] if len(rest) == 1 else {"anyOf": rest})
        return out
    if isinstance(node, list):
        return [_ecma(v) for v in node]
    return node


def _schema_of(cls: type) -> dict[str, Any]:
    (root,), defs = msgspec.json.schema_components([cls], ref_template="#/$defs/{name}")
    name = root["$ref"].rsplit("/", 1)[1]
    body = dict(defs.pop(name))
    defs.pop("_OtherVersion", None)
    for def_name, d in defs.items():
        d["title"] = f"meca.{def_name}"
    body["title"] = cls.SCHEMA_NAME
    out = {"$schema": _DRAFT, **body}
    if defs:
        out["$defs"] = defs
    return _ecma(out)


SCHEMAS: dict[str, dict[str, Any]] = {name: _schema_of(cls) for name, cls in MESSAGE_TYPES.items()}
