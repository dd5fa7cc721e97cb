"""Load the fleet and mission YAML files into frozen configs; every error is one line naming the file and key.

Validation is table-driven: each section is a table of fields with a type and a range (the `_Check` classes
below), walked by one generic function, so a key's rules live in one place. The mission's tables are the
dataclasses themselves (each field carries its check in its metadata); the fleet's robot layers
(`all` -> `robot_types.<type>` -> `robots[i]`) share one table and are merged after validation.

Relative paths in a file are relative to that file's folder, and are stored absolute.
This module imports only the standard library and PyYAML, so any process can read the configuration.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from onboard.errors import ConfigError
from onboard.keys import ID_PATTERN
from onboard.targets import DEFAULT_TARGETS, parse_targets

FILEVERSION = 1
# B of the paper: the smallest group around one target (equals onboard.spec.B_MIN; a test keeps them equal).
MIN_GROUP_SIZE = 3
# The policy rate is the training step's (onboard.spec.DT_S = 0.1 s); a model cannot run at another rate.
POLICY_RATE_HZ = 10.0
KEY_MIN_BYTES = 32  # HMAC-SHA256 keys shorter than the hash add no strength (RFC 2104, section 3)
KEY_MAX_BYTES = 1024

# Names that appear in zenoh key expressions (meca/<fleet>/robot/<id>/...): no '/', '*', '$', '?', '#'.
NAME_RE = re.compile(ID_PATTERN)  # ids of robots, bodies and fleets (fullmatch): onboard.keys.ID_PATTERN
_NAME_DESC = "a name of 1 to 64 letters, digits, '_' or '-' that starts with a letter or digit"
_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


# --- Reading YAML -------------------------------------------------------------------------------------------


class _Loader(yaml.SafeLoader):
    """yaml.SafeLoader that also reads YAML 1.2 floats such as 1e-3 (PyYAML alone reads them as strings)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+][0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def _check_duplicates(node: yaml.Node, where: str, label: str) -> None:
    """Reject a mapping that names a key twice (yaml.safe_load would silently keep the last one)."""
    if isinstance(node, yaml.MappingNode):
        seen: set[Any] = set()
        for key_node, value_node in node.value:
            key = key_node.value if isinstance(key_node, yaml.ScalarNode) else None
            if key is not None:
                if key in seen:
                    line = key_node.start_mark.line + 1
                    raise ConfigError(f"{label}: {_join(where, key)}: duplicate key (again on line {line})")
                seen.add(key)
            _check_duplicates(value_node, _join(where, str(key)), label)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _check_duplicates(item, f"{where}[{i}]", label)


def _read_yaml(path: str | os.PathLike[str]) -> Any:
    label = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(
            f"{label}: file not found (run from the repository root or pass its path)"
        ) from None
    except UnicodeDecodeError:
        raise ConfigError(f"{label}: not a UTF-8 text file") from None
    except OSError as exc:
        raise ConfigError(f"{label}: cannot read: {exc.strerror}") from None
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_duplicates(node, "", label)
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{label}: {where}YAML error: {' '.join(str(problem).split())}") from None
    finally:
        loader.dispose()


# --- The schema walker --------------------------------------------------------------------------------------


def _join(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


@dataclass(frozen=True)
class _Ctx:
    label: str  # the file as the user named it, for messages
    base: Path  # the file's folder, absolute, for relative paths

    def fail(self, where: str, message: str) -> ConfigError:
        return ConfigError(f"{self.label}: {where}: {message}" if where else f"{self.label}: {message}")


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


class _Check:
    """The type and range of one value: `parse` returns the value to store or raises ConfigError."""

    desc = "a value"

    def parse(self, value: Any, ctx: _Ctx, where: str) -> Any:
        raise NotImplementedError

    def bad(self, value: Any, ctx: _Ctx, where: str) -> ConfigError:
        return ctx.fail(where, f"expected {self.desc}, got {_show(value)}")


class _Num(_Check):
    """A finite number in a range; an int is accepted for a float, a bool never is."""

    def __init__(
        self,
        lo: float,
        hi: float,
        *,
        lo_open: bool = False,
        hi_open: bool = False,
        integer: bool = False,
        desc: str | None = None,
    ) -> None:
        self.lo, self.hi, self.lo_open, self.hi_open, self.integer = lo, hi, lo_open, hi_open, integer
        kind = "an integer" if integer else "a number"
        interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        self.desc = desc or f"{kind} in {interval}"

    def parse(self, value: Any, ctx: _Ctx, where: str) -> Any:
        allowed = (int,) if self.integer else (int, float)
        if isinstance(value, bool) or not isinstance(value, allowed) or not math.isfinite(value):
            raise self.bad(value, ctx, where)
        if value < self.lo or value > self.hi or (self.lo_open and value == self.lo):
            raise self.bad(value, ctx, where)
        if self.hi_open and value == self.hi:
            raise self.bad(value, ctx, where)
        return int(value) if self.integer else float(value)


class _Bool(_Check):
    desc = "true or false"

    def parse(self, value: Any, ctx: _Ctx, where: str) -> Any:
        if not isinstance(value, bool):
            raise self.bad(value, ctx, where)
        return value


class _Str(_Check):
    """A non-empty string, optionally one of a few choices or matching a pattern."""

    def __init__(
        self, *, choices: tuple[str, ...] = (), pattern: re.Pattern[str] | None = None, desc: str = ""
    ) -> None:
        self.choices, self.pattern = choices, pattern
        self.desc = desc or (
            "one of " + ", ".join(repr(c) for c in choices) if choices else "a non-empty string"
        )

    def parse(self, value: Any, ctx: _Ctx, where: str) -> Any:
        if isinstance(value, bool):  # YAML 1.1 reads yes/no/on/off/true/false unquoted as booleans
            raise ctx.fail(where, f"expected {self.desc}, got {value!r} (quote it to mean the word)")
        if not isinstance(value, str) or not value.strip():
            raise self.bad(value, ctx, where)
        if self.choices and value not in self.choices:
            raise self.bad(value, ctx, where)
        if self.pattern is not None and not self.pattern.fullmatch(value):
            raise self.bad(value, ctx, where)
        return value


class _Path(_Check):
    """A file path, relative to the config file's folder (`~` is expanded); stored absolute."""

    def __init__(self, *, nullable: bool = False) -> None:
        self.nullable = nullable
        self.desc = "a file path or null" if nullable else "a file path"

    def parse(self, value: Any, ctx: _Ctx, where: str) -> Any:
        if value is None and self.nullable:
            return None
        if not isinstance(value, str) or not value.strip():
            raise self.bad(value, ctx, where)
        return Path(os.path.normpath(ctx.base / Path(value).expanduser()))


class _Vec(_Check):
    """A fixed-length list of numbers, stored as a tuple."""

    def __init__(self, n: int, item: _Num) -> None:
        self.n, self.item = n, item
        self.desc = f"a list of {n} numbers"

    def parse(self, value: Any, ctx: _Ctx, where: str) -> Any:
        if not isinstance(value, list) or len(value) != self.n:
            raise self.bad(value, ctx, where)
        return tuple(self.item.parse(v, ctx, f"{where}[{i}]") for i, v in enumerate(value))


class _List(_Check):
    """A list of items of one kind, stored as a tuple."""

    def __init__(self, item: _Check, *, min_len: int = 0) -> None:
        self.item, self.min_len = item, min_len
        self.desc = (
            f"a list of at least {min_len} entries"
            if min_len > 1
            else "a non-empty list"
            if min_len
            else "a list"
        )

    def parse(self, value: Any, ctx: _Ctx, where: str) -> Any:
        if value is None and self.min_len == 0:
            return ()
        if not isinstance(value, list) or len(value) < self.min_len:
            raise self.bad(value, ctx, where)
        return tuple(self.item.parse(v, ctx, f"{where}[{i}]") for i, v in enumerate(value))


_REQUIRED = object()  # a key that must be present
_ABSENT = object()  # an optional key that is left out of the result when absent


class _Section(_Check):
    """A mapping with a fixed table of keys {key: (check, default)}; returns a dict, defaults filled in."""

    desc = "a mapping of keys to values"

    def __init__(self, table: Mapping[str, tuple[_Check, Any]]) -> None:
        self.table = dict(table)

    def parse(self, value: Any, ctx: _Ctx, where: str) -> Any:
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise self.bad(value, ctx, where)
        for key in value:
            if key not in self.table:
                close = difflib.get_close_matches(str(key), list(self.table), n=1)
                hint = f"did you mean {close[0]!r}?" if close else f"expected one of {', '.join(self.table)}"
                raise ctx.fail(_join(where, str(key)), f"unknown key ({hint})")
        out: dict[str, Any] = {}
        for key, (check, default) in self.table.items():
            if key in value:
                out[key] = check.parse(value[key], ctx, _join(where, key))
            elif default is _REQUIRED:
                raise ctx.fail(_join(where, key), "missing required key")
            elif default is not _ABSENT:
                out[key] = default
        return out


class _MapOf(_Check):
    """A mapping from names to sections of one kind (e.g. robot_types), returned as a dict."""

    desc = "a mapping of names to sections"

    def __init__(self, item: _Check) -> None:
        self.item = item

    def parse(self, value: Any, ctx: _Ctx, where: str) -> Any:
        if value is None:
            return {}
        if not isinstance(value, dict):
            raise self.bad(value, ctx, where)
        out = {}
        for name, item in value.items():
            if not isinstance(name, str) or not NAME_RE.fullmatch(name):
                raise ctx.fail(_join(where, str(name)), f"expected the key to be {_NAME_DESC}")
            out[name] = self.item.parse(item, ctx, _join(where, name))
        return out


class _Record(_Section):
    """A section whose table is a frozen dataclass: each field's check is in its metadata, its default is the
    dataclass default. Fields without a check (set by the loader, e.g. `source`) are keyword arguments of
    `parse`."""

    def __init__(self, cls: type) -> None:
        self.cls = cls
        table = {}
        for f in dataclasses.fields(cls):
            check = f.metadata.get("check")
            if check is None:
                continue
            default = _REQUIRED if f.default is dataclasses.MISSING else f.default
            table[f.name] = (check, default)
        super().__init__(table)

    def parse(self, value: Any, ctx: _Ctx, where: str, **extra: Any) -> Any:
        return self.cls(**super().parse(value, ctx, where), **extra)


def _f(check: _Check, default: Any = dataclasses.MISSING) -> Any:
    """A dataclass field that the loader validates with `check`; without a default the key is required."""
    return field(default=default, metadata={"check": check})


def _top(data: Any, ctx: _Ctx) -> dict[str, Any]:
    """The top-level mapping of a config file, after checking `fileversion` (first: a newer file's keys are
    better explained by its version than by a list of unknown keys)."""
    if data is None:
        raise ctx.fail("", "the file is empty (expected a mapping of keys)")
    if not isinstance(data, dict):
        raise ctx.fail("", f"expected a mapping of keys at the top level, got {_show(data)}")
    if "fileversion" not in data:
        raise ctx.fail("fileversion", f"missing required key (this loader reads fileversion: {FILEVERSION})")
    version = data["fileversion"]
    if isinstance(version, bool) or version != FILEVERSION or not isinstance(version, int):
        raise ctx.fail("fileversion", f"expected {FILEVERSION}, got {_show(version)}")
    return {k: v for k, v in data.items() if k != "fileversion"}


def _context(path: str | os.PathLike[str]) -> _Ctx:
    return _Ctx(label=str(path), base=Path(os.path.abspath(path)).parent)


# --- Mission ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TargetConfig:
    """A moving target, tracked as a rigid body of the mocap system (or of the sim plant)."""

    id: str = _f(_Str(pattern=NAME_RE, desc=_NAME_DESC))
    body: str = _f(_Str())  # rigid-body name in the mocap system
    radius_m: float = _f(_Num(0.0, 1.0, lo_open=True), 0.05)  # paper IV-A: 0.05


@dataclass(frozen=True)
class ObstacleConfig:
    """A static obstacle: a disc in the world frame, also published in the mocap frame (kind=obstacle)."""

    id: str = _f(_Str(pattern=NAME_RE, desc=_NAME_DESC))
    position_m: tuple[float, float] = _f(_Vec(2, _Num(-100.0, 100.0)))  # centre [x, y] [m; world frame]
    radius_m: float = _f(_Num(0.0, 2.0, lo_open=True), 0.08)  # paper IV-A: 0.08


_BOUNDS = _Vec(2, _Num(-100.0, 100.0))


@dataclass(frozen=True)
class ArenaConfig:
    """The axis-aligned box [min, max] [m; world frame] that is the robots' geofence and the targets' box."""

    x_m: tuple[float, float] = _f(_BOUNDS, (-1.5, 1.5))  # paper IV-A: targets confined to 3 x 3 m
    y_m: tuple[float, float] = _f(_BOUNDS, (-1.5, 1.5))

    def contains(self, x_m: float, y_m: float, margin_m: float = 0.0) -> bool:
        """Whether the point (x_m, y_m) lies inside the box shrunk by margin_m on every side."""
        return (
            self.x_m[0] + margin_m <= x_m <= self.x_m[1] - margin_m
            and self.y_m[0] + margin_m <= y_m <= self.y_m[1] - margin_m
        )


@dataclass(frozen=True)
class SafetyConfig:
    """Limits the onboard safety layer applies to every velocity setpoint, whatever the policy says."""

    speed_limit_mps: float = _f(_Num(0.0, 5.0, lo_open=True), 1.0)  # also capped by the type's max_speed_mps
    accel_limit_mps2: float = _f(_Num(0.0, 50.0, lo_open=True), 8.0)  # also capped by the type's max_accel
    geofence_margin_m: float = _f(_Num(0.0, 10.0), 0.1)  # robots are held this far inside the arena
    collision_shield: bool = _f(_Bool(), True)  # slow down or stop before a contact
    shield_buffer_m: float = _f(_Num(0.0, 1.0), 0.02)  # clearance the shield keeps between discs [m]
    # time the base keeps its velocity after a setpoint, on top of the frame's age (transport + motor lag)
    shield_reaction_s: float = _f(_Num(0.0, 1.0), 0.06)


@dataclass(frozen=True)
class HeartbeatConfig:
    """Mission heartbeat from the ground station; an agent that hears none for timeout_s holds."""

    period_s: float = _f(_Num(0.01, 10.0), 0.2)
    timeout_s: float = _f(_Num(0.02, 60.0), 1.0)


@dataclass(frozen=True)
class MissionConfig:
    """One mission (mission.yaml): targets, obstacles, arena, task parameters, rates and safety limits.

    Defaults are the paper's (III-C, IV-A, IV-B) where it gives one. Derived values are properties.
    """

    source: Path  # the file it was loaded from, as given to the loader
    model: Path = _f(_Path())  # exported ONNX policy (absolute)
    targets: tuple[TargetConfig, ...] = _f(_List(_Record(TargetConfig), min_len=1))
    obstacles: tuple[ObstacleConfig, ...] = _f(_List(_Record(ObstacleConfig)), ())
    arena: ArenaConfig = _f(_Record(ArenaConfig), ArenaConfig())
    rho_m: float = _f(_Num(0.0, 2.0, lo_open=True), 0.2)  # encirclement radius rho
    d_thred_m: float = _f(_Num(0.0, 1.0, lo_open=True), 0.05)  # success tolerance D_thred
    target_max_speed_mps: float = _f(_Num(0.0, 5.0), 0.4)  # targets' speed cap (0: static targets)
    # the simulated targets' escape dynamics (onboard.targets): an alias or a preset name; real targets ignore it
    target_escape: str = _f(_Str(), DEFAULT_TARGETS)
    time_limit_s: float = _f(_Num(0.0, 3600.0, lo_open=True), 5.0)  # T_max = 50 steps of 0.1 s
    success: str = _f(_Str(choices=("paper", "strict")), "paper")  # success criterion (DESIGN section 5)
    mocap_rate_hz: float = _f(_Num(50.0, 360.0), 100.0)  # mocap frames per second
    policy_rate_hz: float = _f(
        _Num(
            POLICY_RATE_HZ, POLICY_RATE_HZ, desc=f"{POLICY_RATE_HZ:g} (the policy's training step is 0.1 s)"
        ),
        POLICY_RATE_HZ,
    )
    safety: SafetyConfig = _f(_Record(SafetyConfig), SafetyConfig())
    heartbeat: HeartbeatConfig = _f(_Record(HeartbeatConfig), HeartbeatConfig())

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


def _unique(items: tuple[Any, ...], attr: str, section: str, ctx: _Ctx, taken: dict[str, str] | None = None):
    seen: dict[str, str] = dict(taken or {})
    for i, item in enumerate(items):
        value = getattr(item, attr)
        if value in seen:
            raise ctx.fail(f"{section}[{i}].{attr}", f"{value!r} is already used by {seen[value]}")
        seen[value] = f"{section}[{i}]"
    return seen


def load_mission(path: str | os.PathLike[str]) -> MissionConfig:
    """Read and validate a mission file (deploy/mission.yaml); raises ConfigError naming the file and key."""
    ctx = _context(path)
    cfg: MissionConfig = _Record(MissionConfig).parse(_top(_read_yaml(path), ctx), ctx, "", source=Path(path))
    ids = _unique(cfg.targets, "id", "targets", ctx)
    _unique(cfg.obstacles, "id", "obstacles", ctx, taken=ids)
    _unique(cfg.targets, "body", "targets", ctx)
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


@dataclass(frozen=True)
class AuthConfig:
    """Where the fleet's HMAC-SHA256 mission key comes from: the env var when it is set, else the file."""

    key_file: Path | None = _f(_Path(nullable=True))  # hex key file ('#' comments allowed), or null
    key_env: str = _f(_Str(pattern=_ENV_NAME, desc="an environment variable name"), "MECA_FLEET_KEY")


@dataclass(frozen=True)
class ZenohRoles:
    """The zenoh session config file of each kind of process (absolute paths)."""

    ground: Path = _f(_Path())  # mission control, mocap bridge, recorder, monitor
    robot: Path = _f(_Path())  # onboard agents (a robot may override it)
    plant: Path = _f(_Path())  # the simulated plant (backend: sim)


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
    "radius_m": _Num(0.0, 1.0, lo_open=True),
    "max_speed_mps": _Num(0.0, 5.0, lo_open=True),
    "max_accel_mps2": _Num(0.0, 50.0, lo_open=True),
}
_LAYER = {
    "type": _Str(pattern=NAME_RE, desc=_NAME_DESC),
    "enabled": _Bool(),
    "zenoh": _Path(),
    **_PARAMS,
}
_ROBOT = _Section(
    {
        "id": (_Str(pattern=NAME_RE, desc=_NAME_DESC), _REQUIRED),
        "body": (_Str(), _ABSENT),
        **{key: (check, _ABSENT) for key, check in _LAYER.items()},
    }
)
_FLEET = _Section(
    {
        "fleet": (_Str(pattern=NAME_RE, desc=_NAME_DESC), _REQUIRED),
        "backend": (_Str(choices=("sim", "real")), _REQUIRED),
        "auth": (_Record(AuthConfig), _REQUIRED),
        "zenoh": (_Record(ZenohRoles), _REQUIRED),
        "all": (_Section({key: (check, _ABSENT) for key, check in _LAYER.items()}), {}),
        "robot_types": (_MapOf(_Section({key: (check, _ABSENT) for key, check in _PARAMS.items()})), {}),
        "robots": (_List(_ROBOT, min_len=1), _REQUIRED),
    }
)


def _resolve_robot(i: int, own: dict[str, Any], raw: dict[str, Any], ctx: _Ctx) -> RobotConfig:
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
    ctx = _context(path)
    raw = _FLEET.parse(_top(_read_yaml(path), ctx), ctx, "")
    robots = tuple(_resolve_robot(i, own, raw, ctx) for i, own in enumerate(raw["robots"]))
    _unique(robots, "id", "robots", ctx)
    _unique(robots, "body", "robots", ctx)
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


def fleet_key(cfg: FleetConfig) -> bytes:
    """The fleet's HMAC-SHA256 key: from the environment variable auth.key_env when it is set (so a lab can
    inject its key without editing files, and a forgotten demo key file is never used over it), else from
    auth.key_file. Raises ConfigError when neither yields a valid key."""
    source = fleet_key_source(cfg)
    if source.startswith("env "):
        origin = f"environment variable {cfg.auth.key_env} (auth.key_env of {cfg.source})"
        return _parse_key(os.environ[cfg.auth.key_env], origin)
    assert cfg.auth.key_file is not None
    try:
        text = cfg.auth.key_file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        why = getattr(exc, "strerror", None) or "not a UTF-8 text file"
        raise ConfigError(f"{cfg.source}: auth.key_file: cannot read {cfg.auth.key_file}: {why}") from None
    return _parse_key(text, f"{cfg.auth.key_file} (auth.key_file of {cfg.source})")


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
