"""Target escape presets: aliases, canonical names, and one-line refusals of bad ones."""

from __future__ import annotations

import pytest

from onboard.targets import DEFAULT_TARGETS, PRESET_ALIASES, TargetDynamics, canonical_name, parse_targets


def test_aliases_resolve_to_their_presets_and_round_trip_by_name():
    for alias, preset in PRESET_ALIASES.items():
        assert parse_targets(alias) == preset
        assert parse_targets(preset.name) == preset
    assert parse_targets(DEFAULT_TARGETS) == PRESET_ALIASES["calibrated"]
    assert canonical_name("mpe-f5") == "vertex-f5-norm"


def test_a_name_spells_every_parameter():
    p = parse_targets("centroid-f1.5-axis-s0.8")
    assert p == TargetDynamics("centroid", 1.5, "axis", 0.8)
    assert p.name == "centroid-f1.5-axis-s0.8" and p.escape_rule == "voronoi_centroid"
    assert TargetDynamics("vertex", 2.0, "norm").name == "vertex-f2-norm"
    assert TargetDynamics("vertex", 2.0, "norm").top_speed_mps == pytest.approx(0.8)


@pytest.mark.parametrize(
    ("spec", "names"),
    [
        ("teleport", "teleport"),
        ("warp-f2-axis", "warp"),
        ("vertex-f0-axis", "escape force"),
        ("vertex-f99-axis", "escape force"),
        ("vertex-fnan-axis", "escape force"),
        ("vertex-f2-box", "box"),
        ("vertex-f2-axis-s-1", "vertex-f2-axis-s-1"),
        ("vertex-f2-axis-s20", "sensing radius"),
        ("vertex-fx-axis", "must be numbers"),
    ],
)
def test_bad_presets_are_refused_in_one_line_naming_what_is_wrong(spec, names):
    with pytest.raises(ValueError) as info:
        parse_targets(spec)
    text = str(info.value)
    assert names in text and "\n" not in text
