"""The policy's observation (layout v1 of onboard/spec.py): one robot's view, and every view of a batch.

The same slot-filling code serves both forms, so the robot sees exactly the numbers the policy saw in
training: an entity is visible when it is valid (exists) and its centre lies within VISUAL_RADIUS_M of the
ego robot's centre; visible entities fill the padded slots in order of increasing distance (a stable sort,
so equal distances keep index order); the remaining slots are masked (mask 0.0, features 0.0). A pad larger
than the number of entities only adds masked slots; a pad smaller keeps the nearest visible ones.

Numpy only: this module runs on the robot.
"""

from __future__ import annotations

import math

import numpy as np

from onboard.spec import (
    EGO_DIM,
    OBSTACLE_FEAT_DIM,
    ROBOT_FEAT_DIM,
    TARGET_FEAT_DIM,
    VISUAL_RADIUS_M,
)

__all__ = ["build_observation", "build_observations", "observation_shapes"]


def observation_shapes(pads: tuple[int, int, int]) -> dict[str, tuple[int, ...]]:
    """Per-robot shape of each observation key for padded sizes pads = (R, K, L)."""
    r, k, l = (int(p) for p in pads)
    return {
        "ego": (EGO_DIM,),
        "robots": (r, ROBOT_FEAT_DIM),
        "robots_mask": (r,),
        "targets": (k, TARGET_FEAT_DIM),
        "targets_mask": (k,),
        "obstacles": (l, OBSTACLE_FEAT_DIM),
        "obstacles_mask": (l,),
    }


def _slots(
    src_pos: np.ndarray,
    src_vel: np.ndarray | None,
    valid: np.ndarray,
    ego_pos: np.ndarray,
    ego_vel: np.ndarray,
    pad: int,
    exclude_self: bool = False,
    radius: float = VISUAL_RADIUS_M,
) -> tuple[np.ndarray, np.ndarray]:
    """Fill `pad` slots per viewer with the visible entities, nearest first. Shared by both forms.

    src_pos, src_vel: (B, M, 2) entity positions [m] and velocities [m/s] (src_vel None: positions only);
    valid: (B, M) bool; ego_pos, ego_vel: (B, N, 2) the viewers. exclude_self: entity i is viewer i (robots).
    radius: the visual radius [m]; math.inf makes every valid entity visible.
    Returns (slots (B, N, pad, F) float32 with F = 2 or 4: [p - p_i(, v - v_i)], mask (B, N, pad) float32).
    """
    b, m = src_pos.shape[:2]
    n = ego_pos.shape[1]
    f = 2 if src_vel is None else 4
    slots = np.zeros((b, n, pad, f), dtype=np.float32)
    mask = np.zeros((b, n, pad), dtype=np.float32)
    n_fill = min(pad, m - 1 if exclude_self else m)
    if n_fill <= 0:
        return slots, mask
    # x and y kept apart: numpy is slow on a broadcast trailing axis of length 2.
    rel_x = src_pos[:, None, :, 0] - ego_pos[:, :, None, 0]  # (B, N, M): p_j - p_i
    rel_y = src_pos[:, None, :, 1] - ego_pos[:, :, None, 1]
    dist = np.sqrt(rel_x * rel_x + rel_y * rel_y)
    visible = (dist <= radius) & valid[:, None, :]
    if exclude_self:
        visible &= ~np.eye(n, m, dtype=bool)
    # Invisible entities sort after every visible one; the stable sort keeps index order for equal distances.
    key = np.where(visible, dist, np.inf)
    if m == 2:  # the usual K = 2 targets and L = 2 obstacles: one comparison is the whole stable sort
        second_first = key[..., 1] < key[..., 0]
        order = np.stack([second_first, ~second_first], axis=-1).astype(np.intp)[..., :n_fill]
    else:
        order = np.argsort(key, axis=-1, kind="stable")[..., :n_fill]
    flat = order + (np.arange(b * n) * m).reshape(b, n, 1)  # index into the flattened (B, N, M) axes
    shown = visible.reshape(-1)[flat]  # (B, N, n_fill)
    slots[:, :, :n_fill, 0] = np.where(shown, rel_x.reshape(-1)[flat], 0.0)
    slots[:, :, :n_fill, 1] = np.where(shown, rel_y.reshape(-1)[flat], 0.0)
    if src_vel is not None:
        src_index = order + (np.arange(b) * m).reshape(b, 1, 1)  # index into the flattened (B, M) axes
        vx, vy = src_vel[..., 0].reshape(-1), src_vel[..., 1].reshape(-1)
        slots[:, :, :n_fill, 2] = np.where(shown, vx[src_index] - ego_vel[:, :, None, 0], 0.0)
        slots[:, :, :n_fill, 3] = np.where(shown, vy[src_index] - ego_vel[:, :, None, 1], 0.0)
    mask[:, :, :n_fill] = shown
    return slots, mask


def _as_valid(valid: np.ndarray | None, shape: tuple[int, ...]) -> np.ndarray:
    if valid is None:
        return np.ones(shape, dtype=bool)
    v = np.asarray(valid, dtype=bool)
    if v.shape != shape:
        raise ValueError(f"validity mask has shape {v.shape}, expected {shape}")
    return v


def build_observation(
    ego_pos: np.ndarray,
    ego_vel: np.ndarray,
    robot_pos: np.ndarray,
    robot_vel: np.ndarray,
    robot_valid: np.ndarray | None,
    target_pos: np.ndarray,
    target_vel: np.ndarray,
    target_valid: np.ndarray | None,
    obstacle_pos: np.ndarray,
    obstacle_valid: np.ndarray | None,
    pads: tuple[int, int, int],
) -> dict[str, np.ndarray]:
    """One robot's observation, as the robot computes it each tick.

    ego_pos, ego_vel: (2,) own position [m] and velocity [m/s], world frame.
    robot_pos, robot_vel: (M, 2) the OTHER robots; target_pos, target_vel: (K0, 2); obstacle_pos: (L0, 2).
    *_valid: (count,) bool, False for a body that is absent (e.g. lost by mocap); None means all valid.
    pads: (R, K, L) padded slot counts. Returns float32 arrays shaped as `observation_shapes(pads)`.
    """
    r_pad, k_pad, l_pad = (int(p) for p in pads)
    p = np.asarray(ego_pos, dtype=np.float64).reshape(2)
    v = np.asarray(ego_vel, dtype=np.float64).reshape(2)
    rp = np.asarray(robot_pos, dtype=np.float64).reshape(-1, 2)
    rv = np.asarray(robot_vel, dtype=np.float64).reshape(-1, 2)
    tp = np.asarray(target_pos, dtype=np.float64).reshape(-1, 2)
    tv = np.asarray(target_vel, dtype=np.float64).reshape(-1, 2)
    op = np.asarray(obstacle_pos, dtype=np.float64).reshape(-1, 2)
    if rv.shape != rp.shape or tv.shape != tp.shape:
        raise ValueError("velocity arrays must match their position arrays")
    ego = (float(p[0]), float(p[1]), float(v[0]), float(v[1]))
    robots, robots_mask = _slots_one(ego, rp, rv, _as_valid(robot_valid, (len(rp),)), r_pad)
    targets, targets_mask = _slots_one(ego, tp, tv, _as_valid(target_valid, (len(tp),)), k_pad)
    obstacles, obstacles_mask = _slots_one(ego, op, None, _as_valid(obstacle_valid, (len(op),)), l_pad)
    return {
        "ego": np.concatenate([p, v]).astype(np.float32),
        "robots": robots,
        "robots_mask": robots_mask,
        "targets": targets,
        "targets_mask": targets_mask,
        "obstacles": obstacles,
        "obstacles_mask": obstacles_mask,
    }


def _slots_one(
    ego: tuple[float, float, float, float],
    src_pos: np.ndarray,
    src_vel: np.ndarray | None,
    valid: np.ndarray,
    pad: int,
) -> tuple[np.ndarray, np.ndarray]:
    """`_slots` for one viewer in plain floats (the robot's per-tick call: a handful of entities, where numpy's
    per-call cost dominated, ~230 us a tick). The same float64 arithmetic (difference, then sqrt(dx dx +
    dy dy)), the same visibility test and the same stable order, so the same float32 numbers;
    tests/onboard/test_observation.py checks it against the batched form."""
    feat = 2 if src_vel is None else 4
    slots = np.zeros((pad, feat), dtype=np.float32)
    mask = np.zeros(pad, dtype=np.float32)
    if pad <= 0 or len(src_pos) == 0:
        return slots, mask
    px, py, vx, vy = ego
    shown = []
    for j, ((x, y), ok) in enumerate(zip(src_pos.tolist(), valid.tolist(), strict=True)):
        dx, dy = x - px, y - py
        dist = math.sqrt(dx * dx + dy * dy)
        if ok and dist <= VISUAL_RADIUS_M:
            shown.append((dist, j, dx, dy))
    shown.sort(key=lambda e: e[0])  # stable: equal distances keep index order
    vel = src_vel.tolist() if src_vel is not None else None
    for s, (_, j, dx, dy) in enumerate(shown[:pad]):
        slots[s] = (dx, dy) if vel is None else (dx, dy, vel[j][0] - vx, vel[j][1] - vy)
        mask[s] = 1.0
    return slots, mask


def build_observations(
    robot_pos: np.ndarray,
    robot_vel: np.ndarray,
    target_pos: np.ndarray,
    target_vel: np.ndarray,
    obstacle_pos: np.ndarray,
    pads: tuple[int, int, int],
    robot_valid: np.ndarray | None = None,
    target_valid: np.ndarray | None = None,
    obstacle_valid: np.ndarray | None = None,
    *,
    radius: float = VISUAL_RADIUS_M,
) -> dict[str, np.ndarray]:
    """Every robot's observation for a batch of worlds (the vectorized env's form).

    robot_pos, robot_vel: (B, N, 2); target_pos, target_vel: (B, K0, 2); obstacle_pos: (B, L0, 2), world
    frame, [m] and [m/s]. *_valid: (B, count) bool or None (all valid). Robot i's view excludes robot i.
    Returns float32 arrays with leading axes (B, N), equal number for number to `build_observation`.
    radius: the visual radius [m], VISUAL_RADIUS_M as on the robot; math.inf gives the view without a
    radius (`sim.comm_policy.global_observations`).
    """
    r_pad, k_pad, l_pad = (int(p) for p in pads)
    rp = np.asarray(robot_pos, dtype=np.float64)
    rv = np.asarray(robot_vel, dtype=np.float64)
    tp = np.asarray(target_pos, dtype=np.float64)
    tv = np.asarray(target_vel, dtype=np.float64)
    op = np.asarray(obstacle_pos, dtype=np.float64)
    b, n = rp.shape[:2]
    k0, l0 = tp.shape[1], op.shape[1]

    robots, robots_mask = _slots(
        rp, rv, _as_valid(robot_valid, (b, n)), rp, rv, r_pad, exclude_self=True, radius=radius
    )
    targets, targets_mask = _slots(tp, tv, _as_valid(target_valid, (b, k0)), rp, rv, k_pad, radius=radius)
    obstacles, obstacles_mask = _slots(
        op, None, _as_valid(obstacle_valid, (b, l0)), rp, rv, l_pad, radius=radius
    )

    return {
        "ego": np.concatenate([rp, rv], axis=-1).astype(np.float32),
        "robots": robots,
        "robots_mask": robots_mask,
        "targets": targets,
        "targets_mask": targets_mask,
        "obstacles": obstacles,
        "obstacles_mask": obstacles_mask,
    }
