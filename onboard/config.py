"""Load the fleet and mission YAML files into frozen configs; every error is one line naming the file and key.

Validation is table-driven: each section is a table of fields with a type and a range (the `Check` classes
of onboard.config_schema), walked by one generic function, so a key's rules live in one place. The mission's
tables are the dataclasses themselves (each field carries its check in its metadata); the fleet's robot layers
(`all` -> `robot_types.<type>` -> `robots[i]`) share one table and are merged after validation.

Relative paths in a file are relative to that file's folder, and are stored absolute.
This module and onboard.config_schema import only the standard library and PyYAML, so any process can read
the configuration.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from onboard.config_schema import (
    ABSENT,
    NAME_DESC,
    NAME_RE,
    REQUIRED,
    Bool,
    Ctx,
    FilePath,
    ListOf,
    MapOf,
    Num,
    OneOf,
    Record,
    Section,
    Str,
    Vec,
    WordOrPath,
    checked,
    context_of,
    read_yaml,
    top_mapping,
    unique,
)
from onboard.errors import ConfigError
from onboard.targets import DEFAULT_TARGETS, parse_targets

# B of the paper: the smallest group around one target (equals onboard.spec.B_MIN; a test keeps them equal).
MIN_GROUP_SIZE = 3
# The policy rate is the training step's (onboard.spec.DT_S = 0.1 s); a model cannot run at another rate.
POLICY_RATE_HZ = 10.0
KEY_MIN_BYTES = 32  # HMAC-SHA256 keys shorter than the hash add no strength (RFC 2104, section 3)
KEY_MAX_BYTES = 1024

_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


# --- Mission ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TargetConfig:
    """A moving target, tracked as a rigid body of the mocap system (or of the sim plant)."""

    id: str = checked(Str(pattern=NAME_RE, desc=NAME_DESC))
    body: str = checked(Str())  # rigid-body name in the mocap system
    radius_m: float = checked(Num(0.0, 1.0, lo_open=True), 0.05)  # paper IV-A: 0.05


@dataclass(frozen=True)
class ObstacleConfig:
    """A static obstacle: a disc in the world frame, also published in the mocap frame (kind=obstacle)."""

    id: str = checked(Str(pattern=NAME_RE, desc=NAME_DESC))
    position_m: tuple[float, float] = checked(Vec(2, Num(-100.0, 100.0)))  # centre [x, y] [m; world frame]
    radius_m: float = checked(Num(0.0, 2.0, lo_open=True), 0.08)  # paper IV-A: 0.08


_BOUNDS = Vec(2, Num(-100.0, 100.0))


@dataclass(frozen=True)
class ArenaConfig:
    """The axis-aligned box [min, max] [m; world frame] that is the robots' geofence and the targets' box."""

    x_m: tuple[float, float] = checked(_BOUNDS, (-1.5, 1.5))  # paper IV-A: targets confined to 3 x 3 m
    y_m: tuple[float, float] = checked(_BOUNDS, (-1.5, 1.5))

    def contains(self, x_m: float, y_m: float, margin_m: float = 0.0) -> bool:
        """Whether the point (x_m, y_m) lies inside the box shrunk by margin_m on every side."""
        return (
            self.x_m[0] + margin_m <= x_m <= self.x_m[1] - margin_m
            and self.y_m[0] + margin_m <= y_m <= self.y_m[1] - margin_m
        )


@dataclass(frozen=True)
class SafetyConfig:
    """Limits the onboard safety layer applies to every velocity setpoint, whatever the policy says."""

    # also capped by the type's max_speed_mps and max_accel_mps2
    speed_limit_mps: float = checked(Num(0.0, 5.0, lo_open=True), 1.0)
    accel_limit_mps2: float = checked(Num(0.0, 50.0, lo_open=True), 8.0)
    geofence_margin_m: float = checked(Num(0.0, 10.0), 0.1)  # robots are held this far inside the arena
    collision_shield: bool = checked(Bool(), True)  # slow down or stop before a contact
    shield_buffer_m: float = checked(Num(0.0, 1.0), 0.02)  # clearance the shield keeps between discs [m]
    # time the base keeps its velocity after a setpoint, on top of the frame's age (transport + motor lag)
    shield_reaction_s: float = checked(Num(0.0, 1.0), 0.06)
    # how long the shield keeps a body the tracker lost (invalid or missing) at its last pose, grown by its
    # top speed times its age; beyond it the robot holds until the body is seen again (onboard.agent)
    shield_memory_s: float = checked(Num(0.0, 10.0), 1.0)
    # how far ahead of the agent's clock a mocap frame may be dated (clock skew between the mocap host and
    # the robot) before the agent holds: implausible mocap (onboard.mocap_check)
    mocap_future_tolerance_s: float = checked(Num(0.0, 60.0), 0.5)


@dataclass(frozen=True)
class HeartbeatConfig:
    """Mission heartbeat from the ground station; an agent that hears none for timeout_s holds."""

    period_s: float = checked(Num(0.01, 10.0), 0.2)
    timeout_s: float = checked(Num(0.02, 60.0), 1.0)


@dataclass(frozen=True)
class MissionConfig:
    """One mission (mission.yaml): targets, obstacles, arena, task parameters, rates and safety limits.

    Defaults are the paper's (III-C, IV-A, IV-B) where it gives one. Derived values are properties.
    """

    source: Path  # the file it was loaded from, as given to the loader
    model: Path = checked(FilePath())  # exported ONNX policy (absolute)
    targets: tuple[TargetConfig, ...] = checked(ListOf(Record(TargetConfig), min_len=1))
    obstacles: tuple[ObstacleConfig, ...] = checked(ListOf(Record(ObstacleConfig)), ())
    arena: ArenaConfig = checked(Record(ArenaConfig), ArenaConfig())
    rho_m: float = checked(Num(0.0, 2.0, lo_open=True), 0.2)  # encirclement radius rho
    d_thred_m: float = checked(Num(0.0, 1.0, lo_open=True), 0.05)  # success tolerance D_thred
    target_max_speed_mps: float = checked(Num(0.0, 5.0), 0.4)  # targets' speed cap (0: static targets)
    # the simulated targets' escape dynamics (onboard.targets): an alias or a preset name; real targets ignore it
    target_escape: str = checked(Str(), DEFAULT_TARGETS)
    time_limit_s: float = checked(Num(0.0, 3600.0, lo_open=True), 5.0)  # T_max = 50 steps of 0.1 s
    success: str = checked(Str(choices=("paper", "strict")), "paper")  # success criterion (sim.task)
    mocap_rate_hz: float = checked(Num(50.0, 360.0), 100.0)  # mocap frames per second
    policy_rate_hz: float = checked(
        Num(POLICY_RATE_HZ, POLICY_RATE_HZ, desc=f"{POLICY_RATE_HZ:g} (the policy's training step is 0.1 s)"),
        POLICY_RATE_HZ,
    )
    safety: SafetyConfig = checked(Record(SafetyConfig), SafetyConfig())
    heartbeat: HeartbeatConfig = checked(Record(HeartbeatConfig), HeartbeatConfig())

    @property
    def policy_period_s(self) -> float:
        return 1.0 / self.policy_rate_hz

    @property
    def time_limit_steps(self) -> int:
        """The time limit in policy steps (T_max)."""
        return round(self.time_limit_s * self.policy_rate_hz)

    @property
    def target_ids(self) -> tuple[str, ...]:
        return tuple(t.id for t in self.targets)

    @property
    def obstacle_ids(self) -> tuple[str, ...]:
        return tuple(o.id for o in self.obstacles)


def _read_config(path: str | os.PathLike[str], option: str) -> Any:
    """read_yaml, with a missing file reported with the two ways to name one (e.g. outside the checkout)."""
    if not os.path.exists(path):
        raise ConfigError(
            f"{path}: file not found (pass {option} PATH, or write a lab's config folder with `meca init DIR`)"
        )
    return read_yaml(path)


def load_mission(path: str | os.PathLike[str]) -> MissionConfig:
    """Read and validate a mission file (deploy/mission.yaml); raises ConfigError naming the file and key."""
    ctx = context_of(path)
    cfg: MissionConfig = Record(MissionConfig).parse(
        top_mapping(_read_config(path, "--mission"), ctx), ctx, "", source=Path(path)
    )
    ids = unique(cfg.targets, "id", "targets", ctx)
    unique(cfg.obstacles, "id", "obstacles", ctx, taken=ids)
    unique(cfg.targets, "body", "targets", ctx)
    for axis in ("x_m", "y_m"):
        lo, hi = getattr(cfg.arena, axis)
        if not lo < hi:
            raise ctx.fail(f"arena.{axis}", f"expected [min, max] with min < max, got [{lo:g}, {hi:g}]")
    half_side_m = min(cfg.arena.x_m[1] - cfg.arena.x_m[0], cfg.arena.y_m[1] - cfg.arena.y_m[0]) / 2
    if cfg.safety.geofence_margin_m >= half_side_m:
        raise ctx.fail(
            "safety.geofence_margin_m",
            f"expected less than half the arena's smaller side ({half_side_m:g} m), "
            f"got {cfg.safety.geofence_margin_m:g}",
        )
    for i, obstacle in enumerate(cfg.obstacles):
        if not cfg.arena.contains(*obstacle.position_m):
            x, y = obstacle.position_m
            raise ctx.fail(f"obstacles[{i}].position_m", f"[{x:g}, {y:g}] is outside the arena")
    try:
        parse_targets(cfg.target_escape)
    except ValueError as exc:
        raise ctx.fail("target_escape", str(exc)) from None
    steps = cfg.time_limit_s * cfg.policy_rate_hz
    if abs(steps - round(steps)) > 1e-6:
        raise ctx.fail(
            "time_limit_s",
            f"expected a multiple of the policy period {cfg.policy_period_s:g} s, got {cfg.time_limit_s:g}",
        )
    if cfg.heartbeat.timeout_s < 2 * cfg.heartbeat.period_s:
        raise ctx.fail(
            "heartbeat.timeout_s",
            f"expected at least two periods (2 x {cfg.heartbeat.period_s:g} s) so one lost heartbeat does "
            f"not stop the fleet, got {cfg.heartbeat.timeout_s:g}",
        )
    return cfg


# --- Fleet --------------------------------------------------------------------------------------------------


# Baud rates a serial base link may use (each has a termios constant B<rate> on Linux).
BAUD_RATES = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)


@dataclass(frozen=True)
class BaseConfig:
    """A robot type's omnidirectional base (`base:` under robot_types; `meca base --driver serial`): 3 or 4
    omni wheels, wheel i at wheel_angles_deg[i] [deg] around the centre (from the body's x axis,
    counter-clockwise), centre_distance_m [m] from it, rolling tangentially (positive: counter-clockwise about
    the centre); wheel_radius_m [m]; max_wheel_speed_radps [rad/s] caps every wheel; port and baud of the
    serial link to the wheel controller."""

    wheel_angles_deg: tuple[float, ...] = checked(ListOf(Num(-360.0, 360.0), min_len=3), (90.0, 210.0, 330.0))
    wheel_radius_m: float = checked(Num(0.0, 0.5, lo_open=True), 0.02)
    centre_distance_m: float = checked(Num(0.0, 2.0, lo_open=True), 0.04)
    max_wheel_speed_radps: float = checked(Num(0.0, 1000.0, lo_open=True), 60.0)
    port: str = checked(Str(), "/dev/ttyUSB0")
    baud: int = checked(OneOf(BAUD_RATES), 115200)


def _check_base(cfg: BaseConfig, ctx: Ctx, where: str) -> None:
    """3 or 4 wheels whose rolling directions and offsets can make every motion (vx, vy, wz): some three
    wheels' rows (-sin a, cos a, 1) of the inverse kinematics are independent."""
    angles = [math.radians(a) for a in cfg.wheel_angles_deg]
    if len(angles) > 4:
        raise ctx.fail(f"{where}.wheel_angles_deg", f"expected 3 or 4 wheels, got {len(angles)}")
    rows = [(-math.sin(a), math.cos(a), 1.0) for a in angles]

    def det(a: tuple[float, ...], b: tuple[float, ...], c: tuple[float, ...]) -> float:
        return (
            a[0] * (b[1] * c[2] - b[2] * c[1])
            - a[1] * (b[0] * c[2] - b[2] * c[0])
            + a[2] * (b[0] * c[1] - b[1] * c[0])
        )

    if all(abs(det(*rows_3)) < 1e-6 for rows_3 in itertools.combinations(rows, 3)):
        shown = ", ".join(f"{a:g}" for a in cfg.wheel_angles_deg)
        raise ctx.fail(
            f"{where}.wheel_angles_deg",
            f"wheels at [{shown}] deg cannot make every motion (angles that coincide modulo 360 deg)",
        )


@dataclass(frozen=True)
class RobotConfig:
    """One robot after layering (all -> robot_types.<type> -> the robot's own keys)."""

    id: str  # used in key expressions meca/<fleet>/robot/<id>/...
    body: str  # rigid-body name in the mocap system (default: the id)
    type: str  # name of its entry in robot_types
    radius_m: float  # disc radius [m] (paper: 0.05)
    max_speed_mps: float  # the base's speed limit [m/s] (paper: 1.0)
    max_accel_mps2: float  # the base's acceleration limit [m/s^2]
    enabled: bool  # disabled robots stay in the file but do not fly
    zenoh: Path  # its agent's zenoh session config (default: the fleet's zenoh.robot)
    # The frame of its velocity commands (onboard.heading): "world" (the mocap system's), or "body" (its own,
    # rotated by its mocap heading: omnidirectional bases take body-frame velocity). Any layer may set it.
    command_frame: str = "world"
    base: BaseConfig = BaseConfig()  # its type's base (robot_types.<type>.base), for `meca base`


@dataclass(frozen=True)
class AuthConfig:
    """Where the fleet's HMAC-SHA256 mission key comes from: the env var when it is set, else the file."""

    key_file: Path | None = checked(FilePath(nullable=True))  # hex key file ('#' comments allowed), or null
    key_env: str = checked(Str(pattern=_ENV_NAME, desc="an environment variable name"), "MECA_FLEET_KEY")
    # The keys robot commands and statuses are signed with (onboard.robot_auth): "derived" from the fleet key
    # (keeps out whoever lacks the fleet key), or a folder of <robot id>.key files, one random key per robot.
    robot_keys: str = checked(WordOrPath(("derived",)), "derived")
    # An e-stop-only key (hex file, or the env var when set), null for none: agents obey an e-stop signed with
    # it and nothing else, so every operator console can hold it without being able to start a mission.
    estop_key_file: Path | None = checked(FilePath(nullable=True), None)
    estop_key_env: str = checked(
        Str(pattern=_ENV_NAME, desc="an environment variable name"), "MECA_ESTOP_KEY"
    )


@dataclass(frozen=True)
class ZenohRoles:
    """The zenoh session config file of each kind of process (absolute paths)."""

    ground: Path = checked(FilePath())  # mission control, mocap bridge, recorder, monitor
    robot: Path = checked(FilePath())  # onboard agents (a robot may override it)
    plant: Path = checked(FilePath())  # the simulated plant (backend: sim)


@dataclass(frozen=True)
class FleetConfig:
    """The fleet (fleet.yaml): its name, backend, key source, zenoh configs and resolved robots."""

    source: Path  # the file it was loaded from, as given to the loader
    fleet: str  # name in key expressions meca/<fleet>/...
    backend: str  # "sim" or "real"
    auth: AuthConfig
    zenoh: ZenohRoles
    robots: tuple[RobotConfig, ...]  # in file order, disabled ones included

    @property
    def enabled_robots(self) -> tuple[RobotConfig, ...]:
        return tuple(r for r in self.robots if r.enabled)

    @property
    def robot_ids(self) -> tuple[str, ...]:
        return tuple(r.id for r in self.robots)

    def robot(self, robot_id: str) -> RobotConfig:
        """The robot with this id; ConfigError (naming the file) when the fleet has none."""
        for r in self.robots:
            if r.id == robot_id:
                return r
        raise ConfigError(
            f"{self.source}: robots: no robot {robot_id!r} (the fleet has {', '.join(self.robot_ids)})"
        )


# Physical parameters that every layer may set; the most specific layer wins.
_PARAMS = {
    "radius_m": Num(0.0, 1.0, lo_open=True),
    "max_speed_mps": Num(0.0, 5.0, lo_open=True),
    "max_accel_mps2": Num(0.0, 50.0, lo_open=True),
}
_LAYER = {
    "type": Str(pattern=NAME_RE, desc=NAME_DESC),
    "enabled": Bool(),
    "zenoh": FilePath(),
    "command_frame": Str(choices=("world", "body")),  # onboard.heading.COMMAND_FRAMES (a test holds so)
    **_PARAMS,
}
_ROBOT = Section(
    {
        "id": (Str(pattern=NAME_RE, desc=NAME_DESC), REQUIRED),
        "body": (Str(), ABSENT),
        **{key: (check, ABSENT) for key, check in _LAYER.items()},
    }
)
_FLEET = Section(
    {
        "fleet": (Str(pattern=NAME_RE, desc=NAME_DESC), REQUIRED),
        "backend": (Str(choices=("sim", "real")), REQUIRED),
        "auth": (Record(AuthConfig), REQUIRED),
        "zenoh": (Record(ZenohRoles), REQUIRED),
        "all": (Section({key: (check, ABSENT) for key, check in _LAYER.items()}), {}),
        "robot_types": (
            MapOf(
                Section(
                    {
                        **{key: (check, ABSENT) for key, check in _PARAMS.items()},
                        "command_frame": (_LAYER["command_frame"], ABSENT),
                        "base": (Record(BaseConfig), ABSENT),
                    }
                )
            ),
            {},
        ),
        "robots": (ListOf(_ROBOT, min_len=1), REQUIRED),
    }
)


def _resolve_robot(i: int, own: dict[str, Any], raw: dict[str, Any], ctx: Ctx) -> RobotConfig:
    where = f"robots[{i}]"
    base = raw["all"]
    type_name = own.get("type", base.get("type"))
    if type_name is None:
        raise ctx.fail(f"{where}.type", "missing (set it here or in all.type)")
    types = raw["robot_types"]
    if type_name not in types:
        known = ", ".join(types) or "none"
        raise ctx.fail(f"{where}.type", f"unknown robot type {type_name!r} (robot_types has: {known})")
    params = {**{k: v for k, v in base.items() if k in _PARAMS}, **types[type_name]}
    params.update({k: v for k, v in own.items() if k in _PARAMS})
    for key in _PARAMS:
        if key not in params:
            raise ctx.fail(f"{where}.{key}", f"missing (set it in all, robot_types.{type_name} or the robot)")
    frame = types[type_name].get("command_frame", base.get("command_frame", "world"))
    params["command_frame"] = own.get("command_frame", frame)  # the most specific layer wins, as above
    return RobotConfig(
        id=own["id"],
        body=own.get("body", own["id"]),
        type=type_name,
        enabled=own.get("enabled", base.get("enabled", True)),
        zenoh=own.get("zenoh", base.get("zenoh", raw["zenoh"].robot)),
        **params,
    )


def load_fleet(path: str | os.PathLike[str]) -> FleetConfig:
    """Read and validate a fleet file (deploy/fleet.yaml); raises ConfigError naming the file and key."""
    ctx = context_of(path)
    raw = _FLEET.parse(top_mapping(_read_config(path, "--fleet"), ctx), ctx, "")
    for name, robot_type in raw["robot_types"].items():
        if "base" in robot_type:
            _check_base(robot_type["base"], ctx, f"robot_types.{name}.base")
    robots = tuple(_resolve_robot(i, own, raw, ctx) for i, own in enumerate(raw["robots"]))
    unique(robots, "id", "robots", ctx)
    unique(robots, "body", "robots", ctx)
    if not any(r.enabled for r in robots):
        raise ctx.fail("robots", "no robot is enabled")
    return FleetConfig(
        source=Path(path),
        fleet=raw["fleet"],
        backend=raw["backend"],
        auth=raw["auth"],
        zenoh=raw["zenoh"],
        robots=robots,
    )


# --- Fleet key ----------------------------------------------------------------------------------------------


def _parse_key(text: str, origin: str) -> bytes:
    """A key in hex on one line; lines starting with '#' are comments. Never echoes the key in errors."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    how = 'make one with: python -c "import secrets; print(secrets.token_hex(32))"'
    if len(lines) != 1:
        raise ConfigError(f"{origin}: expected one line with the key in hex, found {len(lines)} ({how})")
    try:
        key = bytes.fromhex(lines[0])
    except ValueError:
        raise ConfigError(f"{origin}: the key is not hex ({how})") from None
    if not KEY_MIN_BYTES <= len(key) <= KEY_MAX_BYTES:
        raise ConfigError(
            f"{origin}: expected a key of {KEY_MIN_BYTES} to {KEY_MAX_BYTES} bytes, got {len(key)} ({how})"
        )
    return key


def fleet_key_source(cfg: FleetConfig) -> str:
    """Where fleet_key(cfg) reads the key: 'env NAME' when that variable is set (non-empty), else 'file PATH'.

    Raises ConfigError when neither is available.
    """
    if os.environ.get(cfg.auth.key_env):
        return f"env {cfg.auth.key_env}"
    if cfg.auth.key_file is None:
        raise ConfigError(
            f"{cfg.source}: auth: no fleet key: environment variable {cfg.auth.key_env} is not set "
            "and auth.key_file is null"
        )
    return f"file {cfg.auth.key_file}"


# sha256 of the public demo key (deploy/keys/dev.key): it is recognised by its content, whatever file or
# variable holds it (a test keeps this equal to the file's key).
DEV_KEY_SHA256 = "c2088f2fefc9da8e1779787a859f48dbc05026c40653834fdf3c8a22e16d9454"


def is_dev_key(key: bytes) -> bool:
    """Whether `key` is the repository's public demo key."""
    return hashlib.sha256(key).hexdigest() == DEV_KEY_SHA256


def fleet_key(cfg: FleetConfig, allow_dev: bool = False) -> bytes:
    """The fleet's HMAC-SHA256 key: from the environment variable auth.key_env when it is set (so a lab can
    inject its key without editing files, and a forgotten demo key file is never used over it), else from
    auth.key_file. Raises ConfigError when neither yields a valid key, and when the key is the public demo key
    under `backend: real` unless allow_dev (`--dev`): anyone with the repository can sign with that key."""
    fleet_key_source(cfg)  # ConfigError when there is neither
    key, origin = _key_from(cfg, "key_env", "key_file")
    assert key is not None  # fleet_key_source found the variable or the file
    if cfg.backend == "real" and not allow_dev and is_dev_key(key):
        raise ConfigError(
            f"{origin}: the public demo key, refused under backend: real (anyone with the repository can sign "
            "with it): make the lab's own key (docs/deploy.md), or pass --dev on a network no one else shares"
        )
    return key


def _key_from(cfg: FleetConfig, env_field: str, file_field: str) -> tuple[bytes | None, str]:
    """(key, where it came from) by the auth section's variable `env_field` when it is set, else its file
    `file_field`; (None, "") when that is null. Raises ConfigError naming the variable or file."""
    env = getattr(cfg.auth, env_field)
    if os.environ.get(env):
        origin = f"environment variable {env} (auth.{env_field} of {cfg.source})"
        return _parse_key(os.environ[env], origin), origin
    path = getattr(cfg.auth, file_field)
    if path is None:
        return None, ""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        why = getattr(exc, "strerror", None) or "not a UTF-8 text file"
        raise ConfigError(f"{cfg.source}: auth.{file_field}: cannot read {path}: {why}") from None
    origin = f"{path} (auth.{file_field} of {cfg.source})"
    key = _parse_key(text, origin)
    check_private(path, key, origin)
    return key, origin


def check_private(path: Path, key: bytes, origin: str) -> None:
    """Refuse a key file that other users may read (group or other permission bits): on a shared robot
    computer they could sign with it. The public demo key is exempt, as everyone has it anyway (and it is
    refused under backend: real unless --dev)."""
    if os.name != "posix" or is_dev_key(key):
        return
    try:
        mode = path.stat().st_mode & 0o777
    except OSError:
        return  # it was just read: a race with its removal is no permission problem
    if mode & 0o077:
        raise ConfigError(
            f"{origin}: readable by other users (mode {mode:04o}): a key must be private to its owner; "
            f"run: chmod 600 {path}"
        )


def estop_key(cfg: FleetConfig) -> bytes | None:
    """The fleet's e-stop-only key (auth.estop_key_env when set, else auth.estop_key_file), None when the
    fleet has none. Raises ConfigError when the named one is not a valid key."""
    return _key_from(cfg, "estop_key_env", "estop_key_file")[0]


# --- Fleet and mission together -----------------------------------------------------------------------------


def check_compatible(fleet: FleetConfig, mission: MissionConfig) -> None:
    """Raise ConfigError when a mission cannot be flown by a fleet: too few enabled robots for groups of at
    least B = 3 per target (paper II), or a target's mocap body that is also a robot's."""
    n, k = len(fleet.enabled_robots), len(mission.targets)
    if n < MIN_GROUP_SIZE * k:
        raise ConfigError(
            f"{mission.source}: targets: {k} targets need at least {MIN_GROUP_SIZE * k} enabled robots "
            f"(groups of >= {MIN_GROUP_SIZE}), {fleet.source} enables {n}"
        )
    bodies = {r.body: r.id for r in fleet.robots}
    for i, target in enumerate(mission.targets):
        if target.body in bodies:
            raise ConfigError(
                f"{mission.source}: targets[{i}].body: {target.body!r} is also the body of robot "
                f"{bodies[target.body]} in {fleet.source}"
            )


def to_dict(cfg: Any, path_str: Callable[[Path], str] = str) -> Any:
    """A config as plain JSON/YAML data: dataclasses as dicts, tuples as lists, paths as path_str(path)."""
    if dataclasses.is_dataclass(cfg) and not isinstance(cfg, type):
        return {f.name: to_dict(getattr(cfg, f.name), path_str) for f in dataclasses.fields(cfg)}
    if isinstance(cfg, (tuple, list)):
        return [to_dict(v, path_str) for v in cfg]
    if isinstance(cfg, Path):
        return path_str(cfg)
    return cfg
