"""The frame a robot's velocity command is in (`command_frame` of the fleet file): the world frame of the mocap
system, or the robot's body frame, which real omnidirectional bases take.

The control step (`onboard.controller`) and its safety layer work in the world frame. A body-frame robot's
agent rotates the safe world setpoint by the robot's heading from the mocap frame the step used:

    v_body = R(-yaw) v_world        (`to_body`; the base or the plant turns it back: v_world = R(yaw) v_body,
                                     `to_world`)

with yaw the body's `yaw_rad` [rad, about world z] and R(a) the counter-clockwise rotation by a. A frame whose
own body has no heading (None: the source gives none) leaves a body-frame robot nothing to rotate by: it holds
(`HeadingGuard.admit` refuses the view, so the agent's watchdog holds it as it does for a lost body) and
resumes once the heading is back. A world-frame robot sends the world setpoint as it is and never needs a
heading.

Standard library only: this module runs on the robot.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from onboard.messages import MocapBody

__all__ = ["BODY", "COMMAND_FRAMES", "WORLD", "HeadingGuard", "rotate", "to_body", "to_world"]

WORLD = "world"
BODY = "body"
COMMAND_FRAMES = (WORLD, BODY)  # the values of command_frame and of RobotCommand.frame

V = TypeVar("V")


def rotate(v: tuple[float, float], angle_rad: float) -> tuple[float, float]:
    """v [any unit] rotated counter-clockwise by angle_rad [rad]."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1])


def to_body(v_world: tuple[float, float], yaw_rad: float) -> tuple[float, float]:
    """A world-frame vector in the frame of a body whose heading is yaw_rad: R(-yaw) v_world."""
    return rotate(v_world, -yaw_rad)


def to_world(v_body: tuple[float, float], yaw_rad: float) -> tuple[float, float]:
    """A body-frame vector of a body whose heading is yaw_rad in the world frame: R(yaw) v_body."""
    return rotate(v_body, yaw_rad)


class HeadingGuard:
    """One robot's command frame in the agent: which views it may act on, and its command's velocity.

    frame: the robot's command_frame ("world" or "body"); log: one line of text to the agent's log.
    Each tick the agent passes the view it read and the robot's own mocap body to `admit`, then turns the
    step's safe world setpoint into the command's velocity with `velocity`, which uses the heading of the
    body `admit` last let through.

    Counts: `held_ticks`, the ticks a missing heading refused; `episodes`, how often that began. One log
    line when an episode begins (with the count) and one when the heading is back, not a line per tick.
    """

    def __init__(self, frame: str, log: Callable[[str], None]) -> None:
        if frame not in COMMAND_FRAMES:
            raise ValueError(f"command_frame must be one of {', '.join(COMMAND_FRAMES)}, got {frame!r}")
        self.frame = frame
        self._log = log
        self.yaw_rad: float | None = None  # heading of the last admitted view [rad]; None: none yet
        self.held_ticks = 0
        self.episodes = 0
        self._holding = False

    @property
    def body(self) -> bool:
        return self.frame == BODY

    def admit(self, view: V | None, why: str, ego: MocapBody | None) -> tuple[V | None, str]:
        """(view, why) as the frame reader gave them for a frame whose own body is ego, or (None, the
        reason) when the robot's frame is body and ego has no heading (yaw_rad None). A view already refused
        stays refused for its own reason."""
        if not self.body or view is None or ego is None:
            return view, why
        robot_id, yaw_rad = ego.id, ego.yaw_rad
        if yaw_rad is None:
            self.held_ticks += 1
            reason = (
                f"own body {robot_id!r} has no heading (yaw_rad) in the mocap frame and its command_frame is "
                "body: holding until the heading is back"
            )
            if not self._holding:
                self._holding = True
                self.episodes += 1
                self._log(f"{reason} (time {self.episodes} since start)")
            return None, reason
        if self._holding:
            self._holding = False
            self._log(f"heading of {robot_id!r} is back after {self.held_ticks} held tick(s) since start")
        self.yaw_rad = yaw_rad
        return view, why

    def velocity(self, v_world: tuple[float, float]) -> tuple[float, float]:
        """The command's velocity for the safe world setpoint v_world [m/s]: as it is in the world frame,
        R(-yaw) v_world in the body frame (yaw of the last admitted view)."""
        if not self.body:
            return v_world
        if self.yaw_rad is None:
            raise RuntimeError("a body-frame command needs a heading: admit a view with one first")
        return to_body(v_world, self.yaw_rad)
