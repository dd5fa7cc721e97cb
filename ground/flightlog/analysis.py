"""Per-frame analysis of a flight (`analyse_frames`): on every recorded mocap frame the assignment of robots
to targets (`sim.task.Assigner`), both success criteria (`sim.task.success_per_target`) with the mission's rho
and D_thred (the same code `ground.mission.SuccessJudge` runs live, here over all frames at once), the group
errors and the surface gaps between bodies (centre distance minus both radii).

The assignment shortcut (`assign_frames`) stays here rather than in sim.task: it pays only over a long run of
consecutive frames of one scene, where each frame's distances differ little from those a few frames before.
The live judge assigns one frame per check and the vectorized env a batch of unrelated environments per step,
so neither would use it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ground.flightlog.columns import MocapSeries
from ground.flightlog.setup import Setup
from onboard import spec
from onboard.spec import B_MIN
from sim.task import Assigner, success_per_target

ASSIGN_CELLS = 4_000_000  # label-table rows x frames per Assigner call (bounds its temporary matrix)
ASSIGN_BUDGET = 5_000_000  # label-table rows x frames above which only the frames that matter are assigned
SUCCESS_CHUNK = 2048  # frames per success_per_target call
INHERIT_ROWS = 64  # label tables from this many rows on are searched on every INHERIT_STRIDE-th frame only
INHERIT_STRIDE = 40  # (`assign_frames`); the frames between take that assignment where it provably wins too
INHERIT_SLACK_M = 1e-9  # [m] above the rounding of the assignment costs (about 1e-14 m)


def true_runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges of the True runs of a 1-D bool array."""
    if mask.size == 0:
        return []
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


@dataclass
class FrameAnalysis:
    """Arrays over the F mocap frames (see Setup for N robots, K targets, L obstacles).

    robots (F, N, 2), targets (F, K, 2), obstacles (F, L, 2) [m], NaN where absent; tracked (F,): every robot
    and target in the frame and valid (what SuccessJudge needs); groups (F, N) target index (-1 untracked);
    success_paper, success_strict (F, K) per target; radius_err_m (F, K): mean |dist - rho| of the group;
    radius_err_max_m (F, K); spacing_err_m (F, K): mean |gap - d| over the group's cyclic neighbours around
    its target (the strict criterion's spacing), spacing_err_max_m (F, K); gap_rr (F, P) surface gaps [m] of
    the robot pairs `pairs` (P, 2); gap_rt (F, N, K); gap_ro (F, N, L).

    Success is exact on every frame. The assignment runs on every tracked frame unless its label table times
    the frames exceeds ASSIGN_BUDGET (10 robots on 2 targets: 912 rows); then it runs on every frame where
    some target has at least B robots within rho + D_thred (the only frames where success is possible) and
    once per policy period, and is held in between for the group errors (`groups_every_frame` False).
    """

    t_s: np.ndarray
    robots: np.ndarray
    targets: np.ndarray
    obstacles: np.ndarray
    robot_valid: np.ndarray
    tracked: np.ndarray
    groups: np.ndarray
    success_paper: np.ndarray
    success_strict: np.ndarray
    radius_err_m: np.ndarray
    radius_err_max_m: np.ndarray
    spacing_err_m: np.ndarray
    spacing_err_max_m: np.ndarray
    pairs: np.ndarray
    gap_rr: np.ndarray
    gap_rt: np.ndarray
    gap_ro: np.ndarray
    groups_every_frame: bool = True  # False: assigned on candidate frames and per policy period, held between


def _body_columns(mocap: MocapSeries, ids: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Positions (F, n, 2) and valid flags (F, n) of these bodies (NaN / False where a body is never seen)."""
    f = mocap.t_ns.shape[0]
    pos = np.full((f, len(ids), 2), np.nan)
    ok = np.zeros((f, len(ids)), dtype=bool)
    for j, b in enumerate(ids):
        c = mocap.column(b)
        if c is not None:
            pos[:, j] = mocap.pos[:, c]
            ok[:, j] = mocap.valid[:, c]
    return pos, ok


def analyse_frames(mocap: MocapSeries, setup: Setup, t0_ns: int) -> FrameAnalysis:
    """Assignment, success, group errors and surface gaps on every frame, vectorized over frames."""
    rp, r_ok = _body_columns(mocap, setup.robot_ids)
    tp, t_ok = _body_columns(mocap, setup.target_ids)
    op, o_ok = _body_columns(mocap, setup.obstacle_ids)
    for j, o in enumerate(setup.obstacle_ids):  # static: from the mission where the frames lack them
        if not o_ok[:, j].any() and o in setup.obstacle_pos_m:
            op[:, j] = setup.obstacle_pos_m[o]
            o_ok[:, j] = True
    f, n, k = rp.shape[0], rp.shape[1], tp.shape[1]
    tracked = r_ok.all(axis=1) & t_ok.all(axis=1) & (n > 0) & (k > 0)
    groups = np.full((f, n), -1, dtype=np.int64)
    sp = np.zeros((f, k), dtype=bool)
    ss = np.zeros((f, k), dtype=bool)
    exact = True
    idx = np.flatnonzero(tracked)
    assigner = None
    if idx.size and k > 0:
        try:
            assigner = Assigner(n, k)
        except ValueError:
            assigner = None  # fewer robots than k groups of B: no assignment (and no success) exists
    if assigner is not None:
        # A target can only be encircled (either criterion) on a frame where at least B robots are within
        # rho + D_thred of it: on the other frames success is false whatever the assignment.
        dist = np.hypot(
            rp[:, :, None, 0] - tp[:, None, :, 0], rp[:, :, None, 1] - tp[:, None, :, 1]
        )  # (F, N, K)
        near = dist <= setup.rho_m + setup.d_thred_m
        candidate = tracked & ((near.sum(axis=1) >= B_MIN).any(axis=1))
        rows = assigner.n_label_vectors if assigner.uses_table else 1
        assign = tracked
        if rows * idx.size > ASSIGN_BUDGET:
            # A big label table (e.g. 912 rows for 10 robots on 2 targets): assign exactly on the candidate
            # frames and once per policy period (as the live judge does), and hold the assignment in between
            # for the group errors.
            per = max(1, round(setup.policy_period_s / max(np.median(np.diff(mocap.t_ns)) * 1e-9, 1e-6)))
            tick = np.zeros(f, dtype=bool)
            tick[::per] = True
            assign = tracked & (candidate | tick)
            exact = bool(assign.sum() == idx.size)
        sel_all = np.flatnonzero(assign)
        groups[sel_all] = assign_frames(assigner, rp[sel_all], tp[sel_all], dist[sel_all])
        if not exact:  # hold the last assignment over the frames in between (tracked frames only)
            last = np.maximum.accumulate(np.where(assign, np.arange(f), -1))
            fill = tracked & ~assign & (last >= 0)
            groups[fill] = groups[last[fill]]
        cand = np.flatnonzero(candidate)
        for s in range(0, cand.size, SUCCESS_CHUNK):
            sel = cand[s : s + SUCCESS_CHUNK]
            g = groups[sel]
            sp[sel] = success_per_target(rp[sel], tp[sel], g, "paper", setup.rho_m, setup.d_thred_m)
            ss[sel] = success_per_target(rp[sel], tp[sel], g, "strict", setup.rho_m, setup.d_thred_m)
    rad_mean, rad_max, spc_mean, spc_max = group_errors(rp, tp, groups, setup.rho_m)

    radius = np.array([setup.radii_m.get(r, spec.ROBOT_RADIUS_M) for r in setup.robot_ids])
    t_rad = np.array([setup.radii_m.get(t, spec.TARGET_RADIUS_M) for t in setup.target_ids])
    o_rad = np.array([setup.radii_m.get(o, spec.OBSTACLE_RADIUS_M) for o in setup.obstacle_ids])
    # Gaps only between tracked bodies. Computed body-major ((pairs, F) rows, x and y apart: contiguous), and
    # kept so: the arrays below are transposed views, (F, ...) as documented, whose columns are contiguous.
    (rx, ry), (tx, ty), (ox, oy) = (
        (np.where(ok, pos[..., 0], np.nan).T.copy(), np.where(ok, pos[..., 1], np.nan).T.copy())
        for pos, ok in ((rp, r_ok), (tp, t_ok), (op, o_ok))
    )
    pairs = np.array([(i, j) for i in range(n) for j in range(i + 1, n)], dtype=np.intp).reshape(-1, 2)
    a, b = pairs[:, 0], pairs[:, 1]
    gap_rr = (np.hypot(rx[a] - rx[b], ry[a] - ry[b]) - (radius[a] + radius[b])[:, None]).T
    gap_rt = (
        np.hypot(rx[:, None] - tx[None], ry[:, None] - ty[None])
        - (radius[:, None] + t_rad[None, :])[..., None]
    ).transpose(2, 0, 1)
    gap_ro = (
        np.hypot(rx[:, None] - ox[None], ry[:, None] - oy[None])
        - (radius[:, None] + o_rad[None, :])[..., None]
    ).transpose(2, 0, 1)
    return FrameAnalysis(
        t_s=(mocap.t_ns - t0_ns) * 1e-9,
        robots=rp,
        targets=tp,
        obstacles=op,
        robot_valid=r_ok,
        tracked=tracked,
        groups=groups,
        success_paper=sp,
        success_strict=ss,
        radius_err_m=rad_mean,
        radius_err_max_m=rad_max,
        spacing_err_m=spc_mean,
        spacing_err_max_m=spc_max,
        pairs=pairs,
        gap_rr=gap_rr,
        gap_rt=gap_rt,
        gap_ro=gap_ro,
        groups_every_frame=exact,
    )


def assign_frames(assigner: Assigner, rp: np.ndarray, tp: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """The assignment `sim.task.Assigner` makes on each of these frames: (B, N) target index per robot.
    rp (B, N, 2), tp (B, K, 2) [m]; dist (B, N, K) [m] their distances.

    With a big label table (10 robots on 2 targets: 912 rows) the Assigner runs on every INHERIT_STRIDE-th
    frame (the reference) and on the frames where the following bound does not decide. A labelling's cost is
    the sum over robots of the distance to its target: from the reference to a later frame it changes by at
    most delta = sum_i max_k |d_ik(frame) - d_ik(reference)|, so a reference labelling that is cheaper than any
    other by more than 2 delta is still the cheapest there, by more than the costs' rounding (the slack): the
    Assigner would pick it. Same result as assigning every frame; ties are left to the Assigner. (Kept here,
    not in sim.task: only a recording's long runs of similar frames make it pay; see the module docstring.)
    """
    rows = assigner.n_label_vectors if assigner.uses_table else 1
    step = max(64, ASSIGN_CELLS // max(rows, 1))

    def direct(idx: np.ndarray) -> np.ndarray:
        out = np.empty((idx.size, rp.shape[1]), dtype=np.int64)
        for s in range(0, idx.size, step):
            out[s : s + step] = assigner(rp[idx[s : s + step]], tp[idx[s : s + step]])
        return out

    b, n = rp.shape[0], rp.shape[1]
    if rows < INHERIT_ROWS or b <= INHERIT_STRIDE:
        return direct(np.arange(b))
    k = tp.shape[1]
    refs = np.arange(0, b, INHERIT_STRIDE)
    groups = np.empty((b, n), dtype=np.int64)
    groups[refs] = direct(refs)
    table = assigner.table  # (rows, N): every feasible labelling
    one_hot = np.zeros((rows, n * k))
    one_hot[np.arange(rows)[:, None], np.arange(n) * k + table] = 1.0
    margin = np.zeros(refs.size)
    for s in range(0, refs.size, step):
        cost = dist[refs[s : s + step]].reshape(-1, n * k) @ one_hot.T  # (refs, rows) [m]
        two = np.partition(cost, 1, axis=1)
        ok = (table[cost.argmin(axis=1)] == groups[refs[s : s + step]]).all(axis=1)
        margin[s : s + step] = np.where(ok, two[:, 1] - two[:, 0], 0.0)
    ref = np.arange(b) // INHERIT_STRIDE
    change = np.abs(dist - dist[refs][ref])
    delta = (
        change.max(axis=2).sum(axis=1) if k > 2 else np.maximum(change[..., 0], change[..., -1]).sum(axis=1)
    )
    inherit = margin[ref] > 2.0 * delta + INHERIT_SLACK_M
    inherit[refs] = False
    groups[inherit] = groups[refs][ref[inherit]]
    rest = np.flatnonzero(~inherit)
    rest = rest[rest % INHERIT_STRIDE != 0]
    if rest.size:
        groups[rest] = direct(rest)
    return groups


def _robot_sum(x: np.ndarray) -> np.ndarray:
    """Row sums of an (F, N) array, robot after robot: the order (and rounding) of numpy's sum over the middle
    axis of an (F, N, K) array."""
    acc = x[:, 0].copy()
    for i in range(1, x.shape[1]):
        acc += x[:, i]
    return acc


def group_errors(
    rp: np.ndarray, tp: np.ndarray, groups: np.ndarray, rho: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per frame and group: mean and max |dist to target - rho|, and mean and max |gap - d| between cyclic
    neighbours sorted by angle around the target (d = 2 rho sin(pi / n), eq. (1)). NaN where untracked.
    (x and y apart and a group at a time: (F, N) arrays, not (F, N, 2) or (F, N, K).)"""
    f, n = groups.shape
    k = tp.shape[1]
    nan = np.full((f, k), np.nan)
    if f == 0 or n == 0 or k == 0:
        return nan, nan.copy(), nan.copy(), nan.copy()
    ok = groups >= 0
    g = np.where(ok, groups, 0)
    rx, ry = rp[..., 0], rp[..., 1]
    relx = rx - np.take_along_axis(tp[..., 0], g, axis=1)
    rely = ry - np.take_along_axis(tp[..., 1], g, axis=1)
    err = np.abs(np.hypot(relx, rely) - rho)  # (F, N) [m]
    member = [(g == c) & ok for c in range(k)]
    size = np.stack([m.sum(axis=1) for m in member], axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rad_mean = np.where(size > 0, np.stack([_robot_sum(err * m) for m in member], axis=1) / size, np.nan)
        rad_max = np.where(
            size > 0, np.stack([np.where(m, err, -np.inf).max(axis=1) for m in member], axis=1), np.nan
        )
    # Sort the robots by (group, angle around the own target); each one's successor is the next robot of the
    # same group in that order, the group's first robot after its last.
    angle = np.mod(np.arctan2(rely, relx), 2.0 * np.pi) / (2.0 * np.pi)  # [0, 1)
    order = np.argsort(np.where(ok, g + angle, np.inf), axis=1)
    gs = np.take_along_axis(np.where(ok, g, -1), order, axis=1)
    px = np.take_along_axis(rx, order, axis=1)
    py = np.take_along_axis(ry, order, axis=1)
    j = np.arange(n)
    starts = np.concatenate([np.ones((f, 1), bool), gs[:, 1:] != gs[:, :-1]], axis=1)
    first = np.maximum.accumulate(np.where(starts, j, 0), axis=1)
    same_next = np.concatenate([gs[:, 1:] == gs[:, :-1], np.zeros((f, 1), bool)], axis=1)
    succ = np.where(same_next, j + 1, first)
    gap = np.hypot(np.take_along_axis(px, succ, axis=1) - px, np.take_along_axis(py, succ, axis=1) - py)
    gsize = np.take_along_axis(size, np.maximum(gs, 0), axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        d_k = 2.0 * rho * np.sin(np.pi / np.maximum(gsize, 1))
    serr = np.abs(gap - d_k)
    smember = [(gs == c) for c in range(k)]
    with np.errstate(invalid="ignore", divide="ignore"):
        spc_mean = np.where(
            size > 1, np.stack([_robot_sum(serr * m) for m in smember], axis=1) / size, np.nan
        )
        spc_max = np.where(
            size > 1, np.stack([np.where(m, serr, -np.inf).max(axis=1) for m in smember], axis=1), np.nan
        )
    return rad_mean, rad_max, spc_mean, spc_max
