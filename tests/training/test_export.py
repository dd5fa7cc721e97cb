"""Tests of checkpoints, ONNX export, the model manifest and the onboard PolicyModel that loads the export."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
import yaml

from onboard import spec
from onboard.model import ModelError, PolicyModel, load_manifest
from onboard.targets import parse_targets
from tests.training.test_networks import CONFIGS, make_actor
from training.checkpoint import (
    CheckpointError,
    actor_from_checkpoint,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from training.export import canonical_sha256, checkpoint_pads, example_inputs, export_onnx, update_manifest
from training.networks import Actor, ActorConfig, Critic, CriticConfig

PADS = {"robots": 5, "targets": 2, "obstacles": 2}
REPO = Path(__file__).resolve().parents[2]


def exportable_actor(name: str):
    """A random actor whose logits are O(1) (the policy head's init gain would make them ~0.01)."""
    actor = make_actor(name)
    with torch.no_grad():
        actor.policy_head[-1].weight.normal_()
    return actor


def torch_outputs(actor, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        out = actor.outputs({k: torch.from_numpy(v) for k, v in obs.items()})
    if out.predicted_targets is None:  # the export's constant-position stand-in
        pred = obs["targets"][..., :2] * obs["targets_mask"][..., None]
    else:
        pred = out.predicted_targets.numpy()
    return out.logits.numpy(), pred


def emptied(obs: dict[str, np.ndarray], kinds: tuple[str, ...]) -> dict[str, np.ndarray]:
    obs = dict(obs)
    for kind in kinds:
        obs[kind] = np.zeros_like(obs[kind])
        obs[kind + "_mask"] = np.zeros_like(obs[kind + "_mask"])
    return obs


@pytest.fixture(scope="module", params=list(CONFIGS))
def exported(request, tmp_path_factory):
    actor = exportable_actor(request.param)
    path = tmp_path_factory.mktemp("onnx") / f"{request.param}.onnx"
    export_onnx(actor, path, PADS, train_config={"lr": 3e-4, "stage": [0.0, 0.4]})
    return actor, path


def test_onnxruntime_matches_torch_with_masks_empty_types_and_larger_pads(exported):
    actor, path = exported
    model = PolicyModel(path)
    cases = {
        "training pads": example_inputs(7, PADS, seed=1),
        "one sample": example_inputs(1, PADS, seed=2),
        "larger pads (N=9, K=3, L=6)": example_inputs(5, {"robots": 8, "targets": 3, "obstacles": 6}, seed=3),
    }
    base = example_inputs(6, PADS, seed=4)
    for kinds in (("robots",), ("targets",), ("obstacles",), ("robots", "targets", "obstacles")):
        cases["empty " + "+".join(kinds)] = emptied(base, kinds)
    for label, obs in cases.items():
        got = model.run(obs)
        want_logits, want_pred = torch_outputs(actor, obs)
        np.testing.assert_allclose(got["logits"], want_logits, rtol=0, atol=1e-5, err_msg=label)
        np.testing.assert_allclose(got["predicted_targets"], want_pred, rtol=0, atol=1e-5, err_msg=label)
        assert np.isfinite(got["logits"]).all(), label
        np.testing.assert_array_equal(model.act_batch(obs), np.argmax(want_logits, axis=-1), err_msg=label)


def test_act_takes_one_unbatched_observation(exported):
    actor, path = exported
    model = PolicyModel(path)
    obs = example_inputs(1, {"robots": 8, "targets": 3, "obstacles": 6}, seed=5)
    action, logits = model.act({k: v[0] for k, v in obs.items()})
    want_logits, _ = torch_outputs(actor, obs)
    assert isinstance(action, int) and action == int(np.argmax(want_logits[0]))
    np.testing.assert_allclose(logits, want_logits[0], rtol=0, atol=1e-5)


def test_model_acts_on_the_robots_observation_of_a_larger_world(exported):
    """The onboard observation code (N=9, K=3, L=6 world, padded to fit) feeds the model trained at N=6."""
    from onboard.observation import build_observation

    actor, path = exported
    model = PolicyModel(path)
    rng = np.random.default_rng(7)
    robots, targets, obstacles = (
        rng.uniform(-1, 1, (9, 2)),
        rng.uniform(-1, 1, (3, 2)),
        rng.uniform(-1, 1, (6, 2)),
    )
    vel = rng.uniform(-0.5, 0.5, (12, 2))
    obs = build_observation(
        robots[0], vel[0], robots[1:], vel[1:9], None, targets, vel[9:], None, obstacles, None, pads=(8, 3, 6)
    )
    action, logits = model.act(obs)
    want_logits, _ = torch_outputs(actor, {k: v[None] for k, v in obs.items()})
    np.testing.assert_allclose(logits, want_logits[0], rtol=0, atol=1e-5)
    assert action == int(np.argmax(want_logits[0]))


def test_metadata_stamps_layout_physics_pads_and_provenance(exported):
    actor, path = exported
    meta = {p.key: p.value for p in onnx.load(path).metadata_props}
    assert meta["obs_layout_version"] == str(spec.OBS_LAYOUT_VERSION)
    assert meta["obs_keys"].split(",") == list(spec.OBS_KEYS)
    assert float(meta["dt_s"]) == spec.DT_S
    assert float(meta["robot_max_speed_mps"]) == spec.ROBOT_MAX_SPEED_MPS
    assert float(meta["accel_mps2"]) == spec.ACCEL_MPS2
    assert float(meta["visual_radius_m"]) == spec.VISUAL_RADIUS_M
    assert int(meta["n_actions"]) == spec.N_ACTIONS
    assert (meta["pad_robots"], meta["pad_targets"], meta["pad_obstacles"]) == ("5", "2", "2")
    assert meta["arch"] == actor.config.arch and meta["hidden"] == str(actor.config.hidden)
    assert json.loads(meta["actor_config"]) == actor.config.to_dict()
    assert meta["train_config_sha256"] == canonical_sha256({"stage": [0.0, 0.4], "lr": 3e-4})
    assert meta["movement_model"] == ("mu_delta" if actor.config.has_movement_model else "none")
    assert meta["software_version"].startswith("meca-hil")
    assert PolicyModel(path).pads == PADS
    # a train config without `targets` was saved before the presets: it ran on mpe-f5's dynamics
    assert meta["target_escape"] == "vertex-f5-norm" == PolicyModel(path).target_escape


def test_metadata_records_the_canonical_preset_the_model_was_trained_on():
    from training.export import build_metadata

    actor = Actor(ActorConfig(hidden=16))
    meta = build_metadata(actor, {"robots": 5, "targets": 2, "obstacles": 2}, {"targets": "calibrated"})
    assert meta["target_escape"] == parse_targets("calibrated").name
    assert (
        build_metadata(actor, {"robots": 5, "targets": 2, "obstacles": 2}, None)["target_escape"] == "unknown"
    )


def test_graph_has_the_contract_names_and_dynamic_axes(exported):
    _, path = exported
    graph = onnx.load(path).graph
    assert [i.name for i in graph.input] == list(spec.OBS_KEYS)
    assert [o.name for o in graph.output] == ["logits", "predicted_targets"]
    dims = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in graph.input}
    assert dims["robots"] == ["batch", "n_robots", 4]
    assert dims["targets_mask"] == ["batch", "n_targets"]
    assert dims["obstacles"] == ["batch", "n_obstacles", 2]


def test_manifest_lists_the_file_with_its_sha256_and_replaces_by_name(exported, tmp_path):
    _, path = exported
    manifest = tmp_path / "models" / "manifest.yaml"
    meta = {p.key: p.value for p in onnx.load(path).metadata_props}
    update_manifest(manifest, "first", path, meta)
    update_manifest(manifest, "second", path, meta)
    entry = update_manifest(manifest, "first", path, meta)
    entries = load_manifest(manifest)
    assert [e["name"] for e in entries] == ["second", "first"]
    assert entry["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest() == entries[1]["sha256"]
    assert (manifest.parent / entries[1]["file"]).resolve() == path.resolve()
    assert entries[1]["arch"] == meta["arch"] and entries[1]["metadata"] == meta
    assert PolicyModel(path, manifest=manifest).manifest_entry["name"] == "second"


def test_a_manifest_keeps_the_comment_that_opens_it(exported, tmp_path):
    _, path = exported
    meta = {p.key: p.value for p in onnx.load(path).metadata_props}
    new = tmp_path / "new" / "manifest.yaml"
    update_manifest(new, "first", path, meta)
    assert new.read_text().startswith("# Policy models a fleet may run")
    research = tmp_path / "research.yaml"
    research.write_text("# Research models, not for a fleet.\n# Pass it explicitly.\nmodels: []\n")
    update_manifest(research, "trial", path, meta)
    update_manifest(research, "trial2", path, meta)
    text = research.read_text()
    assert text.startswith("# Research models, not for a fleet.\n# Pass it explicitly.\nmodels:\n"), text
    assert [e["name"] for e in load_manifest(research)] == ["trial", "trial2"]


SIGN_KEY = bytes(range(1, 33))


def test_a_manifest_entry_written_with_a_sign_key_verifies_and_the_others_are_kept(exported, tmp_path):
    from onboard.messages import AuthError
    from onboard.model_auth import check_entry, entry_of

    _, path = exported
    manifest = tmp_path / "models" / "manifest.yaml"
    meta = {p.key: p.value for p in onnx.load(path).metadata_props}
    update_manifest(manifest, "plain", path, meta)
    update_manifest(manifest, "signed", path, meta, sign_key=SIGN_KEY)
    plain, signed = load_manifest(manifest)
    assert "signature" not in plain
    check_entry(entry_of(signed), SIGN_KEY)
    with pytest.raises(AuthError, match="bad signature"):
        check_entry(entry_of(signed), bytes(32))
    with pytest.raises(AuthError, match="not signed"):
        check_entry(entry_of(plain), SIGN_KEY)


def test_meca_export_refuses_a_bad_sign_key_in_one_line_before_exporting(tmp_path):
    ckpt, out = tmp_path / "ckpt.pt", tmp_path / "m.onnx"
    ckpt.write_bytes(b"not read: the key is checked first")
    key = tmp_path / "fleet.key"
    cases = [
        ([], "cannot read"),
        (["--no-manifest"], "cannot go with --no-manifest"),
    ]
    for extra, expect in cases:
        run = subprocess.run(
            [sys.executable, "-m", "onboard", "export", str(ckpt), "-o", str(out), "--sign-key", str(key), *extra],
            capture_output=True, text=True, cwd=REPO, timeout=60,
        )  # fmt: skip
        assert run.returncode == 2 and run.stderr.count("\n") == 1 and expect in run.stderr, run.stderr
    key.write_text("00" * 32 + "\n")
    key.chmod(0o644)
    run = subprocess.run(
        [sys.executable, "-m", "onboard", "export", str(ckpt), "-o", str(out), "--sign-key", str(key)],
        capture_output=True, text=True, cwd=REPO, timeout=60,
    )  # fmt: skip
    assert run.returncode == 2 and run.stderr.count("\n") == 1 and "chmod 600" in run.stderr, run.stderr
    assert not out.exists()


def one_line_error(excinfo) -> str:
    text = str(excinfo.value)
    assert "\n" not in text
    return text


def test_policy_model_refuses_a_tampered_file(tmp_path):
    path = tmp_path / "m.onnx"
    meta = export_onnx(exportable_actor("hrg"), path, PADS)
    manifest = tmp_path / "manifest.yaml"
    update_manifest(manifest, "m", path, meta)
    PolicyModel(path, manifest=manifest)  # accepted as exported
    model = onnx.load(path)
    model.graph.initializer[0].raw_data = bytes(len(model.graph.initializer[0].raw_data))  # zero one weight
    onnx.save(model, path)
    with pytest.raises(ModelError) as excinfo:
        PolicyModel(path, manifest=manifest)
    assert "does not match" in one_line_error(excinfo)


def test_policy_model_refuses_a_file_not_in_the_manifest_and_a_missing_file(tmp_path):
    path = tmp_path / "m.onnx"
    export_onnx(exportable_actor("gat"), path, PADS)
    manifest = tmp_path / "manifest.yaml"
    manifest.write_text("models: []\n")
    with pytest.raises(ModelError) as excinfo:
        PolicyModel(path, manifest=manifest)
    assert "not listed" in one_line_error(excinfo)
    with pytest.raises(ModelError) as excinfo:
        PolicyModel(tmp_path / "absent.onnx")
    assert "no such model file" in one_line_error(excinfo)


def test_policy_model_refuses_another_layout_version_or_other_physics(tmp_path):
    path = tmp_path / "m.onnx"
    export_onnx(exportable_actor("gat"), path, PADS)
    with pytest.raises(ModelError) as excinfo:
        PolicyModel(path, expected_layout=spec.OBS_LAYOUT_VERSION + 1)
    assert "layout version" in one_line_error(excinfo)
    model = onnx.load(path)
    for prop in model.metadata_props:
        if prop.key == "dt_s":
            prop.value = "0.05"
    onnx.save(model, path)
    with pytest.raises(ModelError) as excinfo:
        PolicyModel(path)
    assert "dt_s=0.05" in one_line_error(excinfo)


@pytest.mark.slow
def test_checkpoint_round_trip_restores_actor_critic_optimizer_and_rng(tmp_path):
    actor = make_actor("rg")
    critic = Critic(CriticConfig(n_agents=6, hidden=16, embed_dim=actor.config.hidden))
    opt = torch.optim.Adam(list(actor.policy_parameters()) + list(critic.parameters()), lr=1e-3)
    actor.outputs(example_inputs_t(4)).logits.sum().backward()
    opt.step()
    path = tmp_path / "run" / "ckpt.pt"
    save_checkpoint(
        path,
        actor=actor.state_dict(),
        actor_config=actor.config.to_dict(),
        critic=critic.state_dict(),
        critic_config=critic.config.to_dict(),
        optimizers={"ppo": opt.state_dict()},
        trainer_state={"update": 3, "env_steps": 1200},
        train_config={"lr": 1e-3},
        rng=rng_state(),
        pads=PADS,
    )
    assert [p.name for p in path.parent.iterdir()] == ["ckpt.pt"]  # no temporary file left behind
    expected_draw = torch.rand(3), np.random.rand(2)
    ckpt = load_checkpoint(path)
    restored = actor_from_checkpoint(ckpt)
    obs = example_inputs_t(5)
    with torch.no_grad():
        torch.testing.assert_close(restored(obs), actor.eval()(obs), rtol=0, atol=0)
    opt2 = torch.optim.Adam(list(restored.policy_parameters()) + list(critic.parameters()), lr=1e-3)
    opt2.load_state_dict(ckpt["optimizers"]["ppo"])
    assert ckpt["trainer_state"] == {"update": 3, "env_steps": 1200}
    set_rng_state(ckpt["rng"])
    assert torch.equal(torch.rand(3), expected_draw[0]) and np.array_equal(
        np.random.rand(2), expected_draw[1]
    )


def example_inputs_t(batch: int) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(v) for k, v in example_inputs(batch, PADS, seed=9).items()}


def test_checkpoint_refuses_objects_that_would_need_unpickling(tmp_path):
    with pytest.raises(TypeError, match="trainer_state.best"):
        save_checkpoint(tmp_path / "a.pt", trainer_state={"best": np.float64(1.0)})
    torch.save({"format": 1, "actor": object()}, tmp_path / "b.pt")
    with pytest.raises(CheckpointError) as excinfo:
        load_checkpoint(tmp_path / "b.pt")
    assert "refused" in one_line_error(excinfo)
    with pytest.raises(CheckpointError, match="no 'actor_config' part"):
        actor_from_checkpoint({"format": 1, "actor": {}})


def test_export_finds_the_training_pads_in_the_pads_part_or_the_train_config():
    assert checkpoint_pads({"pads": PADS}) == PADS
    assert checkpoint_pads({"pads": (8, 3, 6)}) == {"robots": 8, "targets": 3, "obstacles": 6}
    from_config = checkpoint_pads({"train_config": {"n_robots": 6, "n_targets": 2, "n_obstacles": 4}})
    assert from_config == {"robots": 5, "targets": 2, "obstacles": 4}
    assert checkpoint_pads({"train_config": {"lr": 1e-3}}) is None


@pytest.mark.slow
def test_meca_export_writes_model_and_manifest_end_to_end(tmp_path):
    actor = make_actor("rg")
    train_config = {"env": {"n_robots": 6, "n_targets": 2}, "lr": 3e-4}
    ckpt = save_checkpoint(
        tmp_path / "ckpt.pt",
        actor=actor.state_dict(),
        actor_config=actor.config.to_dict(),
        train_config=train_config,
        pads=PADS,
    )
    out, manifest = tmp_path / "models" / "policy.onnx", tmp_path / "models" / "manifest.yaml"
    cmd = [sys.executable, "-m", "onboard", "export", str(ckpt), "-o", str(out), "--manifest", str(manifest)]
    key = tmp_path / "fleet.key"
    key.write_text("# fleet key\n" + SIGN_KEY.hex() + "\n")
    key.chmod(0o600)
    proc = subprocess.run(
        [*cmd, "--name", "trial", "--json", "--sign-key", str(key)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest() and result["signed"] is True
    [entry] = yaml.safe_load(manifest.read_text())["models"]
    assert entry["name"] == "trial" and entry["file"] == "policy.onnx" and entry["sha256"] == result["sha256"]
    from onboard.model_auth import check_entry, entry_of

    check_entry(entry_of(entry), SIGN_KEY)  # what an agent checks before switching to it
    model = PolicyModel(out, manifest=manifest)
    assert model.metadata["train_config_sha256"] == canonical_sha256(train_config)
    obs = example_inputs(3, PADS, seed=6)
    np.testing.assert_allclose(model.run(obs)["logits"], torch_outputs(actor, obs)[0], rtol=0, atol=1e-5)

    missing = subprocess.run(
        [sys.executable, "-m", "onboard", "export", str(tmp_path / "nope.pt"), "-o", str(out)],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert missing.returncode == 2
    assert missing.stderr.strip().count("\n") == 0 and "no such checkpoint" in missing.stderr
