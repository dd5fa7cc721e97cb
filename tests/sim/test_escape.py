"""Target escape rules: Voronoi cells, the flight direction, and the box the targets live in."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull, HalfspaceIntersection

from sim.escape import ESCAPE_RULES, _cells_xy, _clip_general, confine_to_box, make_escape, voronoi_cells
from sim.vecenv import TARGET_CENTRE_HALF_M, VecEnv

H = TARGET_CENTRE_HALF_M


def _scipy_cell(target, robots, h):
    halfspaces = [[1, 0, -h], [-1, 0, -h], [0, 1, -h], [0, -1, -h]]
    for r in robots:
        normal = r - target
        halfspaces.append([normal[0], normal[1], -normal @ (0.5 * (target + r))])
    points = HalfspaceIntersection(np.array(halfspaces), target).intersections
    hull = ConvexHull(points)
    return points[hull.vertices], hull.volume


def _area(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)


def test_voronoi_cells_match_scipy_halfspace_intersection():
    rng = np.random.default_rng(2)
    b, k, n = 60, 2, 6
    targets = rng.uniform(-1.4, 1.4, (b, k, 2))
    robots = rng.uniform(-1.6, 1.6, (b, n, 2))
    robots[:10, 1] = robots[:10, 0]  # two robots on the same spot
    robots[10:20, 2] = 2 * robots[10:20, 1] - robots[10:20, 0]  # three robots on one line
    verts, count = voronoi_cells(targets, robots, H)
    for e in range(b):
        for t in range(k):
            poly = verts[e, t, : count[e, t]]
            ref_pts, ref_area = _scipy_cell(targets[e, t], robots[e], H)
            assert _area(poly) == pytest.approx(ref_area, abs=1e-9)  # also: counter-clockwise (> 0)
            # Every true vertex is one of ours; ours may add coincident duplicates only.
            gap = np.abs(ref_pts[:, None, :] - poly[None]).max(-1).min(1)
            assert gap.max() < 1e-9
            assert count[e, t] >= len(ref_pts)


def test_general_clip_agrees_with_single_exit_path():
    # The fallback (used where rounding yields several exits) computes the same polygons on regular input.
    rng = np.random.default_rng(4)
    targets = rng.uniform(-1.0, 1.0, (40, 1, 2))
    robots = rng.uniform(-1.5, 1.5, (40, 2, 2))
    x, y, count = _cells_xy(targets, robots[:, :1], H)  # clipped by robot 0 only
    t, r = targets[:, 0], robots[:, 1]
    normal = r - t
    offset = 0.5 * (normal * (t + r)).sum(-1)
    gx, gy, gcount = _clip_general(x, y, count, x * normal[:, 0] + y * normal[:, 1] - offset)
    fx, fy, fcount = _cells_xy(targets, robots, H)
    for m in range(40):
        general = np.stack([gx[: gcount[m], m], gy[: gcount[m], m]], -1)
        fast = np.stack([fx[: fcount[m], m], fy[: fcount[m], m]], -1)
        assert len(general) == len(fast)
        assert _area(general) == pytest.approx(_area(fast), abs=1e-12)
        assert np.abs(general[:, None] - fast[None]).max(-1).min(1).max() < 1e-12


@pytest.mark.parametrize("rule", ["voronoi_vertex", "voronoi_centroid", "flee_nearest"])
def test_target_surrounded_on_three_sides_heads_for_the_open_side(rule):
    # Robots on the left, top and bottom of a target at the origin; the right side (+x) is open.
    robots = np.array([[[-0.3, 0.0], [-0.3, 0.2], [0.0, 0.3], [0.2, 0.3], [0.0, -0.3], [0.2, -0.3]]])
    target = np.zeros((1, 1, 2))
    direction = make_escape(rule)(target, np.zeros_like(target), robots, np.zeros((1, 0, 2)), H)
    assert direction.shape == (1, 1, 2)
    assert np.linalg.norm(direction[0, 0]) == pytest.approx(1.0)
    assert direction[0, 0, 0] > 0.9


def test_escaping_target_moves_out_through_the_gap():
    env = VecEnv(1, 6, 1, 0, target_speed=0.5, seed=0, targets="vertex-f5-norm")
    env.reset()
    w = env.world
    w.robot_pos[0] = [[-0.3, 0.0], [-0.3, 0.2], [0.0, 0.3], [0.2, 0.3], [0.0, -0.3], [0.2, -0.3]]
    w.robot_vel[0] = 0.0
    w.target_pos[0] = [[0.0, 0.0]]
    w.target_vel[0] = 0.0
    for _ in range(10):
        env.step(np.zeros((1, 6), dtype=np.int64))
    assert w.target_pos[0, 0, 0] > 0.4  # close to 10 steps x 0.05 m at its 0.5 m/s limit
    assert abs(w.target_pos[0, 0, 1]) < 0.2


@pytest.mark.parametrize("rule", sorted(ESCAPE_RULES))
def test_every_rule_returns_unit_or_zero_directions(rule):
    rng = np.random.default_rng(9)
    targets = rng.uniform(-1.4, 1.4, (50, 3, 2))
    robots = rng.uniform(-1.5, 1.5, (50, 6, 2))
    d = make_escape(rule)(targets, np.zeros_like(targets), robots, rng.uniform(-1, 1, (50, 2, 2)), H)
    norms = np.linalg.norm(d, axis=-1)
    assert d.shape == (50, 3, 2)
    assert np.all(np.isclose(norms, 1.0) | (norms == 0.0))


def test_vertex_rule_picks_the_cell_vertex_farthest_from_the_robots():
    rng = np.random.default_rng(6)
    targets = rng.uniform(-1.2, 1.2, (30, 1, 2))
    robots = rng.uniform(-1.5, 1.5, (30, 5, 2))
    d = make_escape("voronoi_vertex")(targets, np.zeros_like(targets), robots, np.zeros((30, 0, 2)), H)
    for e in range(30):
        pts, _ = _scipy_cell(targets[e, 0], robots[e], H)
        clearance = np.linalg.norm(pts[:, None] - robots[e][None], axis=-1).min(1)
        best = pts[np.argmax(clearance)] - targets[e, 0]
        np.testing.assert_allclose(d[e, 0], best / np.linalg.norm(best), atol=1e-9)


def test_unknown_rule_is_rejected_with_the_known_names():
    with pytest.raises(ValueError, match="voronoi_vertex"):
        make_escape("teleport")


def test_confine_to_box_clamps_and_stops_outward_motion_only():
    pos = np.array([[1.6, 0.0], [0.0, -2.0], [1.45, 0.3], [0.2, 0.2]])
    vel = np.array([[0.5, 0.1], [0.3, -0.4], [-0.2, 0.1], [0.4, 0.4]])
    p, v = confine_to_box(pos, vel, 1.45)
    np.testing.assert_array_equal(p, [[1.45, 0.0], [0.0, -1.45], [1.45, 0.3], [0.2, 0.2]])
    np.testing.assert_array_equal(v, [[0.0, 0.1], [0.3, 0.0], [-0.2, 0.1], [0.4, 0.4]])


def test_fast_targets_never_leave_their_box():
    env = VecEnv(32, 6, 2, 2, target_speed=1.0, seed=1, targets="flee-f5-norm", t_max=200)
    env.reset()
    rng = np.random.default_rng(0)
    at_wall = 0
    for _ in range(120):
        env.step(rng.integers(0, 5, size=(32, 6)))
        assert np.abs(env.world.target_pos).max() <= H
        at_wall += int(np.isclose(np.abs(env.world.target_pos), H).sum())
    assert at_wall > 0  # the box was tested: fleeing targets did reach its walls


def test_targets_with_zero_max_speed_do_not_move():
    env = VecEnv(16, 6, 2, 2, target_speed=0.0, seed=3)
    env.reset()
    start = env.world.target_pos.copy()
    rng = np.random.default_rng(1)
    for _ in range(30):
        _, _, done, _ = env.step(rng.integers(0, 5, size=(16, 6)))
        live = env.world.t > 0  # episodes that were not just reset
        np.testing.assert_array_equal(env.world.target_pos[live], start[live])
        start[done] = env.world.target_pos[done]
        np.testing.assert_array_equal(env.world.target_vel, 0.0)
