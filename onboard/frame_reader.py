"""One robot's view of a mocap frame: velocities of the bodies (`VelocityEstimator`) and the split of the frame
into that robot's `WorldView` with its collision-shield neighbours (`FrameReader`), including the shield's
memory of bodies the tracker lost. Shared by the agent (`onboard.agent`), lockstep (`sim.lockstep`) and the
onboard bench; numpy only.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from onboard import protocol, spec
from onboard.controller import WorldView
from onboard.protocol import MocapFrame
from onboard.safety import KIND_CODES, Neighbors

if TYPE_CHECKING:
    from onboard.config import FleetConfig, MissionConfig, RobotConfig

MAX_DIFF_GAP_S = 0.5  # finite-difference velocities only across frames closer than this [s]


class VelocityEstimator:
    """Velocity [m/s] of each body of a frame: the frame's own, else a finite difference over used frames."""

    def __init__(self) -> None:
        self._last: dict[str, tuple[int, tuple[float, float]]] = {}
        self.estimated: set[str] = set()  # ids whose velocity the last update estimated

    def update(self, frame: MocapFrame) -> dict[str, tuple[float, float]]:
        out: dict[str, tuple[float, float]] = {}
        self.estimated = set()
        for b in frame.bodies:
            if b.velocity_mps is not None:
                out[b.id] = b.velocity_mps
            else:
                self.estimated.add(b.id)
                prev = self._last.get(b.id)
                dt_s = (frame.t_ns - prev[0]) * 1e-9 if prev is not None else 0.0
                if prev is not None and 0.0 < dt_s <= MAX_DIFF_GAP_S and b.valid:
                    out[b.id] = (
                        (b.position_m[0] - prev[1][0]) / dt_s,
                        (b.position_m[1] - prev[1][1]) / dt_s,
                    )
                else:
                    out[b.id] = (0.0, 0.0)
            if b.valid:
                self._last[b.id] = (frame.t_ns, b.position_m)
        return out


def _arrays(rows: list[tuple[float, float]]) -> np.ndarray:
    return np.array(rows, dtype=np.float64).reshape(-1, 2)


class FrameReader:
    """Splits a MocapFrame into one robot's WorldView, with radii from the fleet and mission files.

    The collision shield keeps what the tracker lost: a body marked invalid, or gone from the frame, stays a
    neighbour at its last valid pose for `safety.shield_memory_s`, as a static disc grown by the body's top
    speed times the time since it was seen (robots: their type's max_speed_mps; targets: the mission's
    target_max_speed_mps; obstacles: 0). It is kept as an obstacle (full responsibility, no reciprocal
    halving): a robot whose own body is lost holds, so it cannot be counted on to take its half. A moving body
    lost for longer makes `read` refuse the frame, and the robot holds until the body is seen again; a static
    one (top speed 0) is kept at its last pose. A mission obstacle that the frame lacks, or that the tracker
    has never seen valid, stays at its mission position."""

    def __init__(self, robot: RobotConfig, fleet: FleetConfig, mission: MissionConfig) -> None:
        self.robot = robot
        self._memory_s = mission.safety.shield_memory_s
        self._top_speed = {"robot": {}, "target": {}, "obstacle": {}}
        for r in fleet.robots:
            self._top_speed["robot"][r.id] = self._top_speed["robot"][r.body] = r.max_speed_mps
        self._default_top_speed = {
            "robot": spec.ROBOT_MAX_SPEED_MPS,
            "target": mission.target_max_speed_mps,
            "obstacle": 0.0,
        }
        # body id -> (capture time [ns], position [m], radius [m], top speed [m/s]) of its last valid pose
        self._last_seen: dict[str, tuple[int, tuple[float, float], float, float]] = {}
        self._radii = {"robot": {}, "target": {}, "obstacle": {}}
        for r in fleet.robots:
            self._radii["robot"][r.id] = self._radii["robot"][r.body] = r.radius_m
        for t in mission.targets:
            self._radii["target"][t.id] = self._radii["target"][t.body] = t.radius_m
        for o in mission.obstacles:
            self._radii["obstacle"][o.id] = o.radius_m
        self._default_radius = {
            "robot": spec.ROBOT_RADIUS_M,
            "target": spec.TARGET_RADIUS_M,
            "obstacle": spec.OBSTACLE_RADIUS_M,
        }
        self._mission_obstacles = tuple((o.id, o.position_m, o.radius_m) for o in mission.obstacles)
        self._mission_obstacle_ids = frozenset(o.id for o in mission.obstacles)

    def find_ego(self, frame: MocapFrame) -> protocol.MocapBody | None:
        ego = frame.find(self.robot.id)
        if ego is None and self.robot.body != self.robot.id:
            ego = frame.find(self.robot.body)
        return ego if ego is not None and ego.kind == "robot" else None

    def read(
        self, frame: MocapFrame, velocities: dict[str, tuple[float, float]]
    ) -> tuple[WorldView | None, str]:
        """(view, "") or (None, why the robot cannot act on this frame)."""
        ego = self.find_ego(frame)
        if ego is None:
            return None, f"own body {self.robot.id!r} is not in the mocap frame"
        if not ego.valid:
            return None, f"own body {self.robot.id!r} is marked invalid (lost by the tracker)"
        zero = (0.0, 0.0)
        pos: dict[str, list[tuple[float, float]]] = {"robot": [], "target": [], "obstacle": []}
        vel: dict[str, list[tuple[float, float]]] = {"robot": [], "target": [], "obstacle": []}
        valid: dict[str, list[bool]] = {"robot": [], "target": [], "obstacle": []}
        nb_p, nb_v, nb_r, nb_k = [], [], [], []
        in_frame: set[str] = set()
        valid_now: set[str] = {ego.id}
        t_ns, last_seen = frame.t_ns, self._last_seen
        for b in frame.bodies:
            if b is ego:
                continue
            v = velocities.get(b.id, zero) if b.kind != "obstacle" else zero
            pos[b.kind].append(b.position_m)
            vel[b.kind].append(v)
            valid[b.kind].append(b.valid)
            in_frame.add(b.id)
            radius = self._radii[b.kind].get(b.id, self._default_radius[b.kind])
            if b.valid:
                nb_p.append(b.position_m)
                nb_v.append(v)
                nb_r.append(radius)
                nb_k.append(KIND_CODES[b.kind])
                valid_now.add(b.id)
                top = self._top_speed[b.kind].get(b.id, self._default_top_speed[b.kind])
                last_seen[b.id] = (t_ns, b.position_m, radius, top)
            elif b.id not in last_seen:  # invalid since this reader started: how old its pose is, is unknown
                if b.kind != "obstacle":
                    return None, (
                        f"body {b.id!r} is marked invalid and has not been seen valid since this agent "
                        "started: holding until it is"
                    )
                if b.id not in self._mission_obstacle_ids:  # a static body at the pose the frame repeats
                    nb_p.append(b.position_m)
                    nb_v.append(zero)
                    nb_r.append(radius)
                    nb_k.append(KIND_CODES["obstacle"])
        for oid, position, radius in self._mission_obstacles:
            if oid not in in_frame:  # static obstacles of the mission file that the frame lacks
                pos["obstacle"].append(position)
                valid["obstacle"].append(True)
            if oid not in valid_now and oid not in last_seen:  # never tracked: its mission position
                nb_p.append(position)
                nb_v.append(zero)
                nb_r.append(radius)
                nb_k.append(KIND_CODES["obstacle"])
        if len(valid_now) <= len(last_seen):  # a body seen before is lost now (invalid or gone)
            for bid, (t_seen, p_seen, radius, top) in last_seen.items():
                if bid in valid_now:
                    continue
                age_s = max(t_ns - t_seen, 0) * 1e-9
                if age_s > self._memory_s and top > 0.0:  # a static body cannot have moved: kept
                    return None, (
                        f"body {bid!r} lost for {age_s:.1f} s, longer than safety.shield_memory_s "
                        f"({self._memory_s:g} s): holding until it is seen again"
                    )
                nb_p.append(p_seen)
                nb_v.append(zero)
                nb_r.append(radius + top * age_s)
                nb_k.append(KIND_CODES["obstacle"])
        neighbors = Neighbors(nb_p, nb_v, nb_r, nb_k)
        view = WorldView(
            ego_p=np.array(ego.position_m, dtype=np.float64),
            ego_v=np.array(velocities.get(ego.id, zero), dtype=np.float64),
            robot_pos=_arrays(pos["robot"]),
            robot_vel=_arrays(vel["robot"]),
            robot_valid=np.array(valid["robot"], dtype=bool),
            target_pos=_arrays(pos["target"]),
            target_vel=_arrays(vel["target"]),
            target_valid=np.array(valid["target"], dtype=bool),
            obstacle_pos=_arrays(pos["obstacle"]),
            obstacle_valid=np.array(valid["obstacle"], dtype=bool),
            neighbors=neighbors,
        )
        return view, ""
