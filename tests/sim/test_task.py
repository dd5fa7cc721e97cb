"""Tests of the MECA task module: assignment, reward eq. (4)-(6), success criteria and contacts."""

from __future__ import annotations

import numpy as np
import pytest

from onboard.spec import K1, RHO_M
from sim.task import (
    Assigner,
    assign_hungarian,
    assignment_cost,
    contacts,
    desired_spacing,
    group_size_combinations,
    reward_terms,
    step_outcome,
    success,
    success_per_target,
)

FAR = 50.0  # [m] a place for entities a test wants out of the way


def ring(centre, n, radius=RHO_M, phase=0.0):
    """n points evenly on a circle around centre: (n, 2)."""
    a = phase + 2.0 * np.pi * np.arange(n) / n
    return np.asarray(centre, dtype=float) + radius * np.stack([np.cos(a), np.sin(a)], axis=-1)


def batch(*arrays):
    return [np.asarray(a, dtype=float)[None] for a in arrays]


# --- Assignment ---------------------------------------------------------------------------------------------


def test_group_size_combinations_match_the_papers_examples():
    assert group_size_combinations(7, 2) == [(3, 4), (4, 3)]
    assert group_size_combinations(8, 2) == [(3, 5), (4, 4), (5, 3)]
    assert group_size_combinations(6, 2) == [(3, 3)]
    assert group_size_combinations(9, 3) == [(3, 3, 3)]
    assert group_size_combinations(10, 3) == [(3, 3, 4), (3, 4, 3), (4, 3, 3)]


def test_group_size_combinations_reject_too_few_robots():
    with pytest.raises(ValueError):
        group_size_combinations(5, 2)
    with pytest.raises(ValueError):
        Assigner(8, 3)


def test_assignment_moves_the_two_cheapest_robots_to_the_lonely_target():
    # Five robots crowd target 0 at the origin and one sits next to target 1 at (4, 0). Target 1 needs two
    # more; the extra cost of sending a robot is ||p - t1|| - ||p - t0||: 2 for (1, 0), 3 for (0.5, 0),
    # sqrt(17) - 1 = 3.12 for (0, 1), 4 for the others, so (1, 0) and (0.5, 0) go.
    robots = np.array([[-1.0, 0.0], [-0.5, 0.0], [0.0, 1.0], [0.5, 0.0], [1.0, 0.0], [4.0, 1.0]])
    targets = np.array([[0.0, 0.0], [4.0, 0.0]])
    expected = np.array([0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(assign_hungarian(robots, targets), expected)
    np.testing.assert_array_equal(Assigner(6, 2)(robots[None], targets[None])[0], expected)


def test_assigner_table_sizes():
    assert Assigner(6, 2).table.shape == (20, 6)
    assert Assigner(9, 3).table.shape == (1680, 9)
    table = Assigner(7, 2).table
    assert len({tuple(r) for r in table}) == len(table)
    assert ((table[:, :, None] == np.arange(2)).sum(axis=1) >= 3).all()


@pytest.mark.parametrize("n_robots,n_targets", [(6, 2), (7, 2), (8, 2), (9, 3)])
def test_assigner_cost_equals_the_reference_minimum(n_robots, n_targets):
    rng = np.random.default_rng(n_robots * 10 + n_targets)
    robots = rng.uniform(-1.0, 1.0, (100, n_robots, 2))
    targets = rng.uniform(-1.0, 1.0, (100, n_targets, 2))
    groups = Assigner(n_robots, n_targets)(robots, targets)
    reference = np.stack([assign_hungarian(r, t) for r, t in zip(robots, targets, strict=True)])
    np.testing.assert_allclose(
        assignment_cost(robots, targets, groups), assignment_cost(robots, targets, reference)
    )
    assert ((groups[:, :, None] == np.arange(n_targets)).sum(axis=1) >= 3).all()


def test_assigner_falls_back_to_the_reference_for_huge_tables():
    assigner = Assigner(14, 3)
    assert not assigner.uses_table and assigner.n_label_vectors > 200_000
    rng = np.random.default_rng(3)
    robots, targets = rng.uniform(-1, 1, (2, 14, 2)), rng.uniform(-1, 1, (2, 3, 2))
    np.testing.assert_array_equal(
        assigner(robots, targets), [assign_hungarian(r, t) for r, t in zip(robots, targets, strict=True)]
    )


# --- Reward -------------------------------------------------------------------------------------------------


def test_desired_spacing_is_the_chord_of_the_rho_circle():
    assert desired_spacing(3) == pytest.approx(2 * 0.2 * np.sin(np.pi / 3))
    assert desired_spacing(4) == pytest.approx(0.2 * np.sqrt(2))
    assert desired_spacing(6) == pytest.approx(0.2)


def two_rings(n_per_group=3):
    """Two groups exactly on their rho circles, evenly spaced, targets 3 m apart, obstacles far away."""
    targets = np.array([[0.0, 0.0], [3.0, 0.0]])
    robots = np.concatenate([ring(targets[0], n_per_group), ring(targets[1], n_per_group)])
    groups = np.repeat([0, 1], n_per_group)
    obstacles = np.array([[FAR, 0.0], [0.0, FAR]])
    return robots, targets, obstacles, groups


def test_perfect_rings_earn_zero_reward():
    robots, targets, obstacles, groups = two_rings(3)
    terms = reward_terms(*batch(robots, targets, obstacles), groups[None])
    np.testing.assert_allclose(terms.radius, 0.0, atol=1e-12)
    np.testing.assert_allclose(terms.spacing, 0.0, atol=1e-12)
    np.testing.assert_allclose(terms.collision, 0.0)
    np.testing.assert_allclose(terms.total, 0.0, atol=1e-12)
    # Neighbours on a 3-ring are d apart: surface gap d - 2 * 0.05; the target gap 0.2 - 0.1 is smaller.
    np.testing.assert_allclose(terms.d_min, 0.1)


def test_spacing_term_averages_all_pairs_so_a_perfect_square_is_penalised():
    # Eq. (5) as printed averages over all ordered pairs: a 4-ring has 8 neighbour pairs at d and 4 diagonal
    # pairs at 2 rho, so the mean exceeds d by (2 rho - d) / 3.
    robots, targets, obstacles, groups = two_rings(4)
    terms = reward_terms(*batch(robots, targets, obstacles), groups[None])
    expected = -(2 * RHO_M - desired_spacing(4)) / 3
    np.testing.assert_allclose(terms.spacing, [[expected, expected]], atol=1e-12)
    np.testing.assert_allclose(terms.total, 2 * expected, atol=1e-12)


def test_radius_term_clips_the_signed_mean_so_inside_offsets_outside():
    targets = np.array([[0.0, 0.0], [3.0, 0.0]])
    obstacles = np.array([[FAR, 0.0], [0.0, FAR]])
    angles = np.array([0.0, 2 * np.pi / 3, 4 * np.pi / 3])
    unit = np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    groups = np.array([0, 0, 0, 1, 1, 1])

    def radius_term(radii_0, radii_1):
        robots = np.concatenate(
            [unit * np.asarray(radii_0)[:, None], targets[1] + unit * np.asarray(radii_1)[:, None]]
        )
        return reward_terms(*batch(robots, targets, obstacles), groups[None]).radius[0]

    # Group 0: 0.1 inside and 0.1 outside cancel; group 1 all 0.1 outside: -0.1.
    np.testing.assert_allclose(radius_term([0.1, 0.3, 0.2], [0.3, 0.3, 0.3]), [0.0, -0.1], atol=1e-12)
    # A group sitting inside rho on average earns 0 (clip at 0), not a penalty.
    np.testing.assert_allclose(radius_term([0.12, 0.12, 0.12], [0.2, 0.2, 0.2]), [0.0, 0.0], atol=1e-12)
    # The clip caps the penalty at 10.
    np.testing.assert_allclose(radius_term([30.0, 30.0, 30.0], [0.2, 0.2, 0.2])[0], -10.0)


def test_collision_term_has_three_branches():
    # Robot 0 and 1 overlap (centres 0.08 apart: gap -0.02) -> -2. Robot 2 is 0.12 from robot 3 (gap 0.02)
    # -> k1 (0.02 - 0.05) = -0.45, and so is robot 3. Robot 4 is 0.16 from an obstacle (gap 0.16 - 0.13 =
    # 0.03) -> -0.3. Robot 5 is 0.11 from a target (gap 0.01) -> -0.6.
    robots = np.array([[0.0, 0.0], [0.08, 0.0], [2.0, 0.0], [2.12, 0.0], [4.0, 0.0], [6.0, 0.11]])
    targets = np.array([[6.0, 0.0], [FAR, FAR]])
    obstacles = np.array([[4.16, 0.0], [-FAR, FAR]])
    groups = np.array([0, 0, 0, 1, 1, 1])
    terms = reward_terms(*batch(robots, targets, obstacles), groups[None])
    np.testing.assert_allclose(terms.d_min[0], [-0.02, -0.02, 0.02, 0.02, 0.03, 0.01], atol=1e-12)
    np.testing.assert_allclose(
        terms.collision[0], [-2.0, -2.0, -0.45, -0.45, -0.3, K1 * (0.01 - 0.05)], atol=1e-12
    )
    group_sum = terms.radius[0].sum() + terms.spacing[0].sum()
    np.testing.assert_allclose(terms.total[0], terms.collision[0] + group_sum)


def test_robot_at_comfortable_distance_gets_no_collision_penalty():
    robots = np.array([[0.0, 0.0], [0.2, 0.0], [-0.2, 0.0], [3.0, 0.0], [3.2, 0.0], [2.8, 0.0]])
    targets = np.array([[0.0, 0.5], [3.0, 0.5]])
    obstacles = np.array([[FAR, 0.0], [0.0, FAR]])
    terms = reward_terms(*batch(robots, targets, obstacles), np.array([[0, 0, 0, 1, 1, 1]]))
    np.testing.assert_allclose(terms.collision, 0.0)  # every gap is 0.1 > D


def test_reward_terms_are_batched_per_episode():
    rng = np.random.default_rng(0)
    robots, targets, obstacles = (
        rng.uniform(-1, 1, (5, 6, 2)),
        rng.uniform(-1, 1, (5, 2, 2)),
        rng.uniform(-1, 1, (5, 2, 2)),
    )
    groups = Assigner(6, 2)(robots, targets)
    together = reward_terms(robots, targets, obstacles, groups)
    for b in range(5):
        alone = reward_terms(robots[b : b + 1], targets[b : b + 1], obstacles[b : b + 1], groups[b : b + 1])
        for name in ("radius", "spacing", "collision", "total", "d_min"):
            np.testing.assert_allclose(getattr(together, name)[b], getattr(alone, name)[0])
    assert together.radius.shape == (5, 2) and together.total.shape == (5, 6)


# --- Success ------------------------------------------------------------------------------------------------


def one_target(points, n_other=3):
    """Episode with target 0 at the origin holding `points`, target 1 far away with a perfect ring."""
    targets = np.array([[0.0, 0.0], [FAR, 0.0]])
    robots = np.concatenate([np.asarray(points, dtype=float), ring(targets[1], n_other)])
    groups = np.array([0] * len(points) + [1] * n_other)
    return robots[None], targets[None], groups[None]


def test_bunched_robots_pass_paper_but_fail_strict():
    # Three robots at -30, 0, 30 degrees on the rho circle: all within rho + D_thred of the target and
    # within d + D_thred of each other, but the target is outside their hull.
    bunched = ring((0, 0), 12)[[11, 0, 1]]
    args = one_target(bunched)
    np.testing.assert_array_equal(success_per_target(*args, criterion="paper"), [[True, True]])
    np.testing.assert_array_equal(success_per_target(*args, criterion="strict"), [[False, True]])
    assert success(*args, criterion="paper")[0] and not success(*args, criterion="strict")[0]


def test_even_ring_passes_both_criteria_and_tolerances_are_respected():
    for radius, paper, strict in [
        (0.2, True, True),
        (0.22, True, True),
        (0.23, False, False),
        (0.26, False, False),
    ]:
        # 0.22: gaps 0.381 < d + D_thred = 0.396 and |0.381 - d| = 0.035 <= 0.05; 0.23: gap 0.398 too long.
        args = one_target(ring((0, 0), 3, radius=radius, phase=0.3))
        assert success(*args, criterion="paper")[0] == paper, radius
        assert success(*args, criterion="strict")[0] == strict, radius


def test_strict_rejects_an_uneven_ring_that_paper_accepts():
    # Angles 0, 90, 200 degrees on the rho circle: chords 0.283, 0.328, 0.394. Paper needs every pair
    # < d + D_thred = 0.396 (passes); strict needs |0.283 - d| = 0.064 <= 0.05 (fails).
    angles = np.deg2rad([0.0, 90.0, 200.0])
    points = RHO_M * np.stack([np.cos(angles), np.sin(angles)], axis=-1)
    args = one_target(points)
    assert success(*args, criterion="paper")[0]
    assert not success(*args, criterion="strict")[0]


def test_a_perfect_square_passes_the_neighbour_reading_and_fails_all_pairs_on_its_diagonal():
    # Cyclic neighbours of a square are d(4) = 0.283 m apart (< d + D_thred); the literal every-pair reading
    # also tests the diagonal 2 rho = 0.4, which exceeds d(4) + D_thred = 0.333.
    args = one_target(ring((0, 0), 4), n_other=4)
    assert success(*args, criterion="paper")[0]
    assert not success(*args, criterion="paper_all_pairs")[0]
    assert success(*args, criterion="strict")[0]


@pytest.mark.parametrize("n", [3, 4, 5, 6])
def test_even_rings_of_every_size_pass_paper_and_strict(n):
    args = one_target(ring((0, 0), n, phase=0.3), n_other=3)
    for criterion in ("paper", "strict"):
        assert success(*args, criterion=criterion)[0], criterion
    # Every pair agrees with the neighbour pairs only for a triangle.
    assert bool(success(*args, criterion="paper_all_pairs")[0]) == (n == 3)


@pytest.mark.parametrize("n", [3, 4, 5, 6])
def test_a_ring_with_one_member_missing_fails_the_neighbour_test(n):
    # n + 1 evenly spaced slots with one left empty: the two members beside the gap are two spacings of
    # d(n + 1) apart, and d is the n-ring's, so the pair across the gap is too far (n = 3: 0.4 m vs 0.396).
    slots = ring((0, 0), n + 1)[1:]
    args = one_target(slots, n_other=3)
    assert not success(*args, criterion="paper")[0]
    assert not success(*args, criterion="strict")[0]


@pytest.mark.parametrize("n", [4, 5, 6])
def test_a_bunched_group_of_four_or_more_passes_the_neighbour_reading_only(n):
    # Members 0.6 d apart on an arc of the rho circle: neighbours close, but the target is outside their hull.
    step = 2 * np.arcsin(0.3 * np.sin(np.pi / n))  # chord 0.6 d(n) on the rho circle
    a = step * np.arange(n)
    bunched = RHO_M * np.stack([np.cos(a), np.sin(a)], axis=-1)
    args = one_target(bunched, n_other=3)
    # The wrap-around pair (last to first) closes the cycle: its chord must also be within d + D_thred.
    wrap = np.linalg.norm(bunched[-1] - bunched[0])
    d = 2 * RHO_M * np.sin(np.pi / n)
    assert bool(success(*args, criterion="paper")[0]) == (wrap < d + 0.05)
    assert not success(*args, criterion="strict")[0]


def test_groups_smaller_than_b_min_never_succeed():
    targets = np.array([[0.0, 0.0], [FAR, 0.0]])
    robots = np.concatenate([ring(targets[0], 2), ring(targets[1], 4)])
    groups = np.array([[0, 0, 1, 1, 1, 1]])
    np.testing.assert_array_equal(
        success_per_target(robots[None], targets[None], groups, "paper"), [[False, True]]
    )
    np.testing.assert_array_equal(
        success_per_target(robots[None], targets[None], groups, "paper_all_pairs"), [[False, False]]
    )


def test_unknown_criterion_is_an_error():
    with pytest.raises(ValueError):
        success(*one_target(ring((0, 0), 3)), criterion="lenient")


def test_success_criteria_match_a_per_episode_loop_on_random_near_rings():
    rng = np.random.default_rng(7)
    b = 300
    targets = rng.uniform(-1, 1, (b, 2, 2))
    noise = rng.normal(0.0, 0.03, (b, 6, 2))
    robots = (
        np.concatenate([targets[:, :1] + ring((0, 0), 3), targets[:, 1:] + ring((0, 0), 3)], axis=1) + noise
    )
    groups = Assigner(6, 2)(robots, targets)
    for criterion in ("paper", "strict"):
        together = success_per_target(robots, targets, groups, criterion)
        assert 0 < together.sum() < together.size  # the sample exercises both outcomes
        for e in range(0, b, 37):
            np.testing.assert_array_equal(
                together[e],
                success_per_target(robots[e : e + 1], targets[e : e + 1], groups[e : e + 1], criterion)[0],
            )
    # For groups of three every pair is a neighbour pair, so strict implies paper (up to the boundary).
    strict = success_per_target(robots, targets, groups, "strict")
    paper = success_per_target(robots, targets, groups, "paper")
    assert not (strict & ~paper).any()


def reference_success(robots, targets, groups, criterion):
    """The IV-A condition and the strict one written out per target with loops, a sort and scipy's hull."""
    from scipy.spatial import ConvexHull

    out = []
    for k, t in enumerate(targets):
        members = robots[groups == k]
        n = len(members)
        d = 2 * RHO_M * np.sin(np.pi / n)
        dist = np.linalg.norm(members - t, axis=1)
        if criterion == "paper_all_pairs":
            pairs = [np.linalg.norm(members[i] - members[j]) for i in range(n) for j in range(n) if i != j]
            out.append(bool((dist < 0.05 + RHO_M).all() and (np.array(pairs) < 0.05 + d).all()))
            continue
        ordered = members[np.argsort(np.arctan2(*(members - t).T[::-1]))]
        gaps = np.linalg.norm(ordered - np.roll(ordered, -1, axis=0), axis=1)
        if criterion == "paper":
            out.append(bool((dist < 0.05 + RHO_M).all() and (gaps < 0.05 + d).all()))
            continue
        hull = ConvexHull(members)
        inside = bool((hull.equations[:, :2] @ t + hull.equations[:, 2] < 0).all())
        out.append(inside and bool((np.abs(dist - RHO_M) <= 0.05).all() and (np.abs(gaps - d) <= 0.05).all()))
    return out


@pytest.mark.parametrize("n_robots", [6, 8])
def test_success_criteria_match_a_written_out_reference(n_robots):
    rng = np.random.default_rng(n_robots)
    b = 200
    targets = rng.uniform(-1, 1, (b, 2, 2))
    sizes = [3, n_robots - 3]
    robots = np.concatenate(
        [targets[:, k : k + 1] + ring((0, 0), sizes[k], phase=rng.uniform(0, 6)) for k in range(2)], axis=1
    )
    robots = robots + rng.normal(0.0, 0.025, robots.shape)
    robots[::4, :3] = targets[::4, :1] + ring((0, 0), 12)[[11, 0, 1]]  # some bunched groups
    groups = Assigner(n_robots, 2)(robots, targets)
    for criterion in ("paper", "paper_all_pairs", "strict"):
        ours = success_per_target(robots, targets, groups, criterion)
        ref = np.array([reference_success(robots[e], targets[e], groups[e], criterion) for e in range(b)])
        assert 0 < ref.sum() < ref.size
        np.testing.assert_array_equal(ours, ref)


# --- Contacts and the combined step -------------------------------------------------------------------------


def test_contacts_flag_each_kind_and_report_gaps():
    robots = np.array([[0.0, 0.0], [0.09, 0.0], [2.0, 0.0], [4.0, 0.0], [6.0, 0.0], [8.0, 0.0]])
    targets = np.array([[2.0, 0.09], [FAR, FAR]])
    obstacles = np.array([[4.0, 0.12], [-FAR, FAR]])
    c = contacts(*batch(robots, targets, obstacles))
    np.testing.assert_array_equal(c.robot_robot[0], [True, True, False, False, False, False])
    np.testing.assert_array_equal(c.robot_target[0], [False, False, True, False, False, False])
    np.testing.assert_array_equal(c.robot_obstacle[0], [False, False, False, True, False, False])
    np.testing.assert_allclose(c.gap_robot[0, :2], -0.01, atol=1e-12)
    np.testing.assert_allclose(c.gap_target[0, 2], -0.01, atol=1e-12)
    np.testing.assert_allclose(c.gap_obstacle[0, 3], -0.01, atol=1e-12)
    np.testing.assert_allclose(c.min_gaps[0, 4], np.hypot(2.0, 0.12) - 0.13)  # the obstacle at (4, 0.12)
    assert c.any[0].tolist() == [True, True, True, True, False, False]


def test_step_outcome_equals_the_separate_functions():
    rng = np.random.default_rng(11)
    targets = rng.uniform(-1, 1, (64, 2, 2))
    robots = np.concatenate([targets[:, :1] + ring((0, 0), 3), targets[:, 1:] + ring((0, 0), 3)], axis=1)
    robots = robots + rng.normal(0.0, 0.03, robots.shape)
    obstacles = rng.uniform(-1, 1, (64, 2, 2))
    groups = Assigner(6, 2)(robots, targets)
    out = step_outcome(robots, targets, obstacles, groups)
    ref = reward_terms(robots, targets, obstacles, groups)
    for name in ("radius", "spacing", "collision", "total", "d_min"):
        np.testing.assert_allclose(getattr(out.reward, name), getattr(ref, name))
    np.testing.assert_array_equal(out.success_paper, success_per_target(robots, targets, groups, "paper"))
    np.testing.assert_array_equal(out.success_strict, success_per_target(robots, targets, groups, "strict"))
    np.testing.assert_allclose(out.contacts.min_gaps, contacts(robots, targets, obstacles).min_gaps)
