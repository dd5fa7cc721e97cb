"""Observations and the decentralized ONNX runner of the communication baselines MECA-DRL-CommC / CommD.

The two baselines of paper IV-A (training/comm_actor.py has the network) see the world in two ways:
- CommD ("local"): each robot's own observation of layout v1 (onboard/spec.py), entities within D^o only,
  and it talks only to the robots it sees (centre within D^o);
- CommC ("global"): the same layout with no visual radius (every robot, target and obstacle, nearest
  first; `global_observations`), and every robot talks to every other one.

Training needs every robot's input to hold what its messages are computed from, because the trainer's
imitation and PPO minibatches shuffle single robots. `team_view` therefore gives each robot a row with the
observations of its whole team: member 0 is the robot itself, then the other robots by distance from it,
padded with all-zero members to pads[0] + 1. The torch actor computes the message passing of the team
inside the row (the same numbers a team of robots exchanging messages computes; redundant N times, which
buys shuffle-proof samples). `VecEnv(comm_view=...)` returns these rows.

Who talks to whom (`neighbour_mask`, and `training.comm_actor.comm_adjacency` in torch) is read from the
observations, the same rule in both: robot j's message reaches robot i (j != i) when both see at least one
robot (a padded member sees none) and, for CommD, when their float32 ego positions lie within D^o. A robot
that sees no robot has no robot within D^o, so the first test only removes padding. The float32 distance can
differ from the observation builder's float64 test for a pair within a rounding error of D^o.

`CommModel` runs an exported model (training/comm_export.py: encoder, round and head files) for a whole team
step by step: every robot encodes its own observation, then for `comm_rounds` rounds it receives the hidden
states of the robots it may talk to (padded to N - 1 slots with a mask; the other slots hold zeros) and
updates its own, then its head gives the action values. All robots of all episodes run as one batch of rows
per call; a row holds only what its robot has. Numpy and onnxruntime only (no torch).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from onboard import spec
from onboard.observation import build_observations

__all__ = [
    "ARCH_VIEWS",
    "CommModel",
    "comm_observations",
    "global_observations",
    "is_comm_model",
    "neighbour_mask",
    "team_view",
]

# The observation each communication arch reads; other archs read the plain per-robot observation.
ARCH_VIEWS = {"commc": "global", "commd": "local"}
COMM_VIEWS = ("local", "global")
# Metadata of the exported files (training/comm_export.py).
META_PART = "comm_part"  # encoder | round | head
META_ROUNDS = "comm_rounds"
META_VIEW = "comm_view"
META_FILES = {
    "round": ("comm_round_file", "comm_round_sha256"),
    "head": ("comm_head_file", "comm_head_sha256"),
}
ENCODER_INPUTS = ("ego", "targets", "targets_mask", "obstacles", "obstacles_mask")
ROUND_INPUTS = ("hidden", "ego", "neighbour_hidden", "neighbour_ego", "neighbour_mask")


def global_observations(
    robot_pos: np.ndarray,
    robot_vel: np.ndarray,
    target_pos: np.ndarray,
    target_vel: np.ndarray,
    obstacle_pos: np.ndarray,
    pads: tuple[int, int, int],
) -> dict[str, np.ndarray]:
    """`onboard.observation.build_observations` without the visual radius: every entity fills a slot.

    Same arguments, layout, slot order (nearest first) and float64 arithmetic (it is that function with an
    infinite radius); equal to it number for number when every entity lies within D^o. A pad smaller than
    the entity count keeps the nearest ones.
    """
    return build_observations(
        robot_pos, robot_vel, target_pos, target_vel, obstacle_pos, pads, radius=math.inf
    )


def team_view(obs: Mapping[str, np.ndarray], members: int) -> dict[str, np.ndarray]:
    """Per-robot observations (B, N, ...) -> team rows (B, N, members, ...).

    Row (b, i) holds the observations of robot i (member 0) and of the other robots of episode b by distance
    from robot i (ego positions; stable, so ties keep index order), padded with all-zero members or cut to
    `members` (the farthest dropped).
    """
    ego = np.asarray(obs["ego"])
    b, n = ego.shape[:2]
    p = ego[..., :2].astype(np.float64)
    d = np.linalg.norm(p[:, :, None, :] - p[:, None, :, :], axis=-1)  # (B, N, N)
    d[:, np.arange(n), np.arange(n)] = -1.0  # the robot itself first
    keep = min(members, n)
    order = np.argsort(d, axis=-1, kind="stable")[..., :keep]  # (B, N, keep)
    b_idx = np.arange(b)[:, None, None]
    out = {}
    for key in spec.OBS_KEYS:
        v = np.asarray(obs[key], dtype=np.float32)
        rows = np.zeros((b, n, members, *v.shape[2:]), dtype=np.float32)
        rows[:, :, :keep] = v[b_idx, order]
        out[key] = rows
    return out


def comm_observations(
    robot_pos: np.ndarray,
    robot_vel: np.ndarray,
    target_pos: np.ndarray,
    target_vel: np.ndarray,
    obstacle_pos: np.ndarray,
    pads: tuple[int, int, int],
    view: str,
) -> dict[str, np.ndarray]:
    """Team rows (B, N, pads[0] + 1, ...) of the local (CommD) or global (CommC) observations of a batch."""
    if view not in COMM_VIEWS:
        raise ValueError(f"comm view must be one of {COMM_VIEWS}, got {view!r}")
    build = global_observations if view == "global" else build_observations
    obs = build(robot_pos, robot_vel, target_pos, target_vel, obstacle_pos, pads)
    return team_view(obs, int(pads[0]) + 1)


def neighbour_mask(ego: np.ndarray, robots_mask: np.ndarray, local: bool) -> np.ndarray:
    """(..., N, 4) egos and (..., N, R) robot masks -> (..., N, N) bool: [i, j] robot j's message reaches i.

    The rule of the module docstring, in the float32 arithmetic of `training.comm_actor.comm_adjacency`.
    """
    ego = np.asarray(ego, dtype=np.float32)
    present = np.asarray(robots_mask, dtype=np.float32).max(axis=-1, initial=0.0) > 0.5  # (..., N)
    n = ego.shape[-2]
    adj = present[..., :, None] & present[..., None, :] & ~np.eye(n, dtype=bool)
    if local:
        dx = ego[..., None, :, 0] - ego[..., :, None, 0]  # [i, j]: p_j - p_i
        dy = ego[..., None, :, 1] - ego[..., :, None, 1]
        adj &= np.sqrt(dx * dx + dy * dy) <= np.float32(spec.VISUAL_RADIUS_M)
    return adj


def _session(path: Path):
    from onboard.model import ort_session

    return ort_session(path)


def _metadata(path: str | os.PathLike) -> dict[str, str]:
    return dict(_session(Path(path)).get_modelmeta().custom_metadata_map)


def is_comm_model(path: str | os.PathLike) -> bool:
    """Whether `path` is the encoder file of an exported communication model (arch commc or commd); False
    for a missing or unreadable file, which `onboard.model.PolicyModel` then refuses with its own message."""
    from onboard.model import ort_load_errors

    p = Path(path)
    if not p.is_file():
        return False
    try:
        meta = _metadata(p)
    except ort_load_errors():
        return False
    return meta.get(META_PART) == "encoder" and meta.get("arch") in ARCH_VIEWS


class CommModel:
    """An exported communication model (encoder file `path`, its round and head files beside it).

    The encoder's metadata must pass the agent's layout and physics checks and name the other two files with
    their sha256; a file that differs is refused (ModelError).
    """

    def __init__(self, path: str | os.PathLike) -> None:
        from onboard.model import ModelError, _check_metadata, file_sha256

        self.path = Path(path)
        if not self.path.is_file():
            raise ModelError(f"{self.path}: no such model file")
        self._encoder = _session(self.path)
        self.metadata: dict[str, str] = dict(self._encoder.get_modelmeta().custom_metadata_map)
        _check_metadata(self.path, self.metadata, spec.OBS_LAYOUT_VERSION)
        if self.metadata.get(META_PART) != "encoder" or self.metadata.get("arch") not in ARCH_VIEWS:
            raise ModelError(f"{self.path}: not the encoder file of a commc / commd model")
        self.arch = self.metadata["arch"]
        self.view = ARCH_VIEWS[self.arch]
        self.rounds = int(self.metadata[META_ROUNDS])
        sessions = {}
        for part, (file_key, sha_key) in META_FILES.items():
            other = self.path.parent / self.metadata[file_key]
            if not other.is_file():
                raise ModelError(f"{self.path}: its {part} file {other} is missing")
            if file_sha256(other) != self.metadata[sha_key]:
                raise ModelError(f"{other}: sha256 differs from the one {self.path.name} was exported with")
            sessions[part] = _session(other)
        self._round, self._head = sessions["round"], sessions["head"]

    @property
    def pads(self) -> dict[str, int]:
        from onboard.model import METADATA_PADS

        return {kind: int(self.metadata[key]) for kind, key in METADATA_PADS.items()}

    @property
    def target_escape(self) -> str:
        return self.metadata.get("target_escape", "unknown")

    @property
    def actor_config(self) -> dict[str, Any]:
        return json.loads(self.metadata.get("actor_config", "{}"))

    # --- the three calls of one robot's step, batched over rows ---------------------------------------------
    def encode(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Own observations (M, ...) -> initial hidden states (M, H)."""
        feed = {k: np.ascontiguousarray(obs[k], dtype=np.float32) for k in ENCODER_INPUTS}
        return self._encoder.run(["hidden"], feed)[0]

    def round_update(self, hidden, ego, neighbour_hidden, neighbour_ego, mask) -> np.ndarray:
        """One message-passing round: (M, H), (M, 4), (M, S, H), (M, S, 4), (M, S) -> next hidden (M, H)."""
        args = (hidden, ego, neighbour_hidden, neighbour_ego, mask)
        feed = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in zip(ROUND_INPUTS, args, strict=True)}
        return self._round.run(["hidden_next"], feed)[0]

    def head(self, hidden: np.ndarray) -> np.ndarray:
        """Final hidden states (M, H) -> action values (M, 5)."""
        return self._head.run(["logits"], {"hidden": np.ascontiguousarray(hidden, dtype=np.float32)})[0]

    # --- a team ---------------------------------------------------------------------------------------------
    def observe(self, obs: Mapping[str, np.ndarray], world) -> dict[str, np.ndarray]:
        """What the robots of a batch read (B, N, ...): their own observations (CommD) or, for CommC, the
        global ones of `world` (sim.world.WorldState) at the pads of `obs`."""
        if self.view == "local":
            return {k: np.asarray(obs[k]) for k in spec.OBS_KEYS}
        pads = (obs["robots"].shape[2], obs["targets"].shape[2], obs["obstacles"].shape[2])
        return global_observations(
            world.robot_pos, world.robot_vel, world.target_pos, world.target_vel, world.obstacle_pos, pads
        )

    def team_logits(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Action values (B, N, 5) of every robot of B teams from their observations (B, N, ...)."""
        h = self.team_hidden(obs)
        b, n = h.shape[:2]
        return self.head(h.reshape(b * n, -1)).reshape(b, n, -1)

    def team_hidden(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """Final hidden states (B, N, H) of every robot of B teams, step by step: each robot encodes its own
        observation, then `rounds` times receives the hidden states along `neighbour_mask` and updates."""
        ego = np.asarray(obs["ego"], dtype=np.float32)
        b, n = ego.shape[:2]
        flat = {}
        for k in ENCODER_INPUTS:
            v = np.asarray(obs[k], dtype=np.float32).reshape(b * n, *np.shape(obs[k])[2:])
            if k != "ego" and v.shape[1] == 0:  # no slot of that type: one masked slot says the same
                v = np.zeros((b * n, 1, *v.shape[2:]), np.float32)
            flat[k] = v
        h = self.encode(flat).reshape(b, n, -1)
        adj = neighbour_mask(ego, obs["robots_mask"], local=self.view == "local")  # (B, N, N)
        if n > 1:  # robot i's slots: the other robots j != i in index order, N - 1 of them
            others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.intp)
            mask = adj[:, np.arange(n)[:, None], others]  # (B, N, N - 1)
        else:  # a lone robot: one masked slot
            others, mask = np.zeros((1, 1), np.intp), np.zeros((b, 1, 1), bool)
        nb_ego = np.where(mask[..., None], ego[:, others], 0.0)
        s = others.shape[1]
        for _ in range(self.rounds):
            nb_h = np.where(mask[..., None], h[:, others], 0.0)  # only what robot i received
            h = self.round_update(
                h.reshape(b * n, -1),
                ego.reshape(b * n, -1),
                nb_h.reshape(b * n, s, -1),
                nb_ego.reshape(b * n, s, -1),
                mask.reshape(b * n, s),
            ).reshape(b, n, -1)
        return h

    def policy(self, seed: int | None = None):
        """A `sim.evaluate.Policy`: greedy actions, or sampled ones from a generator seeded with `seed`."""
        from onboard.model import select_actions

        rng = np.random.default_rng(seed) if seed is not None else None

        def act(obs: dict, world) -> np.ndarray:
            logits = self.team_logits(self.observe(obs, world))
            b, n = logits.shape[:2]
            return select_actions(logits.reshape(b * n, -1), rng).reshape(b, n)

        return act
