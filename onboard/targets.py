"""The targets' escape dynamics as named presets: one definition read by the vectorized env, the pymunk plant,
lockstep, `meca eval`, the mission file and the exported models' metadata.

The paper (IV-A) says only that "the targets adopt a fixed Voronoi escape strategy [27]" and caps their speed
at S^a_max; it gives no force, no speed-limit shape and no sensing range. Those are the parameters here:

- rule: the escape direction (`sim.escape.ESCAPE_RULES`: vertex = the safest vertex of the target's Voronoi
  cell, centroid = the cell's centroid, flee = straight away from the nearest robot, static = none);
- force [m/s^2, mass 1]: the MPE force along that direction. Under MPE damping 0.25 at dt 0.1 s a constant
  force F tops out at F dt / damping = 0.4 F m/s, so F sets the targets' own top speed whatever S^a_max is;
- limit: how S^a_max caps the velocity: `norm` (|v| <= S, MPE's max_speed) or `axis` (|v_x|, |v_y| <= S
  each, as hand-written MPE variants clip, so diagonal flight reaches sqrt(2) S);
- sensing radius [m]: the target flees only while its nearest robot is within this distance (0: always).

A preset is named by its parameters, `<rule>-f<force>-<limit>[-s<radius>]` (e.g. `vertex-f2-axis`); two
aliases stand for fixed presets: `mpe-f5` (the robots' force 5, norm limit: the env before calibration) and
`calibrated`, the default, the preset `meca study calibrate` chose as closest to the paper's MECA-NODRL
numbers (docs/results.md has the sweep).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

__all__ = [
    "DEFAULT_TARGETS",
    "LIMITS",
    "PRESET_ALIASES",
    "RULES",
    "TargetDynamics",
    "canonical_name",
    "parse_targets",
]

# Short rule names of a preset -> sim.escape rule names.
RULES = {
    "vertex": "voronoi_vertex",
    "centroid": "voronoi_centroid",
    "flee": "flee_nearest",
    "static": "static",
}
LIMITS = ("norm", "axis")
FORCE_MAX_MPS2 = 50.0  # above this a target would outrun any S^a_max within one step
SENSING_MAX_M = 10.0


@dataclass(frozen=True)
class TargetDynamics:
    """One escape preset; see the module doc for each parameter."""

    rule: str = "vertex"  # a key of RULES
    force_mps2: float = 2.0  # escape force per unit mass
    limit: str = "axis"  # norm | axis
    sensing_radius_m: float = 0.0  # 0: always flees

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise ValueError(f"unknown escape rule {self.rule!r}; known: {', '.join(RULES)}")
        if not (math.isfinite(self.force_mps2) and 0.0 < self.force_mps2 <= FORCE_MAX_MPS2):
            raise ValueError(
                f"escape force must be in (0, {FORCE_MAX_MPS2:g}] m/s^2, got {self.force_mps2:g}"
            )
        if self.limit not in LIMITS:
            raise ValueError(f"unknown speed limit {self.limit!r}; known: {', '.join(LIMITS)}")
        if not (math.isfinite(self.sensing_radius_m) and 0.0 <= self.sensing_radius_m <= SENSING_MAX_M):
            raise ValueError(
                f"sensing radius must be in [0, {SENSING_MAX_M:g}] m (0: always flees), "
                f"got {self.sensing_radius_m:g}"
            )

    @property
    def name(self) -> str:
        """The canonical preset name, e.g. `vertex-f2-axis` or `centroid-f1.5-norm-s0.8`."""
        out = f"{self.rule}-f{self.force_mps2:g}-{self.limit}"
        return out + (f"-s{self.sensing_radius_m:g}" if self.sensing_radius_m > 0.0 else "")

    @property
    def escape_rule(self) -> str:
        """The sim.escape rule name."""
        return RULES[self.rule]

    @property
    def top_speed_mps(self) -> float:
        """The speed a constant force reaches under MPE damping, before any S^a_max cap [m/s]."""
        from onboard.spec import DAMPING, DT_S  # numpy there; this module stays stdlib-only for config

        return self.force_mps2 * DT_S / DAMPING


# Fixed presets by alias. `calibrated` is the default of the env, the evaluator, the plant and missions.
PRESET_ALIASES: dict[str, TargetDynamics] = {
    "mpe-f5": TargetDynamics("vertex", 5.0, "norm", 0.0),
    "calibrated": TargetDynamics("vertex", 2.5, "axis", 0.5),
}
DEFAULT_TARGETS = "calibrated"

_NAME = re.compile(r"^(?P<rule>[a-z]+)-f(?P<force>[^-]+)-(?P<limit>[a-z]+)(?:-s(?P<sense>[^-]+))?$")


def parse_targets(spec: str | TargetDynamics) -> TargetDynamics:
    """A preset from an alias or a canonical name; ValueError in one line naming what is wrong."""
    if isinstance(spec, TargetDynamics):
        return spec
    text = str(spec).strip()
    if text in PRESET_ALIASES:
        return PRESET_ALIASES[text]
    m = _NAME.match(text)
    if m is None:
        raise ValueError(
            f"unknown target preset {text!r}: expected {', '.join(PRESET_ALIASES)} or "
            "<rule>-f<force>-<norm|axis>[-s<radius>], e.g. vertex-f2-axis"
        )
    try:
        force = float(m["force"])
        sense = float(m["sense"]) if m["sense"] is not None else 0.0
    except ValueError:
        raise ValueError(f"target preset {text!r}: force and sensing radius must be numbers") from None
    try:
        return TargetDynamics(m["rule"], force, m["limit"], sense)
    except ValueError as exc:
        raise ValueError(f"target preset {text!r}: {exc}") from None


def canonical_name(spec: str | TargetDynamics) -> str:
    """The canonical name of a preset given by alias or name (what a model's metadata records)."""
    return parse_targets(spec).name
