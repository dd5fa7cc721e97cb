"""Tests of the numpy ORCA: the linear programs against scipy, and collision-free motion in simple scenes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import linprog

from sim.orca import OrcaLines, orca_lines, orca_velocities, solve_velocities

DT = 0.1
RADIUS = 0.05
V_MAX = 1.0


def simulate(start, goal, steps=80, **orca_kwargs):
    """Agents driven to their goals at up to V_MAX through ORCA, p += v dt: (closest centre distance over
    the run, farthest final distance from a goal)."""
    p = np.array(start, dtype=float)
    goal = np.array(goal, dtype=float)
    v = np.zeros_like(p)
    closest = np.inf
    for _ in range(steps):
        to_goal = goal - p
        dist = np.linalg.norm(to_goal, axis=-1, keepdims=True)
        pref = to_goal * np.minimum(V_MAX / np.maximum(dist, 1e-12), 1.0 / DT)  # arrive without overshoot
        v = orca_velocities(p, v, pref, RADIUS, V_MAX, dt_s=DT, **orca_kwargs)
        p = p + v * DT
        if len(p) > 1:
            centre = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(len(p)) * 1e9
            closest = min(closest, centre.min())
    return closest, np.linalg.norm(p - goal, axis=-1).max()


def test_without_neighbours_the_preferred_velocity_is_kept_up_to_max_speed():
    v = orca_velocities(
        np.zeros((2, 2)) + [[0, 0], [5, 5]],
        np.zeros((2, 2)),
        [[0.3, 0.4], [3.0, 4.0]],
        RADIUS,
        1.0,
        neighbor_dist_m=1.0,
    )
    np.testing.assert_allclose(v, [[0.3, 0.4], [0.6, 0.8]])


def test_one_half_plane_projects_the_preferred_velocity_onto_its_edge():
    # Permitted: left of direction (1, 0) through (0, 0.5), i.e. v_y >= 0.5.
    one = np.ones((1, 1))
    lines = OrcaLines(px=0 * one, py=0.5 * one, dx=one, dy=0 * one, valid=one.astype(bool), n_hard=0)
    np.testing.assert_allclose(solve_velocities(lines, [[0.3, 0.0]], 1.0), [[0.3, 0.5]])
    # The same edge, but the speed circle forces the point to the circle: (sqrt(0.75), 0.5).
    np.testing.assert_allclose(solve_velocities(lines, [[2.0, 0.0]], 1.0), [[np.sqrt(0.75), 0.5]])


@pytest.mark.parametrize(
    "start,goal",
    [
        ([[-1.0, 0.0], [1.0, 0.0]], [[1.0, 0.0], [-1.0, 0.0]]),  # head-on, exactly symmetric
        ([[-1.0, 0.02], [1.0, 0.0]], [[1.0, 0.02], [-1.0, 0.0]]),  # head-on, slightly offset
        ([[-1.0, 0.0], [0.0, -1.0]], [[1.0, 0.0], [0.0, 1.0]]),  # crossing at right angles
        ([[-1, -1], [1, -1], [1, 1], [-1, 1]], [[1, 1], [-1, 1], [-1, -1], [1, -1]]),  # 4-agent swap
    ],
    ids=["head-on", "head-on-offset", "crossing", "four-swap"],
)
def test_reciprocal_agents_never_overlap_and_reach_their_goals(start, goal):
    closest, final_error = simulate(start, goal, steps=80, time_horizon_s=1.0)
    assert closest >= 2 * RADIUS - 1e-9
    assert final_error < 1e-6


def test_agent_heading_at_a_static_disc_goes_around_it():
    disc, disc_radius = np.array([[0.0, 0.0]]), 0.08
    p, v, goal = np.array([[-1.0, 0.01]]), np.zeros((1, 2)), np.array([[1.0, 0.01]])
    min_gap, max_detour = np.inf, 0.0
    for _ in range(60):
        to_goal = goal - p
        dist = np.linalg.norm(to_goal, axis=-1, keepdims=True)
        pref = to_goal * np.minimum(V_MAX / np.maximum(dist, 1e-12), 1.0 / DT)
        v = orca_velocities(p, v, pref, RADIUS, V_MAX, static_pos=disc, static_radius=disc_radius, dt_s=DT)
        p = p + v * DT
        min_gap = min(min_gap, np.linalg.norm(p[0] - disc[0]) - RADIUS - disc_radius)
        max_detour = max(max_detour, abs(p[0, 1]))
    assert min_gap >= -1e-9
    assert max_detour > RADIUS + disc_radius - 0.02  # it went round, not through
    np.testing.assert_allclose(p, goal, atol=1e-6)


def test_non_reactive_mover_is_avoided_with_full_responsibility():
    # A disc crosses at 0.8 m/s straight through a resting agent and does not yield; the agent, which wants
    # to stay home, steps aside and never overlaps it.
    p, v = np.array([[0.0, 0.0]]), np.zeros((1, 2))
    mover, mover_vel = np.array([[-1.0, 0.01]]), np.array([[0.8, 0.0]])
    min_gap, max_offset = np.inf, 0.0
    for _ in range(30):
        v = orca_velocities(
            p,
            v,
            -p / DT * 0.2,
            RADIUS,
            V_MAX,
            moving_pos=mover,
            moving_vel=mover_vel,
            moving_radius=RADIUS,
            dt_s=DT,
        )
        p = p + v * DT
        mover = mover + mover_vel * DT
        min_gap = min(min_gap, np.linalg.norm(p[0] - mover[0]) - 2 * RADIUS)
        max_offset = max(max_offset, np.linalg.norm(p[0]))
    assert min_gap >= -1e-9
    assert max_offset > 0.05  # it had to move
    assert mover[0, 0] > 1.0  # the mover has passed


def test_mover_horizon_changes_only_the_lines_against_movers():
    # Two agents and one mover ahead of agent 0: a shorter horizon against movers lets agent 0 keep more of
    # its speed toward the mover; the robot-robot lines are those of the shared horizon either way.
    p = np.array([[[0.0, 0.0], [0.0, 0.5]]])
    v = np.array([[[0.8, 0.0], [0.0, 0.0]]])
    mover = dict(moving_pos=np.array([[[0.3, 0.0]]]), moving_vel=np.zeros((1, 1, 2)), moving_radius=RADIUS)
    kw = dict(time_horizon_s=1.0, time_horizon_obst_s=1.0, dt_s=DT)
    same = orca_lines(p, v, RADIUS, V_MAX, **mover, **kw, time_horizon_mover_s=1.0)
    default = orca_lines(p, v, RADIUS, V_MAX, **mover, **kw)
    short = orca_lines(p, v, RADIUS, V_MAX, **mover, **kw, time_horizon_mover_s=0.1)
    for f in ("px", "py", "dx", "dy"):
        np.testing.assert_array_equal(getattr(same, f), getattr(default, f))
    no_mover = orca_lines(p, v, RADIUS, V_MAX, **kw)
    no_mover_short = orca_lines(p, v, RADIUS, V_MAX, **kw, time_horizon_mover_s=0.1)
    np.testing.assert_array_equal(no_mover.px, no_mover_short.px)
    pref = np.array([[1.0, 0.0], [0.0, 0.0]])
    v_long = solve_velocities(default, pref, V_MAX)
    v_short = solve_velocities(short, pref, V_MAX)
    assert v_short[0, 0] > v_long[0, 0] + 0.1


def test_batched_call_equals_one_call_per_scene():
    rng = np.random.default_rng(5)
    b, a = 6, 5
    args = dict(
        position=rng.uniform(-0.5, 0.5, (b, a, 2)),
        velocity=rng.uniform(-0.5, 0.5, (b, a, 2)),
        pref_velocity=rng.uniform(-1, 1, (b, a, 2)),
    )
    extra = dict(
        static_pos=rng.uniform(-0.5, 0.5, (b, 2, 2)),
        moving_pos=rng.uniform(-0.5, 0.5, (b, 2, 2)),
        moving_vel=rng.uniform(-0.3, 0.3, (b, 2, 2)),
    )
    together = orca_velocities(
        **args, radius=RADIUS, max_speed=V_MAX, static_radius=0.08, moving_radius=0.05, **extra
    )
    for e in range(b):
        alone = orca_velocities(
            **{k: x[e] for k, x in args.items()},
            radius=RADIUS,
            max_speed=V_MAX,
            static_radius=0.08,
            moving_radius=0.05,
            **{k: x[e] for k, x in extra.items()},
        )
        np.testing.assert_allclose(together[e], alone, atol=1e-12)


def test_linear_programs_match_scipy_on_crowded_scenes():
    # Crowded random scenes make many programs infeasible: then linearProgram3 must minimise the largest
    # violation of the agent lines while keeping the obstacle lines (an LP: checked against scipy's HiGHS
    # with the speed circle as a 256-gon); elsewhere the result must satisfy every line.
    rng = np.random.default_rng(1)
    b, a = 20, 8
    pos = rng.uniform(-0.3, 0.3, (b, a, 2))
    vel = rng.uniform(-1, 1, (b, a, 2))
    pref = rng.uniform(-1, 1, (b, a, 2)).transpose(1, 0, 2).reshape(-1, 2)  # agent-major rows
    obstacles = rng.uniform(-0.4, 0.4, (b, 2, 2))
    lines = orca_lines(pos, vel, RADIUS, V_MAX, static_pos=obstacles, static_radius=0.08)
    result = solve_velocities(lines, pref, V_MAX)
    angles = np.linspace(0, 2 * np.pi, 256, endpoint=False)
    n_infeasible = 0
    for m in range(result.shape[0]):
        valid = lines.valid[:, m]
        hard = (np.arange(len(valid)) < lines.n_hard)[valid]
        px, py, dx, dy = (f[valid, m] for f in (lines.px, lines.py, lines.dx, lines.dy))
        # Penetration of line k by v: det(d_k, p_k - v) = c_k + dy_k v_x - dx_k v_y.
        c = dx * py - dy * px
        pen = c + dy * result[m, 0] - dx * result[m, 1]
        assert np.linalg.norm(result[m]) <= V_MAX + 1e-9
        if pen.max(initial=-1.0) <= 1e-9:
            continue
        a_ub = [[dy[k], -dx[k], 0.0 if hard[k] else -1.0] for k in range(len(c))]
        a_ub += [[np.cos(t), np.sin(t), 0.0] for t in angles]
        b_ub = np.concatenate([-c, np.ones(len(angles))])
        best = linprog([0, 0, 1], A_ub=a_ub, b_ub=b_ub, bounds=[(None, None)] * 3)
        if best.status == 2:  # the obstacle lines alone conflict (an agent already inside obstacles)
            continue
        assert best.status == 0
        n_infeasible += 1
        assert pen[hard].max(initial=0.0) <= 1e-6
        assert pen[~hard].max() == pytest.approx(best.x[2], abs=1e-3)
    assert n_infeasible > 10  # the scenes exercise linearProgram3
