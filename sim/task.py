"""The MECA task (paper II, III-C, IV-A), batched: assignment, the compound reward, success, contacts.

Every batched function takes positions (B, N|K|L, 2) [m] with a leading batch axis and loops over no
episode. `step_outcome` computes reward, both success criteria and contacts from one set of distances
(what an env step needs, about 25% cheaper than the four separate calls).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from onboard.spec import (
    B_MIN,
    D_THRED_M,
    D_UNCOMFORTABLE_M,
    K1,
    OBSTACLE_RADIUS_M,
    RHO_M,
    ROBOT_RADIUS_M,
    TARGET_RADIUS_M,
)

# Above this many feasible label vectors the Assigner stops building a table and loops over assign_hungarian.
ASSIGNER_MAX_TABLE_ROWS = 200_000
# Reward eq. (4) and (5) clip their signed means to [0, 10] and negate them.
REWARD_CLIP_MAX = 10.0
COLLISION_PENALTY = -2.0  # eq. (6), first branch

Criterion = Literal["paper", "paper_all_pairs", "strict"]
CRITERIA = ("paper", "paper_all_pairs", "strict")


# --- Assignment (paper II-1 and III-C, two-phase) -----------------------------------------------------------


def group_size_combinations(n_robots: int, n_targets: int, b_min: int = B_MIN) -> list[tuple[int, ...]]:
    """Phase one: every ordered tuple of group sizes, each >= b_min, summing to n_robots (lexicographic).

    N=7, K=2 gives [(3, 4), (4, 3)]. Raises ValueError when no such tuple exists (N < b_min K, or K < 1).
    """
    if n_targets < 1 or b_min < 0 or n_robots < b_min * n_targets:
        raise ValueError(
            f"no feasible group sizes: {n_robots} robots, {n_targets} targets, at least {b_min} per group"
        )
    out: list[tuple[int, ...]] = []

    def extend(prefix: tuple[int, ...], left: int) -> None:
        slots = n_targets - len(prefix)
        if slots == 1:
            out.append((*prefix, left))
            return
        for size in range(b_min, left - b_min * (slots - 1) + 1):
            extend((*prefix, size), left - size)

    extend((), n_robots)
    return out


def _distance_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Centre distances [m] between every point of a (..., n, 2) and of b (..., m, 2): (..., n, m)."""
    diff = a[..., :, None, :] - b[..., None, :, :]
    return np.sqrt(diff[..., 0] ** 2 + diff[..., 1] ** 2)


def _batch_last(pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, n, 2) positions -> x, y each (n, B) contiguous.

    The batched functions below work batch-last: numpy reduces a short axis (N = 6) of a (B, N, N) array
    about 20x slower than the leading axis of an (N, N, B) one, and these run every env step.
    """
    t = np.ascontiguousarray(np.asarray(pos, dtype=np.float64).transpose(2, 1, 0))
    return t[0], t[1]


def _pair_distances(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    """Batch-last centre distances: a (n, B) and b (m, B) coordinates -> (n, m, B) [m]."""
    dx = ax[:, None, :] - bx[None, :, :]
    dy = ay[:, None, :] - by[None, :, :]
    return np.sqrt(dx * dx + dy * dy)


def assign_hungarian(robot_pos: np.ndarray, target_pos: np.ndarray, b_min: int = B_MIN) -> np.ndarray:
    """The paper's two-phase assignment for one episode (reference implementation; scipy).

    robot_pos (N, 2) [m], target_pos (K, 2) [m] -> (N,) int64 target index of each robot. For each group-size
    combination, `linear_sum_assignment` on the cost ||p_i - p_k|| with target k's column repeated size_k
    times; the cheapest combination wins (the first in `group_size_combinations` order on a tie).
    """
    from scipy.optimize import linear_sum_assignment

    robot_pos = np.asarray(robot_pos, dtype=np.float64)
    target_pos = np.asarray(target_pos, dtype=np.float64)
    n, k = robot_pos.shape[0], target_pos.shape[0]
    cost = _distance_matrix(robot_pos, target_pos)  # (N, K)
    best_cost, best = np.inf, None
    for sizes in group_size_combinations(n, k, b_min):
        column_target = np.repeat(np.arange(k), sizes)  # (N,) which target each column stands for
        rows, cols = linear_sum_assignment(cost[:, column_target])
        total = cost[rows, column_target[cols]].sum()
        if total < best_cost:
            best_cost = total
            best = np.empty(n, dtype=np.int64)
            best[rows] = column_target[cols]
    assert best is not None
    return best


def _count_label_vectors(n_robots: int, n_targets: int, b_min: int) -> int:
    """Number of maps robot -> target that give every target >= b_min robots (sum of multinomials)."""
    total = 0
    for sizes in group_size_combinations(n_robots, n_targets, b_min):
        count = math.factorial(n_robots)
        for s in sizes:
            count //= math.factorial(s)
        total += count
    return total


def _label_vectors(n_robots: int, n_targets: int, b_min: int) -> np.ndarray:
    """All feasible label vectors, (rows, N) int64: per size combination, every way to split the robots."""
    rows: list[np.ndarray] = []
    for sizes in group_size_combinations(n_robots, n_targets, b_min):

        def split(free: tuple[int, ...], k: int, labels: np.ndarray, sizes: tuple[int, ...] = sizes) -> None:
            if k == n_targets - 1:
                labels = labels.copy()
                labels[list(free)] = k
                rows.append(labels)
                return
            for chosen in itertools.combinations(free, sizes[k]):
                nxt = labels.copy()
                nxt[list(chosen)] = k
                split(tuple(i for i in free if i not in chosen), k + 1, nxt)

        split(tuple(range(n_robots)), 0, np.zeros(n_robots, dtype=np.int64))
    return np.stack(rows)


class Assigner:
    """Exact min-cost assignment (same optimum as `assign_hungarian`) for a batch, by table lookup.

    The table holds every feasible label vector (each robot -> one target, every target >= b_min robots):
    20 rows for N=6, K=2; 1680 for N=9, K=3. A call gathers ||p_i - p_k|| into one matrix product
    (rows, N K) @ (N K, B) and takes the argmin. When the table would exceed ASSIGNER_MAX_TABLE_ROWS rows
    (e.g. N=14, K=3) it is not built and the call loops over `assign_hungarian` per episode instead (slow,
    but the same optimum). Ties between equal-cost labellings may resolve differently from the reference.
    """

    def __init__(self, n_robots: int, n_targets: int, b_min: int = B_MIN) -> None:
        self.n_robots, self.n_targets, self.b_min = n_robots, n_targets, b_min
        self.n_label_vectors = _count_label_vectors(n_robots, n_targets, b_min)  # raises when infeasible
        self.uses_table = self.n_label_vectors <= ASSIGNER_MAX_TABLE_ROWS
        if self.uses_table:
            self.table = _label_vectors(n_robots, n_targets, b_min)  # (rows, N)
            # one_hot[row, i * K + k] = 1 where the row sends robot i to target k.
            one_hot = np.zeros((self.table.shape[0], n_robots, n_targets))
            one_hot[np.arange(self.table.shape[0])[:, None], np.arange(n_robots)[None, :], self.table] = 1.0
            self._one_hot = one_hot.reshape(self.table.shape[0], -1)

    def __call__(self, robot_pos: np.ndarray, target_pos: np.ndarray) -> np.ndarray:
        """robot_pos (B, N, 2), target_pos (B, K, 2) [m] -> (B, N) int64 target index of each robot."""
        robot_pos = np.asarray(robot_pos, dtype=np.float64)
        target_pos = np.asarray(target_pos, dtype=np.float64)
        if not self.uses_table:
            return np.stack(
                [assign_hungarian(r, t, self.b_min) for r, t in zip(robot_pos, target_pos, strict=True)]
            )
        rx, ry = _batch_last(robot_pos)
        tx, ty = _batch_last(target_pos)
        cost = _pair_distances(rx, ry, tx, ty)  # (N, K, B)
        totals = self._one_hot @ cost.reshape(-1, cost.shape[-1])  # (rows, B)
        return self.table[np.argmin(totals, axis=0)]


def assignment_cost(robot_pos: np.ndarray, target_pos: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Sum over robots of ||p_i - p_{groups_i}|| [m]: (B,) for batched input, a scalar for one episode."""
    dist = _distance_matrix(np.asarray(robot_pos, float), np.asarray(target_pos, float))
    return np.take_along_axis(dist, np.asarray(groups)[..., None], axis=-1)[..., 0].sum(axis=-1)


# --- Geometry shared by reward, success and contacts --------------------------------------------------------


def desired_spacing(group_size: int | np.ndarray, rho: float = RHO_M) -> float | np.ndarray:
    """d of eq. (1): the spacing of n robots evenly on a circle of radius rho [m], 2 rho sin(pi / n)."""
    return 2.0 * rho * np.sin(np.pi / np.asarray(group_size, dtype=np.float64))


class _Geometry:
    """Batch-last distances of one step, each computed once: robot coordinates (N, B), pairs (N, N, B), ..."""

    def __init__(
        self,
        robot_pos: np.ndarray,
        target_pos: np.ndarray,
        obstacle_pos: np.ndarray | None = None,
        groups: np.ndarray | None = None,
    ) -> None:
        self.rx, self.ry = _batch_last(robot_pos)
        self.tx, self.ty = _batch_last(target_pos)
        self.n, self.k = self.rx.shape[0], self.tx.shape[0]
        self.rr = _pair_distances(self.rx, self.ry, self.rx, self.ry)  # (N, N, B)
        self.rt = _pair_distances(self.rx, self.ry, self.tx, self.ty)  # (N, K, B)
        if obstacle_pos is not None:
            ox, oy = _batch_last(obstacle_pos)
            self.ro = _pair_distances(self.rx, self.ry, ox, oy)  # (N, L, B)
        if groups is not None:
            # member[i, k, b]: robot i belongs to group k in episode b.
            self.member = np.asarray(groups).T[:, None, :] == np.arange(self.k)[None, :, None]  # (N, K, B)
            self.n_k = self.member.sum(axis=0)  # (K, B)

    def gaps(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per robot the smallest surface-to-surface gap [m] (centre distance minus both radii) to another
        robot, a target, an obstacle: (N, B) each, inf where there is no such entity."""
        self_gap = np.where(np.eye(self.n, dtype=bool), np.inf, -2.0 * ROBOT_RADIUS_M)[:, :, None]
        gap_robot = (self.rr + self_gap).min(axis=1, initial=np.inf)
        gap_target = self.rt.min(axis=1, initial=np.inf) - (ROBOT_RADIUS_M + TARGET_RADIUS_M)
        gap_obstacle = self.ro.min(axis=1, initial=np.inf) - (ROBOT_RADIUS_M + OBSTACLE_RADIUS_M)
        return gap_robot, gap_target, gap_obstacle


def _rows(a: np.ndarray) -> np.ndarray:
    """A batch-last (..., B) result back to the public batch-first layout, C-contiguous."""
    return np.ascontiguousarray(np.moveaxis(a, -1, 0))


# --- Reward (paper III-C, eq. (4)-(6)) ----------------------------------------------------------------------


@dataclass(frozen=True)
class RewardTerms:
    """The paper's compound reward, each term separately (all values dimensionless rewards, d_min in [m]).

    radius (B, K): eq. (4) per group; spacing (B, K): eq. (5) per group; collision (B, N): eq. (6) per robot;
    total (B, N): R_i = collision_i + sum_k (radius_k + spacing_k); d_min (B, N): d_min^i of eq. (6) [m].
    """

    radius: np.ndarray
    spacing: np.ndarray
    collision: np.ndarray
    total: np.ndarray
    d_min: np.ndarray


def _reward(g: _Geometry, rho: float) -> RewardTerms:
    member = g.member.astype(np.float64)  # (N, K, B)
    n_k = g.n_k.astype(np.float64)  # (K, B)

    # Eq. (4): -clip(mean_i (||p_i - p_k|| - rho), 0, 10). As printed the clip acts on the SIGNED mean, so a
    # member inside rho offsets one outside, and a group that sits inside rho on average earns 0, not a
    # penalty. An empty group (never produced by the assignment) earns 0.
    radius_sum = (member * (g.rt - rho)).sum(axis=0)
    radius_mean = np.divide(radius_sum, n_k, out=np.zeros_like(radius_sum), where=n_k > 0)
    radius = -np.clip(radius_mean, 0.0, REWARD_CLIP_MAX)

    # Eq. (5): -clip(mean over ordered pairs i != j of (||p_i - p_j|| - d), 0, 10), d = 2 rho sin(pi / |G_k|).
    # Also a clip of a signed mean: pairs closer than d offset pairs farther apart. rr has a zero diagonal,
    # so sum_ij member_ik rr_ij member_jk sums exactly the ordered pairs i != j. A group of fewer than 2
    # robots has no pairs and earns 0.
    pair_count = n_k * (n_k - 1.0)
    to_group = (g.rr[:, :, None, :] * member[None, :, :, :]).sum(axis=1)  # (N, K, B): sum_j in G_k rr_ij
    pair_dist_sum = (member * to_group).sum(axis=0)
    d_k = desired_spacing(np.maximum(n_k, 1.0), rho)
    spacing_mean = np.divide(
        pair_dist_sum - pair_count * d_k, pair_count, out=np.zeros_like(pair_dist_sum), where=pair_count > 0
    )
    spacing = -np.clip(spacing_mean, 0.0, REWARD_CLIP_MAX)

    # Eq. (6): d_min^i is the smallest surface-to-surface gap (centre distance minus both radii) to any other
    # robot, any target or any obstacle; -2 when overlapping, k1 (d_min - D) when closer than D, else 0.
    gap_robot, gap_target, gap_obstacle = g.gaps()
    d_min = np.minimum(np.minimum(gap_robot, gap_target), gap_obstacle)  # (N, B)
    collision = np.where(
        d_min < 0.0,
        COLLISION_PENALTY,
        np.where(d_min < D_UNCOMFORTABLE_M, K1 * (d_min - D_UNCOMFORTABLE_M), 0.0),
    )

    # R_i = R_i^c + sum_k (R^rho_Gk + R^d_Gk): the group terms of ALL groups go to every robot, as printed.
    total = collision + (radius + spacing).sum(axis=0)[None, :]
    return RewardTerms(
        radius=_rows(radius),
        spacing=_rows(spacing),
        collision=_rows(collision),
        total=_rows(total),
        d_min=_rows(d_min),
    )


def reward_terms(
    robot_pos: np.ndarray,
    target_pos: np.ndarray,
    obstacle_pos: np.ndarray,
    groups: np.ndarray,
    rho: float = RHO_M,
) -> RewardTerms:
    """The reward of eq. (4), (5), (6) exactly as printed, for a batch.

    robot_pos (B, N, 2), target_pos (B, K, 2), obstacle_pos (B, L, 2) [m]; groups (B, N) target index of each
    robot (the assignment of this step).
    """
    return _reward(_Geometry(robot_pos, target_pos, obstacle_pos, groups), rho)


# --- Success (paper IV-A, plus a strict variant) ------------------------------------------------------------


def _success_kb(g: _Geometry, criterion: Criterion, rho: float, d_thred: float, b_min: int) -> np.ndarray:
    """(K, B) bool; see `success_per_target`. The pairwise checks run only on the episodes whose radius test
    passes for some target: the same answer, and cheap while most episodes are far from success."""
    if criterion not in CRITERIA:
        raise ValueError(f"unknown success criterion {criterion!r} (expected one of {', '.join(CRITERIA)})")
    member, n_k = g.member, g.n_k  # (N, K, B), (K, B)
    if criterion != "strict":
        radius_ok = np.all((g.rt < d_thred + rho) | ~member, axis=0)
    else:
        radius_ok = np.all((np.abs(g.rt - rho) <= d_thred) | ~member, axis=0)
    ok = (n_k >= max(b_min, 1)) & radius_ok  # (K, B)
    cols = np.flatnonzero(ok.any(axis=0))
    if cols.size == 0:
        return ok
    if cols.size < ok.shape[1]:
        # np.take keeps the result C-contiguous (a[..., cols] does not, and slows every later op).
        member, n_k, rr, rx, ry, tx, ty = (
            np.take(a, cols, axis=-1) for a in (member, n_k, g.rr, g.rx, g.ry, g.tx, g.ty)
        )
    else:
        rr, rx, ry, tx, ty = g.rr, g.rx, g.ry, g.tx, g.ty
    d_k = desired_spacing(np.maximum(n_k, 1), rho)  # (K, B')
    not_self = ~np.eye(g.n, dtype=bool)[:, :, None, None]
    pair = member[:, None, :, :] & member[None, :, :, :] & not_self  # (N, N, K, B') ordered member pairs

    if criterion == "paper_all_pairs":
        pair_ok = np.all((rr[:, :, None, :] < (d_thred + d_k)[None, None]) | ~pair, axis=(0, 1))
        ok[:, cols] &= pair_ok
        return ok

    # Each member's counter-clockwise successor around the target is the member j with the smallest angle
    # step (theta_j - theta_i) mod 2 pi: the same as sorting the members by angle and pairing cyclic
    # neighbours, without a sort (slow on short axes). Members at equal angles follow each other (step 0).
    angle = np.arctan2(ry[:, None, :] - ty[None, :, :], rx[:, None, :] - tx[None, :, :])  # (N, K, B')
    step = angle[None, :, :, :] - angle[:, None, :, :]  # (N_i, N_j, K, B'): theta_j - theta_i
    step = np.where(step < 0.0, step + 2.0 * np.pi, step)
    step = np.where(pair, step, np.inf)
    succ_step = step.min(axis=1)  # (N, K, B') the angular gap after member i (inf for a lone member)
    succ_dist = np.where(step == succ_step[:, None], rr[:, :, None, :], np.inf).min(axis=1)  # (N, K, B')
    if criterion == "paper":  # every cyclic neighbour pair within D_thred + d (strict <)
        ok[:, cols] &= np.all((succ_dist < (d_thred + d_k)[None]) | ~member, axis=0)
        return ok
    # Strictly inside the hull <=> no closed half-plane through the target holds all members <=> every
    # angular gap < pi.
    inside = np.all((succ_step < np.pi) | ~member, axis=0)
    spacing_ok = np.all((np.abs(succ_dist - d_k[None]) <= d_thred) | ~member, axis=0)
    ok[:, cols] &= inside & spacing_ok
    return ok


def success_per_target(
    robot_pos: np.ndarray,
    target_pos: np.ndarray,
    groups: np.ndarray,
    criterion: Criterion = "paper",
    rho: float = RHO_M,
    d_thred: float = D_THRED_M,
    b_min: int = B_MIN,
) -> np.ndarray:
    """Whether each target is encircled by its group: (B, K) bool. Positions (B, N|K, 2) [m], groups (B, N).

    `paper` (IV-A): every member within D_thred + rho of target k and, with the members sorted by angle
    around the target, every cyclic neighbour pair within D_thred + d of each other (strict <),
    d = 2 rho sin(pi / |G_k|). It accepts robots bunched on one side of the target. IV-A writes the pair
    test for "i, j in G_k"; d is the spacing of adjacent robots (Definition 1), and the paper's MECA-NODRL,
    which places groups evenly on the circle, passes 36.3% at N=8 K=2 (groups of four), so the pairs are
    read as neighbours. For groups of three every pair is a neighbour pair and the readings agree.
    `paper_all_pairs`: the literal reading, every pair of members within D_thred + d; 4 robots exactly on
    the rho circle fail it (the diagonal 2 rho exceeds d + D_thred).
    `strict`: the target strictly inside the convex hull of its group, every |dist - rho| <= D_thred and,
    with members sorted by angle around the target, every cyclic neighbour spacing |gap - d| <= D_thred.
    Both require a group of at least b_min robots (Definition 1: n >= B); an empty group never succeeds.
    """
    return _rows(_success_kb(_Geometry(robot_pos, target_pos, groups=groups), criterion, rho, d_thred, b_min))


def success(
    robot_pos: np.ndarray,
    target_pos: np.ndarray,
    groups: np.ndarray,
    criterion: Criterion = "paper",
    rho: float = RHO_M,
    d_thred: float = D_THRED_M,
    b_min: int = B_MIN,
) -> np.ndarray:
    """Whether every target is encircled (the episode's success test): (B,) bool. See `success_per_target`."""
    return _success_kb(_Geometry(robot_pos, target_pos, groups=groups), criterion, rho, d_thred, b_min).all(
        axis=0
    )


# --- Contacts (metrics) -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Contacts:
    """Per-robot overlap (surface gap < 0) with another robot, an obstacle, a target: (B, N) bool each.

    gap_robot, gap_obstacle, gap_target (B, N): the smallest surface-to-surface gap [m] of each kind (inf when
    there is no entity of that kind); `min_gaps` (B, N): the smallest of the three (d_min of eq. (6)).
    """

    robot_robot: np.ndarray
    robot_obstacle: np.ndarray
    robot_target: np.ndarray
    gap_robot: np.ndarray
    gap_obstacle: np.ndarray
    gap_target: np.ndarray

    @property
    def min_gaps(self) -> np.ndarray:
        return np.minimum(np.minimum(self.gap_robot, self.gap_obstacle), self.gap_target)

    @property
    def any(self) -> np.ndarray:
        """(B, N) bool: the robot overlaps something."""
        return self.robot_robot | self.robot_obstacle | self.robot_target


def _contacts(g: _Geometry) -> Contacts:
    gap_robot, gap_target, gap_obstacle = (_rows(a) for a in g.gaps())
    return Contacts(
        robot_robot=gap_robot < 0.0,
        robot_obstacle=gap_obstacle < 0.0,
        robot_target=gap_target < 0.0,
        gap_robot=gap_robot,
        gap_obstacle=gap_obstacle,
        gap_target=gap_target,
    )


def contacts(robot_pos: np.ndarray, target_pos: np.ndarray, obstacle_pos: np.ndarray) -> Contacts:
    """Overlaps of each robot with robots, obstacles and targets. Positions (B, N|K|L, 2) [m]."""
    return _contacts(_Geometry(robot_pos, target_pos, obstacle_pos))


# --- Everything an env step needs, sharing one geometry -----------------------------------------------------


@dataclass(frozen=True)
class StepOutcome:
    """reward: the paper's terms; success_paper, success_strict (B, K) bool per target; contacts."""

    reward: RewardTerms
    success_paper: np.ndarray
    success_strict: np.ndarray
    contacts: Contacts


def step_outcome(
    robot_pos: np.ndarray,
    target_pos: np.ndarray,
    obstacle_pos: np.ndarray,
    groups: np.ndarray,
    rho: float = RHO_M,
    d_thred: float = D_THRED_M,
    b_min: int = B_MIN,
) -> StepOutcome:
    """`reward_terms`, both `success_per_target` criteria and `contacts` in one call (the distances are
    computed once; same numbers as the separate functions)."""
    g = _Geometry(robot_pos, target_pos, obstacle_pos, groups)
    return StepOutcome(
        reward=_reward(g, rho),
        success_paper=_rows(_success_kb(g, "paper", rho, d_thred, b_min)),
        success_strict=_rows(_success_kb(g, "strict", rho, d_thred, b_min)),
        contacts=_contacts(g),
    )
