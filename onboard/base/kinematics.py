"""Inverse kinematics of an omnidirectional base with 3 or 4 omni wheels (onboard.config.BaseConfig).

Wheel i sits at angle a_i around the base's centre (from the body's x axis, counter-clockwise), at distance L
from it, and rolls tangentially, positive counter-clockwise about the centre. For a body-frame velocity
(vx, vy) [m/s] and turn rate wz [rad/s] its rim moves at -sin(a_i) vx + cos(a_i) vy + L wz, so its speed is

    w_i = (-sin(a_i) vx + cos(a_i) vy + L wz) / r            [rad/s], r the wheel radius.

A motion that would need a wheel faster than the cap is slowed as a whole (every wheel by the same factor),
so the base keeps the commanded direction and only moves slower.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from onboard.config import BaseConfig


@dataclass(frozen=True)
class WheelCommand:
    speeds_radps: tuple[float, ...]  # one per wheel, in the order of wheel_angles_deg [rad/s]
    scale: float  # 1.0, or the factor (< 1) by which the cap slowed the motion


def wheel_speeds(base: BaseConfig, vx: float, vy: float, wz: float) -> WheelCommand:
    """The wheel speeds [rad/s] of a body-frame motion (vx, vy [m/s], wz [rad/s]), capped at
    base.max_wheel_speed_radps by slowing all wheels alike."""
    raw = [
        (-math.sin(a) * vx + math.cos(a) * vy + base.centre_distance_m * wz) / base.wheel_radius_m
        for a in (math.radians(d) for d in base.wheel_angles_deg)
    ]
    fastest = max(abs(w) for w in raw)
    scale = 1.0 if fastest <= base.max_wheel_speed_radps else base.max_wheel_speed_radps / fastest
    return WheelCommand(tuple(w * scale for w in raw), scale)


def body_velocity(vx: float, vy: float, yaw_rad: float) -> tuple[float, float]:
    """A world-frame velocity in the body frame of a base whose heading is yaw_rad (about world z)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return c * vx + s * vy, -s * vx + c * vy
