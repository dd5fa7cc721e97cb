"""Constants and layouts shared by the trainer, the simulator and the robots.

Everything here is a contract: the observation layout and the action table are stamped into every exported
ONNX model, and the agent refuses a model whose stamp differs from `OBS_LAYOUT_VERSION` below.
"""

from __future__ import annotations

import math

import numpy as np

# --- Physics of the training environment (openai/multiagent-particle-envs core.py, paper IV-A) ---------------
DT_S = 0.1  # policy and physics step [s]
DAMPING = 0.25  # MPE damping: v <- (1 - damping) v + F/m dt
ACCEL_MPS2 = 5.0  # MPE "sensitivity": force of one discrete action, mass 1 [m/s^2]
CONTACT_FORCE = 100.0  # MPE soft contact force
CONTACT_MARGIN = 1e-3  # MPE soft contact margin [m]
MASS_KG = 1.0
ROBOT_MAX_SPEED_MPS = 1.0

# --- Freshness of mocap frames (the robots' watchdog and the ground's success judge) ------------------------
# A frame older than this many policy periods is stale: an agent in RUNNING holds, the ground station judges
# no success on it, and the shield's look-ahead by the frame's age is capped there.
STALE_FRAME_PERIODS = 3

# --- Geometry and task (paper II, III-C, IV-A, IV-B) ----------------------------------------------------------
ROBOT_RADIUS_M = 0.05
TARGET_RADIUS_M = 0.05
OBSTACLE_RADIUS_M = 0.08
VISUAL_RADIUS_M = 1.6  # D^o: an entity is visible when its centre is within this distance
SPAWN_SIDE_M = 2.0  # everything spawns uniformly in a 2 x 2 m square centred at the origin
TARGET_BOX_SIDE_M = 3.0  # targets are confined to a 3 x 3 m square centred at the origin
RHO_M = 0.2  # encirclement radius rho
D_THRED_M = 0.05  # success tolerance D_thred
D_UNCOMFORTABLE_M = 0.05  # D of eq. (6)
K1 = 15.0  # k1 of eq. (6)
B_MIN = 3  # minimum group size B
T_MAX_STEPS = 50  # episode length limit

# --- Actions (MPE discrete convention) ------------------------------------------------------------------------
N_ACTIONS = 5
# Unit acceleration direction of each discrete action: 0 no-op, 1 +x, 2 -x, 3 +y, 4 -y.
ACTION_DIRECTIONS = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def velocity_setpoint(v_mps: np.ndarray, action: np.ndarray | int) -> np.ndarray:
    """Velocity after one step of the training dynamics without contacts: v' = clip(0.75 v + a dt).

    v_mps: (..., 2) current velocity [m/s, world frame]; action: (...) discrete action index.
    The robot uses this to turn the policy's discrete action into the setpoint it sends to its base.
    """
    if isinstance(action, (int, np.integer)) and len(v_mps) == 2 and np.ndim(v_mps) == 1:
        return _velocity_setpoint_one(float(v_mps[0]), float(v_mps[1]), int(action))
    v = np.asarray(v_mps, dtype=np.float64)
    a = ACTION_DIRECTIONS[np.asarray(action)] * (ACCEL_MPS2 / MASS_KG)
    v_new = (1.0 - DAMPING) * v + a * DT_S
    speed = np.linalg.norm(v_new, axis=-1, keepdims=True)
    scale = np.where(speed > ROBOT_MAX_SPEED_MPS, ROBOT_MAX_SPEED_MPS / np.maximum(speed, 1e-12), 1.0)
    return v_new * scale


_ACTION_ACCEL = tuple(
    (float(x) * ACCEL_MPS2 / MASS_KG, float(y) * ACCEL_MPS2 / MASS_KG) for x, y in ACTION_DIRECTIONS
)


def _velocity_setpoint_one(vx: float, vy: float, action: int) -> np.ndarray:
    """velocity_setpoint of one robot in plain floats (the agent's per-tick call; numpy on 2-vectors costs
    ~60 us a call, this ~4 us). The same arithmetic; the norm may differ from np.linalg.norm by an ulp."""
    ax, ay = _ACTION_ACCEL[action]
    nx, ny = (1.0 - DAMPING) * vx + ax * DT_S, (1.0 - DAMPING) * vy + ay * DT_S
    speed = math.sqrt(nx * nx + ny * ny)
    if speed > ROBOT_MAX_SPEED_MPS:
        scale = ROBOT_MAX_SPEED_MPS / max(speed, 1e-12)
        nx, ny = nx * scale, ny * scale
    return np.array((nx, ny))


# --- Observation layout ---------------------------------------------------------------------------------------
# Version 1. Per robot i, all float32, world frame, SI units:
#   ego        (4,)      [p_x, p_y, v_x, v_y] of robot i (absolute, as the paper's s_i^s = [p_i, v_i])
#   robots     (R, 4)    other robots: [p_j - p_i, v_j - v_i]
#   robots_mask (R,)     1.0 where the slot holds a visible robot, else 0.0 (and the slot's features are 0)
#   targets    (K, 4)    targets: [p_k - p_i, v_k - v_i]
#   targets_mask (K,)
#   obstacles  (L, 2)    obstacles: [p_l - p_i]
#   obstacles_mask (L,)
# Slots are filled with visible entities (existing, valid, centre within VISUAL_RADIUS_M) in order of increasing
# distance; ties keep index order. R, K, L are the padded sizes: a model accepts any padded size (the entity
# axes are dynamic in the ONNX graph), and padding larger only adds masked slots.
OBS_LAYOUT_VERSION = 1
OBS_KEYS = ("ego", "robots", "robots_mask", "targets", "targets_mask", "obstacles", "obstacles_mask")
EGO_DIM = 4
ROBOT_FEAT_DIM = 4
TARGET_FEAT_DIM = 4
OBSTACLE_FEAT_DIM = 2
