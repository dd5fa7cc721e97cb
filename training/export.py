"""Export a trained actor to the ONNX policy contract of `onboard/model.py` and list it in the model manifest.

The actor goes through a small wrapper with fixed input names (`spec.OBS_KEYS`) and outputs (`logits`,
`predicted_targets`), with the batch and every entity axis dynamic, via the TorchScript exporter
(`dynamo=False`: the torch.export-based one needs onnxscript, which this stack does not install). The metadata
stamps the observation layout, the physics constants and the pads of training; the agent refuses a model whose
stamp differs from its own `onboard.spec`.
"""

from __future__ import annotations

import copy
import datetime
import hashlib
import importlib.metadata
import itertools
import json
import os
import tempfile
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from onboard import spec
from onboard.errors import ConfigError
from onboard.model import (
    INPUT_NAMES,
    METADATA_CHECKED,
    METADATA_LAYOUT,
    METADATA_PADS,
    OUTPUT_NAMES,
    file_sha256,
    load_manifest,
)
from onboard.targets import canonical_name
from training.networks import Actor

OPSET = 17
GRAPHS = ("auto", "fused", "reference")
# The fused graph vs the reference, relative to the outputs' magnitude: float32 sums in another order.
FUSED_RTOL = 1e-5
# Tolerance of the check that onnxruntime reproduces torch right after export (float32 arithmetic).
_VERIFY_ATOL = 1e-4
_MANIFEST_HEADER = (
    "# Policy models a fleet may run, written by `meca export`. Agents check sha256 against it.\n"
)


class OnnxPolicy(nn.Module):
    """Export wrapper: positional inputs in `spec.OBS_KEYS` order, outputs (logits, predicted_targets).

    For archs without a target movement model ("hrg", "gat"), `predicted_targets` is the targets' current
    relative positions (a constant-position prediction, metadata movement_model=none), so that every model has
    the same outputs.
    """

    def __init__(self, actor: Actor) -> None:
        super().__init__()
        self.actor = copy.deepcopy(actor).cpu().float().eval()

    def forward(self, ego, robots, robots_mask, targets, targets_mask, obstacles, obstacles_mask):
        out = self.actor.outputs_flat(
            ego, robots, robots_mask, targets, targets_mask, obstacles, obstacles_mask
        )
        pred = out.predicted_targets
        if pred is None:
            pred = torch.where(
                (targets_mask > 0.5).unsqueeze(-1), targets[..., :2], torch.zeros_like(targets[..., :2])
            )
        return out.logits, pred


def canonical_sha256(data: Mapping[str, Any]) -> str:
    """sha256 of the canonical JSON of a config dict (sorted keys, no spaces, UTF-8)."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def software_version() -> str:
    try:
        return f"meca-hil {importlib.metadata.version('meca-hil')}"
    except importlib.metadata.PackageNotFoundError:
        return "meca-hil (not installed)"


def example_inputs(
    batch: int, pads: Mapping[str, int], seed: int = 0, p_visible: float = 0.6
) -> dict[str, np.ndarray]:
    """Random observations (float32, layout of `onboard.spec`) with some slots masked and zeroed."""
    rng = np.random.default_rng(seed)
    obs = {"ego": rng.normal(size=(batch, spec.EGO_DIM)).astype(np.float32)}
    for kind, dim in (
        ("robots", spec.ROBOT_FEAT_DIM),
        ("targets", spec.TARGET_FEAT_DIM),
        ("obstacles", spec.OBSTACLE_FEAT_DIM),
    ):
        mask = (rng.random((batch, pads[kind])) < p_visible).astype(np.float32)
        obs[kind] = (rng.normal(size=(batch, pads[kind], dim)) * mask[..., None]).astype(np.float32)
        obs[kind + "_mask"] = mask
    return obs


def _trained_targets(train_config: Mapping[str, Any] | None) -> str:
    """The canonical escape preset a model was trained on; a config saved before presets existed ran on
    mpe-f5 (training.config)."""
    if train_config is None:
        return "unknown"
    return canonical_name(train_config.get("targets", "mpe-f5"))


def build_metadata(
    actor: Actor, pads: Mapping[str, int], train_config: Mapping[str, Any] | None
) -> dict[str, str]:
    cfg = actor.config
    meta = {METADATA_LAYOUT: str(spec.OBS_LAYOUT_VERSION), "obs_keys": ",".join(INPUT_NAMES)}
    meta.update({key: repr(value) for key, value in METADATA_CHECKED.items()})
    meta.update({key: str(int(pads[kind])) for kind, key in METADATA_PADS.items()})
    meta.update(
        arch=cfg.arch,
        hidden=str(cfg.hidden),
        use_entity_velocity=str(cfg.use_entity_velocity).lower(),
        movement_model="mu_delta" if cfg.has_movement_model else "none",
        actor_config=json.dumps(cfg.to_dict(), sort_keys=True),
        train_config_sha256=canonical_sha256(train_config) if train_config is not None else "none",
        target_escape=_trained_targets(train_config),
        software_version=software_version(),
    )
    return meta


def export_onnx(
    actor: Actor,
    path: str | os.PathLike,
    pads: Mapping[str, int],
    train_config: Mapping[str, Any] | None = None,
    verify: bool = True,
    graph: str = "auto",
) -> dict[str, str]:
    """Write `actor` to `path` as ONNX with the contract's names, dynamic axes and metadata; return that.

    pads: {"robots": R, "targets": K, "obstacles": L}, the padded sizes used in training (stamped, not
    imposed: the graph accepts any sizes). verify: run the file in onnxruntime on random observations at twice
    the pads and compare with torch. graph: "reference" exports `Actor.outputs_flat` as written; "fused" the
    same function with fewer ONNX nodes (training/fused.py; arch "rg" only), checked against the reference;
    "auto" (default): fused where the actor has one. Arch commc / commd write three files, the encoder at
    `path` (training/comm_export.py).
    """
    from training.fused import FusedPolicy, supports_fused

    missing = [k for k in METADATA_PADS if k not in pads]
    if missing:
        raise ValueError(f"pads lacks {missing}")
    if graph not in GRAPHS:
        raise ValueError(f"graph must be one of {GRAPHS}, got {graph!r}")
    if actor.config.is_comm:  # commc / commd: encoder, round and head files (training/comm_export.py)
        if graph == "fused":
            raise ValueError(f"no fused graph for arch {actor.config.arch!r}")
        from training.comm_export import export_comm_onnx

        return export_comm_onnx(actor, path, pads, train_config, verify=verify)
    if graph == "auto":
        graph = "fused" if supports_fused(actor) else "reference"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    reference = OnnxPolicy(actor)
    wrapper = FusedPolicy(actor) if graph == "fused" else reference
    # Trace at sizes distinct from each other and from 1, so no axis gets specialised to a broadcast.
    trace_pads = {"robots": 5, "targets": 3, "obstacles": 4}
    args = tuple(torch.from_numpy(x) for x in example_inputs(2, trace_pads).values())
    entity_axes = {"robots": "n_robots", "targets": "n_targets", "obstacles": "n_obstacles"}
    dynamic_axes: dict[str, dict[int, str]] = {"ego": {0: "batch"}}
    for kind, axis in entity_axes.items():
        dynamic_axes[kind] = {0: "batch", 1: axis}
        dynamic_axes[kind + "_mask"] = {0: "batch", 1: axis}
    dynamic_axes["logits"] = {0: "batch"}
    dynamic_axes["predicted_targets"] = {0: "batch", 1: "n_targets"}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        meta = build_metadata(actor, pads, train_config)
        meta["graph"] = graph
        write_onnx(wrapper, args, tmp, INPUT_NAMES, OUTPUT_NAMES, dynamic_axes, meta)
        if verify:
            _verify(wrapper, tmp, {k: 2 * v for k, v in pads.items()})
            if wrapper is not reference:
                _verify_same_function(wrapper, reference, {k: 2 * v for k, v in pads.items()})
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return meta


def write_onnx(
    module: nn.Module,
    args: tuple[torch.Tensor, ...],
    path: str,
    input_names: tuple[str, ...],
    output_names: tuple[str, ...],
    dynamic_axes: dict[str, dict[int, str]],
    metadata: Mapping[str, str],
) -> None:
    """Trace `module` on `args` to an ONNX file at `path` (TorchScript exporter, opset OPSET), replace its
    metadata props with `metadata`, check it and save it there again."""
    import onnx

    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of the dynamo one, which needs onnxscript.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            module,
            args,
            path,
            input_names=list(input_names),
            output_names=list(output_names),
            dynamic_axes=dynamic_axes,
            opset_version=OPSET,
            dynamo=False,
        )
    model = onnx.load(path)
    del model.metadata_props[:]
    for key, value in metadata.items():
        model.metadata_props.add(key=key, value=value)
    model.producer_name = "meca export"
    onnx.checker.check_model(model)
    onnx.save(model, path)


def _verify(wrapper: nn.Module, path: str, pads: Mapping[str, int]) -> None:
    import onnxruntime as ort

    obs = example_inputs(16, {k: max(1, v) for k, v in pads.items()}, seed=1)
    session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    got = session.run(list(OUTPUT_NAMES), obs)
    with torch.no_grad():
        want = wrapper(*(torch.from_numpy(obs[k]) for k in INPUT_NAMES))
    for name, g, w in zip(OUTPUT_NAMES, got, want, strict=True):
        err = float(np.max(np.abs(g - w.numpy()))) if g.size else 0.0
        if not err <= _VERIFY_ATOL:
            raise RuntimeError(f"exported {name} differs from torch by {err:.2e} (> {_VERIFY_ATOL})")


def _verify_same_function(fused: nn.Module, reference: nn.Module, pads: Mapping[str, int]) -> None:
    """The fused graph computes the reference's outputs (float32 rounding of a different summation order)."""
    for p_visible in (0.0, 0.5, 1.0):
        obs = example_inputs(64, {k: max(1, v) for k, v in pads.items()}, seed=2, p_visible=p_visible)
        args = [torch.from_numpy(obs[k]) for k in INPUT_NAMES]
        with torch.no_grad():
            got, want = fused(*args), reference(*args)
        for name, g, w in zip(OUTPUT_NAMES, got, want, strict=True):
            err = float((g - w).abs().max()) if g.numel() else 0.0
            scale = max(1.0, float(w.abs().max())) if w.numel() else 1.0
            if not err <= FUSED_RTOL * scale:
                raise RuntimeError(f"fused {name} differs from the reference graph by {err:.2e}")


def _manifest_header(manifest: Path) -> str:
    """The comment lines that open an existing manifest (what it is for, kept as its author wrote them), or
    the fleet manifest's header for a new file."""
    if manifest.exists():
        lines = manifest.read_text().splitlines(keepends=True)
        lead = "".join(itertools.takewhile(lambda ln: ln.startswith("#"), lines))
        if lead:
            return lead
    return _MANIFEST_HEADER


def update_manifest(
    manifest: str | os.PathLike,
    name: str,
    model_path: str | os.PathLike,
    metadata: Mapping[str, str],
    sign_key: bytes | None = None,
) -> dict[str, Any]:
    """Add or replace (by name) the entry of `model_path` in `manifest`; create the manifest if needed.
    With sign_key (the fleet key), the entry carries its signature (onboard.model_auth.entry_mac), as
    `meca models sign` would write it; the other entries are left as they are."""
    import yaml

    manifest, model_path = Path(manifest), Path(model_path)
    models = load_manifest(manifest) if manifest.exists() else []
    entry = {
        "name": name,
        "file": os.path.relpath(model_path.resolve(), manifest.parent.resolve()),
        "sha256": file_sha256(model_path),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "arch": metadata.get("arch", "unknown"),
        "metadata": dict(metadata),
    }
    if sign_key is not None:
        from onboard.messages import WireError
        from onboard.model_auth import entry_mac, entry_of

        try:
            entry["signature"] = entry_mac(entry_of(entry), sign_key)
        except WireError as exc:
            raise ConfigError(f"{manifest}: entry {name!r} cannot be signed: {exc}") from None
    models = [m for m in models if m.get("name") != name] + [entry]
    text = _manifest_header(manifest) + yaml.safe_dump({"models": models}, sort_keys=False, width=120)
    manifest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{manifest.name}.", suffix=".tmp", dir=manifest.parent)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, manifest)
    return entry


@dataclass(frozen=True)
class ExportResult:
    path: Path
    sha256: str
    metadata: dict[str, str]
    manifest_entry: dict[str, Any] | None


def checkpoint_pads(ckpt: Mapping[str, Any]) -> dict[str, int] | None:
    """The training pads of a checkpoint: its `pads` part (mapping or (R, K, L)), else from train_config."""
    pads = ckpt.get("pads")
    if isinstance(pads, (list, tuple)) and len(pads) == 3:
        pads = dict(zip(METADATA_PADS, pads, strict=True))
    if isinstance(pads, Mapping) and all(isinstance(pads.get(k), int) for k in METADATA_PADS):
        return {k: int(pads[k]) for k in METADATA_PADS}
    cfg = ckpt.get("train_config")
    keys = ("n_robots", "n_targets", "n_obstacles")
    if isinstance(cfg, Mapping) and all(isinstance(cfg.get(k), int) for k in keys):
        # The observation of robot i has a slot for each other robot: R = N - 1.
        return {"robots": cfg["n_robots"] - 1, "targets": cfg["n_targets"], "obstacles": cfg["n_obstacles"]}
    return None


def export_checkpoint(
    checkpoint: str | os.PathLike,
    out: str | os.PathLike,
    manifest: str | os.PathLike | None = None,
    name: str | None = None,
    pads: Mapping[str, int] | None = None,
    graph: str = "auto",
    sign_key: bytes | None = None,
) -> ExportResult:
    """`meca export`: the checkpoint's actor to `out`, listed in `manifest` as `name` (default: file stem),
    the entry signed with sign_key when given."""
    from training.checkpoint import actor_from_checkpoint, load_checkpoint

    ckpt = load_checkpoint(checkpoint)
    actor = actor_from_checkpoint(ckpt, where=str(checkpoint))
    train_config = ckpt.get("train_config")
    if pads is None:
        pads = checkpoint_pads(ckpt)
    if pads is None:
        raise ConfigError(
            f"{checkpoint}: no 'pads' part {{robots, targets, obstacles}}; pass --pads R K L (training sizes)"
        )
    meta = export_onnx(
        actor, out, pads, train_config if isinstance(train_config, Mapping) else None, graph=graph
    )
    entry = None
    if manifest is not None:
        entry = update_manifest(manifest, name or Path(out).stem, out, meta, sign_key)
    return ExportResult(Path(out), file_sha256(out), meta, entry)
