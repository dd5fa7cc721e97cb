"""The collision shield keeps what the tracker lost (`onboard.frame_reader.FrameReader`): a neighbour marked invalid or
gone from the frame stays at its last pose, grown by its top speed times its age, until safety.shield_memory_s;
then the robot holds. Static bodies stay where they were last seen."""

from __future__ import annotations

import pytest

from onboard.config import load_fleet, load_mission
from onboard.frame_reader import FrameReader, VelocityEstimator
from onboard.safety import SafetyLayer, SafetyLimits
from tests.conftest import REPO_ROOT
from tests.messages import At, mocap_frame

T0 = 1_000_000_000_000
AHEAD = (0.13, 0.0)  # r2 just ahead of r1: 3 cm between the discs (radii 0.05)
TARGETS = {"t1": (0.0, 0.8), "t2": (-0.8, 0.6)}
FAR = {f"r{i}": (-1.0 + 0.3 * i, -1.2) for i in range(3, 7)}


@pytest.fixture(scope="module")
def configs():
    return load_fleet(REPO_ROOT / "deploy" / "fleet.yaml"), load_mission(
        REPO_ROOT / "deploy" / "mission.yaml"
    )


def _frame(seq: int, dt_s: float, r2=AHEAD, obstacles=None):
    robots = {"r1": At((0.0, 0.0), (0.5, 0.0))} | ({} if r2 is None else {"r2": r2}) | FAR
    return mocap_frame(seq, T0 + round(dt_s * 1e9), robots, TARGETS, obstacles)


def _push_ahead(configs, view) -> float:
    """The x velocity the safety layer lets r1 keep when its policy asks for 0.6 m/s straight at r2."""
    fleet, mission = configs
    layer = SafetyLayer(SafetyLimits.from_config(mission, fleet.robot("r1")))
    layer.last_mps = (0.5, 0.0)
    return layer.apply((0.6, 0.0), view.ego_p, view.neighbors, v_self_mps=view.ego_v).velocity_mps[0]


def _read(reader, frame):
    return reader.read(frame, VelocityEstimator().update(frame))


def test_an_occluded_neighbour_ahead_still_bounds_the_setpoint(configs):
    fleet, mission = configs
    reader = FrameReader(fleet.robot("r1"), fleet, mission)
    seen, _ = _read(reader, _frame(1, 0.0))
    bound_seen = _push_ahead(configs, seen)
    assert bound_seen < 0.3  # the shield slows r1 for a neighbour 3 cm ahead

    lost, why = _read(reader, _frame(2, 0.2, r2=At(AHEAD, (0.0, 0.0), valid=False)))
    assert lost is not None, why
    assert _push_ahead(configs, lost) <= bound_seen  # kept, and grown by 1 m/s x 0.2 s: no faster than seen

    gone, why = _read(reader, _frame(3, 0.3, r2=None))  # gone from the frame: the same
    assert gone is not None, why
    assert _push_ahead(configs, gone) <= bound_seen

    fresh = FrameReader(fleet.robot("r1"), fleet, mission)  # nothing remembered: r2 is not there for it
    blind, _ = _read(fresh, _frame(1, 0.0, r2=None))
    assert _push_ahead(configs, blind) == pytest.approx(0.6)


def test_a_neighbour_lost_longer_than_the_memory_holds_the_robot_until_seen_again(configs):
    fleet, mission = configs
    assert mission.safety.shield_memory_s == 1.0
    reader = FrameReader(fleet.robot("r1"), fleet, mission)
    assert _read(reader, _frame(1, 0.0))[0] is not None
    invalid = At(AHEAD, (0.0, 0.0), valid=False)
    assert _read(reader, _frame(2, 0.9, r2=invalid))[0] is not None
    view, why = _read(reader, _frame(3, 1.1, r2=invalid))
    assert view is None and "'r2' lost for 1.1 s" in why and "shield_memory_s" in why
    view, why = _read(reader, _frame(4, 1.2))  # seen again
    assert view is not None, why


def test_a_body_invalid_since_the_agent_started_holds_it(configs):
    fleet, mission = configs
    reader = FrameReader(fleet.robot("r1"), fleet, mission)
    view, why = _read(reader, _frame(1, 0.0, r2=At(AHEAD, (0.0, 0.0), valid=False)))
    assert view is None and "'r2'" in why and "not been seen valid" in why


def test_a_lost_obstacle_stays_at_its_last_pose_without_holding(configs):
    fleet, mission = configs
    reader = FrameReader(fleet.robot("r1"), fleet, mission)
    box = {"box": (0.2, 0.0)}  # an obstacle body the mission file does not list, just ahead of r1
    first, why = _read(reader, _frame(1, 0.0, r2=(-0.5, 0.5), obstacles=box))
    assert first is not None, why
    bound = _push_ahead(configs, first)
    assert bound < 0.6
    later, why = _read(reader, _frame(2, 5.0, r2=(-0.5, 0.5), obstacles={"box": At((0.2, 0.0), None, False)}))
    assert later is not None, why  # five seconds lost: a static body cannot have moved
    assert _push_ahead(configs, later) == pytest.approx(bound)
