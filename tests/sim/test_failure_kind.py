"""`sim.evaluate.failure_kind`: a failed episode's last state sorted by its groups and what their robots see."""

from __future__ import annotations

import numpy as np
import pytest

from sim.evaluate import failure_kind


def _ring(centre, n, radius=0.2):
    a = 2 * np.pi * np.arange(n) / n
    return np.asarray(centre) + radius * np.stack([np.cos(a), np.sin(a)], axis=1)


@pytest.mark.parametrize(
    ("second_target", "sizes", "kind"),
    [
        ((1.9, 0.0), (4, 2), "short_unseen"),  # the fuller ring's robots are 1.7-2.1 m from the short target
        ((1.2, 0.0), (4, 2), "short_seen"),
        ((1.9, 0.0), (3, 3), "groups_formed"),
        ((1.9, 0.0), (5, 1), "short_unseen"),
    ],
)
def test_a_failed_episode_is_classified_by_its_groups_and_what_their_robots_see(second_target, sizes, kind):
    targets = np.array([(0.0, 0.0), second_target])
    robots = np.concatenate([_ring(targets[0], sizes[0]), _ring(targets[1], sizes[1])])
    assert failure_kind(robots, targets) == kind
