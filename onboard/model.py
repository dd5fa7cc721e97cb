"""The exported policy as the robots run it: an onnxruntime session behind file, manifest and metadata checks.

The ONNX contract (written by `training/export.py`):
- inputs, named `spec.OBS_KEYS`, float32, batch first: ego (M,4), robots (M,R,4), robots_mask (M,R),
  targets (M,K,4), targets_mask (M,K), obstacles (M,L,2), obstacles_mask (M,L); M, R, K, L are dynamic;
- outputs: `logits` (M,5) action values, `predicted_targets` (M,K,2) the target movement model's prediction of
  p_k(t+1) - p_i(t) (for models without that model, the current relative positions; see `movement_model`);
- metadata props (`METADATA_*` below): the observation layout version and the physical constants the policy
  was trained with, which must equal `onboard.spec`'s, plus the pads used in training and provenance.
`deploy/models/manifest.yaml` lists the models a fleet may run, each with its sha256.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from onboard import spec
from onboard.errors import ConfigError
from onboard.targets import canonical_name

INPUT_NAMES = spec.OBS_KEYS
OUTPUT_NAMES = ("logits", "predicted_targets")

# Metadata keys: the checked ones must match `onboard.spec` exactly (floats compared to 1e-9 relative).
METADATA_LAYOUT = "obs_layout_version"
METADATA_CHECKED = {
    "dt_s": spec.DT_S,
    "robot_max_speed_mps": spec.ROBOT_MAX_SPEED_MPS,
    "accel_mps2": spec.ACCEL_MPS2,
    "damping": spec.DAMPING,
    "visual_radius_m": spec.VISUAL_RADIUS_M,
    "n_actions": spec.N_ACTIONS,
}
METADATA_PADS = {"robots": "pad_robots", "targets": "pad_targets", "obstacles": "pad_obstacles"}
METADATA_INFO = (
    "obs_keys",
    "arch",
    "hidden",
    "use_entity_velocity",
    "movement_model",
    "actor_config",
    "train_config_sha256",
    "software_version",
    "target_escape",
)


class ModelError(ConfigError):
    """A policy model is missing, tampered with, not in the manifest, or stamped for other observations."""


def file_sha256(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def load_manifest(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Entries of a model manifest (`models:` list of mappings with at least name, file, sha256)."""
    import yaml

    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such model manifest")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ModelError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from exc
    models = data.get("models") if isinstance(data, dict) else None
    if not isinstance(models, list):
        raise ModelError(f"{path}: expected a mapping with a 'models' list")
    for i, entry in enumerate(models):
        if not isinstance(entry, dict) or not all(
            isinstance(entry.get(k), str) for k in ("name", "file", "sha256")
        ):
            raise ModelError(f"{path}: models[{i}] needs string keys name, file and sha256")
    return models


def _check_manifest(model_path: Path, sha: str, manifest: Path) -> dict[str, Any]:
    entries = load_manifest(manifest)
    for entry in entries:
        if entry["sha256"].lower() == sha:
            return entry
    for entry in entries:
        listed = (manifest.parent / entry["file"]).resolve()
        if listed == model_path.resolve():
            raise ModelError(
                f"{model_path}: sha256 {sha[:12]}... does not match {entry['sha256'][:12]}... listed for "
                f"'{entry['name']}' in {manifest} (file changed since export?)"
            )
    raise ModelError(f"{model_path}: sha256 {sha[:12]}... is not listed in {manifest}")


def _check_metadata(path: Path, meta: Mapping[str, str], expected_layout: int) -> None:
    if METADATA_LAYOUT not in meta:
        raise ModelError(
            f"{path}: no '{METADATA_LAYOUT}' in the model metadata (not exported by `meca export`?)"
        )
    if meta[METADATA_LAYOUT] != str(expected_layout):
        raise ModelError(
            f"{path}: observation layout version {meta[METADATA_LAYOUT]} in the model, this code builds "
            f"version {expected_layout}"
        )
    for key, want in METADATA_CHECKED.items():
        got = meta.get(key)
        try:
            ok = got is not None and math.isclose(float(got), float(want), rel_tol=1e-9, abs_tol=0.0)
        except ValueError:
            ok = False
        if not ok:
            raise ModelError(f"{path}: model metadata {key}={got} but onboard.spec has {want}")
    for key in METADATA_PADS.values():
        if not meta.get(key, "").isdigit():
            raise ModelError(f"{path}: model metadata {key}={meta.get(key)} is not a pad size")


def ort_session(path: Path):
    """An onnxruntime CPU session of the model file `path`, one thread, sequential: for one robot's
    observation the latency is call overhead, not arithmetic, and the agent shares its computer with the
    zenoh threads. Raises one of `ort_load_errors()` for a file onnxruntime cannot load."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort.InferenceSession(path.read_bytes(), sess_options=options, providers=["CPUExecutionProvider"])


def ort_load_errors() -> tuple[type[Exception], ...]:
    """The onnxruntime exceptions of a model file it cannot load (not a model, a broken graph, ...)."""
    from onnxruntime.capi import onnxruntime_pybind11_state as ort_errors

    return (
        ort_errors.Fail,
        ort_errors.InvalidArgument,
        ort_errors.InvalidProtobuf,
        ort_errors.InvalidGraph,
        ort_errors.NotImplemented,
        ort_errors.RuntimeException,
    )


class PolicyModel:
    """A checked ONNX policy: `act` for one robot's observation, `act_batch` for many.

    path: the .onnx file. manifest: `deploy/models/manifest.yaml` (or another); when given, the file's sha256
    must be listed in it; None skips that check (tests, development). expected_layout: the observation layout
    version that this code builds. Every failed check raises ModelError with one line.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        manifest: str | os.PathLike | None = None,
        expected_layout: int = spec.OBS_LAYOUT_VERSION,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise ModelError(f"{self.path}: no such model file")
        self.sha256 = file_sha256(self.path)
        self.manifest_entry = (
            None if manifest is None else _check_manifest(self.path, self.sha256, Path(manifest))
        )
        try:
            self._session = ort_session(self.path)
        except ort_load_errors() as exc:
            raise ModelError(f"{self.path}: onnxruntime cannot load it ({str(exc).splitlines()[0]})") from exc
        self.metadata: dict[str, str] = dict(self._session.get_modelmeta().custom_metadata_map)
        _check_metadata(self.path, self.metadata, expected_layout)
        inputs = tuple(i.name for i in self._session.get_inputs())
        outputs = tuple(o.name for o in self._session.get_outputs())
        if set(inputs) != set(INPUT_NAMES) or "logits" not in outputs:
            raise ModelError(f"{self.path}: inputs {inputs} / outputs {outputs} are not the policy contract")
        self._outputs = [o for o in OUTPUT_NAMES if o in outputs]

    @property
    def pads(self) -> dict[str, int]:
        """Padded sizes the model was trained with: {"robots": R, "targets": K, "obstacles": L}."""
        return {kind: int(self.metadata[key]) for kind, key in METADATA_PADS.items()}

    @property
    def target_escape(self) -> str:
        """The escape preset (onboard.targets canonical name) the model was trained on; models exported
        before the metadata had it were trained on mpe-f5's dynamics."""
        return self.metadata.get("target_escape") or canonical_name("mpe-f5")

    @property
    def arch(self) -> str:
        return self.metadata.get("arch", "unknown")

    @property
    def actor_config(self) -> dict[str, Any]:
        """The exporting actor's ActorConfig as a dict (for display; the robot needs none of it)."""
        return json.loads(self.metadata.get("actor_config", "{}"))

    def run(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """All outputs for a batch (M, ...) of observations, by output name."""
        feed = {key: np.ascontiguousarray(obs[key], dtype=np.float32) for key in INPUT_NAMES}
        return dict(zip(self._outputs, self._session.run(self._outputs, feed), strict=True))

    def act_batch(self, obs: Mapping[str, np.ndarray], rng: np.random.Generator | None = None) -> np.ndarray:
        """Actions (M,) int64 for a batch of observations: greedy, or sampled from the policy with `rng`."""
        logits = self._session.run(
            ["logits"], {k: np.asarray(obs[k], dtype=np.float32) for k in INPUT_NAMES}
        )[0]
        return select_actions(logits, rng)

    def act(
        self, obs: Mapping[str, np.ndarray], rng: np.random.Generator | None = None
    ) -> tuple[int, np.ndarray]:
        """Action (greedy, or sampled with `rng`) and the (5,) logits for one robot's unbatched observation."""
        feed = {key: np.asarray(obs[key], dtype=np.float32)[None] for key in INPUT_NAMES}
        logits = self._session.run(["logits"], feed)[0][0]
        return int(select_actions(logits[None], rng)[0]), logits


def select_actions(logits: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
    """(M, 5) logits -> (M,) actions: argmax when `rng` is None, else one sample of the softmax policy.

    PPO trains a stochastic policy; with 5 discrete accelerations sampling also acts as dithering (a robot
    that needs a velocity between two action levels gets it on average), so `meca eval --sample` and the
    agent's `sample` switch exist beside the greedy default.
    """
    if rng is None:
        return np.argmax(logits, axis=-1)
    z = logits - logits.max(axis=-1, keepdims=True)
    p = np.exp(z)
    cdf = np.cumsum(p, axis=-1)
    u = rng.random((logits.shape[0], 1)) * cdf[:, -1:]
    return np.minimum((cdf < u).sum(axis=-1), logits.shape[-1] - 1).astype(np.int64)
