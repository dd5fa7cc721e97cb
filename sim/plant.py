"""The simulated plant without zenoh: pymunk robots, fleeing targets, obstacles and walls.

Stands in for the robots' bases and the motion capture system in HIL runs; the zenoh process around it is
`sim.plant_node`. Everything here can be stepped in-process, for tests and benches. The scene it holds and its
physics parameters are `sim.scene` (`Scene`, `PlantParams`); the mocap emulator that turns its positions into
frames is `sim.mocap`; its bench is `sim.bench_plant`.

World (SI units, world frame, z up; pymunk Space without gravity, no built-in damping):

- **Robots**: dynamic discs (radius from fleet.yaml) of `robot_mass_kg` = 1 kg (a small omni base of 10 cm
  diameter with its battery), rotation locked (an omnidirectional base translates without turning). Each
  keeps the heading it starts with (`headings` of the plant: 0 unless given; no rotation dynamics) and
  tracks its velocity setpoint through a first-order lag with time constant `motor_tau_s` (50 ms: the
  velocity loop of a small wheeled base settles within one 0.1 s policy step, as the training dynamics
  assume) and a force limit m * max_accel_mps2 of the robot's type (8 m/s^2 in deploy/fleet.yaml, above the
  7.5 m/s^2 the training dynamics can ask for). The force of one substep of dt is the one that moves the
  velocity by the exact first-order step: F = m (v_set - v) (1 - exp(-dt / tau)) / dt, clipped to the limit.
  The setpoint is the newest command's velocity (clipped to the type's max_speed_mps) while the command is
  fresher than `cmd_timeout_s` (0.3 s, three policy periods) and its mode is "run"; otherwise (no command
  yet, a stale one, hold/stop/estop) the setpoint is zero: the base brakes to a stop at its force limit.
  A setpoint in the body frame (`set_command(..., frame="body")`: the commands of a robot whose command_frame
  is body) is turned into the world frame by the robot's heading: v_world = R(yaw) v_body (`onboard.heading`).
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

Outputs: positions and velocities; headings (`headings`: each body's pymunk angle, wrapped to [-pi, pi];
the plant has no angular command and the rotation is locked, so they stay at the start headings, 0 unless
given, and the raw mocap frames carry them as a real system's rigid-body yaw); contact events (a pymunk
`begin` callback per pair of kinds: one event per new touch of two shapes, counted per kind and per pair);
minimum surface gaps [m] (centre distance minus both radii, negative when overlapping) between robots,
robot-obstacle, robot-target and robot-wall, now and since the last reset, checked after every `advance_to`.

Mocap (`sim.mocap.MocapEmulator`): raw frames of the positions and headings per capture, with noise, dropout,
a publication delay and fault windows (occlusion, dropout bursts, extra latency, a noise change).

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

import math
from collections.abc import Mapping, Sequence
from typing import Any

import msgspec
import numpy as np
import pymunk
import pymunk.batch

from onboard import protocol
from onboard.errors import ConfigError
from onboard.heading import BODY, COMMAND_FRAMES, WORLD, to_world
from onboard.messages import CONTROL_ACTIONS, PlantControl, PlantTruth, decode, encode
from sim.escape import make_escape
from sim.scene import PlantParams, Scene, spawn_layout

__all__ = [
    "CONTACT_KINDS",
    "CONTROL_ACTIONS",
    "Plant",
    "PlantControl",
    "decode_control",
    "decode_truth",
    "encode_control",
    "encode_truth",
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


# --- The plant ----------------------------------------------------------------------------------------------


class Plant:
    """The pymunk world of one scene; advance it with `advance_to(t_s)` (simulated seconds since creation).

    positions: optional explicit start centres {robot or target id: (x, y)} [m]; the others spawn at random
    from `seed` (non-overlapping, in the spawn square, clear of the obstacles and of the given ones).
    headings: optional start headings {robot or target id (or mocap name): yaw [rad, about world z]}, kept
    over every reset; the others start at 0.
    """

    def __init__(
        self,
        scene: Scene,
        params: PlantParams | None = None,
        *,
        seed: int = 0,
        positions: Mapping[str, Sequence[float]] | None = None,
        headings: Mapping[str, float] | None = None,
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
        self._start_yaw = self._start_headings(headings or {})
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
        for body, p, yaw in zip(self._bodies, start, self._start_yaw, strict=True):
            body.position = (float(p[0]), float(p[1]))
            body.angle = float(yaw)  # the start heading (rotation is locked: it stays)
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

    def _start_headings(self, given: Mapping[str, float]) -> np.ndarray:
        """(N + K,) start heading [rad] of each robot and target: the given ones, 0 for the others."""
        yaw = np.zeros(self.n_robots + self.n_targets)
        for key, value in given.items():
            i = self._index.get(key)
            if i is None:
                raise ConfigError(
                    f"headings: no robot or target {key!r} in the plant (it has {', '.join(self.ids)})"
                )
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"headings: {key}: expected a finite yaw [rad], got {value!r}")
            yaw[i] = math.atan2(math.sin(value), math.cos(value))
        return yaw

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

    def headings(self) -> np.ndarray:
        """(N + K,) heading [rad, in [-pi, pi]] of the robots then the targets: each pymunk body's angle."""
        a = np.array([b.angle for b in self._bodies], dtype=np.float64)
        return np.arctan2(np.sin(a), np.cos(a))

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
        self,
        robot_id: str,
        velocity_mps: Sequence[float],
        mode: str = "run",
        t_s: float | None = None,
        frame: str = WORLD,
    ) -> None:
        """The base's new setpoint [m/s, in `frame`], received at plant time t_s (default now).

        mode "run" tracks it; "hold", "stop" and "estop" brake to zero. frame "body": the setpoint is in the
        robot's body frame and turned by its heading now (v_world = R(yaw) v_body); in-process callers may
        give any robot world-frame setpoints (the plant node takes a robot's commands only in its
        command_frame, as its base would). The setpoint is clipped to the robot type's max speed. KeyError
        for a robot the plant does not have, ValueError for a bad setpoint, mode or frame.
        """
        i = self._robot_index.get(robot_id)
        if i is None:
            raise KeyError(f"no robot {robot_id!r} in the plant")
        v = np.asarray(velocity_mps, dtype=np.float64).reshape(-1)
        if v.size != 2 or not np.all(np.isfinite(v)):
            raise ValueError(f"velocity setpoint must be 2 finite numbers, got {velocity_mps!r}")
        if mode not in protocol.COMMAND_MODES:
            raise ValueError(f"mode must be one of {protocol.COMMAND_MODES}, got {mode!r}")
        if frame not in COMMAND_FRAMES:
            raise ValueError(f"frame must be one of {COMMAND_FRAMES}, got {frame!r}")
        if frame == BODY:
            v = np.array(to_world((float(v[0]), float(v[1])), self._bodies[i].angle))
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
