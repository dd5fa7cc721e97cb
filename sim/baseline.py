"""Scripted baselines on the batched world: MECA-NODRL (paper IV-A) and a uniform random policy."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import numpy as np

from onboard.spec import (
    B_MIN,
    D_THRED_M,
    N_ACTIONS,
    OBSTACLE_RADIUS_M,
    RHO_M,
    ROBOT_MAX_SPEED_MPS,
    ROBOT_RADIUS_M,
    TARGET_RADIUS_M,
    velocity_setpoint,
)
from sim.orca import orca_lines, solve_velocities
from sim.task import Assigner, desired_spacing
from sim.world import WorldState

# Slot matching enumerates every permutation of a group up to this size (5! = 120); larger groups loop over
# scipy's linear_sum_assignment per episode and candidate phase (slow, but only for groups of 6 or more).
_MAX_PERMUTATION_GROUP = 5


@dataclass(frozen=True)
class NodrlConfig:
    """Settings of `NodrlPolicy` beyond the slot radius; defaults tuned on static targets, N=6 K=2 L=2."""

    b_min: int = B_MIN  # minimum group size of the assignment
    gain_per_s: float = 6.0  # P gain from slot error [m] to preferred velocity [m/s]
    max_speed_mps: float = ROBOT_MAX_SPEED_MPS  # cap of the preferred and ORCA velocities
    target_feedforward: bool = True  # add the target's velocity to the preferred velocity
    time_horizon_s: float = 0.2  # ORCA horizon for robots and targets
    time_horizon_obst_s: float = 0.2  # ORCA horizon for obstacles
    # ORCA horizon against the targets (None: time_horizon_s), so that the robot-robot horizon can change alone
    # (a DAgger stage's expert_robot_horizon_s keeps the targets at 0.2 s). Shortening only this one did not
    # change success at target speed 0.8 (a sweep of the two horizons); shortening the robot-robot one did (46% -> 76%).
    time_horizon_target_s: float | None = None
    safety_margin_m: float = 0.03  # added to the robot radius in ORCA and in the blocked-slot test
    neighbor_dist_m: float = 1.0  # ORCA ignores robots and targets farther than this
    n_phase_candidates: int = 8  # uniform ring phases tried besides the previous and member-aligned ones
    phase_hysteresis_m: float = 0.02  # matching cost bonus [m] of keeping last step's ring phase
    blocked_slot_penalty_m: float = 1.0  # matching cost [m] of a slot inside an obstacle or another target
    safe_quantization: bool = False  # penalise actions whose velocity violates ORCA half-planes
    unsafe_penalty: float = 1.0  # weight of that violation [(m/s)^2 per m/s]
    dither: bool = False  # error-diffusion rounding of the ORCA velocity to the 5 actions
    dither_limit_mps: float = 0.25  # clip of the carried rounding error per axis
    shrink_large_groups: bool = False  # shrink rings of 4+ robots to fit the paper criterion's pair bound
    paper_slack_m: float = 0.04  # how far below that bound the widest chord stays


class NodrlPolicy:
    """MECA-NODRL: the paper's assignment, pre-desired encirclement positions and ORCA, as discrete actions.

    Each step, for every episode of the batch:
    1. groups from the exact min-cost assignment (`sim.task.Assigner`, the paper's two-phase method);
    2. per target, |G_k| slots evenly spaced on a circle of radius `slot_radius` [m] around it. The ring's
       phase is chosen among the previous step's phase (kept across steps, favoured by
       `phase_hysteresis_m`), the phases that put a slot on a member's current angle and
       `n_phase_candidates` uniform ones, by the cost of the best robot-to-slot matching (sum of distances,
       exact over all permutations) plus `blocked_slot_penalty_m` per slot that lies in an obstacle or
       another target. The matching of the chosen ring gives each robot its slot;
    3. preferred velocity: the target's velocity (if `target_feedforward`) plus `gain_per_s` (slot - p),
       capped at the robot's max speed (a P law);
    4. ORCA (`sim.orca`): robots avoid each other reciprocally; obstacles (hard lines) and targets
       (non-reactive movers) with full responsibility; radii inflated by `safety_margin_m`;
    5. the discrete action whose one-step velocity under the training dynamics
       (`onboard.spec.velocity_setpoint`) is closest to the ORCA velocity.
    Options beyond the paper's description, off by default:
    - `dither`: aim step 5 at the ORCA velocity plus the rounding error of earlier steps (error diffusion,
      clipped to `dither_limit_mps`). The 5 actions change the velocity in steps of 0.5 m/s, so a plain
      rounding turns every ORCA velocity under about 0.25 m/s (sliding round a neighbour, the last
      centimetres to a slot) into a no-op and robots stall; dithering realises it on average.
    - `safe_quantization`: add `unsafe_penalty` x the worst ORCA half-plane violation to each action's cost.
    - `shrink_large_groups`: see `ring_radius`.
    Measured (tests/sim/test_baseline.py integrator, static targets, N=6 K=2 L=2, 400 episodes, paper
    criterion): slot_radius 0.15: 93.8% success, contacts in 6% of episodes; 0.2: 89%; with dither=True and
    safety_margin_m=0.04: 99.8% (0.15) and 99.5% (0.2), contacts 4-5%. Slots at 0.15 pass the paper
    test more often than at rho = 0.2: discrete accelerations overshoot rho + D_thred.
    Per-episode memory (ring phases, dither error) is dropped by `reset(mask)`.
    """

    def __init__(
        self,
        n_robots: int,
        n_targets: int,
        slot_radius: float = RHO_M,
        *,
        config: NodrlConfig | None = None,
        **overrides: float | bool | int,
    ) -> None:
        """slot_radius [m]: radius of the slot rings; config: the other settings, any field of which a
        keyword argument overrides (`NodrlPolicy(6, 2, 0.15, dither=True)`)."""
        self.n_robots, self.n_targets = n_robots, n_targets
        self.slot_radius = slot_radius
        self.config = replace(config or NodrlConfig(), **overrides)
        self.assigner = Assigner(n_robots, n_targets, self.config.b_min)
        self._carry: np.ndarray | None = None  # (N, B, 2) [m/s] rounding error carried by `dither`
        self._phase: np.ndarray | None = None  # (B, K) ring phase [rad] of the previous step
        self._has_phase: np.ndarray | None = None  # (B, K) bool
        self._perms: dict[int, np.ndarray] = {}

    def reset(self, mask: np.ndarray | None = None) -> None:
        """Forget the ring phases of the episodes where mask (B,) is True (all episodes when None)."""
        if self._has_phase is None:
            return
        mask = slice(None) if mask is None else np.asarray(mask, dtype=bool)
        self._has_phase[mask] = False
        if self._carry is not None:
            self._carry[:, mask] = 0.0

    def ring_radius(self, n: int) -> float:
        """Radius [m] of the slot ring for a group of n robots: `slot_radius`, or with `shrink_large_groups`
        at most the radius whose widest chord, 2 R sin(pi floor(n/2) / n), is `paper_slack_m` below the
        paper criterion's pair bound d(n) + D_thred (a ring at rho fails that bound for n >= 4)."""
        if not self.config.shrink_large_groups:
            return self.slot_radius
        widest = 2.0 * np.sin(np.pi * (n // 2) / n)
        return float(
            min(self.slot_radius, (desired_spacing(n) + D_THRED_M - self.config.paper_slack_m) / widest)
        )

    def _permutations(self, n: int) -> np.ndarray:
        if n not in self._perms:
            self._perms[n] = np.array(list(itertools.permutations(range(n))), dtype=np.int64).reshape(-1, n)
        return self._perms[n]

    def slots(self, world: WorldState) -> tuple[np.ndarray, np.ndarray]:
        """This step's assignment (B, N) int64 and each robot's slot position (B, N, 2) [m]; updates the
        remembered ring phases."""
        b, k = world.batch, world.n_targets
        if self._phase is None or self._phase.shape[0] != b:
            self._phase = np.zeros((b, k))
            self._has_phase = np.zeros((b, k), dtype=bool)
        robot_pos = np.asarray(world.robot_pos, dtype=np.float64)
        target_pos = np.asarray(world.target_pos, dtype=np.float64)
        obstacle_pos = np.asarray(world.obstacle_pos, dtype=np.float64)
        groups = self.assigner(robot_pos, target_pos)
        slot_pos = robot_pos.copy()  # a robot in no group (impossible with the assigner) holds its place
        sizes = (groups[:, :, None] == np.arange(k)).sum(axis=1)  # (B, K)
        for tk in range(k):
            for n in np.unique(sizes[:, tk]):
                if n == 0:
                    continue
                rows = np.flatnonzero(sizes[:, tk] == n)
                members = np.argsort(groups[rows] != tk, axis=1, kind="stable")[:, :n]  # (b', n)
                pos = robot_pos[rows[:, None], members]  # (b', n, 2)
                phase, slot_of_member = self._fit_ring(
                    pos,
                    target_pos[rows, tk],
                    np.delete(target_pos[rows], tk, axis=1),
                    obstacle_pos[rows],
                    self._phase[rows, tk],
                    self._has_phase[rows, tk],
                )
                self._phase[rows, tk], self._has_phase[rows, tk] = phase, True
                angle = phase[:, None] + 2.0 * np.pi * slot_of_member / n
                offset = self.ring_radius(n) * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
                slot_pos[rows[:, None], members] = target_pos[rows, tk][:, None, :] + offset
        return groups, slot_pos

    def _fit_ring(
        self,
        pos: np.ndarray,
        centre: np.ndarray,
        other_targets: np.ndarray,
        obstacles: np.ndarray,
        prev_phase: np.ndarray,
        has_prev: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Best ring phase (b',) [rad] and slot index of each member (b', n) for b' groups of n robots.

        Batch-last arrays (candidate, member, slot, episode) throughout: numpy is far slower reducing short
        trailing axes; and no trigonometry per candidate slot (unit vectors are rotated instead).
        """
        b, n = pos.shape[:2]
        px, py = pos[..., 0].T, pos[..., 1].T  # (n, b')
        rx, ry = px - centre[:, 0], py - centre[:, 1]
        norm = np.sqrt(rx * rx + ry * ry)
        safe = norm > 1e-9
        mux = np.where(safe, rx / np.where(safe, norm, 1.0), 1.0)  # member directions from the centre
        muy = np.where(safe, ry / np.where(safe, norm, 1.0), 0.0)
        prev = np.where(has_prev, prev_phase, np.arctan2(muy[0], mux[0]))  # (b',)
        uniform = np.arange(self.config.n_phase_candidates) * (
            2.0 * np.pi / (n * max(self.config.n_phase_candidates, 1))
        )
        u = len(uniform)
        # Candidate ring phases (C, b'): last step's, one per member (a slot on that member), uniform.
        phase = np.concatenate([prev[None], np.arctan2(muy, mux), np.broadcast_to(uniform[:, None], (u, b))])
        cos_c = np.concatenate([np.cos(prev)[None], mux, np.broadcast_to(np.cos(uniform)[:, None], (u, b))])
        sin_c = np.concatenate([np.sin(prev)[None], muy, np.broadcast_to(np.sin(uniform)[:, None], (u, b))])
        offs = 2.0 * np.pi * np.arange(n) / n
        cos_s, sin_s = np.cos(offs)[None, :, None], np.sin(offs)[None, :, None]
        radius = self.ring_radius(n)
        sx = centre[:, 0] + radius * (cos_c[:, None] * cos_s - sin_c[:, None] * sin_s)  # (C, n, b')
        sy = centre[:, 1] + radius * (cos_c[:, None] * sin_s + sin_c[:, None] * cos_s)

        # A slot inside an obstacle or another target (with the robot's radius and margin) is unusable.
        blocked = np.zeros(sx.shape, dtype=bool)
        for discs, radius in ((obstacles, OBSTACLE_RADIUS_M), (other_targets, TARGET_RADIUS_M)):
            reach_sq = (radius + ROBOT_RADIUS_M + self.config.safety_margin_m) ** 2
            for d in range(discs.shape[1]):
                ddx, ddy = sx - discs[:, d, 0], sy - discs[:, d, 1]
                blocked |= ddx * ddx + ddy * ddy < reach_sq
        penalty = self.config.blocked_slot_penalty_m * blocked.sum(axis=1)  # (C, b')
        penalty[0] -= np.where(
            has_prev, self.config.phase_hysteresis_m, 0.0
        )  # keep last step's ring unless beaten

        ddx = px[None, :, None, :] - sx[:, None, :, :]
        ddy = py[None, :, None, :] - sy[:, None, :, :]
        dist = np.sqrt(ddx * ddx + ddy * ddy)  # (C, member, slot, b')
        cols = np.arange(b)
        if n <= _MAX_PERMUTATION_GROUP:
            perms = self._permutations(n)  # (P, n): perms[p, i] = slot of member i
            cost = penalty[:, None, :] + dist[:, 0, perms[:, 0]]  # (C, P, b')
            for i in range(1, n):
                cost += dist[:, i, perms[:, i]]
            best = np.ascontiguousarray(cost.reshape(-1, b).T).argmin(axis=1)  # over (candidate, permutation)
            c, p = np.divmod(best, len(perms))
            return np.mod(phase[c, cols], 2.0 * np.pi), perms[p]
        from scipy.optimize import linear_sum_assignment

        best_cost = np.full(b, np.inf)
        best_c = np.zeros(b, dtype=np.int64)
        assignment = np.zeros((b, n), dtype=np.int64)
        for c, e in np.ndindex(phase.shape[0], b):
            rows, slots = linear_sum_assignment(dist[c, :, :, e])
            total = dist[c, rows, slots, e].sum() + penalty[c, e]
            if total < best_cost[e]:
                best_cost[e], best_c[e] = total, c
                assignment[e, rows] = slots
        return np.mod(phase[best_c, cols], 2.0 * np.pi), assignment

    def __call__(self, world: WorldState) -> np.ndarray:
        """Actions (B, N) int64 in [0, 5) for the world's current state."""
        groups, slot_pos = self.slots(world)
        robot_pos = np.asarray(world.robot_pos, dtype=np.float64)
        robot_vel = np.asarray(world.robot_vel, dtype=np.float64)
        target_vel = np.asarray(world.target_vel, dtype=np.float64)
        pref = self.config.gain_per_s * (slot_pos - robot_pos)
        if self.config.target_feedforward:
            pref += np.take_along_axis(target_vel, groups[..., None], axis=1)
        speed = np.linalg.norm(pref, axis=-1, keepdims=True)
        pref *= np.minimum(1.0, self.config.max_speed_mps / np.maximum(speed, 1e-12))
        margin = self.config.safety_margin_m
        b, n = robot_pos.shape[:2]
        lines = orca_lines(
            robot_pos,
            robot_vel,
            ROBOT_RADIUS_M + margin,
            self.config.max_speed_mps,
            static_pos=world.obstacle_pos,
            static_radius=OBSTACLE_RADIUS_M,
            moving_pos=world.target_pos,
            moving_vel=target_vel,
            moving_radius=TARGET_RADIUS_M,
            time_horizon_s=self.config.time_horizon_s,
            time_horizon_obst_s=self.config.time_horizon_obst_s,
            time_horizon_mover_s=self.config.time_horizon_target_s,
            neighbor_dist_m=self.config.neighbor_dist_m,
        )
        # ORCA columns are agent-major (m = i B + b).
        v_orca = solve_velocities(lines, pref.transpose(1, 0, 2).reshape(-1, 2), self.config.max_speed_mps)
        v_orca = v_orca.reshape(n, b, 2)  # (N, B, 2)
        # The 5 reachable next velocities (training dynamics, no contacts): pick the closest to ORCA's.
        reachable = velocity_setpoint(robot_vel.transpose(1, 0, 2)[:, :, None, :], np.arange(N_ACTIONS))
        rvx, rvy = (
            reachable[..., 0].reshape(n * b, N_ACTIONS).T,
            reachable[..., 1].reshape(n * b, N_ACTIONS).T,
        )
        target = v_orca
        if self.config.dither:
            # Error diffusion: aim at the ORCA velocity plus what earlier steps' rounding left undone, so
            # velocities below the 0.25 m/s rounding step are realised on average instead of rounding to 0.
            if self._carry is None or self._carry.shape[1] != b:
                self._carry = np.zeros((n, b, 2))
            target = v_orca + self._carry
        err = (rvx - target[..., 0].reshape(-1)) ** 2 + (rvy - target[..., 1].reshape(-1)) ** 2  # (5, M)
        if self.config.safe_quantization:
            # Penetration of each ORCA half-plane by each reachable velocity: (J, 5, M).
            pen = lines.dx[:, None] * (lines.py[:, None] - rvy) - lines.dy[:, None] * (
                lines.px[:, None] - rvx
            )
            worst = np.where(lines.valid[:, None], pen, -np.inf).max(axis=0, initial=-np.inf)  # (5, M)
            err = err + self.config.unsafe_penalty * np.maximum(worst, 0.0)
        action = err.argmin(axis=0)  # (M,)
        if self.config.dither:
            chosen = np.stack([rvx[action, np.arange(n * b)], rvy[action, np.arange(n * b)]], axis=-1)
            carry = target.reshape(-1, 2) - chosen  # velocity the quantization left undone this step
            self._carry = np.clip(carry, -self.config.dither_limit_mps, self.config.dither_limit_mps).reshape(
                n, b, 2
            )
        return action.reshape(n, b).T.astype(np.int64)


class RandomPolicy:
    """Uniform random discrete actions: a floor for every metric. Same call signature as NodrlPolicy."""

    def __init__(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self, mask: np.ndarray | None = None) -> None:
        """No per-episode memory."""

    def __call__(self, world: WorldState) -> np.ndarray:
        return self.rng.integers(0, N_ACTIONS, size=(world.batch, world.n_robots), dtype=np.int64)
