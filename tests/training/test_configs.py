"""The shipped training configs load (strict keys and types), and the shipped model's config is the one it ran."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from onboard.targets import parse_targets
from training.config import config_from_dict, load_train_config

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
RECORDS = REPO / "training" / "models"  # what trained each model, fleet or experiment
CONFIGS = sorted(
    [*(DEPLOY / "train").glob("*.yaml"), *RECORDS.glob("*/recipe.yaml"), *RECORDS.glob("archive/*.yaml")]
)
RECIPES = {"meca_rg": DEPLOY / "train" / "meca_rg.yaml", "meca_rg_mpe": RECORDS / "meca_rg_mpe" / "recipe.yaml"}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: str(p.relative_to(REPO)))
def test_every_shipped_training_config_loads(path: Path):
    cfg = load_train_config(path)
    assert cfg.stages and cfg.hidden > 0


@pytest.mark.parametrize("name", ["meca_rg", "meca_rg_mpe"])
def test_the_fleet_models_were_trained_by_their_yaml(name):
    # training/models/<name>/train_config.json is the config stored in the model's checkpoint (switches added
    # since then read as what that run had, as a resumed run reads them: training.config), with init_actor
    # naming the warm start where it lies now (training/models/README.md).
    ran = config_from_dict(json.loads((RECORDS / name / "train_config.json").read_text()))
    assert load_train_config(RECIPES[name]) == ran


def test_the_fleet_model_is_trained_on_the_calibrated_targets_and_every_table_ii_team():
    cfg = load_train_config(DEPLOY / "train" / "meca_rg.yaml")
    assert cfg.targets == parse_targets("calibrated").name and cfg.paper_pairs == "neighbour"
    assert {(6, 2, 4), (6, 2, 6), (8, 2, 2), (9, 3, 2)} <= set(cfg.team_sizes)
    assert {n // k for n, k, _ in cfg.team_sizes} >= {3, 4, 5}  # groups of 3 to 5


def test_the_ring_model_was_trained_by_meca_rg_ring_yaml():
    ran = config_from_dict(json.loads((RECORDS / "meca_rg_ring" / "train_config.json").read_text()))
    assert load_train_config(DEPLOY / "train" / "meca_rg_ring.yaml") == ran
    assert ran.success_criterion == "strict" and ran.dagger.expert_slot_radius == 0.2


def test_a_warm_start_that_a_recipe_names_exists():
    for path in CONFIGS:
        init = load_train_config(path).init_actor
        assert not init or (REPO / init).is_file(), f"{path.name}: init_actor {init} is missing"


def test_deploy_models_holds_only_the_models_the_manifest_lists():
    from onboard.model import load_manifest

    listed = {e["file"] for e in load_manifest(DEPLOY / "models" / "manifest.yaml")}
    on_disk = {p.name for p in (DEPLOY / "models").iterdir()} - {"manifest.yaml"}
    assert on_disk == listed


def test_the_research_manifest_lists_every_research_model_by_its_sha256():
    from onboard.model import file_sha256, load_manifest

    entries = load_manifest(RECORDS / "research-manifest.yaml")
    assert {e["file"] for e in entries} == {str(p.relative_to(RECORDS)) for p in RECORDS.glob("*/model.onnx")}
    for e in entries:
        assert file_sha256(RECORDS / e["file"]) == e["sha256"], e["name"]


STUDY = REPO / "training" / "study"


@pytest.mark.parametrize("arch", ["hrg", "gat", "commc", "commd"])
def test_every_study_method_is_the_fleet_recipe_with_its_own_arch_and_warm_start(arch):
    import dataclasses

    for phase, recipe in (("-dagger", "meca_rg_dagger.yaml"), ("", "meca_rg.yaml")):
        cfg = load_train_config(STUDY / f"{arch}{phase}.yaml")
        want = load_train_config(DEPLOY / "train" / recipe)
        assert cfg.arch == arch and cfg.torch_threads == 1
        same = {"arch": want.arch, "torch_threads": want.torch_threads, "init_actor": want.init_actor}
        assert dataclasses.replace(cfg, **same) == want  # seeds, stages, budgets: the fleet model's
        if not phase:
            assert cfg.init_actor == f"training/models/study_{arch}_dagger/final.pt"


def test_a_base_file_lies_under_a_config_and_a_loop_of_bases_is_refused(tmp_path):
    from onboard.errors import ConfigError

    (tmp_path / "base.yaml").write_text("seed: 3\nhidden: 64\nstages:\n  - {target_speed: 0.4, updates: 2}\n")
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "run.yaml").write_text("base: ../base.yaml\nhidden: 32\n")
    cfg = load_train_config(tmp_path / "sub" / "run.yaml")
    assert (cfg.seed, cfg.hidden, cfg.stages[0].updates) == (3, 32, 2)
    (tmp_path / "a.yaml").write_text("base: b.yaml\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\n")
    with pytest.raises(ConfigError, match="includes itself"):
        load_train_config(tmp_path / "a.yaml")
    (tmp_path / "c.yaml").write_text("base: missing.yaml\n")
    with pytest.raises(ConfigError, match="missing.yaml: file not found"):
        load_train_config(tmp_path / "c.yaml")
