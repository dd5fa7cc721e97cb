"""The fused inference graph (training/fused.py): the reference actor's function in fewer ONNX nodes."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from onboard.model import INPUT_NAMES, PolicyModel
from tests.training.test_export import PADS, emptied, exportable_actor, torch_outputs
from training.export import example_inputs, export_onnx
from training.fused import FusedPolicy, supports_fused
from training.networks import Actor, ActorConfig


def _cases() -> dict[str, dict[str, np.ndarray]]:
    cases = {
        "training pads": example_inputs(9, PADS, seed=11),
        "one sample": example_inputs(1, PADS, seed=12),
        "larger pads": example_inputs(5, {"robots": 8, "targets": 3, "obstacles": 6}, seed=13),
        "all visible": example_inputs(4, PADS, seed=14, p_visible=1.0),
    }
    base = example_inputs(6, PADS, seed=15)
    for kinds in (("robots",), ("targets",), ("obstacles",), ("robots", "targets", "obstacles")):
        cases["empty " + "+".join(kinds)] = emptied(base, kinds)
    return cases


@pytest.mark.parametrize("velocity", [False, True])
def test_fused_torch_module_computes_the_reference_actor(velocity):
    torch.manual_seed(3)
    actor = Actor(ActorConfig(hidden=32, arch="rg", use_entity_velocity=velocity)).eval()
    with torch.no_grad():
        actor.policy_head[-1].weight.normal_()
    fused = FusedPolicy(actor)
    for label, obs in _cases().items():
        with torch.no_grad():
            logits, pred = fused(*(torch.from_numpy(obs[k]) for k in INPUT_NAMES))
        want_logits, want_pred = torch_outputs(actor, obs)
        np.testing.assert_allclose(logits.numpy(), want_logits, rtol=0, atol=1e-5, err_msg=label)
        np.testing.assert_allclose(pred.numpy(), want_pred, rtol=0, atol=1e-6, err_msg=label)


def test_fused_export_matches_torch_has_fewer_nodes_and_ignores_nan_in_masked_slots(tmp_path):
    actor = exportable_actor("rg")
    fused_path, ref_path = tmp_path / "fused.onnx", tmp_path / "ref.onnx"
    meta = export_onnx(actor, fused_path, PADS)  # graph "auto": fused for arch rg
    assert meta["graph"] == "fused"
    assert export_onnx(actor, ref_path, PADS, graph="reference")["graph"] == "reference"
    fused_nodes = len(onnx.load(fused_path).graph.node)
    ref_nodes = len(onnx.load(ref_path).graph.node)
    assert fused_nodes < 0.8 * ref_nodes, (fused_nodes, ref_nodes)
    model = PolicyModel(fused_path)
    for label, obs in _cases().items():
        got = model.run(obs)
        want_logits, want_pred = torch_outputs(actor, obs)
        np.testing.assert_allclose(got["logits"], want_logits, rtol=0, atol=1e-5, err_msg=label)
        np.testing.assert_allclose(got["predicted_targets"], want_pred, rtol=0, atol=1e-5, err_msg=label)
    obs = example_inputs(8, PADS, seed=16)
    poisoned = {k: v.copy() for k, v in obs.items()}
    for kind in ("robots", "targets", "obstacles"):
        poisoned[kind][poisoned[kind + "_mask"] < 0.5] = np.nan
    np.testing.assert_array_equal(model.run(poisoned)["logits"], model.run(obs)["logits"])


def test_only_the_rg_actor_with_the_papers_inputs_has_a_fused_form(tmp_path):
    assert supports_fused(exportable_actor("rg"))
    for name in ("hrg", "gat", "rg-velocity-target-frame"):
        actor = exportable_actor(name)
        assert not supports_fused(actor)
        with pytest.raises(ValueError, match="no fused graph"):
            FusedPolicy(actor)
        assert export_onnx(actor, tmp_path / f"{name}.onnx", PADS)["graph"] == "reference"
        with pytest.raises(ValueError, match="no fused graph"):
            export_onnx(actor, tmp_path / "x.onnx", PADS, graph="fused")
