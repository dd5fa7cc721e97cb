"""The colour table of every figure that draws a scene (`meca sim render`, `meca log review --plot`).

Plain matplotlib colour names, no imports: the simulator and the ground station both draw with it, and this
package is the layer both may import. Group k (the robots assigned to target k, and the rho circle around
that target) is GROUP_COLOURS[k % len(GROUP_COLOURS)].
"""

from __future__ import annotations

GROUP_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:cyan", "tab:olive")
UNASSIGNED = "0.55"  # a robot without a group
TARGET = "k"  # target discs and paths
OBSTACLE_FACE = "0.75"
OBSTACLE_EDGE = "0.35"
ARENA = "0.4"  # the arena (or target box) outline
CONTACT = "red"
HOLD = "darkorange"
ESTOP = "magenta"
SUCCESS = "tab:green"  # the moment the mission's criterion held


def group_colour(k: int) -> str:
    """The colour of group k (UNASSIGNED for k < 0)."""
    return GROUP_COLOURS[k % len(GROUP_COLOURS)] if k >= 0 else UNASSIGNED
