"""The shipped training configs load (strict keys and types), and the shipped model's config is the one it ran."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from training.config import config_from_dict, load_train_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
CONFIGS = sorted((DEPLOY / "train").glob("*.yaml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_training_config_loads(path: Path):
    cfg = load_train_config(path)
    assert cfg.stages and cfg.hidden > 0


def test_the_shipped_model_was_trained_by_meca_rg_yaml():
    # deploy/models/meca_rg_train_config.json is the config stored in the shipped checkpoint (switches added
    # since then read as their defaults, as a resumed run reads them).
    ran = config_from_dict(json.loads((DEPLOY / "models" / "meca_rg_train_config.json").read_text()))
    assert load_train_config(DEPLOY / "train" / "meca_rg.yaml") == ran


def test_the_ring_model_was_trained_by_meca_rg_ring_yaml():
    ran = config_from_dict(json.loads((DEPLOY / "models" / "meca_rg_ring_train_config.json").read_text()))
    assert load_train_config(DEPLOY / "train" / "meca_rg_ring.yaml") == ran
    assert ran.success_criterion == "strict" and ran.dagger.expert_slot_radius == 0.2
