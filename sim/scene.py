"""What the simulated plant holds and how it is set up: the physics parameters (`PlantParams`), the robots,
targets, obstacles and arena of a scene (`RobotSpec`, `TargetSpec`, `ObstacleSpec`, `Scene`, built from the
fleet and mission files by `Scene.from_configs`), and `spawn_layout`, which draws non-overlapping start
positions. These are plain values, checked when made (ConfigError), that need no pymunk; the pymunk world
built from them is `sim.plant.Plant`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from onboard.errors import ConfigError
from onboard.heading import COMMAND_FRAMES
from onboard.spec import DAMPING, DT_S, MASS_KG, SPAWN_SIDE_M
from onboard.targets import DEFAULT_TARGETS, TargetDynamics, parse_targets

if TYPE_CHECKING:
    from onboard.config import FleetConfig, MissionConfig

__all__ = [
    "ObstacleSpec",
    "PlantParams",
    "RobotSpec",
    "Scene",
    "TargetSpec",
    "spawn_layout",
]


# --- Configuration ------------------------------------------------------------------------------------------


def _check(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


@dataclass(frozen=True)
class PlantParams:
    """Physics of the plant (the `sim.plant` module doc says why each default)."""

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
    """One robot: fleet id, mocap body name, disc radius [m], speed [m/s] and acceleration [m/s^2] limits,
    and the frame its base takes velocity commands in (onboard.heading: "world" or "body")."""

    id: str
    body: str
    radius_m: float = 0.05
    max_speed_mps: float = 1.0
    max_accel_mps2: float = 8.0
    command_frame: str = "world"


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
        for r in self.robots:
            _check(
                r.command_frame in COMMAND_FRAMES,
                f"robot {r.id}: command_frame must be one of {', '.join(COMMAND_FRAMES)}, got {r.command_frame!r}",
            )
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
                RobotSpec(r.id, r.body, r.radius_m, r.max_speed_mps, r.max_accel_mps2, r.command_frame)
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
