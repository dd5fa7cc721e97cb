"""ORCA collision avoidance (van den Berg et al. 2011, the RVO2 library's algorithm) for 2D discs, in numpy.

What follows RVO2 (`Agent::computeNewVelocity`, `linearProgram1/2/3`): one ORCA half-plane per neighbour,
the incremental 2D linear program that finds the velocity closest to the preferred one inside the speed
circle and all half-planes, and, when they are infeasible, the 3D program that minimises the largest
violation of the agent half-planes while keeping the obstacle half-planes.
What differs: obstacles are static discs (RVO2 has polygons), built like agents with zero velocity, the
obstacle time horizon and full responsibility, and kept as the hard ("obstacle") lines of linearProgram3.
Non-reactive movers (the MECA targets) are agents that take no share of the avoidance: full responsibility,
their own velocity, agent time horizon, soft lines like the other agents. Other agents take half (reciprocal).
Neighbours are every other agent / disc within `neighbor_dist_m` (RVO2's maxNeighbors cap is not modelled),
ordered by distance as RVO2 orders them.

Cost: the half-planes of all agents of all episodes are built in one vectorized pass (each agent pair
once: swapping two discs negates the line); the linear programs run vectorized over agents too, with a
Python loop over the J lines of an agent calling the 1D program on the agents whose current optimum
violates line i. The infeasible case (linearProgram3) adds up to J 2D programs over just the agents that
need it. So a call costs O(J^2) numpy calls, each over the whole batch: about 5 ms of CPU for 256
episodes x 6 robots with 2 obstacles and 2 targets (J = 9) on the 2-core development machine.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from onboard.spec import DT_S

RVO_EPSILON = 1e-5  # RVO2's threshold for (almost) parallel lines
_TINY = 1e-12


@dataclass(frozen=True)
class OrcaLines:
    """ORCA half-planes of M agents, J lines each: the permitted side is left of the direction (dx, dy)
    through the point (px, py).

    px, py, dx, dy (J, M) [m/s], batch-last so each line is one contiguous vector over agents; valid (J, M)
    bool (a missing or out-of-range neighbour's line is ignored); the first n_hard lines are the obstacle
    lines that linearProgram3 never relaxes.
    """

    px: np.ndarray
    py: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    valid: np.ndarray
    n_hard: int

    def take(self, rows: np.ndarray) -> OrcaLines:
        """The lines of a subset of the agents (np.take keeps the arrays C-contiguous)."""
        return OrcaLines(
            *(np.take(a, rows, axis=1) for a in (self.px, self.py, self.dx, self.dy, self.valid)), self.n_hard
        )


def _det(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    return ax * by - ay * bx


def _vo_lines(
    rx: np.ndarray,
    ry: np.ndarray,
    vx: np.ndarray,
    vy: np.ndarray,
    r: np.ndarray,
    inv_horizon: float,
    inv_dt: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The ORCA line of each (agent, neighbour) pair, as in RVO2's agent loop.

    (rx, ry) = p_other - p, (vx, vy) = v - v_other, r the combined radius, all broadcastable to one shape.
    Returns (ux, uy, dx, dy): u, the smallest change of relative velocity that leaves the velocity obstacle,
    and the line's direction. The line passes through v + responsibility * u. Swapping the two discs
    negates u and the direction (the velocity obstacle is point-symmetric), which `orca_lines` uses to
    build each agent pair once.
    """
    r_sq = r * r
    dist_sq = rx * rx + ry * ry

    # No collision: w runs from the cut-off circle's centre (rel_pos / tau) to the relative velocity.
    wx, wy = vx - inv_horizon * rx, vy - inv_horizon * ry
    w_len_sq = wx * wx + wy * wy
    dot = wx * rx + wy * ry
    on_cutoff = (dot < 0.0) & (dot * dot > r_sq * w_len_sq)
    w_len = np.sqrt(w_len_sq)
    inv_w = 1.0 / np.maximum(w_len, _TINY)
    uwx, uwy = wx * inv_w, wy * inv_w
    cut_s = r * inv_horizon - w_len  # project on the cut-off circle: u = cut_s * unit(w)
    # Project on the left (s = +1) or right (s = -1) leg of the cone; arithmetic, not np.where, because
    # numpy's where is slow on unpredictable masks.
    leg = np.sqrt(np.maximum(dist_sq - r_sq, 0.0))
    inv_d = 1.0 / np.maximum(dist_sq, _TINY)
    s = 2.0 * (_det(rx, ry, wx, wy) > 0.0) - 1.0
    ldx = (s * rx * leg - ry * r) * inv_d
    ldy = (rx * r + s * ry * leg) * inv_d
    proj = vx * ldx + vy * ldy
    lux, luy = proj * ldx - vx, proj * ldy - vy

    # Already overlapping: project on the cut-off circle of one time step.
    cx, cy = vx - inv_dt * rx, vy - inv_dt * ry
    c_len = np.sqrt(cx * cx + cy * cy)
    degenerate = c_len <= _TINY  # overlapping centres with matching velocity: pick any direction
    inv_c = 1.0 / np.maximum(c_len, _TINY)
    cux = np.where(degenerate, 1.0, cx * inv_c)
    cuy = np.where(degenerate, 0.0, cy * inv_c)
    col_s = r * inv_dt - c_len

    colliding = dist_sq <= r_sq
    dx = np.where(colliding, cuy, np.where(on_cutoff, uwy, ldx))
    dy = np.where(colliding, -cux, np.where(on_cutoff, -uwx, ldy))
    ux = np.where(colliding, col_s * cux, np.where(on_cutoff, cut_s * uwx, lux))
    uy = np.where(colliding, col_s * cuy, np.where(on_cutoff, cut_s * uwy, luy))
    return ux, uy, dx, dy


def _param(a: np.ndarray | float, b: int, n: int) -> np.ndarray:
    """A scalar or (B, n) parameter as a batch-last (n, B) array."""
    a = np.asarray(a, dtype=np.float64)
    return np.broadcast_to(a.T if a.ndim == 2 else a, (n, b))


def orca_lines(
    position: np.ndarray,
    velocity: np.ndarray,
    radius: np.ndarray | float,
    max_speed: np.ndarray | float,
    *,
    static_pos: np.ndarray | None = None,
    static_radius: np.ndarray | float = 0.0,
    moving_pos: np.ndarray | None = None,
    moving_vel: np.ndarray | None = None,
    moving_radius: np.ndarray | float = 0.0,
    time_horizon_s: float = 1.0,
    time_horizon_obst_s: float = 1.0,
    time_horizon_mover_s: float | None = None,
    dt_s: float = DT_S,
    neighbor_dist_m: float = np.inf,
) -> OrcaLines:
    """The ORCA half-planes of every agent of a batch (B, A, 2) (see `orca_velocities` for the arguments).

    Lines per agent, in order: static discs (hard), then other agents and movers (soft), each group sorted by
    distance as RVO2 sorts its neighbours; agent a of episode b is column m = a B + b.
    """
    pos = np.asarray(position, dtype=np.float64)
    vel = np.asarray(velocity, dtype=np.float64)
    b, a = pos.shape[:2]
    x, y = pos[..., 0].T[:, None, :], pos[..., 1].T[:, None, :]  # (A, 1, B): agent axis first
    vx, vy = vel[..., 0].T[:, None, :], vel[..., 1].T[:, None, :]
    r = _param(radius, b, a)[:, None, :]
    vmax = _param(max_speed, b, a)[:, None, :]
    inv_tau, inv_tau_obst, inv_dt = 1.0 / time_horizon_s, 1.0 / time_horizon_obst_s, 1.0 / dt_s

    def other(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # (B, X, 2) -> (1, X, B) each
        p = np.asarray(p, dtype=np.float64)
        return p[..., 0].T[None], p[..., 1].T[None]

    groups: list[list[tuple[np.ndarray, ...]]] = [[], []]  # hard, soft; each (px, py, dx, dy, valid, dist)
    if static_pos is not None and np.shape(static_pos)[1] > 0:
        ox, oy = other(static_pos)
        sr = _param(static_radius, b, ox.shape[1])[None]
        rx, ry = ox - x, oy - y  # (A, S, B)
        dist = np.sqrt(rx * rx + ry * ry)
        ux, uy, dx, dy = _vo_lines(rx, ry, vx, vy, r + sr, inv_tau_obst, inv_dt)
        # RVO2 considers an obstacle within timeHorizonObst * maxSpeed + radius of the agent.
        valid = (dist - sr < time_horizon_obst_s * vmax + r) & (dist - sr - r < neighbor_dist_m)
        groups[0].append((vx + ux, vy + uy, dx, dy, valid, dist))
    if a > 1:
        # Each unordered pair once (i < j), then mirrored: agent j's line is -u through v_j, direction -d.
        iu, ju = np.triu_indices(a, 1)
        xa, ya, vxa, vya, ra = x[:, 0], y[:, 0], vx[:, 0], vy[:, 0], r[:, 0]  # (A, B)
        rx, ry = xa[ju] - xa[iu], ya[ju] - ya[iu]  # (P, B)
        ux, uy, dx, dy = _vo_lines(
            rx, ry, vxa[iu] - vxa[ju], vya[iu] - vya[ju], ra[iu] + ra[ju], inv_tau, inv_dt
        )
        dist_pair = np.sqrt(rx * rx + ry * ry)
        fields = []
        for mine, theirs in (
            (vxa[iu] + 0.5 * ux, vxa[ju] - 0.5 * ux),
            (vya[iu] + 0.5 * uy, vya[ju] - 0.5 * uy),
            (dx, -dx),
            (dy, -dy),
            (dist_pair, dist_pair),
        ):
            f = np.zeros((a, a, b))
            f[iu, ju], f[ju, iu] = mine, theirs
            fields.append(f)
        dist = fields[4] + np.where(np.eye(a, dtype=bool), np.inf, 0.0)[:, :, None]
        groups[1].append((*fields[:4], dist < neighbor_dist_m, dist))
    if moving_pos is not None and np.shape(moving_pos)[1] > 0:
        ox, oy = other(moving_pos)
        ovx, ovy = (0.0, 0.0) if moving_vel is None else other(moving_vel)
        mr = _param(moving_radius, b, ox.shape[1])[None]
        rx, ry = ox - x, oy - y
        dist = np.sqrt(rx * rx + ry * ry)
        inv_tau_mover = inv_tau if time_horizon_mover_s is None else 1.0 / time_horizon_mover_s
        ux, uy, dx, dy = _vo_lines(rx, ry, vx - ovx, vy - ovy, r + mr, inv_tau_mover, inv_dt)
        groups[1].append((vx + ux, vy + uy, dx, dy, dist < neighbor_dist_m, dist))

    columns: list[list[np.ndarray]] = [[] for _ in range(5)]
    n_hard = 0
    for h, group in enumerate(groups):
        if not group:
            continue
        full = [[np.broadcast_to(f, parts[-1].shape) for f in parts] for parts in group]
        fields = [np.concatenate(f, axis=1) for f in zip(*full, strict=True)]  # each (A, X, B)
        *arrays, dist = [f.transpose(1, 0, 2).reshape(f.shape[1], a * b) for f in fields]  # (X, M)
        valid = arrays[4]
        if arrays[0].shape[0] > 1:
            order = np.argsort(np.where(valid, dist, np.inf), axis=0, kind="stable")
            arrays = [np.take_along_axis(f, order, axis=0) for f in arrays]
        if h == 0:
            n_hard = arrays[0].shape[0]
        for c, f in zip(columns, arrays, strict=True):
            c.append(f)
    if not columns[0]:
        zeros = np.zeros((0, a * b))
        return OrcaLines(zeros, zeros, zeros, zeros, zeros.astype(bool), 0)
    return OrcaLines(*(np.ascontiguousarray(np.concatenate(c, axis=0)) for c in columns), n_hard)


# --- Linear programs (RVO2 linearProgram1/2/3, vectorized over agents) --------------------------------------


def _lp1(
    lines: OrcaLines, i: int, radius: np.ndarray, opt_x: np.ndarray, opt_y: np.ndarray, direction_opt: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Optimum on line i subject to lines 0..i-1 and the speed circle, for m agents: (ok, x, y), each (m,)."""
    px, py, dx, dy = lines.px[i], lines.py[i], lines.dx[i], lines.dy[i]
    dot = px * dx + py * dy
    disc = dot * dot + radius * radius - (px * px + py * py)
    ok = disc >= 0.0  # else the speed circle excludes line i entirely
    sq = np.sqrt(np.maximum(disc, 0.0))
    t_left, t_right = -dot - sq, -dot + sq
    if i > 0:
        qx, qy, ex, ey, vj = lines.px[:i], lines.py[:i], lines.dx[:i], lines.dy[:i], lines.valid[:i]
        denom = _det(dx, dy, ex, ey)
        numer = _det(ex, ey, px - qx, py - qy)
        parallel = np.abs(denom) <= RVO_EPSILON
        ok &= ~np.any(vj & parallel & (numer < 0.0), axis=0)  # parallel, and line i on the wrong side
        t = numer / np.where(parallel, 1.0, denom)
        bounds = vj & ~parallel
        t_right = np.minimum(t_right, np.where(bounds & (denom >= 0.0), t, np.inf).min(axis=0))
        t_left = np.maximum(t_left, np.where(bounds & (denom < 0.0), t, -np.inf).max(axis=0))
        ok &= t_left <= t_right
    if direction_opt:
        t = np.where(opt_x * dx + opt_y * dy > 0.0, t_right, t_left)
    else:
        t = np.clip(dx * (opt_x - px) + dy * (opt_y - py), t_left, t_right)
    return ok, px + t * dx, py + t * dy


def _lp2(
    lines: OrcaLines, radius: np.ndarray, opt_x: np.ndarray, opt_y: np.ndarray, direction_opt: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The velocity closest to opt (or, direction_opt, farthest along the unit vector opt) inside the
    speed circle and every valid line, for m agents.

    Returns (fail, x, y), each (m,): fail is the first line that made the program infeasible (the result is
    then the optimum before that line), or J where it succeeded.
    """
    j, m = lines.valid.shape
    if direction_opt:
        x, y = opt_x * radius, opt_y * radius
    else:
        norm = np.sqrt(opt_x * opt_x + opt_y * opt_y)
        scale = np.minimum(1.0, radius / np.maximum(norm, _TINY))
        x, y = opt_x * scale, opt_y * scale
    fail = np.full(m, j, dtype=np.int64)
    active = np.ones(m, dtype=bool)
    for i in range(j):
        violated = _det(lines.dx[i], lines.dy[i], lines.px[i] - x, lines.py[i] - y) > 0.0
        violated &= active & lines.valid[i]
        if not violated.any():
            continue
        idx = np.flatnonzero(violated)
        ok, nx, ny = _lp1(lines.take(idx), i, radius[idx], opt_x[idx], opt_y[idx], direction_opt)
        x[idx[ok]], y[idx[ok]] = nx[ok], ny[ok]
        bad = idx[~ok]
        fail[bad] = i
        active[bad] = False
    return fail, x, y


def _lp3(lines: OrcaLines, begin: np.ndarray, radius: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
    """RVO2 linearProgram3, in place on (x, y), for agents whose 2D program failed at line `begin`:
    minimise the largest penetration of the soft lines, keeping the hard ones (a 2D program projected on
    each violated line in turn)."""
    n_hard = lines.n_hard
    j = lines.valid.shape[0]
    distance = np.zeros(len(begin))
    for i in range(int(begin.min()), j):
        pen = _det(lines.dx[i], lines.dy[i], lines.px[i] - x, lines.py[i] - y)
        rows = np.flatnonzero((i >= begin) & lines.valid[i] & (pen > distance))
        if rows.size == 0:
            continue
        sub = lines.take(rows)
        px, py, dx, dy = sub.px[i], sub.py[i], sub.dx[i], sub.dy[i]
        parts = [tuple(a[:n_hard] for a in (sub.px, sub.py, sub.dx, sub.dy, sub.valid))]
        if i > n_hard:
            qx, qy, ex, ey = sub.px[n_hard:i], sub.py[n_hard:i], sub.dx[n_hard:i], sub.dy[n_hard:i]
            determinant = _det(dx, dy, ex, ey)
            parallel = np.abs(determinant) <= RVO_EPSILON
            same_way = dx * ex + dy * ey > 0.0
            s = _det(ex, ey, px - qx, py - qy) / np.where(parallel, 1.0, determinant)
            # Parallel lines pointing the same way add nothing; opposite ones meet half-way.
            lx = np.where(parallel, 0.5 * (px + qx), px + s * dx)
            ly = np.where(parallel, 0.5 * (py + qy), py + s * dy)
            nx, ny = ex - dx, ey - dy
            inv = 1.0 / np.maximum(np.sqrt(nx * nx + ny * ny), _TINY)
            parts.append((lx, ly, nx * inv, ny * inv, sub.valid[n_hard:i] & ~(parallel & same_way)))
        proj = OrcaLines(*(np.concatenate(f, axis=0) for f in zip(*parts, strict=True)), n_hard)
        fail, nx, ny = _lp2(proj, radius[rows], -dy, dx, direction_opt=True)
        # Failure "should in principle not happen" (RVO2): floating point error; keep the current result.
        good = fail >= proj.valid.shape[0]
        x[rows[good]], y[rows[good]] = nx[good], ny[good]
        distance[rows] = _det(dx, dy, px - x[rows], py - y[rows])


def solve_velocities(
    lines: OrcaLines, pref_velocity: np.ndarray, max_speed: np.ndarray | float
) -> np.ndarray:
    """RVO2's linearProgram2 then, where it fails, linearProgram3. pref_velocity (M, 2) [m/s] -> (M, 2)."""
    pref = np.asarray(pref_velocity, dtype=np.float64).reshape(-1, 2)
    vmax = np.broadcast_to(np.asarray(max_speed, dtype=np.float64), (pref.shape[0],)).copy()
    fail, x, y = _lp2(lines, vmax, pref[:, 0].copy(), pref[:, 1].copy(), direction_opt=False)
    need = np.flatnonzero(fail < lines.valid.shape[0])
    if need.size:
        sx, sy = x[need], y[need]
        _lp3(lines.take(need), fail[need], vmax[need], sx, sy)
        x[need], y[need] = sx, sy
    return np.stack([x, y], axis=-1)


def orca_velocities(
    position: np.ndarray,
    velocity: np.ndarray,
    pref_velocity: np.ndarray,
    radius: np.ndarray | float,
    max_speed: np.ndarray | float,
    *,
    static_pos: np.ndarray | None = None,
    static_radius: np.ndarray | float = 0.0,
    moving_pos: np.ndarray | None = None,
    moving_vel: np.ndarray | None = None,
    moving_radius: np.ndarray | float = 0.0,
    time_horizon_s: float = 1.0,
    time_horizon_obst_s: float = 1.0,
    dt_s: float = DT_S,
    neighbor_dist_m: float = np.inf,
) -> np.ndarray:
    """ORCA velocities for the agents of one scene (A, 2) or of a batch of scenes (B, A, 2).

    position [m], velocity and pref_velocity [m/s] (..., A, 2); radius [m] and max_speed [m/s] scalars or
    (..., A). Agents of one scene avoid each other reciprocally (each takes half). static_pos (..., S, 2) are
    discs of static_radius (obstacles: hard constraints, full responsibility, horizon time_horizon_obst_s);
    moving_pos / moving_vel (..., T, 2) are non-reactive discs of moving_radius (e.g. targets: full
    responsibility, horizon time_horizon_s). dt_s is the step used when two discs already overlap.
    Returns the new velocities, the same shape as position.
    """
    p = np.asarray(position, dtype=np.float64)
    single = p.ndim == 2

    def batch(x):
        if x is None:
            return None
        x = np.asarray(x, dtype=np.float64)
        return x[None] if single else x

    def batch_param(x):
        x = np.asarray(x, dtype=np.float64)
        return x[None] if single and x.ndim >= 1 else x

    p = batch(p)
    b, a = p.shape[:2]
    lines = orca_lines(
        p,
        batch(velocity),
        batch_param(radius),
        batch_param(max_speed),
        static_pos=batch(static_pos),
        static_radius=batch_param(static_radius),
        moving_pos=batch(moving_pos),
        moving_vel=batch(moving_vel),
        moving_radius=batch_param(moving_radius),
        time_horizon_s=time_horizon_s,
        time_horizon_obst_s=time_horizon_obst_s,
        dt_s=dt_s,
        neighbor_dist_m=neighbor_dist_m,
    )
    # Columns are agent-major (m = a B + b): reorder the per-agent inputs and the result to match.
    pref = batch(pref_velocity).transpose(1, 0, 2).reshape(-1, 2)
    vmax = _param(batch_param(max_speed), b, a).reshape(-1)
    out = solve_velocities(lines, pref, vmax).reshape(a, b, 2).transpose(1, 0, 2)
    return out[0] if single else out
