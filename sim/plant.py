"""The simulated plant without zenoh: pymunk robots, fleeing targets, obstacles and walls, and a mocap emulator.

Stands in for the robots' bases and the motion capture system in HIL runs; the zenoh
process around it is `sim.plant_node`. Everything here can be stepped in-process, for tests and benches.

World (SI units, world frame, z up; pymunk Space without gravity, no built-in damping):

- **Robots**: dynamic discs (radius from fleet.yaml) of `robot_mass_kg` = 1 kg (a small omni base of 10 cm
  diameter with its battery), rotation locked (an omnidirectional base translates without turning). Each
  tracks its velocity setpoint through a first-order lag with time constant `motor_tau_s` (50 ms: the
  velocity loop of a small wheeled base settles within one 0.1 s policy step, as the training dynamics
  assume) and a force limit m * max_accel_mps2 of the robot's type (8 m/s^2 in deploy/fleet.yaml, above the
  7.5 m/s^2 the training dynamics can ask for). The force of one substep of dt is the one that moves the
  velocity by the exact first-order step: F = m (v_set - v) (1 - exp(-dt / tau)) / dt, clipped to the limit.
  The setpoint is the newest command's velocity (clipped to the type's max_speed_mps) while the command is
  fresher than `cmd_timeout_s` (0.3 s, three policy periods) and its mode is "run"; otherwise (no command
  yet, a stale one, hold/stop/estop) the setpoint is zero: the base brakes to a stop at its force limit.
- **Targets**: dynamic discs of MASS_KG (1 kg) fleeing as the training env's targets do, by the scene's escape
  preset (`onboard.targets`, the mission's `target_escape`; rule from `sim.escape`, batch 1): the preset's
  force per kg along the escape direction (zero while no robot is within its sensing radius), recomputed
  every `escape_period_s` (DT_S = 0.1 s, from the state at that instant as the env does once per step and
  holds it over the step), a linear drag equivalent to MPE's damping (0.25 per 0.1 s step: drag rate
  -ln(0.75) / 0.1 = 2.88 1/s), and the velocity capped at the mission's target_max_speed_mps by the preset's
  limit, on the norm or on each axis (the force of a substep is reduced so the integrated velocity never
  exceeds it). They flee only while `targets_active` (the node ties it to the mission: targets wait
  until the mission runs, as an env episode starts with the targets at rest). The escape rule sees the
  arena box centred at the origin (positions are shifted by the arena centre) with half side
  min(half width, half height) - target radius, as the env's TARGET_CENTRE_HALF_M.
- **Obstacles**: static discs from mission.yaml. **Walls**: static segments whose inner faces lie on the
  mission's arena box (for robots too: a real arena has walls or a net).
- Contacts are inelastic and frictionless (elasticity 0, friction 0); pymunk's collision slop is set to
  0.1 mm (its default, 0.1, is meant for pixels). Physics substeps at `substep_hz` = 400 Hz (>= 200 Hz).

Outputs: positions and velocities; contact events (a pymunk `begin` callback per pair of kinds: one event per
new touch of two shapes, counted per kind and per pair); minimum surface gaps [m] (centre distance minus both
radii, negative when overlapping) between robots, robot-obstacle, robot-target and robot-wall, now and since
the last reset, checked after every `advance_to`.

Mocap (`MocapEmulator`): a `RawMocapFrame` (positions only, by rigid-body name, as a real system sends) per
capture, with Gaussian noise per axis (sigma `noise_mm`), independent frame dropout (`dropout_pct` percent of
frames, their seq numbers skipped, as a lost frame looks downstream), a publication delay (`latency_ms`,
frames keep their capture t_ns and their order), and fault windows: one body occluded (absent from the
frames) for an interval, dropout bursts, extra latency and a noise change.

Fault control message (`PlantControl`, JSON on `onboard.keys.plant_control(fleet)`; decoded strictly by
`decode_control`, which raises only `onboard.protocol.WireError`):

    {"v": 1, "seq": n, "t_ns": n, "action": A, "body": NAME, "duration_s": S, "value": X}

    action   body              duration_s                value
    occlude  mocap name or id  > 0: body absent for S    -
    dropout  -                 > 0: burst of S           percent of frames dropped (default 100)
    latency  -                 0: until changed          extra publication delay [ms] (required)
    noise    -                 0: until changed          noise sigma [mm] replacing the configured one
    reset    -                 -                         seed (integer; default: plant seed + resets)

"body" defaults to "", "duration_s" to 0, "value" to null; unknown keys, wrong types, non-finite numbers
and out-of-range values are rejected. A window starts when the plant applies the message. The topic is
unauthenticated: it exists only in the simulated plant (a real mocap system has no such input).

Truth (`Plant.truth`, JSON on `onboard.keys.plant_truth(fleet)` at about 10 Hz): ground truth for tests and
HIL reports, see `Plant.truth` for the layout; `decode_truth` checks it.
"""

from __future__ import annotations

import collections
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import msgspec
import numpy as np
import pymunk
import pymunk.batch

from onboard import protocol
from onboard.errors import ConfigError
from onboard.messages import (
    CONTROL_ACTIONS,
    PlantControl,
    PlantTruth,
    RawBody,
    RawMocapFrame,
    decode,
    encode,
)
from onboard.spec import DAMPING, DT_S, MASS_KG, SPAWN_SIDE_M
from onboard.targets import DEFAULT_TARGETS, TargetDynamics, parse_targets
from sim.escape import make_escape

if TYPE_CHECKING:
    from onboard.config import FleetConfig, MissionConfig

__all__ = [
    "CONTACT_KINDS",
    "CONTROL_ACTIONS",
    "MocapEmulator",
    "MocapParams",
    "ObstacleSpec",
    "Plant",
    "PlantControl",
    "PlantParams",
    "RobotSpec",
    "Scene",
    "TargetSpec",
    "decode_control",
    "decode_truth",
    "encode_control",
    "encode_truth",
    "run_plant_bench",
    "spawn_layout",
]

TRUTH_VERSION = 1
# Collision types of the pymunk shapes.
_ROBOT, _TARGET, _OBSTACLE, _WALL = 1, 2, 3, 4
_KIND = {_ROBOT: "robot", _TARGET: "target", _OBSTACLE: "obstacle", _WALL: "wall"}
# Kinds of contact events, the moving body's kind first.
CONTACT_KINDS = (
    "robot_robot",
    "robot_obstacle",
    "robot_target",
    "robot_wall",
    "target_target",
    "target_obstacle",
    "target_wall",
)
SEPARATION_KINDS = ("robot_robot", "robot_obstacle", "robot_target", "robot_wall")
_PAIRS = {
    (_ROBOT, _ROBOT): "robot_robot",
    (_ROBOT, _OBSTACLE): "robot_obstacle",
    (_ROBOT, _TARGET): "robot_target",
    (_ROBOT, _WALL): "robot_wall",
    (_TARGET, _TARGET): "target_target",
    (_TARGET, _OBSTACLE): "target_obstacle",
    (_TARGET, _WALL): "target_wall",
}
_MAX_PAIRS = 4096
# The escape rule sees at most this many robots per target (all of them up to this fleet size, as the env).
ESCAPE_MAX_ROBOTS = 16  # distinct contact pairs kept by name (the counts per kind are always complete)


# --- Configuration ------------------------------------------------------------------------------------------


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


@dataclass(frozen=True)
class PlantParams:
    """Physics of the plant (see the module doc for why each default)."""

    substep_hz: float = 400.0  # physics substeps per second of simulated time [Hz]
    robot_mass_kg: float = 1.0  # mass of every robot [kg]
    motor_tau_s: float = 0.05  # time constant of the base's velocity loop [s]
    cmd_timeout_s: float = 0.3  # a command older than this [s] no longer counts: the base brakes
    target_mass_kg: float = MASS_KG  # mass of every target [kg]
    target_drag_per_s: float = -math.log(1.0 - DAMPING) / DT_S  # MPE damping as a drag rate [1/s]
    escape_period_s: float = DT_S  # the escape direction is recomputed this often [s]
    elasticity: float = 0.0  # of every contact
    friction: float = 0.0  # of every contact
    collision_slop_m: float = 1e-4  # overlap pymunk allows before pushing apart [m]
    wall_thickness_m: float = 0.05  # of the arena walls [m]
    spawn_side_m: float = SPAWN_SIDE_M  # robots and targets spawn in this square centred at the origin [m]

    def __post_init__(self) -> None:
        _check(
            200.0 <= self.substep_hz <= 10_000.0, f"substep_hz must be in [200, 10000], got {self.substep_hz}"
        )
        for name in ("robot_mass_kg", "motor_tau_s", "cmd_timeout_s", "target_mass_kg", "escape_period_s"):
            value = getattr(self, name)
            _check(0.0 < value < 1e6, f"{name} must be positive and finite, got {value}")
        for name in ("target_drag_per_s", "elasticity", "friction"):
            value = getattr(self, name)
            _check(0.0 <= value < 1e6, f"{name} must be >= 0 and finite, got {value}")
        _check(
            0.0 < self.collision_slop_m < 0.01,
            f"collision_slop_m must be in (0, 0.01), got {self.collision_slop_m}",
        )
        _check(
            0.0 < self.wall_thickness_m < 10.0,
            f"wall_thickness_m must be in (0, 10), got {self.wall_thickness_m}",
        )
        _check(0.0 < self.spawn_side_m < 1e3, f"spawn_side_m must be positive, got {self.spawn_side_m}")


@dataclass(frozen=True)
class RobotSpec:
    """One robot: fleet id, mocap body name, disc radius [m], speed [m/s] and acceleration [m/s^2] limits."""

    id: str
    body: str
    radius_m: float = 0.05
    max_speed_mps: float = 1.0
    max_accel_mps2: float = 8.0


@dataclass(frozen=True)
class TargetSpec:
    """One target: mission id, mocap body name, disc radius [m]."""

    id: str
    body: str
    radius_m: float = 0.05


@dataclass(frozen=True)
class ObstacleSpec:
    """One static obstacle: id, centre [m] and radius [m]."""

    id: str
    position_m: tuple[float, float]
    radius_m: float = 0.08


@dataclass(frozen=True)
class Scene:
    """What the plant holds: robots, targets, obstacles, the arena box [m], the targets' speed cap [m/s] and
    their escape preset (onboard.targets: an alias, a name or a TargetDynamics; stored parsed)."""

    robots: tuple[RobotSpec, ...]
    targets: tuple[TargetSpec, ...] = ()
    obstacles: tuple[ObstacleSpec, ...] = ()
    arena_x_m: tuple[float, float] = (-1.5, 1.5)
    arena_y_m: tuple[float, float] = (-1.5, 1.5)
    target_max_speed_mps: float = 0.4
    target_escape: str | TargetDynamics = DEFAULT_TARGETS

    def __post_init__(self) -> None:
        try:
            object.__setattr__(self, "target_escape", parse_targets(self.target_escape))
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        _check(len(self.robots) >= 1, "the plant needs at least one robot")
        ids = [s.id for s in (*self.robots, *self.targets, *self.obstacles)]
        _check(len(set(ids)) == len(ids), f"duplicate id among robots, targets and obstacles: {ids}")
        names = [s.body for s in (*self.robots, *self.targets)]
        _check(len(set(names)) == len(names), f"duplicate mocap body name: {names}")
        _check(
            self.arena_x_m[0] < self.arena_x_m[1] and self.arena_y_m[0] < self.arena_y_m[1],
            f"arena must be [min, max] with min < max, got {self.arena_x_m}, {self.arena_y_m}",
        )
        _check(0.0 <= self.target_max_speed_mps <= 100.0, "target_max_speed_mps must be in [0, 100]")

    @classmethod
    def from_configs(cls, fleet: FleetConfig, mission: MissionConfig) -> Scene:
        """The enabled robots of a fleet file and the targets, obstacles and arena of a mission file."""
        return cls(
            robots=tuple(
                RobotSpec(r.id, r.body, r.radius_m, r.max_speed_mps, r.max_accel_mps2)
                for r in fleet.enabled_robots
            ),
            targets=tuple(TargetSpec(t.id, t.body, t.radius_m) for t in mission.targets),
            obstacles=tuple(ObstacleSpec(o.id, tuple(o.position_m), o.radius_m) for o in mission.obstacles),
            arena_x_m=tuple(mission.arena.x_m),
            arena_y_m=tuple(mission.arena.y_m),
            target_max_speed_mps=mission.target_max_speed_mps,
            target_escape=mission.target_escape,
        )

    @property
    def movers(self) -> tuple[RobotSpec | TargetSpec, ...]:
        """Robots then targets: the plant's entity order."""
        return (*self.robots, *self.targets)

    @property
    def body_names(self) -> tuple[str, ...]:
        """Mocap body names of the robots then the targets."""
        return tuple(s.body for s in self.movers)


# --- Spawning -----------------------------------------------------------------------------------------------

_WHOLE_LAYOUT_MAX_BODIES = 16  # above this, whole-layout rejection is hopeless: place bodies one by one


def spawn_layout(
    rng: np.random.Generator,
    radii_m: np.ndarray,
    low_m: tuple[float, float],
    high_m: tuple[float, float],
    fixed_pos_m: np.ndarray | None = None,
    fixed_radii_m: np.ndarray | None = None,
    *,
    rounds: int = 2000,
    batch: int = 64,
) -> np.ndarray:
    """Centres (E, 2) [m] uniform in the box [low, high] such that no two discs and no disc and fixed disc overlap.

    Up to 16 bodies: rejection of whole layouts (as `sim.vecenv.spawn_positions`, the uniform distribution
    conditioned on no overlap, here also with the fixed discs, e.g. the mission's obstacles), `batch` layouts
    per round. More bodies, or no layout found: random sequential placement (each body uniform among the
    places its predecessors left free). Raises ConfigError when the bodies do not fit.
    """
    radii = np.asarray(radii_m, dtype=np.float64).reshape(-1)
    e = radii.size
    fpos = (
        np.zeros((0, 2)) if fixed_pos_m is None else np.asarray(fixed_pos_m, dtype=np.float64).reshape(-1, 2)
    )
    frad = np.zeros(0) if fixed_radii_m is None else np.asarray(fixed_radii_m, dtype=np.float64).reshape(-1)
    lo, hi = np.asarray(low_m, dtype=np.float64), np.asarray(high_m, dtype=np.float64)
    if e == 0:
        return np.zeros((0, 2))
    if np.any(lo > hi):
        raise ConfigError(f"no room to spawn: box {tuple(lo)}..{tuple(hi)}")
    if e <= _WHOLE_LAYOUT_MAX_BODIES:
        ia, ib = np.triu_indices(e, k=1)
        min_pair = radii[ia] + radii[ib]
        min_fixed = radii[:, None] + frad[None, :]
        for _ in range(rounds):
            draw = rng.uniform(lo, hi, size=(batch, e, 2))
            d = draw[:, ia] - draw[:, ib]
            ok = np.all(np.hypot(d[..., 0], d[..., 1]) >= min_pair, axis=1)
            if frad.size:
                df = draw[:, :, None, :] - fpos[None, None]
                ok &= np.all(np.hypot(df[..., 0], df[..., 1]) >= min_fixed, axis=(1, 2))
            if ok.any():
                return draw[int(np.argmax(ok))]
    placed_pos, placed_rad = list(fpos), list(frad)
    out = np.empty((e, 2))
    for i in range(e):
        for _ in range(10_000):
            p = rng.uniform(lo, hi)
            if not placed_rad:
                break
            d = np.hypot(*(np.asarray(placed_pos) - p).T)
            if np.all(d >= np.asarray(placed_rad) + radii[i]):
                break
        else:
            raise ConfigError(f"could not place {e} bodies without overlap in {tuple(lo)}..{tuple(hi)}")
        out[i] = p
        placed_pos.append(p)
        placed_rad.append(radii[i])
    return out


# --- The plant ----------------------------------------------------------------------------------------------


class Plant:
    """The pymunk world of one scene; advance it with `advance_to(t_s)` (simulated seconds since creation).

    positions: optional explicit start centres {robot or target id: (x, y)} [m]; the others spawn at random
    from `seed` (non-overlapping, in the spawn square, clear of the obstacles and of the given ones).
    """

    def __init__(
        self,
        scene: Scene,
        params: PlantParams | None = None,
        *,
        seed: int = 0,
        positions: Mapping[str, Sequence[float]] | None = None,
    ) -> None:
        self.scene = scene
        self.params = params = params or PlantParams()
        self.seed = int(seed)
        self.resets = 0
        self._dt = 1.0 / params.substep_hz
        self._n_sub = 0
        n, k = len(scene.robots), len(scene.targets)
        self.n_robots, self.n_targets = n, k
        self.robot_ids = tuple(r.id for r in scene.robots)
        self.target_ids = tuple(t.id for t in scene.targets)
        self.ids = (*self.robot_ids, *self.target_ids)
        self.body_names = scene.body_names
        self._index = {name: i for i, name in enumerate(self.body_names)}
        self._index.update({name: i for i, name in enumerate(self.ids)})  # an id wins over a body name
        self._robot_index = {rid: i for i, rid in enumerate(self.robot_ids)}
        self._radii = np.array([s.radius_m for s in scene.movers], dtype=np.float64)
        self._obs_pos = np.array([o.position_m for o in scene.obstacles], dtype=np.float64).reshape(-1, 2)
        self._obs_rad = np.array([o.radius_m for o in scene.obstacles], dtype=np.float64)
        self._robot_vmax = np.array([r.max_speed_mps for r in scene.robots])
        self._robot_fmax = np.array([r.max_accel_mps2 for r in scene.robots]) * params.robot_mass_kg
        self._motor_gain = -math.expm1(-self._dt / params.motor_tau_s) / self._dt  # (1 - e^(-dt/tau)) / dt
        self.targets_dynamics = dyn = scene.target_escape
        self._escape = make_escape(dyn.escape_rule)
        self._escape_force = dyn.force_mps2
        self._axis_limit = dyn.limit == "axis"
        self._sensing_m = dyn.sensing_radius_m
        self._escape_every = max(1, round(params.escape_period_s * params.substep_hz))
        (x0, x1), (y0, y1) = scene.arena_x_m, scene.arena_y_m
        self._arena_centre = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0])
        max_target_r = max((t.radius_m for t in scene.targets), default=0.0)
        self._escape_half = min(x1 - x0, y1 - y0) / 2.0 - max_target_r
        self.targets_active = True
        # Commands: velocity setpoint [m/s], receive time [s of plant time], mode run?
        self._cmd_v = np.zeros((n, 2))
        self._cmd_t = np.full(n, -math.inf)
        self._cmd_run = np.zeros(n, dtype=bool)
        self._target_dir = np.zeros((k, 2))
        self._force = np.zeros((n + k, 2))
        self._build_space()
        self.reset(seed=self.seed, positions=positions)
        self.resets = 0

    # --- Construction ---

    def _build_space(self) -> None:
        p, sc = self.params, self.scene
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 1.0  # no built-in damping: drag is the targets' explicit force, robots have motors
        space.collision_slop = p.collision_slop_m
        space.sleep_time_threshold = float("inf")
        self._owner: dict[pymunk.Shape, tuple[int, str, int]] = {}  # shape -> (collision type, name, entity)
        self._bodies: list[pymunk.Body] = []
        for i, spec in enumerate(sc.movers):
            is_robot = i < self.n_robots
            mass = p.robot_mass_kg if is_robot else p.target_mass_kg
            body = pymunk.Body(mass, float("inf"))  # infinite moment: an omni base does not spin on contact
            shape = pymunk.Circle(body, spec.radius_m)
            shape.collision_type = _ROBOT if is_robot else _TARGET
            shape.elasticity, shape.friction = p.elasticity, p.friction
            space.add(body, shape)
            self._bodies.append(body)
            self._owner[shape] = (shape.collision_type, spec.id, i)
        for j, o in enumerate(sc.obstacles):
            shape = pymunk.Circle(space.static_body, o.radius_m, offset=o.position_m)
            shape.collision_type = _OBSTACLE
            shape.elasticity, shape.friction = p.elasticity, p.friction
            space.add(shape)
            self._owner[shape] = (_OBSTACLE, o.id, j)
        (x0, x1), (y0, y1) = sc.arena_x_m, sc.arena_y_m
        h = p.wall_thickness_m / 2.0  # segment radius: the inner face lies on the arena box
        xa, xb, ya, yb = x0 - h, x1 + h, y0 - h, y1 + h
        walls = {
            "wall_xmin": ((xa, ya - h), (xa, yb + h)),
            "wall_xmax": ((xb, ya - h), (xb, yb + h)),
            "wall_ymin": ((xa - h, ya), (xb + h, ya)),
            "wall_ymax": ((xa - h, yb), (xb + h, yb)),
        }
        for j, (name, (a, b)) in enumerate(walls.items()):
            shape = pymunk.Segment(space.static_body, a, b, h)
            shape.collision_type = _WALL
            shape.elasticity, shape.friction = p.elasticity, p.friction
            space.add(shape)
            self._owner[shape] = (_WALL, name, j)
        for (ta, tb), _kind in _PAIRS.items():
            space.on_collision(ta, tb, begin=self._on_begin)
        self.space = space
        # Batched state access (pymunk.batch): records come in the space's native body order.
        self._state_fields = pymunk.batch.BodyFields.POSITION | pymunk.batch.BodyFields.VELOCITY
        layout = pymunk.batch.get_body_layout(self._state_fields)
        self._pos_col = layout[pymunk.batch.BodyFields.POSITION][0]
        self._vel_col = layout[pymunk.batch.BodyFields.VELOCITY][0]
        self._state_stride = layout.float_stride
        self._state_buf = pymunk.batch.Buffer()
        self._force_buf = pymunk.batch.Buffer()
        ids = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(space, pymunk.batch.BodyFields.BODY_ID, ids)
        native = list(np.frombuffer(ids.int_buf(), dtype=np.uintp))
        order = {int(b): pos for pos, b in enumerate(native)}
        # entity i is record _native[i]; a record r belongs to entity _entity_of[r]
        self._native = np.array([order[int(b.id)] for b in self._bodies], dtype=np.intp)
        self._entity_of = np.argsort(self._native)
        self._force_native = np.zeros((len(self._bodies), 2))

    # --- Contacts ---

    def _on_begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: Any) -> None:
        a, b = arbiter.shapes
        ta, na, _ = self._owner[a]
        tb, nb, _ = self._owner[b]
        if (ta, tb) not in _PAIRS or (ta == tb and nb < na):
            ta, na, tb, nb = tb, nb, ta, na
        kind = _PAIRS[(ta, tb)]
        self.contact_counts[kind] += 1
        pair = f"{na}|{nb}"
        if pair in self.contact_pairs or len(self.contact_pairs) < _MAX_PAIRS:
            self.contact_pairs[pair] = self.contact_pairs.get(pair, 0) + 1
        if len(self.contact_log) < _MAX_PAIRS:
            self.contact_log.append((self.time_s, kind, na, nb))

    # --- State ---

    def reset(self, seed: int | None = None, positions: Mapping[str, Sequence[float]] | None = None) -> None:
        """Respawn every robot and target at rest (from `seed`, default seed + number of resets; `positions`
        fixes some centres), forget the commands, zero the contact counts and minimum separations."""
        self.resets += 1
        seed = self.seed + self.resets if seed is None else int(seed)
        self.last_seed = seed
        start = self._start_positions(np.random.default_rng(seed), positions or {})
        for body, p in zip(self._bodies, start, strict=True):
            body.position = (float(p[0]), float(p[1]))
            body.velocity = (0.0, 0.0)
            body.force = (0.0, 0.0)
        self._cmd_v[:] = 0.0
        self._cmd_t[:] = -math.inf
        self._cmd_run[:] = False
        self._target_dir[:] = 0.0
        self.contact_counts = dict.fromkeys(CONTACT_KINDS, 0)
        self.contact_pairs: dict[str, int] = {}
        self.contact_log: list[tuple[float, str, str, str]] = []  # (time [s], kind, a, b), first 4096
        self.min_separation_m: dict[str, float] = dict.fromkeys(SEPARATION_KINDS, math.inf)
        self._escape_phase = self._n_sub  # the escape direction is recomputed at the next substep
        self._update_separations()

    def _start_positions(self, rng: np.random.Generator, given: Mapping[str, Sequence[float]]) -> np.ndarray:
        sc, e = self.scene, self.n_robots + self.n_targets
        pos = np.full((e, 2), np.nan)
        for key, value in given.items():
            i = self._index.get(key)
            if i is None:
                raise ConfigError(
                    f"positions: no robot or target {key!r} in the plant (it has {', '.join(self.ids)})"
                )
            xy = np.asarray(value, dtype=np.float64).reshape(-1)
            if xy.size != 2 or not np.all(np.isfinite(xy)):
                raise ConfigError(f"positions: {key}: expected [x, y] finite, got {value!r}")
            r = self._radii[i]
            (x0, x1), (y0, y1) = sc.arena_x_m, sc.arena_y_m
            if not (x0 + r <= xy[0] <= x1 - r and y0 + r <= xy[1] <= y1 - r):
                raise ConfigError(f"positions: {key}: [{xy[0]:g}, {xy[1]:g}] is not inside the arena")
            pos[i] = xy
        free = np.flatnonzero(np.isnan(pos[:, 0]))
        fixed = np.flatnonzero(~np.isnan(pos[:, 0]))
        if free.size:
            half = self.params.spawn_side_m / 2.0
            r = float(self._radii[free].max())
            low = (max(-half, sc.arena_x_m[0] + r), max(-half, sc.arena_y_m[0] + r))
            high = (min(half, sc.arena_x_m[1] - r), min(half, sc.arena_y_m[1] - r))
            pos[free] = spawn_layout(
                rng,
                self._radii[free],
                low,
                high,
                np.concatenate([self._obs_pos, pos[fixed]]),
                np.concatenate([self._obs_rad, self._radii[fixed]]),
            )
        return pos

    @property
    def time_s(self) -> float:
        """Simulated time [s] since the plant was made (a whole number of substeps)."""
        return self._n_sub * self._dt

    @property
    def substeps(self) -> int:
        return self._n_sub

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions (N + K, 2) [m], velocities (N + K, 2) [m/s]) of the robots then the targets (copies)."""
        buf = self._state_buf
        buf.clear()
        pymunk.batch.get_space_bodies(self.space, self._state_fields, buf)
        rec = np.frombuffer(buf.float_buf(), dtype=np.float64).reshape(-1, self._state_stride)[self._native]
        return (
            rec[:, self._pos_col : self._pos_col + 2].copy(),
            rec[:, self._vel_col : self._vel_col + 2].copy(),
        )

    def position(self, body_id: str) -> tuple[float, float]:
        """Centre [m] of one robot or target, by id or mocap body name."""
        p = self._bodies[self._entity(body_id)].position
        return (p.x, p.y)

    def velocity(self, body_id: str) -> tuple[float, float]:
        """Velocity [m/s] of one robot or target, by id or mocap body name."""
        v = self._bodies[self._entity(body_id)].velocity
        return (v.x, v.y)

    def _entity(self, body_id: str) -> int:
        try:
            return self._index[body_id]
        except KeyError:
            raise KeyError(f"no robot or target {body_id!r} in the plant") from None

    # --- Commands ---

    def has_robot(self, robot_id: str) -> bool:
        return robot_id in self._robot_index

    def set_command(
        self, robot_id: str, velocity_mps: Sequence[float], mode: str = "run", t_s: float | None = None
    ) -> None:
        """The base's new setpoint [m/s, world frame], received at plant time t_s (default now).

        mode "run" tracks it; "hold", "stop" and "estop" brake to zero. The setpoint is clipped to the robot
        type's max speed. KeyError for a robot the plant does not have, ValueError for a bad setpoint.
        """
        i = self._robot_index.get(robot_id)
        if i is None:
            raise KeyError(f"no robot {robot_id!r} in the plant")
        v = np.asarray(velocity_mps, dtype=np.float64).reshape(-1)
        if v.size != 2 or not np.all(np.isfinite(v)):
            raise ValueError(f"velocity setpoint must be 2 finite numbers, got {velocity_mps!r}")
        if mode not in protocol.COMMAND_MODES:
            raise ValueError(f"mode must be one of {protocol.COMMAND_MODES}, got {mode!r}")
        speed = math.hypot(v[0], v[1])
        if speed > self._robot_vmax[i]:
            v = v * (self._robot_vmax[i] / speed)
        self._cmd_v[i] = v
        self._cmd_t[i] = self.time_s if t_s is None else float(t_s)
        self._cmd_run[i] = mode == "run"

    def braking(self) -> np.ndarray:
        """(N,) bool: robots whose setpoint is zero now because they have no fresh run command."""
        return ~self._fresh(self.time_s)

    def command_age_s(self) -> np.ndarray:
        """(N,) seconds since each robot's last command (inf before the first)."""
        return self.time_s - self._cmd_t

    def _fresh(self, t_s: float) -> np.ndarray:
        return self._cmd_run & (t_s - self._cmd_t <= self.params.cmd_timeout_s)

    # --- Stepping ---

    def advance_to(self, t_s: float) -> int:
        """Run whole substeps until the plant time reaches t_s [s] (never past it); returns how many ran."""
        n_goal = math.floor(t_s * self.params.substep_hz + 1e-9)
        ran = 0
        while self._n_sub < n_goal:
            self._substep()
            ran += 1
        if ran:
            self._update_separations()
        return ran

    def step(self, n_substeps: int = 1) -> None:
        """Run n_substeps substeps of 1 / substep_hz seconds."""
        for _ in range(int(n_substeps)):
            self._substep()
        self._update_separations()

    def _substep(self) -> None:
        p, n, dt = self.params, self.n_robots, self._dt
        pos, vel = self.state()
        # Robots: first-order lag towards the setpoint, force-limited (module doc).
        fresh = self._fresh(self.time_s)
        v_set = np.where(fresh[:, None], self._cmd_v, 0.0)
        f = p.robot_mass_kg * self._motor_gain * (v_set - vel[:n])
        mag = np.hypot(f[:, 0], f[:, 1])
        over = mag > self._robot_fmax
        if over.any():
            f[over] *= (self._robot_fmax[over] / mag[over])[:, None]
        self._force[:n] = f
        # Targets: escape force along a direction held for one escape period, drag, speed cap.
        if self.n_targets:
            if (self._n_sub - self._escape_phase) % self._escape_every == 0:
                self._update_escape(pos, vel)
            tv = vel[n:]
            m = p.target_mass_kg
            ft = m * (self._escape_force * self._target_dir - p.target_drag_per_s * tv)
            v_pred = tv + ft / m * dt
            vmax = self.scene.target_max_speed_mps
            if self._axis_limit:
                v_cap = np.clip(v_pred, -vmax, vmax)
                if (v_cap != v_pred).any():
                    ft = m * (v_cap - tv) / dt
            else:
                speed = np.hypot(v_pred[:, 0], v_pred[:, 1])
                capped = speed > vmax
                if capped.any():
                    scale = np.where(speed > 0.0, vmax / np.maximum(speed, 1e-12), 0.0)[:, None]
                    ft = np.where(capped[:, None], m * (v_pred * scale - tv) / dt, ft)
            self._force[n:] = ft
        self._force_native[self._native] = self._force
        self._force_buf.clear()
        self._force_buf.set_float_buf(self._force_native.tobytes())
        pymunk.batch.set_space_bodies(self.space, pymunk.batch.BodyFields.FORCE, self._force_buf)
        self.space.step(dt)
        self._n_sub += 1

    def _update_escape(self, pos: np.ndarray, vel: np.ndarray) -> None:
        n, k = self.n_robots, self.n_targets
        if not self.targets_active or self.scene.target_max_speed_mps <= 0.0:
            self._target_dir[:] = 0.0
            return
        c = self._arena_centre
        rp, tp = pos[:n] - c, pos[n:] - c
        if n <= ESCAPE_MAX_ROBOTS:  # exactly the env's call: every target against every robot
            direction = self._escape(
                tp[None], vel[n:][None], rp[None], (self._obs_pos - c)[None], self._escape_half
            )[0]
            self._target_dir[:] = self._sensed(direction, tp, rp)
            return
        # Large fleets: each target as its own batch entry against its ESCAPE_MAX_ROBOTS nearest robots (the
        # Voronoi rules' cost and lookup tables grow steeply with the robot count; far robots rarely bound
        # a target's cell).
        d = tp[:, None, :] - rp[None, :, :]
        nearest = np.argpartition(np.hypot(d[..., 0], d[..., 1]), ESCAPE_MAX_ROBOTS - 1, axis=1)
        near = rp[nearest[:, :ESCAPE_MAX_ROBOTS]]  # (K, M, 2)
        obstacles = np.broadcast_to((self._obs_pos - c)[None], (k, *self._obs_pos.shape))
        direction = self._escape(tp[:, None], vel[n:][:, None], near, obstacles, self._escape_half)
        self._target_dir[:] = self._sensed(direction[:, 0], tp, rp)

    def _sensed(self, direction: np.ndarray, tp: np.ndarray, rp: np.ndarray) -> np.ndarray:
        """The escape directions (K, 2), zeroed for targets with no robot within the preset's sensing radius."""
        if self._sensing_m <= 0.0 or rp.shape[0] == 0:
            return direction
        d = tp[:, None, :] - rp[None, :, :]
        near = np.hypot(d[..., 0], d[..., 1]).min(axis=1) <= self._sensing_m
        return direction * near[:, None]

    def set_targets_active(self, active: bool) -> None:
        """Let the targets flee (True) or stop pushing them (False: they coast to rest under drag)."""
        active = bool(active)
        if active != self.targets_active:
            self.targets_active = active
            self._escape_phase = self._n_sub  # recompute the direction at the next substep
            if not active:
                self._target_dir[:] = 0.0

    # --- Separations ---

    def separations(self) -> dict[str, float]:
        """The smallest surface gap [m] now per kind (inf when the kind has no pair)."""
        pos, _ = self.state()
        n = self.n_robots
        rp, rr = pos[:n], self._radii[:n]
        out = dict.fromkeys(SEPARATION_KINDS, math.inf)
        if n > 1:
            d = rp[:, None, :] - rp[None, :, :]
            gap = np.hypot(d[..., 0], d[..., 1]) - (rr[:, None] + rr[None, :])
            np.fill_diagonal(gap, np.inf)
            out["robot_robot"] = float(gap.min())
        if self._obs_rad.size:
            d = rp[:, None, :] - self._obs_pos[None]
            out["robot_obstacle"] = float(
                (np.hypot(d[..., 0], d[..., 1]) - rr[:, None] - self._obs_rad).min()
            )
        if self.n_targets:
            d = rp[:, None, :] - pos[None, n:]
            tr = self._radii[n:]
            out["robot_target"] = float((np.hypot(d[..., 0], d[..., 1]) - rr[:, None] - tr[None]).min())
        (x0, x1), (y0, y1) = self.scene.arena_x_m, self.scene.arena_y_m
        wall = np.minimum(np.minimum(rp[:, 0] - x0, x1 - rp[:, 0]), np.minimum(rp[:, 1] - y0, y1 - rp[:, 1]))
        out["robot_wall"] = float((wall - rr).min())
        return out

    def _update_separations(self) -> None:
        now = self.separations()
        self.separation_now_m = now
        for kind, gap in now.items():
            if gap < self.min_separation_m[kind]:
                self.min_separation_m[kind] = gap

    # --- Ground truth ---

    def truth(self, t_ns: int, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Ground truth as a JSON-ready dict (what the node publishes on keys.plant_truth):

        {"v": 1, "t_ns": capture time [ns], "sim_time_s": plant time [s], "resets": n, "seed": s,
         "targets_active": bool,
         "robots": {id: {"position_m": [x, y], "velocity_mps": [vx, vy], "braking": bool,
                         "cmd_age_s": float | null}},
         "targets": {id: {"position_m": [x, y], "velocity_mps": [vx, vy]}},
         "contacts": {kind: events since reset} for every kind of CONTACT_KINDS,
         "contact_pairs": {"a|b": events}, "separation_m": {kind: gap now},
         "min_separation_m": {kind: smallest gap since reset, null when the kind has no pair}, **extra}
        """
        pos, vel = self.state()
        n = self.n_robots
        age = self.command_age_s()
        braking = self.braking()
        robots = {
            rid: {
                "position_m": pos[i].tolist(),
                "velocity_mps": vel[i].tolist(),
                "braking": bool(braking[i]),
                "cmd_age_s": float(age[i]) if math.isfinite(age[i]) else None,
            }
            for i, rid in enumerate(self.robot_ids)
        }
        targets = {
            tid: {"position_m": pos[n + j].tolist(), "velocity_mps": vel[n + j].tolist()}
            for j, tid in enumerate(self.target_ids)
        }

        def finite(x: float) -> float | None:
            return x if math.isfinite(x) else None

        out = {
            "v": TRUTH_VERSION,
            "t_ns": int(t_ns),
            "sim_time_s": self.time_s,
            "resets": self.resets,
            "seed": self.last_seed,
            "targets_active": self.targets_active,
            "robots": robots,
            "targets": targets,
            "contacts": dict(self.contact_counts),
            "contact_pairs": dict(self.contact_pairs),
            "separation_m": {k: finite(v) for k, v in self.separation_now_m.items()},
            "min_separation_m": {k: finite(v) for k, v in self.min_separation_m.items()},
        }
        if extra:
            out.update(extra)
        return out


# --- Truth and fault control on the wire (declared in onboard.messages) --------------------------------------


def encode_truth(truth: Mapping[str, Any]) -> bytes:
    """Compact JSON bytes of a `Plant.truth` dict, keys sorted."""
    return msgspec.json.encode(truth, order="sorted")


def decode_truth(payload: bytes) -> dict[str, Any]:
    """The truth dict of a payload, extra keys kept; WireError when it is not a valid PlantTruth."""
    decode(PlantTruth, payload)
    return msgspec.json.decode(payload)


def encode_control(c: PlantControl) -> bytes:
    """Canonical JSON bytes of a control message."""
    return encode(c)


def decode_control(payload: bytes) -> PlantControl:
    """Strict decode of a control message; raises only WireError (reason malformed, oversized or version)."""
    return decode(PlantControl, payload)


# --- Mocap emulation ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MocapParams:
    """The simulated mocap system: frame rate [Hz], position noise sigma per axis [mm], publication delay [ms],
    percent of frames dropped (independently)."""

    rate_hz: float = 100.0
    noise_mm: float = 0.0
    latency_ms: float = 0.0
    dropout_pct: float = 0.0

    def __post_init__(self) -> None:
        _check(1.0 <= self.rate_hz <= 2000.0, f"mocap rate_hz must be in [1, 2000], got {self.rate_hz}")
        _check(0.0 <= self.noise_mm <= 1000.0, f"noise_mm must be in [0, 1000], got {self.noise_mm}")
        _check(0.0 <= self.latency_ms <= 10_000.0, f"latency_ms must be in [0, 10000], got {self.latency_ms}")
        _check(0.0 <= self.dropout_pct <= 100.0, f"dropout_pct must be in [0, 100], got {self.dropout_pct}")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


class MocapEmulator:
    """Turns true positions into the raw mocap frames a real system would publish, with faults.

    names: mocap body names, in the order of the positions given to `capture`. Times are clock ns.
    """

    def __init__(self, names: Sequence[str], params: MocapParams | None = None, seed: int = 0) -> None:
        self.names = tuple(names)
        self.params = params or MocapParams()
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x6D6F636170]))  # "mocap"
        self._name_index = {name: i for i, name in enumerate(self.names)}
        self._queue: collections.deque[tuple[int, bytes]] = collections.deque()
        self._last_due_ns = 0
        self.seq = 0
        self._occlusions: list[tuple[int, int, int]] = []  # (body index, start ns, end ns)
        self._bursts: list[tuple[int, int, float]] = []  # (start ns, end ns, percent)
        self._extra_latency: tuple[float, int | None] = (0.0, None)  # (ms, until ns or None)
        self._noise: tuple[float, int | None] | None = None  # (mm, until ns or None) replacing params
        self.captured = 0
        self.dropped = 0
        self.occluded_samples = 0
        self.published = 0
        self.skipped = 0

    # --- Faults ---

    def occlude(self, name: str, start_ns: int, end_ns: int) -> None:
        """Leave body `name` out of frames captured in [start_ns, end_ns). KeyError for an unknown name."""
        if name not in self._name_index:
            raise KeyError(f"no mocap body {name!r} (bodies: {', '.join(self.names)})")
        self._occlusions.append((self._name_index[name], int(start_ns), int(end_ns)))

    def dropout_burst(self, start_ns: int, end_ns: int, pct: float = 100.0) -> None:
        """Drop `pct` percent of the frames captured in [start_ns, end_ns) (100: all of them)."""
        self._bursts.append((int(start_ns), int(end_ns), float(pct)))

    def set_extra_latency(self, ms: float, until_ns: int | None = None) -> None:
        """Add `ms` to the publication delay of frames captured before until_ns (None: until changed)."""
        self._extra_latency = (float(ms), until_ns)

    def set_noise(self, mm: float, until_ns: int | None = None) -> None:
        """Use noise sigma `mm` instead of the configured one for frames captured before until_ns."""
        self._noise = (float(mm), until_ns)

    def _expire(self, t_ns: int) -> None:
        self._occlusions = [o for o in self._occlusions if o[2] > t_ns]
        self._bursts = [b for b in self._bursts if b[1] > t_ns]
        ms, until = self._extra_latency
        if until is not None and t_ns >= until:
            self._extra_latency = (0.0, None)
        if self._noise is not None and self._noise[1] is not None and t_ns >= self._noise[1]:
            self._noise = None

    def latency_ms(self, t_ns: int) -> float:
        """Publication delay [ms] of a frame captured at t_ns."""
        ms, until = self._extra_latency
        return self.params.latency_ms + (ms if until is None or t_ns < until else 0.0)

    def noise_mm(self, t_ns: int) -> float:
        if self._noise is not None and (self._noise[1] is None or t_ns < self._noise[1]):
            return self._noise[0]
        return self.params.noise_mm

    def occluded(self, t_ns: int) -> set[str]:
        """Names of the bodies occluded at t_ns."""
        return {self.names[i] for i, a, b in self._occlusions if a <= t_ns < b}

    # --- Frames ---

    def capture(self, t_ns: int, positions_m: np.ndarray) -> RawMocapFrame | None:
        """One capture at clock time t_ns of the true positions (M, 2) [m]; queues its frame for publication
        after the latency and returns it, or returns None when the frame is dropped."""
        t_ns = int(t_ns)
        self._expire(t_ns)
        seq = self.seq
        self.seq += 1
        self.captured += 1
        # Random draws in a fixed order whatever the faults, so a seed gives the same noise with or without them.
        u = self._rng.random()
        noise = self._rng.standard_normal((len(self.names), 2))
        pct = max([self.params.dropout_pct] + [b[2] for b in self._bursts if b[0] <= t_ns < b[1]])
        if u * 100.0 < pct:
            self.dropped += 1
            return None
        pos = np.asarray(positions_m, dtype=np.float64) + noise * (self.noise_mm(t_ns) * 1e-3)
        hidden = {i for i, a, b in self._occlusions if a <= t_ns < b}
        self.occluded_samples += len(hidden)
        xy = pos.tolist()
        bodies = tuple(RawBody(name, tuple(xy[i])) for i, name in enumerate(self.names) if i not in hidden)
        frame = RawMocapFrame(seq, t_ns, bodies)
        due = max(t_ns + round(self.latency_ms(t_ns) * 1e6), self._last_due_ns)  # keep the order
        self._last_due_ns = due
        self._queue.append((due, protocol.encode(frame)))
        return frame

    def skip(self, n: int) -> None:
        """Count n captures that never happened (the plant fell behind): their seq numbers are skipped, as
        frames a real system lost."""
        self.seq += int(n)
        self.skipped += int(n)

    def next_due_ns(self) -> int | None:
        """When the oldest queued frame is due [clock ns], None when none is queued."""
        return self._queue[0][0] if self._queue else None

    def pop_due(self, now_ns: int) -> list[bytes]:
        """The encoded frames due for publication at now_ns, oldest first."""
        out = []
        q = self._queue
        while q and q[0][0] <= now_ns:
            out.append(q.popleft()[1])
        self.published += len(out)
        return out

    def stats(self) -> dict[str, int]:
        return {
            "captured": self.captured,
            "dropped": self.dropped,
            "published": self.published,
            "queued": len(self._queue),
            "occluded_samples": self.occluded_samples,
            "skipped": self.skipped,
        }


# --- Bench --------------------------------------------------------------------------------------------------


def _bench_scene(n_robots: int, spacing_m: float = 0.3) -> tuple[Scene, dict[str, tuple[float, float]]]:
    """N robots on a square grid (spacing 0.3 m) in an arena sized for them; 2 targets and 2 obstacles at
    centres of grid cells (0.21 m from every robot), or outside the grid when it has too few cells."""
    side = math.ceil(math.sqrt(n_robots))
    half = max(1.5, (side + 1) * spacing_m / 2.0 + 0.2)
    origin = -(side - 1) * spacing_m / 2.0
    robots = tuple(RobotSpec(f"r{i + 1}", f"r{i + 1}") for i in range(n_robots))
    positions = {
        r.id: (origin + (i % side) * spacing_m, origin + (i // side) * spacing_m)
        for i, r in enumerate(robots)
    }
    cells = [
        (origin + (i + 0.5) * spacing_m, origin + (j + 0.5) * spacing_m)
        for j in range(side - 1)
        for i in range(side - 1)
    ]
    if len(cells) >= 4:
        spots = [cells[0], cells[len(cells) // 3], cells[2 * len(cells) // 3], cells[-1]]
    else:
        edge = -origin + spacing_m
        spots = [(edge, edge), (-edge, edge), (edge, -edge), (-edge, -edge)]
    targets = (TargetSpec("t1", "t1"), TargetSpec("t2", "t2"))
    positions["t1"], positions["t2"] = spots[0], spots[3]
    obstacles = (ObstacleSpec("o1", spots[1]), ObstacleSpec("o2", spots[2]))
    scene = Scene(robots, targets, obstacles, (-half, half), (-half, half), 0.4)
    return scene, positions


def run_plant_bench(
    robot_counts: Sequence[int] = (10, 25, 50, 100, 200),
    sim_seconds: float = 1.0,
    rate_hz: float = 100.0,
    params: PlantParams | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Wall time of one mocap period of the plant (substeps, separations, frame capture with noise, encode).

    Per robot count: robots on a grid in an arena sized for them, each given a new random velocity setpoint
    (0.3 m/s, any direction) at 10 Hz as agents would, so they also collide; 2 fleeing targets, 2 obstacles.
    After 0.2 s of warm-up, sim_seconds of periods are timed in this process (one core). Returns
    {"rows": [{"robots", "period_ms" (mean), "period_p99_ms", "realtime_factor" (period / mean cost)}],
     "max_robots_at_100hz": the largest count whose mean cost is below the period (0 if none),
     "rate_hz", "substep_hz"}.
    """
    params = params or PlantParams()
    period_s = 1.0 / rate_hz
    rows = []
    for n in robot_counts:
        scene, positions = _bench_scene(int(n))
        plant = Plant(scene, params, seed=seed, positions=positions)
        mocap = MocapEmulator(scene.body_names, MocapParams(rate_hz=rate_hz, noise_mm=1.0), seed=seed)
        rng = np.random.default_rng(seed)
        cmd_every = max(1, round(0.1 / period_s))
        warm = round(0.2 / period_s)
        total = warm + max(1, round(sim_seconds / period_s))
        costs = []
        for k in range(total):
            t0 = time.perf_counter()
            if k % cmd_every == 0:
                angle = rng.uniform(0.0, 2.0 * math.pi, n)
                v = 0.3 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
                for i, rid in enumerate(plant.robot_ids):
                    plant.set_command(rid, v[i])
            plant.advance_to((k + 1) * period_s)
            t_ns = round((k + 1) * period_s * 1e9)
            pos, _ = plant.state()
            mocap.capture(t_ns, pos)
            mocap.pop_due(t_ns)
            if k >= warm:
                costs.append(time.perf_counter() - t0)
        mean_ms = float(np.mean(costs)) * 1e3
        rows.append(
            {
                "robots": int(n),
                "period_ms": mean_ms,
                "period_p99_ms": float(np.percentile(costs, 99)) * 1e3,
                "realtime_factor": period_s * 1e3 / mean_ms,
            }
        )
    ok = [r["robots"] for r in rows if r["period_ms"] < period_s * 1e3]
    return {
        "rows": rows,
        "max_robots_at_100hz": max(ok, default=0),
        "rate_hz": rate_hz,
        "substep_hz": params.substep_hz,
    }
