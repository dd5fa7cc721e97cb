"""The shipped training configs load (strict keys and types), and the shipped model's config is the one it ran."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from onboard.targets import parse_targets
from training.config import config_from_dict, load_train_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
CONFIGS = sorted((DEPLOY / "train").glob("*.yaml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_training_config_loads(path: Path):
    cfg = load_train_config(path)
    assert cfg.stages and cfg.hidden > 0


@pytest.mark.parametrize("name", ["meca_rg", "meca_rg_mpe"])
def test_the_fleet_models_were_trained_by_their_yaml(name):
    # deploy/models/<name>_train_config.json is the config stored in the model's checkpoint (switches added
    # since then read as what that run had, as a resumed run reads them: training.config).
    ran = config_from_dict(json.loads((DEPLOY / "models" / f"{name}_train_config.json").read_text()))
    assert load_train_config(DEPLOY / "train" / f"{name}.yaml") == ran


def test_the_fleet_model_is_trained_on_the_calibrated_targets_and_every_table_ii_team():
    cfg = load_train_config(DEPLOY / "train" / "meca_rg.yaml")
    assert cfg.targets == parse_targets("calibrated").name and cfg.paper_pairs == "neighbour"
    assert {(6, 2, 4), (6, 2, 6), (8, 2, 2), (9, 3, 2)} <= set(cfg.team_sizes)
    assert {n // k for n, k, _ in cfg.team_sizes} >= {3, 4, 5}  # groups of 3 to 5


def test_the_ring_model_was_trained_by_meca_rg_ring_yaml():
    ran = config_from_dict(json.loads((DEPLOY / "models" / "meca_rg_ring_train_config.json").read_text()))
    assert load_train_config(DEPLOY / "train" / "meca_rg_ring.yaml") == ran
    assert ran.success_criterion == "strict" and ran.dagger.expert_slot_radius == 0.2
