"""`meca sim lockstep`: the onboard pipeline on the pymunk plant, in one process."""

from __future__ import annotations

import pytest

from onboard.config import load_fleet, load_mission
from sim.lockstep import lockstep_eval
from tests.conftest import REPO_ROOT, run_meca_json

pytestmark = pytest.mark.slow

FLEET = REPO_ROOT / "deploy" / "fleet.yaml"
MISSION = REPO_ROOT / "deploy" / "mission.yaml"


def test_lockstep_flies_hils_start_positions_with_the_shipped_model_and_the_shield_keeps_contacts_off():
    fleet, mission = load_fleet(FLEET), load_mission(MISSION)
    res = lockstep_eval(fleet, mission, mission.model, episodes=6, seed=2, shield=True)
    assert res.episodes == 6 and [e["seed"] for e in res.per_episode] == list(range(20000, 20006))
    assert res.success_rate >= 0.5  # the shipped model: about 90% over 300 episodes
    assert res.contacts["robot_robot"] == 0 and res.contacts["robot_obstacle"] == 0
    for e in res.per_episode:
        assert (e["time_s"] is not None) == e["success"]
        assert e["time_s"] is None or 0.0 < e["time_s"] <= mission.time_limit_s
    # Same seed, same plant: the run is deterministic.
    again = lockstep_eval(fleet, mission, mission.model, episodes=2, seed=2, shield=True)
    assert again.per_episode == res.per_episode[:2]


def test_lockstep_cli_prints_one_json_object():
    d = run_meca_json("sim", "lockstep", "--episodes", "2", "--shield", "off", "--json")
    assert d["episodes"] == 2 and d["shield"] == "off" and 0.0 <= d["success_rate"] <= 1.0
    assert set(d) >= {"mel_s", "contacts", "failed_seeds", "model", "motor_tau_s"}
