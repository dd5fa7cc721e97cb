"""ONNX export of the communication actors (arch commc / commd) with the communication made explicit.

A robot's step is three calls, so a team can run them decentralized, exchanging hidden states in between
(sim/comm_policy.py `CommModel` is that runner; `meca eval` runs it):
  MODEL.onnx        encoder: ego (M,4), targets (M,K,4), targets_mask (M,K), obstacles (M,L,2),
                    obstacles_mask (M,L) -> hidden (M,H), the robot's h0 from its own observation (local or
                    global, as arch says);
  MODEL.round.onnx  one round: hidden (M,H), ego (M,4), neighbour_hidden (M,S,H), neighbour_ego (M,S,4),
                    neighbour_mask (M,S) -> hidden_next (M,H); run comm_rounds times;
  MODEL.head.onnx   hidden (M,H) -> logits (M,5).
M, K, L and S are dynamic. Every file carries `training.export.build_metadata`'s stamp plus comm_part,
comm_rounds and comm_view; the encoder, the file the manifest lists, also names the other two files with
their sha256, which the runner checks. The encoder does not have the policy contract's outputs, so the
robots' agent (onboard/model.py) refuses it: it has no channel for the messages.
"""

from __future__ import annotations

import copy
import os
import tempfile
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from onboard import spec
from onboard.model import file_sha256
from sim.comm_policy import (
    ARCH_VIEWS,
    ENCODER_INPUTS,
    META_FILES,
    META_PART,
    META_ROUNDS,
    META_VIEW,
    ROUND_INPUTS,
    CommModel,
    comm_observations,
    global_observations,
)
from training.comm_actor import CommActor

# onnxruntime against torch, float32, after export
_VERIFY_ATOL = 1e-4


class _Encoder(nn.Module):
    def __init__(self, actor: CommActor) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, ego, targets, targets_mask, obstacles, obstacles_mask):
        return self.actor.encode(ego, targets, targets_mask, obstacles, obstacles_mask)


class _Round(nn.Module):
    def __init__(self, actor: CommActor) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, hidden, ego, neighbour_hidden, neighbour_ego, neighbour_mask):
        return self.actor.round_update(hidden, ego, neighbour_hidden, neighbour_ego, neighbour_mask)


class _Head(nn.Module):
    def __init__(self, actor: CommActor) -> None:
        super().__init__()
        self.actor = actor

    def forward(self, hidden):
        return self.actor.head(hidden)


def part_paths(path: str | os.PathLike) -> dict[str, Path]:
    """The three files of an export to `path`: encoder (path itself), round and head beside it."""
    path = Path(path)
    stem = path.name[: -len(".onnx")] if path.name.endswith(".onnx") else path.name
    return {
        "encoder": path,
        "round": path.with_name(f"{stem}.round.onnx"),
        "head": path.with_name(f"{stem}.head.onnx"),
    }


def _example_args(part: str, hidden: int) -> tuple[torch.Tensor, ...]:
    """Trace inputs, every dynamic axis at a size distinct from the others and from 1."""
    g = torch.Generator().manual_seed(0)
    m, k, l, s = 2, 3, 4, 5
    if part == "encoder":
        return (
            torch.randn(m, spec.EGO_DIM, generator=g),
            torch.randn(m, k, spec.TARGET_FEAT_DIM, generator=g),
            (torch.rand(m, k, generator=g) < 0.6).float(),
            torch.randn(m, l, spec.OBSTACLE_FEAT_DIM, generator=g),
            (torch.rand(m, l, generator=g) < 0.6).float(),
        )
    if part == "round":
        return (
            torch.randn(m, hidden, generator=g),
            torch.randn(m, spec.EGO_DIM, generator=g),
            torch.randn(m, s, hidden, generator=g),
            torch.randn(m, s, spec.EGO_DIM, generator=g),
            (torch.rand(m, s, generator=g) < 0.6).float(),
        )
    return (torch.randn(m, hidden, generator=g),)


_IO = {
    "encoder": (ENCODER_INPUTS, ("hidden",)),
    "round": (ROUND_INPUTS, ("hidden_next",)),
    "head": (("hidden",), ("logits",)),
}
_SET_AXES = {"targets": "n_targets", "obstacles": "n_obstacles", "neighbour": "n_neighbours"}


def _dynamic_axes(names: tuple[str, ...]) -> dict[str, dict[int, str]]:
    axes = {}
    for name in names:
        axes[name] = {0: "batch"}
        for prefix, axis in _SET_AXES.items():
            if name.startswith(prefix):
                axes[name][1] = axis
    return axes


def _export_part(module: nn.Module, part: str, hidden: int, tmp: str, meta: Mapping[str, str]) -> None:
    from training.export import write_onnx

    inputs, outputs = _IO[part]
    with warnings.catch_warnings():
        # SetLSTM's empty-set branch is a trace-time constant (the runner never feeds an empty set), and the
        # LSTM's batch and length stay dynamic: export_comm_onnx verifies other sizes than the trace's.
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", message="Exporting a model to ONNX with a batch_size other than 1")
        write_onnx(
            module,
            _example_args(part, hidden),
            tmp,
            inputs,
            outputs,
            _dynamic_axes((*inputs, *outputs)),
            meta,
        )


def export_comm_onnx(
    actor: CommActor,
    path: str | os.PathLike,
    pads: Mapping[str, int],
    train_config: Mapping[str, Any] | None = None,
    verify: bool = True,
) -> dict[str, str]:
    """Write the encoder to `path` and the round and head models beside it (`part_paths`); return the
    encoder's metadata. verify: the step-by-step runner on the written files gives the torch actor's logits
    on random teams, at the pads and at twice them."""
    from training.export import build_metadata

    actor = copy.deepcopy(actor).cpu().float().eval()
    paths = part_paths(path)
    paths["encoder"].parent.mkdir(parents=True, exist_ok=True)
    base = build_metadata(actor, pads, train_config)
    base.update(
        {
            META_ROUNDS: str(actor.config.comm_rounds),
            META_VIEW: ARCH_VIEWS[actor.config.arch],
            "graph": "reference",
        }
    )
    modules = {"encoder": _Encoder(actor), "round": _Round(actor), "head": _Head(actor)}
    tmps = {}
    try:
        for part in ("round", "head", "encoder"):  # the encoder names the others' sha256
            fd, tmps[part] = tempfile.mkstemp(
                prefix=f".{paths[part].name}.", suffix=".tmp", dir=paths[part].parent
            )
            os.close(fd)
            meta = {**base, META_PART: part}
            if part == "encoder":
                for other, (file_key, sha_key) in META_FILES.items():
                    meta[file_key] = paths[other].name
                    meta[sha_key] = file_sha256(tmps[other])
            _export_part(modules[part], part, actor.config.hidden, tmps[part], meta)
        for part in ("round", "head", "encoder"):
            os.replace(tmps[part], paths[part])
        if verify:
            for scale in (1, 2):
                _verify(actor, paths["encoder"], {k: scale * int(v) for k, v in pads.items()}, seed=scale)
    finally:
        for tmp in tmps.values():
            Path(tmp).unlink(missing_ok=True)
    return {**base, META_PART: "encoder"}


def random_team_state(
    n_envs: int, pads: Mapping[str, int], seed: int = 0, side_m: float = 3.0
) -> dict[str, np.ndarray]:
    """World arrays of `n_envs` random teams of pads robots + 1, targets and obstacles (at least 1 each)."""
    rng = np.random.default_rng(seed)
    n, k, l = int(pads["robots"]) + 1, max(1, int(pads["targets"])), max(1, int(pads["obstacles"]))
    half = side_m / 2.0
    return {
        "robot_pos": rng.uniform(-half, half, (n_envs, n, 2)),
        "robot_vel": rng.uniform(-0.5, 0.5, (n_envs, n, 2)),
        "target_pos": rng.uniform(-half, half, (n_envs, k, 2)),
        "target_vel": rng.uniform(-0.5, 0.5, (n_envs, k, 2)),
        "obstacle_pos": rng.uniform(-half, half, (n_envs, l, 2)),
    }


_WORLD_KEYS = ("robot_pos", "robot_vel", "target_pos", "target_vel", "obstacle_pos")


def _world(state: Mapping[str, np.ndarray]) -> tuple[tuple[np.ndarray, ...], tuple[int, int, int]]:
    """The builders' positional world arrays and the pads that hold every entity, (N - 1, K, L)."""
    n, k, l = (state[key].shape[1] for key in ("robot_pos", "target_pos", "obstacle_pos"))
    return tuple(state[key] for key in _WORLD_KEYS), (n - 1, k, l)


def torch_team_outputs(actor: CommActor, state: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The torch actor's (logits (B, N, 5), hidden (B, N, H)) for world arrays (`random_team_state`), on the
    team rows the trainer's env gives it."""
    arrays, pads = _world(state)
    rows = comm_observations(*arrays, pads, ARCH_VIEWS[actor.config.arch])
    with torch.no_grad():
        out = actor.outputs({key: torch.from_numpy(v) for key, v in rows.items()})
    return out.logits.numpy(), out.embedding.numpy()


def runner_team_outputs(model: CommModel, state: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The ONNX runner's (logits, hidden) for the same world arrays, from each robot's own observation."""
    from onboard.observation import build_observations

    arrays, pads = _world(state)
    obs = (global_observations if model.view == "global" else build_observations)(*arrays, pads)
    hidden = model.team_hidden(obs)
    return model.team_logits(obs), hidden


def _verify(actor: CommActor, path: Path, pads: Mapping[str, int], seed: int) -> None:
    state = random_team_state(8, pads, seed=seed)
    got = runner_team_outputs(CommModel(path), state)
    want = torch_team_outputs(actor, state)
    for name, g, w in zip(("logits", "hidden"), got, want, strict=True):
        err = float(np.max(np.abs(g - w)))
        if not err <= _VERIFY_ATOL:
            raise RuntimeError(
                f"exported comm model's {name} differ from torch by {err:.2e} (> {_VERIFY_ATOL})"
            )


__all__ = ["export_comm_onnx", "part_paths", "random_team_state", "runner_team_outputs", "torch_team_outputs"]
