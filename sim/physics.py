"""Batched MPE particle physics (openai/multiagent-particle-envs `multiagent/core.py`) in float64, no loops.

One step, for every entity e of every episode of the batch (paper IV-A):

    F_e = u_e + sum_{c != e} f_contact(e, c)           u_e: action force (0 for landmarks)
    f_contact(e, c) = contact_force * (p_e - p_c) / |p_e - p_c| * penetration(e, c)
    penetration(e, c) = k * logaddexp(0, -(|p_e - p_c| - r_e - r_c) / k)   (by `softplus` below, for speed)
    v_e <- v_e * (1 - damping) + F_e / m * dt           only movable entities
    v_e <- v_e / |v_e| * max_speed_e   if |v_e| > max_speed_e
    p_e <- p_e + v_e * dt                               MPE's original order: new velocity, then position

Like MPE, every pair of colliding entities exchanges a (soft, usually vanishing) contact force; immovable
entities (obstacles, MPE landmarks) feel none and keep their state. One deliberate difference: two entities
at exactly the same point push each other with zero force here, where MPE divides by zero and yields NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.spec import (
    ACCEL_MPS2,
    ACTION_DIRECTIONS,
    CONTACT_FORCE,
    CONTACT_MARGIN,
    DAMPING,
    DT_S,
    MASS_KG,
)

__all__ = ["MpePhysics", "PhysicsParams", "action_force", "softplus"]


@dataclass(frozen=True)
class PhysicsParams:
    """Constants of the MPE world (its `World.__init__` defaults; mass of `Entity.initial_mass`)."""

    dt_s: float = DT_S  # integration step [s]
    damping: float = DAMPING  # fraction of velocity lost per step
    contact_force: float = CONTACT_FORCE  # soft contact stiffness [N per m of penetration]
    contact_margin_m: float = CONTACT_MARGIN  # softness k of the logaddexp penetration [m]
    mass_kg: float = MASS_KG  # mass of every movable entity [kg]


def action_force(actions: np.ndarray) -> np.ndarray:
    """Force [N] of discrete MPE actions: unit direction (spec.ACTION_DIRECTIONS) times sensitivity 5.0.

    actions: (...) int in [0, N_ACTIONS). Returns (..., 2) float64. MPE's discrete-action path builds
    u = [a1 - a2, a3 - a4] and multiplies by `sensitivity` (5.0); the force is then u (mass 1).
    """
    return ACTION_DIRECTIONS[np.asarray(actions)] * ACCEL_MPS2


# exp() of arguments below this returns subnormals, which are slow on x86: such terms (pairs more than 0.7 m
# apart, where MPE's force is below 1e-305 N) are flushed to exactly 0.
_EXP_FLOOR = -700.0
# log1p(e) rounds to e in float64 for e below this, so it need not be evaluated there.
_LOG1P_EXACT_BELOW = 1e-17


def softplus(x: np.ndarray) -> np.ndarray:
    """np.logaddexp(0, x) by numpy's own formula, max(x, 0) + log1p(exp(-|x|)), about 4x faster.

    numpy's logaddexp is a scalar loop; this uses the vectorized exp and evaluates log1p only where it
    differs from its argument. Differences from np.logaddexp: a few ulp, and values below exp(-700) ~ 1e-304
    flushed to 0, far below what any float64 state of order 1e-3..1 can resolve.
    """
    e = np.exp(np.maximum(-np.abs(x), _EXP_FLOOR))
    e = np.where(e > np.exp(_EXP_FLOOR), e, 0.0)
    big = e > _LOG1P_EXACT_BELOW
    if big.any():
        e[big] = np.log1p(e[big])
    return np.maximum(x, 0.0) + e


class MpePhysics:
    """MPE integrator for a fixed entity layout, batched over episodes.

    sizes_m: (E,) entity radii [m]; movable: (E,) bool (False for obstacles, which get no update);
    collide: (E,) bool, entities that take part in contacts (default all).
    """

    def __init__(
        self,
        sizes_m: np.ndarray,
        movable: np.ndarray,
        collide: np.ndarray | None = None,
        params: PhysicsParams | None = None,
    ) -> None:
        self.params = params or PhysicsParams()
        self.sizes_m = np.asarray(sizes_m, dtype=np.float64)
        e = self.sizes_m.shape[0]
        self.movable = np.asarray(movable, dtype=bool).reshape(e)
        collide = np.ones(e, dtype=bool) if collide is None else np.asarray(collide, dtype=bool).reshape(e)
        # Pairs a < b as in MPE's double loop, without those that can exert no force on a movable entity.
        ia, ib = np.triu_indices(e, k=1)
        keep = collide[ia] & collide[ib] & (self.movable[ia] | self.movable[ib])
        self._ia, self._ib = ia[keep], ib[keep]
        self._dist_min = self.sizes_m[self._ia] + self.sizes_m[self._ib]
        # Incidence (P, E): +1 on a (force +f), -1 on b (force -f); one matmul sums pair forces per entity.
        inc = np.zeros((len(self._ia), e))
        inc[np.arange(len(self._ia)), self._ia] = 1.0
        inc[np.arange(len(self._ia)), self._ib] = -1.0
        self._incidence = inc
        self._fixed = np.flatnonzero(~self.movable)

    @property
    def n_entities(self) -> int:
        return self.sizes_m.shape[0]

    def contact_forces(self, pos: np.ndarray) -> np.ndarray:
        """Sum of MPE soft contact forces [N] on each entity: (B, E, 2) from positions pos (B, E, 2) [m]."""
        b, e = pos.shape[:2]
        if len(self._ia) == 0:
            return np.zeros((b, e, 2))
        p = self.params
        # x and y kept apart: numpy is slow on a broadcast trailing axis of length 2.
        dx = pos[:, self._ia, 0] - pos[:, self._ib, 0]  # (B, P): p_a - p_b
        dy = pos[:, self._ia, 1] - pos[:, self._ib, 1]
        dist = np.sqrt(dx * dx + dy * dy)
        k = p.contact_margin_m
        penetration = softplus(-(dist - self._dist_min) / k) * k
        scale = p.contact_force * penetration / np.where(dist > 0.0, dist, np.inf)  # 0 for coincident centres
        out = np.empty((b, e, 2))
        # Force on a is +scale * (p_a - p_b), on b its negative: (B, P) @ (P, E) sums them per entity.
        out[..., 0] = (dx * scale) @ self._incidence
        out[..., 1] = (dy * scale) @ self._incidence
        return out

    def step(
        self,
        pos: np.ndarray,
        vel: np.ndarray,
        force: np.ndarray,
        max_speed_mps: np.ndarray,
        max_axis_speed_mps: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One MPE step; returns new (pos, vel), leaving the inputs untouched.

        pos, vel: (B, E, 2) [m], [m/s]; force: (B, E, 2) applied (action) force [N], ignored for immovable
        entities; max_speed_mps: (B, E) or (E,) speed cap (np.inf for none); max_axis_speed_mps: optional
        (B, E) or (E,) cap on each velocity component (np.inf for none), applied after the norm cap and,
        like it, before the position update (the targets' `axis` limit, onboard.targets).
        """
        p = self.params
        total = force + self.contact_forces(pos)
        v_new = vel * (1.0 - p.damping) + (total / p.mass_kg) * p.dt_s
        speed = np.sqrt(v_new[..., 0] * v_new[..., 0] + v_new[..., 1] * v_new[..., 1])
        cap = np.broadcast_to(np.asarray(max_speed_mps, dtype=np.float64), speed.shape)
        over = speed > cap
        if over.any():
            # MPE's own expression, v / |v| * max_speed, on the capped entities only.
            v_new[over] = v_new[over] / speed[over][:, None] * cap[over][:, None]
        if max_axis_speed_mps is not None:
            axis_cap = np.broadcast_to(np.asarray(max_axis_speed_mps, dtype=np.float64), speed.shape)[
                ..., None
            ]
            np.clip(v_new, -axis_cap, axis_cap, out=v_new)
        p_new = pos + v_new * p.dt_s
        if self._fixed.size:  # immovable entities keep their state
            v_new[:, self._fixed] = vel[:, self._fixed]
            p_new[:, self._fixed] = pos[:, self._fixed]
        return p_new, v_new
